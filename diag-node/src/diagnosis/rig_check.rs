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
//! - **out_of_range**: the setpoint lies outside the level range the calibration covered (two
//!   tanks: the discharge coefficients were measured there; the single tank's model has none).
//!
//! ## While running ([`RigCheck::update`], once per stage-2 window evaluation)
//! - **model_mismatch** (baseline): over the first `baseline_s` after stage 2 has a full
//!   window, the mean excess of tank 1's mass balance (eps1) and of tank 2's (eps12 - eps1)
//!   must be zero within `4 sigma / sqrt(independent windows)` plus `calibration_k` standard
//!   errors of the calibration. An excess already there when the diagnosis starts is not a leak
//!   that was seen appearing: the calibration does not describe this rig (or a leak predates
//!   the start). Leak decisions are suspended; the flag latches until the node restarts.
//!   A fault that appears inside the baseline (a stage reports evidence) ends it early: the
//!   windows before the evidence, less one window (which may already hold the fault), are
//!   tested alone when there is at least one window's worth of them; balanced, the baseline
//!   is done and the fault is diagnosed as one seen appearing; not, it is a model mismatch.
//!   With fewer, the baseline runs on as before (an excess from the start stays a mismatch).
//! - **level_noise / flow_noise**: the running noise (median of the last blocks, measured as
//!   in the calibration: `diagnosis::noise`) over the calibrated one outside `[1/r, r]`
//!   (`noise_ratio_max`). Decisions continue, their thresholds use the measured noise; the flag
//!   clears when the ratio is back inside `[1/r', r']`, `r' = 1 + 0.75 (r - 1)`.
//! - **out_of_range**: the window's mean level outside the calibrated range widened by
//!   `max(2 cm, 10 %)`, while the mass balance shows nothing (a leak that moves the level is the
//!   leak's, not the range's). Follows the present, with the same widening as hysteresis.

