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
//! detected, leak isolated and sized, other fault).

pub mod calibration;
pub mod ekf_stage;
pub mod fusion;
pub mod kalman_stage;
pub mod limits;
pub mod rls_stage;
pub mod slope;

pub use calibration::{Calibration, CalibrationError};
pub use fusion::{DiagState, IsolatedFault, LeakDegree};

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
    pub degree: LeakDegree,
    /// Stage 3 residual e(k) (eq. 13) of the level channel over its standard deviation.
    pub residual_norm: f64,
    /// Stage 3 CUSUM statistic, in units of sigma.
    pub cusum_stat: f64,
    /// Stage 5 leak area estimate, cm^2.
    pub leak_area_cm2: f64,
    /// Stage 5 leak flow estimate, cm^3/s.
    pub leak_flow_cm3s: f64,
    /// 95 % half-width of the leak flow estimate, cm^3/s.
    pub leak_flow_ci95_cm3s: f64,
    /// Stage 4 estimated pole of the height model (eq. 20).
    pub a_hat: f64,
}

impl Default for DiagReport {
    fn default() -> Self {
        DiagReport {
            t_s: 0.0,
            state: DiagState::Normal,
            flags: StageFlags::default(),
            isolated: IsolatedFault::None,
            degree: LeakDegree::None,
            residual_norm: 0.0,
            cusum_stat: 0.0,
            leak_area_cm2: 0.0,
            leak_flow_cm3s: 0.0,
            leak_flow_ci95_cm3s: 0.0,
            a_hat: 1.0,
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

/// The diagnosis arms once the level has stayed within `arm_band_cm` of the setpoint for
/// `arm_s`: the operating point the linearised models (eqs. 5-7) and the calibration refer to.
/// Stage 1 runs from the first sample; stages 2-5 from arming on. Arming latches.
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

/// The whole pipeline.
pub struct Diagnosis {
    arm: ArmGate,
    limits: limits::LimitChecks,
    slope: slope::SlopeCheck,
    kalman: kalman_stage::KalmanStage,
    rls: rls_stage::RlsStage,
    ekf: ekf_stage::EkfStage,
    fusion: fusion::Fusion,
    report: DiagReport,
}

impl Diagnosis {
    /// Build every stage from the calibration, for the given controller and sample period.
    pub fn new(
        cal: &Calibration,
        ctrl: &ControllerParams,
        period_s: f64,
    ) -> Result<Self, DiagnosisError> {
        cal.validate()?;
        let t = &cal.thresholds;
        Ok(Diagnosis {
            arm: ArmGate {
                setpoint_cm: ctrl.setpoint_cm,
                band_cm: t.arm_band_cm,
                need: (t.arm_s / period_s).round() as u32,
                in_band: 0,
                armed: false,
            },
            limits: limits::LimitChecks::new(cal, period_s),
            slope: slope::SlopeCheck::new(cal, period_s),
            kalman: kalman_stage::KalmanStage::new(cal, ctrl, period_s)?,
            rls: rls_stage::RlsStage::new(cal, period_s)?,
            ekf: ekf_stage::EkfStage::new(cal, period_s)?,
            fusion: fusion::Fusion::new(cal),
            report: DiagReport::default(),
        })
    }

    /// Run the stages in order on one sample and fuse them.
    pub fn update(&mut self, s: &Sample) -> &DiagReport {
        let limit = self.limits.update(s);
        self.rls.observe_input(s.u_pct);
        if !self.arm.update(s) {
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
        let slope = self.slope.update(s);
        let kf = self.kalman.update(s);
        let rls = self.rls.update(s);
        let ekf = self.ekf.update(s);
        let flags = StageFlags {
            limit: limit.alarm,
            slope: slope.alarm,
            kalman_lrt: kf.lrt_alarm,
            cusum: kf.cusum_alarm,
            rls: rls.alarm,
            ekf: ekf.alarm,
        };
        let f = self
            .fusion
            .update(s.t_s, &flags, &limit, &slope, &kf, &rls, &ekf);
        self.report = DiagReport {
            t_s: s.t_s,
            state: f.state,
            flags,
            isolated: f.isolated,
            degree: f.degree,
            residual_norm: kf.residual_norm,
            cusum_stat: kf.cusum_stat,
            leak_area_cm2: ekf.area_cm2,
            leak_flow_cm3s: ekf.flow_cm3s,
            leak_flow_ci95_cm3s: ekf.flow_ci95_cm3s,
            a_hat: rls.a_hat,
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
