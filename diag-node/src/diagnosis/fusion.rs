//! Fusion of the stages into one diagnosis state (Fig. 3: decreasing importance, increasing
//! precision), for one fault or several at once.
//!
//! ## What the stages give the fusion (per stage-2 window, once per second)
//! - `eps1`: the water tank 1 loses beyond its leak-free outflow (stage 2, eq. 3);
//! - `eps12`: the same through both tanks, which does not use H1's value (eqs. 3 + 4);
//! - `r_f`: the measured inflow minus the calibrated pump model's flow, over the same window
//!   (stage 4); the flow channel is off when it is significant (`slope_sigma` sigmas) or stage
//!   4 flags the pump's gain;
//! - the level-step flag (stage 1), and the confirmations of stage 3 (LRT, CUSUM) and stage 5
//!   (EKF).
//!
//! ## Isolation (fingerprints; several at once)
//! Each fault moves these in its own way: a **tank leak** makes `eps1 = eps12 = q` (water
//! missing in both views); a **level-sensor** fault on H1 moves `eps1` but not `eps12`
//! (tank 2's view does not use H1's value); a **flow-sensor** offset `b` moves `r_f` and the
//! balances alike (`r_f = b`, `eps = q + b`); a **pump** fault moves `r_f` only (the tank gets
//! the water the sensor measures). So, with `q` the excess of the balance the level sensor
//! does not touch (`eps12` when tank 2 disagrees with tank 1, else `eps1`):
//! - tank 2 disagrees with tank 1, or a level step no flow can make (stage 1): **level
//!   sensor**, and a leak as well if `eps12` is significant;
//! - the flow channel is off: `q = r_f` is the **flow sensor** alone; `q = 0` is the **pump**
//!   alone; with `r_f < 0` (less water than the model) and `q > 0`, **pump and leak** (leak
//!   `q`); with `r_f > 0` and `q > r_f`, **flow sensor and leak** (leak `q - r_f`). A pump
//!   delivering less and a flow sensor reading low leave the same trace at one operating
//!   point: the pump is chosen, so a low-reading flow sensor with a leak is shown as pump and
//!   a smaller leak (documented in docs/diagnosis-trust.md);
//! - otherwise a significant positive `q` is a **tank leak**; a negative one (water from
//!   nowhere) is the level sensor on a single tank, unknown on two.
//!
//! A class must have been seen for the stage-2 window plus 10 s before it is latched, so a
//! transient inside one window cannot latch a wrong class: its evidence score grows by the
//! time between windows while the class is seen and falls twice as fast while it is not (an
//! on/off loop hides the pump's fingerprint whenever the pump is off, without clearing it). A
//! level step (stage 1) marks the following window as the sensor's.
//!
//! ## States and transitions
//! - `Normal` -> `PossibleLeak`: stage 1 (limits) or stage 2 (slope check) raises its flag.
//! - -> `LeakDetected`: the leak's mass-balance excess (above, after removing what an isolated
//!   sensor fault explains) is above stage 2's threshold, and stage 3 (LRT or CUSUM, leak
//!   direction) or stage 5 (EKF lower 95 % bound above zero) confirms it; while a sensor fault
//!   is isolated (stages 3 and 5 then see that fault too), the excess holding for the
//!   isolation time confirms it.
//! - -> `LeakIsolatedSized`: after at least [`DETECTED_DWELL_S`] in `LeakDetected` (every
//!   detected leak is shown as detected, on the bus and in the summary), the isolation holds
//!   "tank leak" and the size's lower 95 % bound is above zero. The size is stage 5's; while a
//!   flow-sensor fault is isolated its estimated offset is removed from stage 5's input, and
//!   while a level-sensor fault is isolated the size is tank 2's mass balance (`eps12`).
//! - -> `OtherFault`: a pump, level-sensor or flow-sensor fault is isolated (and no leak).
//! - -> `RigMismatch`: the rig check reports a mismatch and no fault is latched.
//!
//! The published state is the most important latched one: a leak (`LeakIsolatedSized`, then
//! `LeakDetected`) over `OtherFault`, both over `RigMismatch`, then `PossibleLeak` and
//! `Normal`. Every isolated fault is in the fault set (DBC `DiagTrust.Fault*` flags), with the
//! time it was isolated; `IsolatedFault` shows the tank leak if there is one, else the first
//! other fault isolated.
//!
//! ## What latches and what follows the present
//! Latch (until the node restarts, a maintenance action): `LeakDetected`,
//! `LeakIsolatedSized`, `OtherFault` and every fault in the fault set; a leak is not forgotten
//! because the controller hid it. Follow the present: `PossibleLeak` (clears after a quiet
//! minute), the leak's size, flow, interval, degree and a_hat, and the stage flags.
//!
//! ## Degree
//! Section VI's five degrees, by leak flow in percent of the leak-free inflow at the present
//! operating point (the calibration's Torricelli relations at the present level; the single
//! tank, which has no leak-free outflow, uses the calibration's nominal inflow): none < 1 <=
//! small < 5 <= medium < 15 <= large < 30 <= very large.