use super::Calibration;
use super::noise::NoiseMeter;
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
    /// Stage-2 evaluations per window, and the fewest clean ones an early end needs.
    window_evals: u32,
    evals: u32,
    /// The baseline's evaluations (tank 1's excess, tank 2's), `baseline_evals` at most.
    excess: Vec<(f64, f64)>,
    /// A stage has reported evidence inside the baseline (only the first time can end it).
    evidence_seen: bool,
    single_tank: bool,
    noise: NoiseMeter,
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
        if !cal.rig.single_tank
            && (node.setpoint_cm < range[0] - margin || node.setpoint_cm > range[1] + margin)
        {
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
            window_evals: t.slope_window_s.round().max(1.0) as u32,
            evals: 0,
            excess: Vec::with_capacity(baseline_evals.min(4096) as usize),
            evidence_seen: false,
            single_tank: cal.rig.single_tank,
            noise: NoiseMeter::new(
                cal.noise.level_sigma_cm,
                cal.noise.flow_sigma_cm3s,
                cal.rig.area1_cm2,
                cal.period_s,
                cal.rig.single_tank,
            ),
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

    /// The first `n` baseline evaluations: are both mass balances zero within
    /// `4 sigma / sqrt(indep)` plus `calibration_k` standard errors of the calibration?
    fn balanced(&self, n: usize, indep: f64, slope: &SlopeOutput) -> bool {
        let n = n.min(self.excess.len());
        if n == 0 {
            return true;
        }
        let (s1, s2) = self.excess[..n]
            .iter()
            .fold((0.0, 0.0), |(a, b), (e1, e2)| (a + e1, b + e2));
        let root = indep.max(1.0).sqrt();
        let m1 = s1 / n as f64;
        let tol1 = 4.0 * slope.sigma_cm3s / root + self.cal_k * slope.bias_se_cm3s;
        let m2 = s2 / n as f64;
        let tol2 = 4.0 * slope.sigma_cm3s.hypot(slope.sigma12_cm3s) / root
            + self.cal_k * (slope.bias_se_cm3s + slope.bias12_se_cm3s);
        m1.abs() <= tol1 && (self.single_tank || m2.abs() <= tol2)
    }

    /// The latest output.
    pub fn output(&self) -> &RigCheckOutput {
        &self.out
    }

    /// Every sample: the noise meter (H1, H2, and Qi against the flow model's output).
    pub fn observe_noise(
        &mut self,
        h1_cm: f64,
        h2_cm: Option<f64>,
        qi_cm3s: Option<f64>,
        q_model: f64,
    ) {
        self.noise.push(h1_cm, h2_cm, qi_cm3s, q_model);
    }

    /// Blocks the noise meter has closed (the running estimate changes only then).
    pub fn noise_blocks(&self) -> u64 {
        self.noise.blocks()
    }

    /// The running noise levels once [`super::noise::RECENT`] blocks are measured (the rig
    /// check's flags): (level cm, flow cm^3/s).
    pub fn measured_noise(&self) -> (Option<f64>, Option<f64>) {
        self.noise.recent(super::noise::RECENT as u64)
    }

    /// The running noise levels once `min_blocks` blocks are measured (the thresholds follow
    /// them earlier than the flags do).
    pub fn measured_noise_early(&self, min_blocks: u64) -> (Option<f64>, Option<f64>) {
        self.noise.recent(min_blocks)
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
        // Operating range, when the mass balance shows nothing (the single tank has no
        // level-dependent coefficient: its model holds at any level).
        if !self.single_tank && slope.valid {
            let h = slope.h1_mean_cm;
            let outside = h < self.range[0] - self.margin || h > self.range[1] + self.margin;
            let well_inside =
                h > self.range[0] - 0.5 * self.margin && h < self.range[1] + 0.5 * self.margin;
            let was = prev & reason::OUT_OF_RANGE != 0;
            if !evidence && (outside || (was && !well_inside)) {
                reasons |= reason::OUT_OF_RANGE;
            }
        } else if !self.single_tank {
            reasons |= prev & reason::OUT_OF_RANGE;
        }
        // Baseline: the mass balances must be zero when the diagnosis starts.
        if slope.valid && slope.fresh && self.evals < self.baseline_evals {
            // A fault appearing inside the baseline: the windows before it decide.
            let clean = self.evals.saturating_sub(self.window_evals);
            let first_evidence = evidence && !self.evidence_seen;
            self.evidence_seen |= evidence;
            if first_evidence && clean >= self.window_evals {
                let indep = f64::from(clean + self.window_evals) / f64::from(self.window_evals);
                if !self.balanced(clean as usize, indep, slope) {
                    self.sticky |= reason::MODEL;
                    reasons |= reason::MODEL;
                }
                self.evals = self.baseline_evals;
            } else {
                self.evals += 1;
                let eps2 = if self.single_tank {
                    0.0
                } else {
                    slope.eps12_cm3s - slope.eps1_cm3s
                };
                self.excess.push((slope.eps1_cm3s, eps2));
                if self.evals == self.baseline_evals
                    && !self.balanced(self.excess.len(), self.indep_windows, slope)
                {
                    self.sticky |= reason::MODEL;
                    reasons |= reason::MODEL;
                }
            }
            if self.evals >= self.baseline_evals {
                self.excess = Vec::new();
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

    /// The vcan suite's leak at 200 s fell inside the baseline and latched model_mismatch.
    /// A fault that appears there ends the baseline on the windows before it.
    #[test]
    fn a_fault_appearing_inside_the_baseline_ends_it_as_ok_and_one_there_from_the_start_is_a_mismatch()
     {
        let cal = Calibration::nominal();
        let w = cal.thresholds.slope_window_s as usize;
        assert!(cal.thresholds.baseline_s as usize > 4 * w);
        // Balanced for three windows, then a leak's excess with evidence.
        let mut appearing = RigCheck::new(&cal, &node(&cal));
        for _ in 0..3 * w {
            appearing.update(&window(0.02, -0.01, 30.0), false);
        }
        assert_eq!(appearing.output().state, RigCheckState::Starting);
        for _ in 0..5 {
            appearing.update(&window(1.5, 1.5, 30.0), true);
        }
        assert_eq!(appearing.output().state, RigCheckState::Ok);
        assert!(!appearing.output().suspend_decisions);
        // Too few clean windows before the evidence: the baseline runs on, and the excess
        // there from (nearly) the start is a mismatch.
        let mut early = RigCheck::new(&cal, &node(&cal));
        for _ in 0..w {
            early.update(&window(0.02, -0.01, 30.0), false);
        }
        for _ in 0..cal.thresholds.baseline_s as usize {
            early.update(&window(1.5, 1.5, 30.0), true);
        }
        assert_eq!(early.output().reasons, reason::MODEL);
        // Unbalanced before the evidence: a mismatch at once.
        let mut unbalanced = RigCheck::new(&cal, &node(&cal));
        for _ in 0..3 * w {
            unbalanced.update(&window(1.5, 1.5, 30.0), false);
        }
        unbalanced.update(&window(1.5, 1.5, 30.0), true);
        assert_eq!(unbalanced.output().reasons, reason::MODEL);
        assert!(unbalanced.output().suspend_decisions);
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
            rc.observe_noise(h, Some(h2), Some(f), 0.0);
        }
        let out = rc.update(&window(0.0, 0.0, 30.0), false);
        assert!(out.reasons & reason::LEVEL_NOISE != 0, "{out:?}");
        assert!(out.reasons & reason::FLOW_NOISE == 0, "{out:?}");
        assert!((out.level_noise_ratio - 3.0).abs() < 0.3, "{out:?}");
        assert!(!out.suspend_decisions || out.state == RigCheckState::Mismatch);
        for _ in 0..blocks {
            let h = 30.0 + cal.noise.level_sigma_cm * gauss();
            let h2 = 15.0 + cal.noise.level_sigma_cm * gauss();
            rc.observe_noise(h, Some(h2), Some(cal.noise.flow_sigma_cm3s * gauss()), 0.0);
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
