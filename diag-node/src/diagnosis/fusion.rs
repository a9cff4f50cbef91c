//! Fusion of the stages into one diagnosis state (Fig. 3: decreasing importance, increasing
//! precision).
//!
//! ## States and transitions
//! - `Normal` -> `PossibleLeak`: stage 1 (limits) or stage 2 (slope check) raises its flag.
//! - `Normal`/`PossibleLeak` -> `LeakDetected`: stage 3 (Kalman LRT or CUSUM) raises its flag
//!   in the leak direction (level below what the inflow explains), or stages 2 and 5 agree
//!   (the slope check's mass balance is short of water while the EKF's 95 % interval of the
//!   leak area excludes zero): the small leaks the linear filter is too slow for.
//! - -> `LeakIsolatedSized`: the isolation below says "tank leak" and stage 5 (EKF) holds a
//!   leak area whose lower 95 % bound is above zero; the degree comes from the EKF leak flow.
//! - -> `OtherFault`: the isolation says pump, level sensor or flow sensor.
//!
//! ## Latching and clearing
//! `PossibleLeak` clears back to `Normal` after `possible_clear_s` (60 s) with no flag of
//! stages 1-3. `LeakDetected`, `LeakIsolatedSized` and `OtherFault` latch: a leak is not
//! forgotten because the controller hid it; only a restart of the node (a maintenance action)
//! clears them. `LeakIsolatedSized` keeps updating the size and degree.
//!
//! ## Isolation (the fingerprints)
//! - the Kalman flow channel (Qi against the pump model of eq. 21) or the RLS pump gain is off
//!   and tank 1's mass balance is consistent: **pump** degradation;
//! - the flow channel is off and the mass balance shows the same excess: **flow sensor**;
//! - the flow channel is fine, tank 1 loses water (eps1 > 0) and tank 2 confirms it
//!   (eps12 = eps1): **tank leak**;
//! - the flow channel is fine, tank 1's balance is off but tank 2's view is not: the **level
//!   sensor** of tank 1 (gain or bias: at one operating point the two are the same
//!   fingerprint).
//!
//! A level step flagged by stage 1 (a jump no water flow can make) marks the following
//! stage-2 window as the sensor's. A candidate must hold for the stage-2 window plus 10 s
//! before it is declared, so a transient inside one window cannot latch a wrong class.

use serde::Serialize;

use super::StageFlags;
use super::calibration::Calibration;
use super::ekf_stage::EkfOutput;
use super::kalman_stage::KalmanOutput;
use super::limits::LimitOutput;
use super::rls_stage::RlsOutput;
use super::slope::SlopeOutput;

/// The diagnosis state (DBC `DiagStatus.DiagState`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum DiagState {
    Normal = 0,
    PossibleLeak = 1,
    LeakDetected = 2,
    LeakIsolatedSized = 3,
    OtherFault = 4,
}

/// The isolated fault (DBC `DiagStatus.IsolatedFault`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum IsolatedFault {
    None = 0,
    TankLeak = 1,
    Pump = 2,
    LevelSensor = 3,
    FlowSensor = 4,
    Unknown = 5,
}

impl IsolatedFault {
    /// Snake-case name, as in the DBC value table.
    pub fn as_str(self) -> &'static str {
        match self {
            IsolatedFault::None => "none",
            IsolatedFault::TankLeak => "tank_leak",
            IsolatedFault::Pump => "pump",
            IsolatedFault::LevelSensor => "level_sensor",
            IsolatedFault::FlowSensor => "flow_sensor",
            IsolatedFault::Unknown => "unknown",
        }
    }
}

/// The degree of leakage (Section VI, Fig. 4) (DBC `DiagStatus.LeakDegree`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum LeakDegree {
    None = 0,
    Small = 1,
    Medium = 2,
    Large = 3,
    VeryLarge = 4,
}

impl LeakDegree {
    /// The degree of a leak flow, given the bounds of the calibration (percent of the
    /// nominal inflow): below the first bound "none", and so on.
    pub fn from_flow(flow_cm3s: f64, cal: &Calibration) -> LeakDegree {
        let pct = 100.0 * flow_cm3s / cal.degrees.nominal_inflow_cm3s;
        let b = &cal.degrees.lower_pct;
        if pct < b[0] {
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

    /// Snake-case name, as in the DBC value table.
    pub fn as_str(self) -> &'static str {
        match self {
            LeakDegree::None => "none",
            LeakDegree::Small => "small",
            LeakDegree::Medium => "medium",
            LeakDegree::Large => "large",
            LeakDegree::VeryLarge => "very_large",
        }
    }
}

/// What the fusion decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusionOutput {
    pub state: DiagState,
    pub isolated: IsolatedFault,
    pub degree: LeakDegree,
}

/// The state machine.
#[derive(Clone, Debug)]
pub struct Fusion {
    cal: Calibration,
    state: DiagState,
    isolated: IsolatedFault,
    degree: LeakDegree,
    candidate: IsolatedFault,
    candidate_since_s: f64,
    last_evidence_s: f64,
    possible_clear_s: f64,
    iso_persist_s: f64,
    last_level_step_s: f64,
    step_blanking_s: f64,
}

