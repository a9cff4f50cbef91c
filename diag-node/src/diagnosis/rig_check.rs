//! The rig check: does the rig the node runs on still match its calibration?
//!
//! A diagnosis built on a calibration of another rig, another sample period or another noise
//! level is confidently wrong. The rig check says so instead, with its own state and reasons
//! (DBC `DiagTrust`; `summary.json` `rig_check`), and never as a leak alarm.
//!
//! ## At start ([`RigCheck::new`])
//! - **period_mismatch**: the node's sample period is not the one the calibration was
//!   identified at (the discrete models, windows and noise per sample are per period). The
//!   diagnosis is refused: only stage 1 (model-free limits) runs. Recalibrate at this period.
//! - **config_mismatch**: the node's tank configuration (two-tank / single-tank) is not the
//!   calibration's, or a signal the calibrated configuration needs is not bound (Qi always; H2
//!   on two tanks). Refused the same way.
//! - **out_of_range**: the setpoint lies outside the level range the calibration covered.
//!
//! ## While running ([`RigCheck::update`], once per stage-2 window evaluation)
//! - **model_mismatch** (baseline): over the first `baseline_s` after stage 2 has a full
//!   window, the mean excess of tank 1's mass balance (eps1) and of tank 2's (eps12 - eps1)
//!   must be zero within `4 sigma / sqrt(independent windows)` plus `calibration_k` standard
//!   errors of the calibration. An excess already there when the diagnosis starts is not a leak
//!   that was seen appearing: the calibration does not describe this rig (or a leak predates
//!   the start). Leak decisions are suspended; the flag latches until the node restarts.
//! - **level_noise / flow_noise**: the running noise (median of the last blocks, measured as
//!   in the calibration: `diagnosis::noise`) over the calibrated one outside `[1/r, r]`
//!   (`noise_ratio_max`). Decisions continue, their thresholds use the measured noise; the flag
//!   clears when the ratio is back inside `[1/r', r']`, `r' = 1 + 0.75 (r - 1)`.
//! - **out_of_range**: the window's mean level outside the calibrated range widened by
//!   `max(2 cm, 10 %)`, while the mass balance shows nothing (a leak that moves the level is the
//!   leak's, not the range's). Follows the present, with the same widening as hysteresis.

use super::Calibration;
use super::noise::NoiseEstimator;
use super::slope::SlopeOutput;

/// The rig check's state (DBC `DiagTrust.RigCheck`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum RigCheckState {
    /// Not armed yet, or inside the baseline.
    Starting = 0,
    /// The rig matches its calibration.
    Ok = 1,
    /// A running check failed (see the reasons).
    Mismatch = 2,
    /// The diagnosis was refused at start (period or configuration).
    Refused = 3,
}

/// Reasons, as bits of [`RigCheckOutput::reasons`] (one DBC flag each).
pub mod reason {
    pub const PERIOD: u8 = 1;
    pub const CONFIG: u8 = 2;
    pub const MODEL: u8 = 4;
    pub const LEVEL_NOISE: u8 = 8;
    pub const FLOW_NOISE: u8 = 16;
    pub const OUT_OF_RANGE: u8 = 32;
    /// Name of each bit, in bit order (the summary's reason names).
    pub const NAMES: [(u8, &str); 6] = [
        (PERIOD, "period_mismatch"),
        (CONFIG, "config_mismatch"),
        (MODEL, "model_mismatch"),
        (LEVEL_NOISE, "level_noise"),
        (FLOW_NOISE, "flow_noise"),
        (OUT_OF_RANGE, "out_of_range"),
    ];
}

/// The node's side of the start check.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NodeContext {
    /// The node's sample period, s.
    pub period_s: f64,
    /// The configuration the node was told (None: not told, taken from the calibration).
    pub single_tank: Option<bool>,
    /// H2 and Qi are bound.
    pub has_h2: bool,
    pub has_qi: bool,
    /// The level setpoint, cm.
    pub setpoint_cm: f64,
}

/// What the rig check says.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigCheckOutput {
    pub state: RigCheckState,
    /// Bit set of [`reason`].
    pub reasons: u8,
    /// Leak decisions must not be taken (refused, or the model does not fit).
    pub suspend_decisions: bool,
    /// Measured over calibrated noise (NaN until measured).
    pub level_noise_ratio: f64,
    pub flow_noise_ratio: f64,
    /// Start-check messages (for the node's log).
    pub refused_because: Option<&'static str>,
}