use super::StageFlags;
use super::calibration::Calibration;
use super::ekf_stage::EkfOutput;
use super::limits::LimitOutput;
use super::rls_stage::RlsOutput;
use super::slope::SlopeOutput;

/// Least time in `LeakDetected` before `LeakIsolatedSized`, s (longer than any status period,
/// so every detected leak is seen as detected on the bus).
pub const DETECTED_DWELL_S: f64 = 1.0;

// The diagnosis state, the isolated fault and the leak degree are the value tables of
// `DiagStatus` (DiagState, IsolatedFault, LeakDegree): the enums generated from tank.dbc, so the
// node publishes exactly the codes the DBC names.
pub use tankbench_dbc::msg::{DiagState, IsolatedFault, LeakDegree};

/// A set of isolated faults (DBC `DiagTrust.FaultTankLeak` ... `FaultFlowSensor`).
pub mod fault_set {
    pub const TANK_LEAK: u8 = 1;
    pub const PUMP: u8 = 2;
    pub const LEVEL_SENSOR: u8 = 4;
    pub const FLOW_SENSOR: u8 = 8;
    /// Each bit with its isolated-fault code.
    pub const BITS: [(u8, super::IsolatedFault); 4] = [
        (TANK_LEAK, super::IsolatedFault::TankLeak),
        (PUMP, super::IsolatedFault::Pump),
        (LEVEL_SENSOR, super::IsolatedFault::LevelSensor),
        (FLOW_SENSOR, super::IsolatedFault::FlowSensor),
    ];
}

/// The degree of leakage (Section VI, Fig. 4) of a leak flow in percent of the reference
/// inflow, with the calibration's bounds: below the first bound "none", and so on.
pub fn degree_from_pct(pct: f64, cal: &Calibration) -> LeakDegree {
    let b = &cal.degrees.lower_pct;
    if pct.is_nan() || pct < b[0] {
        LeakDegree::None
    } else if pct < b[1] {
        LeakDegree::Small
    } else if pct < b[2] {
        LeakDegree::Medium
    } else if pct < b[3] {
        LeakDegree::Large
    } else {
        LeakDegree::VeryLarge
    }
}

/// What the fusion decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusionOutput {
    pub state: DiagState,
    pub isolated: IsolatedFault,
    pub degree: LeakDegree,
    /// Every isolated fault ([`fault_set`] bits).
    pub faults: u8,
    /// The leak flow the size and degree come from, with its 95 % half-width, cm^3/s.
    pub leak_flow_cm3s: f64,
    pub leak_flow_ci95_cm3s: f64,
    pub leak_area_cm2: f64,
    /// The inflow the degree refers to, cm^3/s.
    pub reference_inflow_cm3s: f64,
    /// The flow-sensor offset removed from stage 5's input (0 unless a flow-sensor fault is
    /// isolated), cm^3/s.
    pub inflow_offset_cm3s: f64,
}

/// What one window's evidence says (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Classification {
    /// [`fault_set`] bits this window explains.
    pub faults: u8,
    /// The water missing from the tank once the sensor faults are removed, cm^3/s.
    pub leak_cm3s: f64,
    /// Its noise standard deviation and calibration standard error, cm^3/s.
    pub leak_sigma_cm3s: f64,
    pub leak_bias_se_cm3s: f64,
    /// The leak is above its threshold.
    pub leak: bool,
    /// Evidence that fits no fault (unknown).
    pub unexplained: bool,
}