impl Fusion {
    /// A fusion in `Normal`.
    pub fn new(cal: &Calibration) -> Self {
        Fusion {
            cal: cal.clone(),
            state: DiagState::Normal,
            isolated: IsolatedFault::None,
            degree: LeakDegree::None,
            candidate: IsolatedFault::None,
            candidate_since_s: 0.0,
            last_evidence_s: f64::NEG_INFINITY,
            possible_clear_s: 60.0,
            // Longer than the stage-2 window, so a transient inside the window cannot latch.
            iso_persist_s: cal.thresholds.slope_window_s + 10.0,
            last_level_step_s: f64::NEG_INFINITY,
            step_blanking_s: cal.thresholds.slope_window_s + 5.0,
        }
    }

    /// The fingerprint classification of the current evidence (see the module docs).
    pub fn classify(
        &self,
        slope: &SlopeOutput,
        kf: &KalmanOutput,
        rls: &RlsOutput,
    ) -> IsolatedFault {
        if !slope.valid {
            return IsolatedFault::None;
        }
        let sigma = slope.sigma_cm3s;
        let flow_off = kf.flow_alarm || rls.alarm;
        let eps1_sig = slope.eps1_cm3s.abs() > 4.0 * sigma;
        let single = self.cal.rig.single_tank;
        if flow_off {
            return if eps1_sig {
                IsolatedFault::FlowSensor
            } else {
                IsolatedFault::Pump
            };
        }
        if !eps1_sig {
            return if kf.lrt_alarm || kf.cusum_alarm {
                IsolatedFault::Unknown
            } else {
                IsolatedFault::None
            };
        }
        if single {
            return if slope.eps1_cm3s > 0.0 {
                IsolatedFault::TankLeak
            } else {
                IsolatedFault::LevelSensor
            };
        }
        let tol = (4.0 * sigma).max(0.25 * slope.eps1_cm3s.abs());
        let tank2_agrees = (slope.eps12_cm3s - slope.eps1_cm3s).abs() < tol;
        if slope.eps1_cm3s > 0.0 && tank2_agrees {
            IsolatedFault::TankLeak
        } else if slope.eps12_cm3s.abs() < tol
            || (!tank2_agrees && slope.eps12_cm3s.abs() < 0.5 * slope.eps1_cm3s.abs())
        {
            // Tank 2 sees (nearly) no missing water while tank 1's balance is off: H1's sensor.
            IsolatedFault::LevelSensor
        } else {
            IsolatedFault::Unknown
        }
    }

