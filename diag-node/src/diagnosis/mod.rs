//! The leak diagnosis: the paper's stages, executed in order of decreasing importance and
//! increasing precision (Fig. 3), then fused by a state machine.
//!
//! | stage | module | paper | what it gives |
//! |---|---|---|---|
//! | 1 limit checks | [`limits`] | Sec. III | gross faults, fast, model-free |
//! | 2 knowledge-based slope check | [`slope`] | Sec. III, Fig. 4 | "possible leak", fast |
//! | 3 Kalman filter + LRT / CUSUM | [`kalman_stage`] | Sec. IV, eqs. 8-15, 18-19 | leak detected |
//! | 4 RLS on the flow and height models | [`rls_stage`] | Sec. V, VIII, eqs. 20-25 | isolation, a_hat, degree |
//! | 5 EKF, leak as augmented state | [`ekf_stage`] | Sec. IX (future work) | leak area and flow with CI |
//!
//! [`fusion`] turns the stage outputs into the diagnosis state (normal, possible leak, leak
//! detected, leak isolated and sized, other fault, rig mismatch) and the set of isolated
//! faults. [`rig_check`] says whether the rig still matches its calibration (at start: the
//! period and the configuration; while running: the mass balances at the start, the noise, the
//! operating range), measuring the noise as the calibration did ([`noise`]); every threshold
//! uses the measured noise where it is higher than the calibrated, and the calibration's
//! standard errors.

pub mod calibration;
pub mod ekf_stage;
pub mod fusion;
pub mod kalman_stage;
pub mod limits;
pub mod noise;
pub mod rig_check;
pub mod rls_stage;
pub mod slope;

pub use calibration::{Calibration, CalibrationError};
pub use fusion::{DiagState, IsolatedFault, LeakDegree};
pub use rig_check::{NodeContext, RigCheckState};

use crate::control::ControllerParams;

/// One sensor sample as the diagnosis sees it. Missing values are `None`: a stale value is
/// never substituted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Time since the node started, s.
    pub t_s: f64,
    /// Measured level of tank 1, cm.
    pub h1_cm: f64,
    /// Measured level of tank 2, cm.
    pub h2_cm: Option<f64>,
    /// Measured inflow, cm^3/s.
    pub qi_cm3s: Option<f64>,
    /// The pump command sent in reaction to this sample, %.
    pub u_pct: f64,
    /// False while the interlock holds the pump off.
    pub loop_closed: bool,
}

/// Which stages are raising their flag right now.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct StageFlags {
    pub limit: bool,
    pub slope: bool,
    pub kalman_lrt: bool,
    pub cusum: bool,
    pub rls: bool,
    pub ekf: bool,
}

/// The diagnosis output after each sample.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct DiagReport {
    pub t_s: f64,
    pub state: DiagState,
    pub flags: StageFlags,
    pub isolated: IsolatedFault,
    /// Every isolated fault ([`fusion::fault_set`] bits).
    pub faults: u8,
    pub degree: LeakDegree,
    /// Stage 3 residual e(k) (eq. 13) of the level channel over its standard deviation.
    pub residual_norm: f64,
    /// Stage 3 CUSUM statistic, in units of sigma.
    pub cusum_stat: f64,
    /// Leak area estimate, cm^2 (stage 5; tank 2's balance during a level-sensor fault).
    pub leak_area_cm2: f64,
    /// Leak flow estimate, cm^3/s.
    pub leak_flow_cm3s: f64,
    /// 95 % half-width of the leak flow estimate (calibration uncertainty included), cm^3/s.
    pub leak_flow_ci95_cm3s: f64,
    /// The leak's pole of eq. (20): 1 without a leak (stage 5).
    pub a_hat: f64,
    /// The inflow the degree refers to (leak-free inflow at the present level), cm^3/s.
    pub reference_inflow_cm3s: f64,
    /// Stage 4: flow the pump delivers at the present operating point over theta0's.
    pub pump_gain_ratio: f64,
    /// The rig check.
    pub rig_check: RigCheckState,
    /// Its reasons ([`rig_check::reason`] bits).
    pub rig_reasons: u8,
    /// Measured over calibrated noise (NaN until measured).
    pub level_noise_ratio: f64,
    pub flow_noise_ratio: f64,
}

impl Default for DiagReport {
    fn default() -> Self {
        DiagReport {
            t_s: 0.0,
            state: DiagState::Normal,
            flags: StageFlags::default(),
            isolated: IsolatedFault::None,
            faults: 0,
            degree: LeakDegree::None,
            residual_norm: 0.0,
            cusum_stat: 0.0,
            leak_area_cm2: 0.0,
            leak_flow_cm3s: 0.0,
            leak_flow_ci95_cm3s: 0.0,
            a_hat: 1.0,
            reference_inflow_cm3s: 0.0,
            pump_gain_ratio: 1.0,
            rig_check: RigCheckState::Starting,
            rig_reasons: 0,
            level_noise_ratio: f64::NAN,
            flow_noise_ratio: f64::NAN,
        }
    }
}