/// The rig check.
#[derive(Clone, Debug)]
pub struct RigCheck {
    cal_level: f64,
    cal_flow: f64,
    ratio_max: f64,
    ratio_clear: f64,
    range: [f64; 2],
    margin: f64,
    baseline_evals: u32,
    indep_windows: f64,
    cal_k: f64,
    evals: u32,
    sum_eps1: f64,
    sum_eps2: f64,
    single_tank: bool,
    level: NoiseEstimator,
    level2: NoiseEstimator,
    flow: NoiseEstimator,
    out: RigCheckOutput,
    sticky: u8,
}

impl RigCheck {
    /// The start check.
    pub fn new(cal: &Calibration, node: &NodeContext) -> Self {
        let mut sticky = 0u8;
        let mut refused = None;
        if (node.period_s - cal.period_s).abs() > 1e-9 * cal.period_s.max(1e-9) {
            sticky |= reason::PERIOD;
            refused = Some("the calibration was identified at another sample period");
        }
        let config_ok = node.single_tank.is_none_or(|s| s == cal.rig.single_tank)
            && node.has_qi
            && (cal.rig.single_tank || node.has_h2);
        if !config_ok {
            sticky |= reason::CONFIG;
            refused = refused.or(Some(
                "the node's tank configuration or bound sensors differ from the calibration's",
            ));
        }
        let t = &cal.thresholds;
        let range = cal.data.h1_range_cm;
        let margin = (0.1 * cal.setpoint_cm).max(2.0);
        let mut reasons = sticky;
        if node.setpoint_cm < range[0] - margin || node.setpoint_cm > range[1] + margin {
            reasons |= reason::OUT_OF_RANGE;
        }
        let refused_now = sticky & (reason::PERIOD | reason::CONFIG) != 0;
        // Stage-2 evaluations happen once per second.
        let baseline_evals = t.baseline_s.round().max(1.0) as u32;
        RigCheck {
            cal_level: cal.noise.level_sigma_cm,
            cal_flow: cal.noise.flow_sigma_cm3s,
            ratio_max: t.noise_ratio_max,
            ratio_clear: 1.0 + 0.75 * (t.noise_ratio_max - 1.0),
            range,
            margin,
            baseline_evals,
            indep_windows: ((t.baseline_s + t.slope_window_s) / t.slope_window_s).max(1.0),
            cal_k: t.calibration_k,
            evals: 0,
            sum_eps1: 0.0,
            sum_eps2: 0.0,
            single_tank: cal.rig.single_tank,
            level: NoiseEstimator::new(),
            level2: NoiseEstimator::new(),
            flow: NoiseEstimator::new(),
            out: RigCheckOutput {
                state: if refused_now {
                    RigCheckState::Refused
                } else {
                    RigCheckState::Starting
                },
                reasons,
                suspend_decisions: refused_now,
                level_noise_ratio: f64::NAN,
                flow_noise_ratio: f64::NAN,
                refused_because: refused,
            },
            sticky,
        }
    }

    /// The latest output.
    pub fn output(&self) -> &RigCheckOutput {
        &self.out
    }

    /// Every sample: the noise estimators (H1, H2 and the flow model's residual).
    pub fn observe_noise(&mut self, h1_cm: f64, h2_cm: Option<f64>, flow_residual: Option<f64>) {
        self.level.push(h1_cm);
        match h2_cm {
            Some(h) if !self.single_tank => self.level2.push(h),
            _ => self.level2.break_history(),
        }
        match flow_residual {
            Some(r) => self.flow.push(r),
            None => self.flow.break_history(),
        }
    }

    /// The running noise levels once [`super::noise::RECENT`] blocks are measured (the rig
    /// check's flags): (level cm, flow cm^3/s).
    pub fn measured_noise(&self) -> (Option<f64>, Option<f64>) {
        self.measured_noise_early(super::noise::RECENT as u64)
    }

    /// The running noise levels once `min_blocks` blocks are measured (the thresholds follow
    /// them earlier than the flags do).
    pub fn measured_noise_early(&self, min_blocks: u64) -> (Option<f64>, Option<f64>) {
        let ready = |e: &NoiseEstimator| e.blocks() >= min_blocks;
        let level = if ready(&self.level) {
            let l1 = self.level.recent();
            Some(if ready(&self.level2) {
                ((l1 * l1 + self.level2.recent().powi(2)) / 2.0).sqrt()
            } else {
                l1
            })
        } else {
            None
        };
        let flow = ready(&self.flow).then(|| self.flow.recent());
        (level, flow)
    }

