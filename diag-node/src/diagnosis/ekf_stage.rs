//! Stage 5, beyond the paper: the extended Kalman filter its conclusion calls for (Section IX),
//! on the nonlinear model (eqs. 2-4) with the leak orifice area C_dl as an augmented
//! random-walk state (see [`crate::estimation::ekf`]). It sizes the leak: area in cm^2 and flow
//! in cm^3/s with 95 % intervals.
//!
//! ## The intervals carry the calibration's uncertainty
//! The published intervals are the filter's for a leak that stays constant (its actual error
//! covariance with its own gains, without the random walk that lets it follow a change: see
//! [`crate::estimation::ekf`]); the flag's lower bound uses the filter's own, wider, interval.
//! The filter's covariances assume the link valve's C_db is exact. It is known to its
//! standard error `SE(C_db)`: the leak-free link flow at level H1 is then off by
//! `SE(C_db) sqrt(2g(H1 - H2))`, and the leak flow (the water tank 1 loses beyond it) by as
//! much. That term is added in quadrature to the filter's: the published 95 % half-width is
//! `1.96 sqrt(var_ekf + var_cal)`, for the flow and (divided by `sqrt(2 g H1)`) the area.
//!
//! ## a_hat
//! The pole of eq. (20) that the leak adds to tank 1 (linearising the leak flow of eq. (2) at
//! H1): `a_hat = exp(-T g C_dl / (A1 sqrt(2 g H1)))`. It is 1 without a leak at any operating
//! point and falls below 1 as the leak grows (the paper: a_hat = 1 without a leak, < 1 with
//! one); in the single tank it is eq. (20)'s pole itself.
//!
//! The flag rises when the lower 95 % bound of the area has stayed above `ekf_area_min_cm2`
//! for 5 s, after a 60 s warm-up from its start (its initial covariance is wide on purpose).

use super::{Calibration, DiagnosisError, Sample};
use crate::estimation::ekf::{EkfParams, LeakEkf};

/// 97.5 % quantile of the standard normal.
const Z95: f64 = 1.959_963_984_540_054;

/// What stage 5 says after a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EkfOutput {
    pub alarm: bool,
    pub armed: bool,
    pub area_cm2: f64,
    /// 95 % half-width of the area, calibration uncertainty included, cm^2.
    pub area_ci95_cm2: f64,
    pub flow_cm3s: f64,
    /// 95 % half-width of the leak flow, calibration uncertainty included, cm^3/s.
    pub flow_ci95_cm3s: f64,
    /// The leak's pole of eq. (20) (1 = no leak).
    pub a_hat: f64,
    /// The filtered level of tank 1, cm.
    pub h1_cm: f64,
}

impl Default for EkfOutput {
    fn default() -> Self {
        EkfOutput {
            alarm: false,
            armed: false,
            area_cm2: 0.0,
            area_ci95_cm2: 0.0,
            flow_cm3s: 0.0,
            flow_ci95_cm3s: 0.0,
            a_hat: 1.0,
            h1_cm: 0.0,
        }
    }
}

/// Stage 5.
pub struct EkfStage {
    params: EkfParams,
    cal: Calibration,
    ekf: Option<LeakEkf>,
    area_min_cm2: f64,
    persist: u32,
    run: u32,
    warmup: u32,
    samples: u32,
    inflow_offset_cm3s: f64,
    out: EkfOutput,
}

impl EkfStage {
    /// The filter's parameters from the calibration; it starts at the first complete sample.
    pub fn new(cal: &Calibration, period_s: f64) -> Result<Self, DiagnosisError> {
        let r = &cal.rig;
        let params = EkfParams {
            period_s,
            area1_cm2: r.area1_cm2,
            area2_cm2: r.area2_cm2,
            c_db_cm2: r.c_db_cm2,
            c_do_cm2: r.c_do_cm2,
            g_cm_s2: r.g_cm_s2,
            single_tank: r.single_tank,
            level_sigma_cm: cal.noise.level_sigma_cm,
            flow_sigma_cm3s: cal.noise.flow_sigma_cm3s,
            leak_walk_cm2: cal.thresholds.ekf_leak_walk_cm2,
            ..EkfParams::default()
        };
        params.validate().map_err(|e| DiagnosisError::Design {
            stage: "5 (EKF)",
            reason: e.to_string(),
        })?;
        Ok(EkfStage {
            params,
            cal: cal.clone(),
            ekf: None,
            area_min_cm2: cal.thresholds.ekf_area_min_cm2,
            persist: (5.0 / period_s) as u32,
            run: 0,
            warmup: (60.0 / period_s) as u32,
            samples: 0,
            inflow_offset_cm3s: 0.0,
            out: EkfOutput::default(),
        })
    }