/// The state machine.
#[derive(Clone, Debug)]
pub struct Fusion {
    cal: Calibration,
    slope_sigma: f64,
    cal_k: f64,
    leak_level: u8,
    faults: u8,
    first_other: IsolatedFault,
    degree: LeakDegree,
    /// Evidence scores of the candidate classes, s (see the module docs).
    score: [f64; 4],
    last_eval_s: f64,
    detected_at_s: f64,
    last_evidence_s: f64,
    possible_clear_s: f64,
    iso_persist_s: f64,
    last_level_step_s: f64,
    step_blanking_s: f64,
    last: Classification,
    inflow_offset: f64,
    out: FusionOutput,
}

// Candidate classes: indices into `Fusion::score`.
const C_LEAK: usize = 0;
const C_PUMP: usize = 1;
const C_LEVEL: usize = 2;
const C_FLOW: usize = 3;

impl Fusion {
    /// A fusion in `Normal`.
    pub fn new(cal: &Calibration) -> Self {
        Fusion {
            cal: cal.clone(),
            slope_sigma: cal.thresholds.slope_sigma,
            cal_k: cal.thresholds.calibration_k,
            leak_level: 0,
            faults: 0,
            first_other: IsolatedFault::None,
            degree: LeakDegree::None,
            score: [0.0; 4],
            last_eval_s: f64::NAN,
            detected_at_s: f64::NAN,
            last_evidence_s: f64::NEG_INFINITY,
            possible_clear_s: 60.0,
            // Longer than the stage-2 window, so a transient inside the window cannot latch.
            iso_persist_s: cal.thresholds.slope_window_s + 10.0,
            last_level_step_s: f64::NEG_INFINITY,
            step_blanking_s: cal.thresholds.slope_window_s + 5.0,
            last: Classification::default(),
            inflow_offset: 0.0,
            out: FusionOutput {
                state: DiagState::Normal,
                isolated: IsolatedFault::None,
                degree: LeakDegree::None,
                faults: 0,
                leak_flow_cm3s: 0.0,
                leak_flow_ci95_cm3s: 0.0,
                leak_area_cm2: 0.0,
                reference_inflow_cm3s: cal.reference_inflow_cm3s(cal.setpoint_cm),
                inflow_offset_cm3s: 0.0,
            },
        }
    }

    /// The fingerprint classification of one window's evidence (see the module docs).
    /// `level_step`: stage 1 saw a level step inside the window.
    pub fn classify(
        &self,
        slope: &SlopeOutput,
        rls: &RlsOutput,
        level_step: bool,
    ) -> Classification {
        let mut c = Classification::default();
        if !slope.valid {
            return c;
        }
        let k = self.slope_sigma;
        let ck = self.cal_k;
        let single = self.cal.rig.single_tank;
        // Tank 2 disagrees with tank 1: H1's sensor (eps12 does not use H1's value).
        let tank2_off = !single && {
            let d = slope.eps1_cm3s - slope.eps12_cm3s;
            let sd = slope.sigma_cm3s.hypot(slope.sigma12_cm3s);
            let tol = (k * sd + ck * (slope.bias_se_cm3s + slope.bias12_se_cm3s))
                .max(0.25 * slope.eps1_cm3s.abs().min(slope.eps12_cm3s.abs()));
            d.abs() > tol
        };
        let level = tank2_off || level_step || self.faults & fault_set::LEVEL_SENSOR != 0;
        let (mut q, sq, bq) = if level && !single {
            (slope.eps12_cm3s, slope.sigma12_cm3s, slope.bias12_se_cm3s)
        } else {
            (slope.eps1_cm3s, slope.sigma_cm3s, slope.bias_se_cm3s)
        };
        let thr_q = k * sq + ck * bq;
        if tank2_off || level_step {
            c.faults |= fault_set::LEVEL_SENSOR;
        }
        // The flow channel over the same window as the mass balances: off when its residual
        // is significant there, or stage 4 flags the pump's gain.
        let rf = rls.flow_residual_window_cm3s;
        let sf = rls.flow_residual_window_sigma_cm3s;
        let flow_off = rls.alarm || (rls.armed && rf.abs() > k * sf);
        let flow_known = self.faults & fault_set::FLOW_SENSOR != 0;
        let mut sigma_leak = sq;
        if flow_known {
            // An isolated flow-sensor offset is removed from the balance.
            q -= rf;
            sigma_leak = sq.hypot(sf);
        } else if flow_off {
            let tol = (k * sq.hypot(sf) + ck * bq).max(0.25 * rf.abs());
            if (q - rf).abs() < tol {
                c.faults |= fault_set::FLOW_SENSOR;
                q -= rf;
                sigma_leak = sq.hypot(sf);
            } else if q.abs() < thr_q || (rf < 0.0 && q > 0.0) {
                // The pump alone (the balance is fine), or the pump and a leak.
                c.faults |= fault_set::PUMP;
            } else if rf > 0.0 && q > rf {
                c.faults |= fault_set::FLOW_SENSOR;
                q -= rf;
                sigma_leak = sq.hypot(sf);
            } else {
                c.unexplained = true;
            }
        }
        c.leak_cm3s = q;
        c.leak_sigma_cm3s = sigma_leak;
        c.leak_bias_se_cm3s = bq;
        if level_step {
            // Water cannot leave a tank in a jump: a level step inside the window is the
            // sensor's, and the window's balances (both use H1's change) say nothing of a leak.
            return c;
        }
        let thr_leak = k * sigma_leak + ck * bq;
        if q > thr_leak && !c.unexplained {
            c.leak = true;
            c.faults |= fault_set::TANK_LEAK;
        } else if q < -thr_leak && c.faults == 0 && !c.unexplained {
            // Water from nowhere: on a single tank only the level sensor does that.
            if single {
                c.faults |= fault_set::LEVEL_SENSOR;
            } else {
                c.unexplained = true;
            }
        }
        c
    }