    /// Update with the outputs of the five stages at time `t_s`.
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &mut self,
        t_s: f64,
        flags: &StageFlags,
        limit: &LimitOutput,
        slope: &SlopeOutput,
        kf: &KalmanOutput,
        rls: &RlsOutput,
        ekf: &EkfOutput,
    ) -> FusionOutput {
        // Evidence keeps a possible leak open: a stage flag, or a mass balance of tank 1 that is
        // significantly off in either direction (a level-sensor fault shows as water gained).
        let evidence = flags.limit
            || flags.slope
            || flags.kalman_lrt
            || flags.cusum
            || (slope.valid && slope.eps1_cm3s.abs() > 4.0 * slope.sigma_cm3s);
        if limit.violations & super::limits::V_H1_STEP != 0 {
            self.last_level_step_s = t_s;
        }
        if evidence {
            self.last_evidence_s = t_s;
        }
        // Stages 1-2: possible leak.
        if self.state == DiagState::Normal && (flags.limit || flags.slope) {
            self.state = DiagState::PossibleLeak;
        }
        // Stage 3: leak detected; or stages 2 and 5 together: the mass balance says water is
        // missing and the EKF's 95 % interval excludes a leak-free tank (the paper's
        // "very small leakages" that the linear filter misses, Section IX).
        if self.state < DiagState::LeakDetected
            && (flags.kalman_lrt || flags.cusum || (flags.slope && flags.ekf))
        {
            self.state = DiagState::LeakDetected;
        }
        // Isolation runs once any stage has raised evidence.
        if self.state != DiagState::Normal || flags.rls || kf.flow_alarm {
            let mut c = self.classify(slope, kf, rls);
            // Water cannot leave a tank in a jump: a level step inside the stage-2 window is
            // the sensor's, and the window's excess is not a leak.
            if matches!(c, IsolatedFault::TankLeak | IsolatedFault::Unknown)
                && t_s - self.last_level_step_s < self.step_blanking_s
            {
                c = IsolatedFault::LevelSensor;
            }
            if c != self.candidate {
                self.candidate = c;
                self.candidate_since_s = t_s;
            }
            let held = t_s - self.candidate_since_s >= self.iso_persist_s;
            if held {
                match c {
                    IsolatedFault::TankLeak
                        if self.state >= DiagState::LeakDetected && ekf.alarm =>
                    {
                        self.isolated = c;
                        self.state = DiagState::LeakIsolatedSized;
                    }
                    IsolatedFault::Pump
                    | IsolatedFault::LevelSensor
                    | IsolatedFault::FlowSensor => {
                        self.isolated = c;
                        self.state = DiagState::OtherFault;
                    }
                    _ => {}
                }
            }
        }
        if self.state == DiagState::LeakIsolatedSized {
            self.degree = LeakDegree::from_flow(ekf.flow_cm3s, &self.cal);
        }
        if self.state == DiagState::PossibleLeak
            && t_s - self.last_evidence_s > self.possible_clear_s
        {
            self.state = DiagState::Normal;
            self.candidate = IsolatedFault::None;
        }
        FusionOutput {
            state: self.state,
            isolated: self.isolated,
            degree: self.degree,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outputs(
        eps1: f64,
        eps12: f64,
        flow_alarm: bool,
    ) -> (SlopeOutput, KalmanOutput, RlsOutput, EkfOutput) {
        let slope = SlopeOutput {
            alarm: eps1 > 0.5,
            valid: true,
            eps1_cm3s: eps1,
            eps12_cm3s: eps12,
            sigma_cm3s: 0.1,
        };
        let kf = KalmanOutput {
            lrt_alarm: eps1 > 0.5,
            cusum_alarm: eps1 > 0.5,
            flow_alarm,
            ..Default::default()
        };
        let rls = RlsOutput::default();
        let ekf = EkfOutput {
            alarm: eps1 > 0.5,
            flow_cm3s: eps1,
            ..Default::default()
        };
        (slope, kf, rls, ekf)
    }

    fn run(eps1: f64, eps12: f64, flow_alarm: bool) -> FusionOutput {
        let cal = Calibration::nominal();
        let mut f = Fusion::new(&cal);
        let (s, k, r, e) = outputs(eps1, eps12, flow_alarm);
        let flags = StageFlags {
            slope: s.alarm,
            kalman_lrt: k.lrt_alarm,
            cusum: k.cusum_alarm,
            ekf: e.alarm,
            ..Default::default()
        };
        let mut out = f.update(0.0, &flags, &LimitOutput::default(), &s, &k, &r, &e);
        for i in 1..=400 {
            out = f.update(
                i as f64 * 0.1,
                &flags,
                &LimitOutput::default(),
                &s,
                &k,
                &r,
                &e,
            );
        }
        out
    }

    #[test]
    fn tank_leak_confirmed_by_tank2_is_isolated_and_sized() {
        let out = run(4.0, 4.1, false);
        assert_eq!(out.state, DiagState::LeakIsolatedSized);
        assert_eq!(out.isolated, IsolatedFault::TankLeak);
        assert_eq!(out.degree, LeakDegree::Medium); // 4 / 42.87 = 9.3 %
    }

    #[test]
    fn excess_in_tank1_not_seen_by_tank2_is_a_level_sensor_fault() {
        let out = run(3.0, 0.05, false);
        assert_eq!(out.isolated, IsolatedFault::LevelSensor);
        assert_eq!(out.state, DiagState::OtherFault);
    }

    #[test]
    fn flow_channel_off_with_consistent_balance_is_the_pump() {
        assert_eq!(run(0.0, 0.0, true).isolated, IsolatedFault::Pump);
    }

    #[test]
    fn flow_channel_off_with_the_same_excess_is_the_flow_sensor() {
        assert_eq!(run(2.5, 2.5, true).isolated, IsolatedFault::FlowSensor);
    }

    #[test]
    fn possible_leak_clears_after_a_quiet_minute_but_detection_latches() {
        let cal = Calibration::nominal();
        let mut f = Fusion::new(&cal);
        let (s, k, r, e) = outputs(0.0, 0.0, false);
        let flags = StageFlags {
            slope: true,
            ..Default::default()
        };
        assert_eq!(
            f.update(0.0, &flags, &LimitOutput::default(), &s, &k, &r, &e)
                .state,
            DiagState::PossibleLeak
        );
        let quiet = StageFlags::default();
        assert_eq!(
            f.update(61.0, &quiet, &LimitOutput::default(), &s, &k, &r, &e)
                .state,
            DiagState::Normal
        );
        let detected = StageFlags {
            cusum: true,
            ..Default::default()
        };
        f.update(70.0, &detected, &LimitOutput::default(), &s, &k, &r, &e);
        assert_eq!(
            f.update(500.0, &quiet, &LimitOutput::default(), &s, &k, &r, &e)
                .state,
            DiagState::LeakDetected
        );
    }

    #[test]
    fn degree_bounds_follow_the_calibration() {
        let cal = Calibration::nominal();
        let q = cal.degrees.nominal_inflow_cm3s;
        assert_eq!(LeakDegree::from_flow(0.005 * q, &cal), LeakDegree::None);
        assert_eq!(LeakDegree::from_flow(0.02 * q, &cal), LeakDegree::Small);
        assert_eq!(LeakDegree::from_flow(0.10 * q, &cal), LeakDegree::Medium);
        assert_eq!(LeakDegree::from_flow(0.20 * q, &cal), LeakDegree::Large);
        assert_eq!(LeakDegree::from_flow(0.50 * q, &cal), LeakDegree::VeryLarge);
    }
}