    /// The noise levels the filter uses (measured ones, when higher than the calibrated).
    pub fn set_noise(&mut self, level_sigma_cm: f64, flow_sigma_cm3s: f64) {
        self.params.level_sigma_cm = level_sigma_cm;
        self.params.flow_sigma_cm3s = flow_sigma_cm3s;
        if let Some(e) = &mut self.ekf {
            e.set_noise(level_sigma_cm, flow_sigma_cm3s);
        }
    }

    /// A known offset of the measured inflow (a flow-sensor fault isolated by the fusion),
    /// removed from the filter's input so the leak stays sized during that fault.
    pub fn set_inflow_offset(&mut self, offset_cm3s: f64) {
        if offset_cm3s.is_finite() {
            self.inflow_offset_cm3s = offset_cm3s;
        }
    }

    /// A sample period that brought no sample (its frames lost): the EKF predicts through it
    /// with the calibrated pump model's inflow `q_model_cm3s`.
    pub fn predict_lost(&mut self, q_model_cm3s: f64) {
        if let Some(e) = &mut self.ekf {
            e.predict(q_model_cm3s);
        }
    }

    /// One sample (needs H2 in the two-tank configuration). Without Qi (its frame lost) the
    /// prediction takes the calibrated pump model's inflow `q_model_cm3s`; the filter never
    /// starts on such a sample.
    pub fn update(&mut self, s: &Sample, q_model_cm3s: f64) -> EkfOutput {
        let qi = match s.qi_cm3s {
            Some(qi) => qi - self.inflow_offset_cm3s,
            None if self.ekf.is_some() && q_model_cm3s.is_finite() => q_model_cm3s,
            None => return self.out,
        };
        let h2 = match (s.h2_cm, self.params.single_tank) {
            (Some(h2), _) => h2,
            (None, true) => 0.0,
            (None, false) => return self.out,
        };
        let ekf = match &mut self.ekf {
            Some(e) => e,
            None => match LeakEkf::new(self.params.clone(), s.h1_cm.max(0.0), h2.max(0.0)) {
                Ok(e) => self.ekf.insert(e),
                Err(_) => return self.out,
            },
        };
        let est = ekf.step(qi, s.h1_cm, h2);
        self.samples = self.samples.saturating_add(1);
        let h1 = est.h1_cm.max(0.0);
        let root = (2.0 * self.params.g_cm_s2 * h1).sqrt();
        // The calibration's share of the uncertainty (module docs).
        let flow_cal_se = self.cal.link_flow_se_cm3s(h1);
        let with_cal = |ci_flow: f64, ci_area: f64| {
            let f = (ci_flow.powi(2) + (Z95 * flow_cal_se).powi(2)).sqrt();
            let a = if root > 0.0 {
                (ci_area.powi(2) + (Z95 * flow_cal_se / root).powi(2)).sqrt()
            } else {
                ci_area
            };
            (f, a)
        };
        let (_, area_ci95_filter) = with_cal(est.flow_ci95_cm3s, est.area_ci95_cm2);
        let (flow_ci95, area_ci95) = with_cal(est.flow_ci95_steady_cm3s, est.area_ci95_steady_cm2);
        let lower = est.area_cm2 - area_ci95_filter;
        // The interval means something once the filter has forgotten its initial covariance.
        if lower > self.area_min_cm2 && self.samples > self.warmup {
            self.run += 1;
        } else {
            self.run = 0;
        }
        let a_hat = if root > 0.0 {
            (-self.params.period_s * self.params.g_cm_s2 * est.area_cm2
                / (self.params.area1_cm2 * root))
                .exp()
        } else {
            1.0
        };
        self.out = EkfOutput {
            alarm: self.run >= self.persist,
            armed: true,
            area_cm2: est.area_cm2,
            area_ci95_cm2: area_ci95,
            flow_cm3s: est.flow_cm3s,
            flow_ci95_cm3s: flow_ci95,
            a_hat,
            h1_cm: est.h1_cm,
        };
        self.out
    }
}