    /// One stage-2 window evaluation (armed). `evidence`: a stage currently reports a fault
    /// (out_of_range is then the fault's doing and not flagged).
    pub fn update(&mut self, slope: &SlopeOutput, evidence: bool) -> RigCheckOutput {
        if self.out.state == RigCheckState::Refused {
            return self.out;
        }
        let mut reasons = self.sticky;
        // Noise ratios, with hysteresis.
        let (level, flow) = self.measured_noise();
        let prev = self.out.reasons;
        let mut noise_flag = |bit: u8, measured: Option<f64>, cal: f64, ratio_out: &mut f64| {
            if let Some(m) = measured {
                let r = m / cal;
                *ratio_out = r;
                let was = prev & bit != 0;
                let out = r > self.ratio_max || r < 1.0 / self.ratio_max;
                let back = r < self.ratio_clear && r > 1.0 / self.ratio_clear;
                if out || (was && !back) {
                    reasons |= bit;
                }
            }
        };
        let mut lr = self.out.level_noise_ratio;
        let mut fr = self.out.flow_noise_ratio;
        noise_flag(reason::LEVEL_NOISE, level, self.cal_level, &mut lr);
        noise_flag(reason::FLOW_NOISE, flow, self.cal_flow, &mut fr);
        // Operating range, when the mass balance shows nothing.
        if slope.valid {
            let h = slope.h1_mean_cm;
            let outside = h < self.range[0] - self.margin || h > self.range[1] + self.margin;
            let well_inside =
                h > self.range[0] - 0.5 * self.margin && h < self.range[1] + 0.5 * self.margin;
            let was = prev & reason::OUT_OF_RANGE != 0;
            if !evidence && (outside || (was && !well_inside)) {
                reasons |= reason::OUT_OF_RANGE;
            }
        } else {
            reasons |= prev & reason::OUT_OF_RANGE;
        }
        // Baseline: the mass balances must be zero when the diagnosis starts.
        if slope.valid && slope.fresh && self.evals < self.baseline_evals {
            self.evals += 1;
            self.sum_eps1 += slope.eps1_cm3s;
            if !self.single_tank {
                self.sum_eps2 += slope.eps12_cm3s - slope.eps1_cm3s;
            }
            if self.evals == self.baseline_evals {
                let n = self.evals as f64;
                let root = self.indep_windows.sqrt();
                let m1 = self.sum_eps1 / n;
                let tol1 = 4.0 * slope.sigma_cm3s / root + self.cal_k * slope.bias_se_cm3s;
                let m2 = self.sum_eps2 / n;
                let tol2 = 4.0 * slope.sigma_cm3s.hypot(slope.sigma12_cm3s) / root
                    + self.cal_k * (slope.bias_se_cm3s + slope.bias12_se_cm3s);
                if m1.abs() > tol1 || (!self.single_tank && m2.abs() > tol2) {
                    self.sticky |= reason::MODEL;
                    reasons |= reason::MODEL;
                }
            }
        }
        let baseline_done = self.evals >= self.baseline_evals;
        self.out = RigCheckOutput {
            state: if reasons != 0 {
                RigCheckState::Mismatch
            } else if baseline_done {
                RigCheckState::Ok
            } else {
                RigCheckState::Starting
            },
            reasons,
            suspend_decisions: reasons & reason::MODEL != 0 || !baseline_done,
            level_noise_ratio: lr,
            flow_noise_ratio: fr,
            refused_because: None,
        };
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(cal: &Calibration) -> NodeContext {
        NodeContext {
            period_s: cal.period_s,
            single_tank: Some(cal.rig.single_tank),
            has_h2: true,
            has_qi: true,
            setpoint_cm: cal.setpoint_cm,
        }
    }

    fn window(eps1: f64, eps12: f64, h1: f64) -> SlopeOutput {
        SlopeOutput {
            valid: true,
            fresh: true,
            eps1_cm3s: eps1,
            eps12_cm3s: eps12,
            sigma_cm3s: 0.1,
            sigma12_cm3s: 0.1,
            bias_se_cm3s: 0.01,
            bias12_se_cm3s: 0.01,
            h1_mean_cm: h1,
            ..Default::default()
        }
    }

    #[test]
    fn another_period_or_configuration_is_refused_at_start() {
        let cal = Calibration::nominal();
        let ok = RigCheck::new(&cal, &node(&cal));
        assert_eq!(ok.output().state, RigCheckState::Starting);
        let p = RigCheck::new(
            &cal,
            &NodeContext {
                period_s: 0.05,
                ..node(&cal)
            },
        );
        assert_eq!(p.output().state, RigCheckState::Refused);
        assert_eq!(p.output().reasons, reason::PERIOD);
        assert!(p.output().suspend_decisions);
        let c = RigCheck::new(
            &cal,
            &NodeContext {
                single_tank: Some(true),
                ..node(&cal)
            },
        );
        assert_eq!(c.output().reasons, reason::CONFIG);
        let h2 = RigCheck::new(
            &cal,
            &NodeContext {
                has_h2: false,
                ..node(&cal)
            },
        );
        assert_eq!(h2.output().reasons, reason::CONFIG);
        let far = RigCheck::new(
            &cal,
            &NodeContext {
                setpoint_cm: 50.0,
                ..node(&cal)
            },
        );
        assert_eq!(far.output().reasons, reason::OUT_OF_RANGE);
        assert_eq!(far.output().state, RigCheckState::Starting);
    }

    #[test]
    fn balanced_baseline_is_ok_and_an_excess_there_is_a_model_mismatch() {
        let cal = Calibration::nominal();
        let mut good = RigCheck::new(&cal, &node(&cal));
        let mut bad = RigCheck::new(&cal, &node(&cal));
        let mut tank2_bad = RigCheck::new(&cal, &node(&cal));
        for _ in 0..cal.thresholds.baseline_s as usize {
            good.update(&window(0.02, -0.01, 30.0), false);
            bad.update(&window(1.5, 1.5, 30.0), true);
            tank2_bad.update(&window(0.0, 1.0, 30.0), true);
        }
        assert_eq!(good.output().state, RigCheckState::Ok);
        assert!(!good.output().suspend_decisions);
        assert_eq!(bad.output().reasons, reason::MODEL);
        assert!(bad.output().suspend_decisions);
        assert_eq!(tank2_bad.output().reasons, reason::MODEL);
        // Latched: a balanced window later does not clear it.
        bad.update(&window(0.0, 0.0, 30.0), false);
        assert_eq!(bad.output().state, RigCheckState::Mismatch);
    }

    #[test]
    fn noise_above_the_calibrated_is_flagged_and_clears_with_hysteresis() {
        let cal = Calibration::nominal();
        let mut rc = RigCheck::new(&cal, &node(&cal));
        let mut x = 12345u64;
        let mut gauss = || {
            // Sum of 12 uniforms: approximately standard normal.
            let mut s = -6.0;
            for _ in 0..12 {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                s += (x >> 11) as f64 / (1u64 << 53) as f64;
            }
            s
        };
        let blocks = super::super::noise::BLOCK * super::super::noise::RECENT;
        for k in 0..blocks + 10 {
            let _ = k;
            let h = 30.0 + 3.0 * cal.noise.level_sigma_cm * gauss();
            let h2 = 15.0 + 3.0 * cal.noise.level_sigma_cm * gauss();
            let f = cal.noise.flow_sigma_cm3s * gauss();
            rc.observe_noise(h, Some(h2), Some(f));
        }
        let out = rc.update(&window(0.0, 0.0, 30.0), false);
        assert!(out.reasons & reason::LEVEL_NOISE != 0, "{out:?}");
        assert!(out.reasons & reason::FLOW_NOISE == 0, "{out:?}");
        assert!((out.level_noise_ratio - 3.0).abs() < 0.3, "{out:?}");
        assert!(!out.suspend_decisions || out.state == RigCheckState::Mismatch);
        for _ in 0..blocks {
            let h = 30.0 + cal.noise.level_sigma_cm * gauss();
            let h2 = 15.0 + cal.noise.level_sigma_cm * gauss();
            rc.observe_noise(h, Some(h2), Some(cal.noise.flow_sigma_cm3s * gauss()));
        }
        let out = rc.update(&window(0.0, 0.0, 30.0), false);
        assert!(out.reasons & reason::LEVEL_NOISE == 0, "{out:?}");
    }

    #[test]
    fn a_level_outside_the_calibrated_range_is_flagged_unless_a_fault_explains_it() {
        let cal = Calibration::nominal();
        let mut rc = RigCheck::new(&cal, &node(&cal));
        let out = rc.update(&window(0.0, 0.0, 40.0), false);
        assert!(out.reasons & reason::OUT_OF_RANGE != 0);
        let mut rc = RigCheck::new(&cal, &node(&cal));
        let out = rc.update(&window(3.0, 3.0, 40.0), true);
        assert!(out.reasons & reason::OUT_OF_RANGE == 0);
    }
}