    /// The latest output.
    pub fn output(&self) -> &FusionOutput {
        &self.out
    }

    /// Update with the outputs of the five stages at time `t_s`. `suspend`: the rig check
    /// says the model does not fit (or is still taking its baseline): no leak or fault is
    /// latched. `rig_mismatch`: the rig check reports a mismatch.
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &mut self,
        t_s: f64,
        flags: &StageFlags,
        limit: &LimitOutput,
        slope: &SlopeOutput,
        rls: &RlsOutput,
        ekf: &EkfOutput,
        suspend: bool,
        rig_mismatch: bool,
    ) -> FusionOutput {
        if limit.violations & super::limits::V_H1_STEP != 0 {
            self.last_level_step_s = t_s;
        }
        // Evidence keeps a possible leak open: a stage flag, or a mass balance of tank 1 that is
        // significantly off in either direction (a level-sensor fault shows as water gained).
        let evidence = flags.limit
            || flags.slope
            || flags.kalman_lrt
            || flags.cusum
            || slope.eps1_significant(4.0, self.cal_k);
        if evidence {
            self.last_evidence_s = t_s;
        }
        if self.leak_level == 0 && (flags.limit || flags.slope) {
            self.leak_level = 1;
        }
        if slope.valid && slope.fresh {
            let step = t_s - self.last_level_step_s < self.step_blanking_s;
            let c = self.classify(slope, rls, step);
            self.last = c;
            let dt = if self.last_eval_s.is_nan() {
                0.0
            } else {
                (t_s - self.last_eval_s).clamp(0.0, 10.0)
            };
            self.last_eval_s = t_s;
            let track = |score: &mut f64, on: bool| {
                *score = if on {
                    *score + dt
                } else {
                    (*score - 2.0 * dt).max(0.0)
                };
            };
            for (slot, bit) in [
                (C_PUMP, fault_set::PUMP),
                (C_LEVEL, fault_set::LEVEL_SENSOR),
                (C_FLOW, fault_set::FLOW_SENSOR),
            ] {
                track(&mut self.score[slot], c.faults & bit != 0);
            }
            track(&mut self.score[C_LEAK], c.leak);
            if c.leak && self.leak_level == 0 {
                self.leak_level = 1;
            }
            if !suspend {
                self.latch(t_s, flags, ekf);
            }
        }
        // Size and degree follow the present leak.
        let h1 = if slope.valid {
            slope.h1_mean_cm
        } else {
            ekf.h1_cm
        };
        let reference = self.cal.reference_inflow_cm3s(h1);
        let z95 = 1.959_963_984_540_054;
        let (flow, ci, area) = if self.faults & fault_set::LEVEL_SENSOR != 0 {
            // The balance the faulty sensor does not touch.
            let c = &self.last;
            let root = (2.0 * self.cal.rig.g_cm_s2 * h1.max(1e-9)).sqrt();
            (
                c.leak_cm3s.max(0.0),
                z95 * c.leak_sigma_cm3s.hypot(c.leak_bias_se_cm3s),
                c.leak_cm3s.max(0.0) / root,
            )
        } else {
            (ekf.flow_cm3s, ekf.flow_ci95_cm3s, ekf.area_cm2)
        };
        if self.leak_level >= 3 {
            self.degree = degree_from_pct(100.0 * flow / reference, &self.cal);
        }
        // A flow-sensor offset, once isolated, is removed from stage 5's input.
        self.inflow_offset = if self.faults & fault_set::FLOW_SENSOR != 0 {
            rls.flow_residual_window_cm3s
        } else {
            0.0
        };
        if self.leak_level == 1 && t_s - self.last_evidence_s > self.possible_clear_s {
            self.leak_level = 0;
        }
        let others = self.faults & !fault_set::TANK_LEAK != 0;
        let state = match self.leak_level {
            3 => DiagState::LeakIsolatedSized,
            2 => DiagState::LeakDetected,
            _ if others => DiagState::OtherFault,
            _ if rig_mismatch => DiagState::RigMismatch,
            1 => DiagState::PossibleLeak,
            _ => DiagState::Normal,
        };
        let isolated = if self.faults & fault_set::TANK_LEAK != 0 {
            IsolatedFault::TankLeak
        } else {
            self.first_other
        };
        self.out = FusionOutput {
            state,
            isolated,
            degree: self.degree,
            faults: self.faults,
            leak_flow_cm3s: flow,
            leak_flow_ci95_cm3s: ci,
            leak_area_cm2: area,
            reference_inflow_cm3s: reference,
            inflow_offset_cm3s: self.inflow_offset,
        };
        self.out
    }

    fn held_for(&self, slot: usize, d: f64) -> bool {
        self.score[slot] >= d
    }

    /// Latch what has held long enough (module docs).
    fn latch(&mut self, t_s: f64, flags: &StageFlags, ekf: &EkfOutput) {
        let persist = self.iso_persist_s;
        for (slot, bit, code) in [
            (C_PUMP, fault_set::PUMP, IsolatedFault::Pump),
            (C_LEVEL, fault_set::LEVEL_SENSOR, IsolatedFault::LevelSensor),
            (C_FLOW, fault_set::FLOW_SENSOR, IsolatedFault::FlowSensor),
        ] {
            if self.faults & bit == 0 && self.held_for(slot, persist) {
                self.faults |= bit;
                if self.first_other == IsolatedFault::None {
                    self.first_other = code;
                }
            }
        }
        let sensor_fault = self.faults & (fault_set::LEVEL_SENSOR | fault_set::FLOW_SENSOR) != 0;
        let leak_now = self.last.leak;
        if self.leak_level < 2 && leak_now {
            let confirmed = flags.kalman_lrt
                || flags.cusum
                || ekf.alarm
                || (sensor_fault && self.held_for(C_LEAK, persist));
            if confirmed {
                self.leak_level = 2;
                self.detected_at_s = t_s;
            }
        }
        if self.leak_level == 2 && t_s - self.detected_at_s >= DETECTED_DWELL_S {
            let c = &self.last;
            let sized = if self.faults & fault_set::LEVEL_SENSOR != 0 {
                c.leak_cm3s - 1.96 * c.leak_sigma_cm3s.hypot(c.leak_bias_se_cm3s) > 0.0
            } else {
                ekf.alarm
            };
            if self.held_for(C_LEAK, persist) && sized {
                self.leak_level = 3;
                self.faults |= fault_set::TANK_LEAK;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diagnosis::kalman_stage::KalmanOutput;

    struct Ev {
        eps1: f64,
        eps12: f64,
        rf: f64,
        flow_alarm: bool,
    }

    fn outputs(e: &Ev) -> (SlopeOutput, KalmanOutput, RlsOutput, EkfOutput) {
        let leak = e.eps1 > 0.5 || e.eps12 > 0.5;
        let slope = SlopeOutput {
            alarm: e.eps1 > 0.5,
            valid: true,
            fresh: true,
            eps1_cm3s: e.eps1,
            eps12_cm3s: e.eps12,
            sigma_cm3s: 0.1,
            sigma12_cm3s: 0.1,
            bias_se_cm3s: 0.01,
            bias12_se_cm3s: 0.01,
            threshold_cm3s: 0.53,
            hole_bound_cm3s: 0.0,
            hole_bound12_cm3s: 0.0,
            h1_mean_cm: 30.0,
            qi_mean_cm3s: 43.0,
        };
        let kf = KalmanOutput {
            lrt_alarm: leak,
            cusum_alarm: leak,
            flow_alarm: e.flow_alarm,
            ..Default::default()
        };
        let rls = RlsOutput {
            alarm: e.flow_alarm,
            armed: true,
            flow_residual_cm3s: e.rf,
            flow_residual_sigma_cm3s: 0.05,
            flow_residual_window_cm3s: e.rf,
            flow_residual_window_sigma_cm3s: 0.05,
            ..RlsOutput::default()
        };
        let ekf = EkfOutput {
            alarm: e.eps1 > 0.5,
            flow_cm3s: e.eps1.max(0.0),
            flow_ci95_cm3s: 0.2,
            area_cm2: e.eps1.max(0.0) / (2.0f64 * 980.0 * 30.0).sqrt(),
            h1_cm: 30.0,
            ..Default::default()
        };
        (slope, kf, rls, ekf)
    }

    fn flags_of(s: &SlopeOutput, k: &KalmanOutput, r: &RlsOutput, e: &EkfOutput) -> StageFlags {
        StageFlags {
            slope: s.alarm,
            kalman_lrt: k.lrt_alarm,
            cusum: k.cusum_alarm,
            rls: r.alarm,
            ekf: e.alarm,
            ..Default::default()
        }
    }

    /// Run `phases` of (evidence, seconds) at 1 s steps; returns every output.
    fn run(phases: &[(Ev, f64)]) -> Vec<FusionOutput> {
        let cal = Calibration::nominal();
        let mut f = Fusion::new(&cal);
        let mut t = 0.0;
        let mut out = vec![];
        for (e, dur) in phases {
            let (s, k, r, x) = outputs(e);
            let fl = flags_of(&s, &k, &r, &x);
            let end = t + dur;
            while t < end {
                out.push(f.update(t, &fl, &LimitOutput::default(), &s, &r, &x, false, false));
                t += 1.0;
            }
        }
        out
    }

    fn quiet() -> Ev {
        Ev {
            eps1: 0.0,
            eps12: 0.0,
            rf: 0.0,
            flow_alarm: false,
        }
    }

    #[test]
    fn tank_leak_confirmed_by_tank2_passes_leak_detected_then_is_isolated_and_sized() {
        let out = run(&[(
            Ev {
                eps1: 4.0,
                eps12: 4.1,
                ..quiet()
            },
            60.0,
        )]);
        let last = out.last().unwrap();
        assert_eq!(last.state, DiagState::LeakIsolatedSized);
        assert_eq!(last.isolated, IsolatedFault::TankLeak);
        assert_eq!(last.faults, fault_set::TANK_LEAK);
        // 4 cm^3/s of the leak-free inflow at 30 cm (42.87): 9.3 %.
        assert_eq!(last.degree, LeakDegree::Medium);
        let first_detected = out
            .iter()
            .position(|o| o.state == DiagState::LeakDetected)
            .expect("shown as detected");
        let first_sized = out
            .iter()
            .position(|o| o.state == DiagState::LeakIsolatedSized)
            .unwrap();
        assert!(first_sized > first_detected);
    }

    #[test]
    fn excess_in_tank1_not_seen_by_tank2_is_a_level_sensor_fault() {
        let out = run(&[(
            Ev {
                eps1: 3.0,
                eps12: 0.05,
                ..quiet()
            },
            60.0,
        )]);
        let last = out.last().unwrap();
        assert_eq!(last.isolated, IsolatedFault::LevelSensor);
        assert_eq!(last.state, DiagState::OtherFault);
        assert_eq!(last.faults, fault_set::LEVEL_SENSOR);
    }

    #[test]
    fn flow_channel_off_with_consistent_balance_is_the_pump() {
        let out = run(&[(
            Ev {
                rf: -6.0,
                flow_alarm: true,
                ..quiet()
            },
            60.0,
        )]);
        assert_eq!(out.last().unwrap().isolated, IsolatedFault::Pump);
        assert_eq!(out.last().unwrap().faults, fault_set::PUMP);
    }

    #[test]
    fn flow_channel_off_with_the_same_excess_is_the_flow_sensor() {
        let out = run(&[(
            Ev {
                eps1: 2.5,
                eps12: 2.5,
                rf: 2.5,
                flow_alarm: true,
            },
            60.0,
        )]);
        let last = out.last().unwrap();
        assert_eq!(last.isolated, IsolatedFault::FlowSensor);
        assert_eq!(last.faults, fault_set::FLOW_SENSOR);
        assert_eq!(last.state, DiagState::OtherFault);
    }

    #[test]
    fn a_leak_during_a_pump_fault_is_detected_and_both_are_isolated() {
        // Pump delivers 6 cm^3/s less than its model (the tank balance is unaffected), then a
        // 3 cm^3/s leak opens.
        let pump = Ev {
            rf: -6.0,
            flow_alarm: true,
            ..quiet()
        };
        let both = Ev {
            eps1: 3.0,
            eps12: 3.0,
            rf: -6.0,
            flow_alarm: true,
        };
        let out = run(&[(pump, 60.0), (both, 60.0)]);
        assert_eq!(out[59].state, DiagState::OtherFault);
        let last = out.last().unwrap();
        assert_eq!(last.state, DiagState::LeakIsolatedSized);
        assert_eq!(last.faults, fault_set::PUMP | fault_set::TANK_LEAK);
        assert_eq!(last.isolated, IsolatedFault::TankLeak);
        assert!(out.iter().any(|o| o.state == DiagState::LeakDetected));
    }

    #[test]
    fn a_pump_fault_after_a_leak_keeps_the_leak_and_adds_the_pump() {
        let leak = Ev {
            eps1: 3.0,
            eps12: 3.0,
            ..quiet()
        };
        let both = Ev {
            eps1: 3.0,
            eps12: 3.0,
            rf: -6.0,
            flow_alarm: true,
        };
        let out = run(&[(leak, 60.0), (both, 60.0)]);
        assert_eq!(out[59].state, DiagState::LeakIsolatedSized);
        let last = out.last().unwrap();
        assert_eq!(last.state, DiagState::LeakIsolatedSized);
        assert_eq!(last.faults, fault_set::PUMP | fault_set::TANK_LEAK);
    }

    #[test]
    fn a_leak_during_a_flow_sensor_fault_is_sized_without_the_offset() {
        let bias = Ev {
            eps1: 2.5,
            eps12: 2.5,
            rf: 2.5,
            flow_alarm: true,
        };
        let both = Ev {
            eps1: 5.5,
            eps12: 5.5,
            rf: 2.5,
            flow_alarm: true,
        };
        let out = run(&[(bias, 60.0), (both, 60.0)]);
        let last = out.last().unwrap();
        assert_eq!(last.faults, fault_set::FLOW_SENSOR | fault_set::TANK_LEAK);
        assert_eq!(last.inflow_offset_cm3s, 2.5);
        assert!(out.iter().any(|o| o.state == DiagState::LeakDetected));
    }

    #[test]
    fn a_leak_during_a_level_sensor_fault_is_seen_through_tank_2() {
        let sensor = Ev {
            eps1: -3.0,
            eps12: 0.0,
            ..quiet()
        };
        let both = Ev {
            eps1: 0.0,
            eps12: 3.0,
            ..quiet()
        };
        let out = run(&[(sensor, 60.0), (both, 60.0)]);
        let last = out.last().unwrap();
        assert_eq!(
            last.faults,
            fault_set::LEVEL_SENSOR | fault_set::TANK_LEAK,
            "{last:?}"
        );
        assert!((last.leak_flow_cm3s - 3.0).abs() < 1e-9);
    }

    #[test]
    fn possible_leak_clears_after_a_quiet_minute_but_detection_latches() {
        let cal = Calibration::nominal();
        let mut f = Fusion::new(&cal);
        let (s, _, r, e) = outputs(&quiet());
        let lim = LimitOutput::default();
        let flags = StageFlags {
            slope: true,
            ..Default::default()
        };
        assert_eq!(
            f.update(0.0, &flags, &lim, &s, &r, &e, false, false).state,
            DiagState::PossibleLeak
        );
        let quiet = StageFlags::default();
        assert_eq!(
            f.update(61.0, &quiet, &lim, &s, &r, &e, false, false).state,
            DiagState::Normal
        );
        let out = run(&[
            (
                Ev {
                    eps1: 3.0,
                    eps12: 3.0,
                    ..quiet_ev()
                },
                10.0,
            ),
            (quiet_ev(), 200.0),
        ]);
        assert_eq!(out.last().unwrap().state, DiagState::LeakDetected);
    }

    fn quiet_ev() -> Ev {
        quiet()
    }

    #[test]
    fn a_suspended_fusion_latches_nothing_and_shows_the_mismatch() {
        let cal = Calibration::nominal();
        let mut f = Fusion::new(&cal);
        let (s, k, r, e) = outputs(&Ev {
            eps1: 4.0,
            eps12: 4.0,
            ..quiet()
        });
        let fl = flags_of(&s, &k, &r, &e);
        let mut out = *f.output();
        for i in 0..100 {
            out = f.update(
                i as f64,
                &fl,
                &LimitOutput::default(),
                &s,
                &r,
                &e,
                true,
                true,
            );
        }
        assert_eq!(out.state, DiagState::RigMismatch);
        assert_eq!(out.faults, 0);
    }

    #[test]
    fn a_level_step_is_the_sensor_not_a_leak_even_while_both_balances_see_it() {
        let cal = Calibration::nominal();
        let mut f = Fusion::new(&cal);
        let step = LimitOutput {
            alarm: true,
            violations: crate::diagnosis::limits::V_H1_STEP,
        };
        // The step inside the window: both balances read it as water lost.
        let (s, k, r, e) = outputs(&Ev {
            eps1: 6.0,
            eps12: 6.0,
            ..quiet()
        });
        let fl = flags_of(&s, &k, &r, &e);
        let mut states = vec![];
        for i in 0..20 {
            let lim = if i == 0 { step } else { LimitOutput::default() };
            states.push(f.update(i as f64, &fl, &lim, &s, &r, &e, false, false));
        }
        // Past the window: tank 2 sees nothing, tank 1's balance is off (H1 reads low).
        let (s, k, r, e) = outputs(&Ev {
            eps1: -3.0,
            eps12: 0.0,
            ..quiet()
        });
        let fl = flags_of(&s, &k, &r, &e);
        for i in 20..90 {
            states.push(f.update(
                i as f64,
                &fl,
                &LimitOutput::default(),
                &s,
                &r,
                &e,
                false,
                false,
            ));
        }
        assert!(
            states.iter().all(|o| o.faults & fault_set::TANK_LEAK == 0
                && o.state != DiagState::LeakDetected),
            "{:?}",
            states.iter().map(|o| o.state).collect::<Vec<_>>()
        );
        let last = states.last().unwrap();
        assert_eq!(last.faults, fault_set::LEVEL_SENSOR);
        assert_eq!(last.state, DiagState::OtherFault);
    }

    #[test]
    fn degree_bounds_follow_the_calibration() {
        let cal = Calibration::nominal();
        assert_eq!(degree_from_pct(0.5, &cal), LeakDegree::None);
        assert_eq!(degree_from_pct(2.0, &cal), LeakDegree::Small);
        assert_eq!(degree_from_pct(10.0, &cal), LeakDegree::Medium);
        assert_eq!(degree_from_pct(20.0, &cal), LeakDegree::Large);
        assert_eq!(degree_from_pct(50.0, &cal), LeakDegree::VeryLarge);
        assert_eq!(degree_from_pct(f64::NAN, &cal), LeakDegree::None);
    }
}