/// Why the diagnosis could not be built from a calibration.
#[derive(Debug, thiserror::Error)]
pub enum DiagnosisError {
    #[error("calibration: {0}")]
    Calibration(#[from] CalibrationError),
    #[error("stage {stage}: {reason}")]
    Design { stage: &'static str, reason: String },
}

/// The diagnosis arms once the level has stayed within the arm band of the setpoint for
/// `arm_s`: the operating point the linearised models (eqs. 5-7) and the calibration refer to.
/// The band is `arm_band_cm`, widened to the level range the calibration covered when the node
/// runs at the calibration's setpoint (an on/off loop swings as it did then). Stage 1 runs
/// from the first sample; stages 2-5 from arming on. Arming latches.
#[derive(Clone, Debug)]
struct ArmGate {
    setpoint_cm: f64,
    band_cm: f64,
    need: u32,
    in_band: u32,
    armed: bool,
}

impl ArmGate {
    fn update(&mut self, s: &Sample) -> bool {
        if !self.armed {
            if (s.h1_cm - self.setpoint_cm).abs() < self.band_cm {
                self.in_band += 1;
            } else {
                self.in_band = 0;
            }
            self.armed = self.in_band >= self.need;
        }
        self.armed
    }
}

/// Stages 2-5 (absent when the rig check refused the calibration).
struct ModelStages {
    slope: slope::SlopeCheck,
    kalman: kalman_stage::KalmanStage,
    rls: rls_stage::RlsStage,
    ekf: ekf_stage::EkfStage,
}

/// The whole pipeline.
pub struct Diagnosis {
    cal: Calibration,
    arm: ArmGate,
    limits: limits::LimitChecks,
    stages: Option<ModelStages>,
    rig: rig_check::RigCheck,
    fusion: fusion::Fusion,
    noise_in_use: (f64, f64),
    noise_blocks_seen: u64,
    report: DiagReport,
    /// The sample period, s, and the last sample's time and pump command (lost periods in
    /// between are predicted through with that command, which the actuator held).
    period_s: f64,
    last_sample: Option<(f64, f64)>,
}

/// Lost sample periods the model stages predict through; a longer silence is the sensor
/// timeout's (the node's safe state), not a hole.
const MAX_LOST_PERIODS: usize = 10;

/// Blocks of the running noise estimate before the thresholds follow it.
const NOISE_BLOCKS_FOR_THRESHOLDS: u64 = 3;

impl Diagnosis {
    /// Build every stage from the calibration, for the given controller and the node's side of
    /// the rig check (its period, configuration and bound sensors). A calibration the start
    /// check refuses (another period or configuration) gives a diagnosis that runs stage 1 only
    /// and reports the refusal ([`Diagnosis::refused`]).
    pub fn new(
        cal: &Calibration,
        ctrl: &ControllerParams,
        node: &NodeContext,
    ) -> Result<Self, DiagnosisError> {
        cal.validate()?;
        let t = &cal.thresholds;
        let period_s = node.period_s;
        let rig = rig_check::RigCheck::new(cal, node);
        let refused = rig.output().state == RigCheckState::Refused;
        let stages = if refused {
            None
        } else {
            Some(ModelStages {
                slope: slope::SlopeCheck::new(cal, period_s, ctrl.setpoint_cm),
                kalman: kalman_stage::KalmanStage::new(cal, ctrl, period_s)?,
                rls: rls_stage::RlsStage::new(cal, period_s)?,
                ekf: ekf_stage::EkfStage::new(cal, period_s)?,
            })
        };
        let same_setpoint = (ctrl.setpoint_cm - cal.setpoint_cm).abs() < 1e-6;
        let band = if same_setpoint {
            let r = cal.data.h1_range_cm;
            t.arm_band_cm
                .max(1.2 * (r[1] - ctrl.setpoint_cm).max(ctrl.setpoint_cm - r[0]))
        } else {
            t.arm_band_cm
        };
        let mut report = DiagReport {
            rig_check: rig.output().state,
            rig_reasons: rig.output().reasons,
            reference_inflow_cm3s: cal.reference_inflow_cm3s(ctrl.setpoint_cm),
            ..DiagReport::default()
        };
        if refused {
            report.state = DiagState::RigMismatch;
        }
        Ok(Diagnosis {
            cal: cal.clone(),
            arm: ArmGate {
                setpoint_cm: ctrl.setpoint_cm,
                band_cm: band,
                need: (t.arm_s / period_s).round() as u32,
                in_band: 0,
                armed: false,
            },
            limits: limits::LimitChecks::new(cal, period_s),
            stages,
            rig,
            period_s,
            last_sample: None,
            fusion: fusion::Fusion::new(cal),
            noise_in_use: (cal.noise.level_sigma_cm, cal.noise.flow_sigma_cm3s),
            noise_blocks_seen: 0,
            report,
        })
    }

    /// Why the start check refused the calibration (None: the model stages run).
    pub fn refused(&self) -> Option<&'static str> {
        self.rig.output().refused_because
    }

    /// Follow the measured noise where it is above the calibrated (every threshold then uses
    /// it; the calibrated one stays the floor).
    fn follow_noise(&mut self) {
        // The running estimate only moves when a block closes.
        let blocks = self.rig.noise_blocks();
        if blocks == self.noise_blocks_seen {
            return;
        }
        self.noise_blocks_seen = blocks;
        let (level, flow) = self.rig.measured_noise_early(NOISE_BLOCKS_FOR_THRESHOLDS);
        let level = level.unwrap_or(0.0).max(self.cal.noise.level_sigma_cm);
        let flow = flow.unwrap_or(0.0).max(self.cal.noise.flow_sigma_cm3s);
        // Only a change of more than 5 % is worth redesigning the thresholds for.
        let (l0, f0) = self.noise_in_use;
        if (level / l0 - 1.0).abs() < 0.05 && (flow / f0 - 1.0).abs() < 0.05 {
            return;
        }
        self.noise_in_use = (level, flow);
        self.limits.set_noise(level, flow);
        if let Some(st) = &mut self.stages {
            st.slope.set_noise(level, flow);
            st.ekf.set_noise(level, flow);
            st.kalman.set_noise_ratio(
                level / self.cal.noise.level_sigma_cm,
                flow / self.cal.noise.flow_sigma_cm3s,
            );
        }
    }

    /// Run the stages in order on one sample and fuse them.
    pub fn update(&mut self, s: &Sample) -> &DiagReport {
        let limit = self.limits.update(s);
        let q_model = match &mut self.stages {
            None => {
                self.report = DiagReport {
                    t_s: s.t_s,
                    flags: StageFlags {
                        limit: limit.alarm,
                        ..StageFlags::default()
                    },
                    ..self.report
                };
                return &self.report;
            }
            Some(st) => {
                // Periods whose samples never came (H1 frames lost on the bus): the stages
                // that model the rig's dynamics predict through them.
                if let Some((t0, u0)) = self.last_sample {
                    let lost = ((s.t_s - t0) / self.period_s).round() - 1.0;
                    if lost >= 1.0 && lost <= MAX_LOST_PERIODS as f64 {
                        for _ in 0..lost as usize {
                            let q = st.rls.lost_period(u0);
                            st.kalman.predict_lost(u0);
                            st.ekf.predict_lost(q);
                        }
                    }
                }
                st.rls.observe_input(s.u_pct)
            }
        };
        self.last_sample = Some((s.t_s, s.u_pct));
        self.rig.observe_noise(s.h1_cm, s.h2_cm, s.qi_cm3s, q_model);
        self.follow_noise();
        let armed = self.arm.update(s);
        let Some(st) = self.stages.as_mut().filter(|_| armed) else {
            self.report = DiagReport {
                t_s: s.t_s,
                flags: StageFlags {
                    limit: limit.alarm,
                    ..StageFlags::default()
                },
                ..self.report
            };
            return &self.report;
        };
        let slope = st.slope.update(s);
        let kf = st.kalman.update(s);
        let rls = st.rls.update(s);
        let ekf = st.ekf.update(s, q_model);
        let flags = StageFlags {
            limit: limit.alarm,
            slope: slope.alarm,
            kalman_lrt: kf.lrt_alarm,
            cusum: kf.cusum_alarm,
            rls: rls.alarm,
            ekf: ekf.alarm,
        };
        let rig = if slope.fresh {
            let evidence = flags.slope
                || flags.kalman_lrt
                || flags.cusum
                || flags.rls
                || kf.flow_alarm
                || slope.eps1_significant(4.0, self.cal.thresholds.calibration_k);
            self.rig.update(&slope, evidence)
        } else {
            *self.rig.output()
        };
        let f = self.fusion.update(
            s.t_s,
            &flags,
            &limit,
            &slope,
            &rls,
            &ekf,
            rig.suspend_decisions,
            rig.state == RigCheckState::Mismatch,
        );
        st.ekf.set_inflow_offset(f.inflow_offset_cm3s);
        self.report = DiagReport {
            t_s: s.t_s,
            state: f.state,
            flags,
            isolated: f.isolated,
            faults: f.faults,
            degree: f.degree,
            residual_norm: kf.residual_norm,
            cusum_stat: kf.cusum_stat,
            leak_area_cm2: f.leak_area_cm2,
            leak_flow_cm3s: f.leak_flow_cm3s,
            leak_flow_ci95_cm3s: f.leak_flow_ci95_cm3s,
            a_hat: ekf.a_hat,
            reference_inflow_cm3s: f.reference_inflow_cm3s,
            pump_gain_ratio: rls.pump_gain_ratio,
            rig_check: rig.state,
            rig_reasons: rig.reasons,
            level_noise_ratio: rig.level_noise_ratio,
            flow_noise_ratio: rig.flow_noise_ratio,
        };
        &self.report
    }

    /// True once stages 2-5 run.
    pub fn armed(&self) -> bool {
        self.arm.armed
    }

    /// The latest report.
    pub fn report(&self) -> &DiagReport {
        &self.report
    }
}
