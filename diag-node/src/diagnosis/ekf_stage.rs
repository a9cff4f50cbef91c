//! Stage 5, beyond the paper: the extended Kalman filter its conclusion calls for (Section IX),
//! on the nonlinear model (eqs. 2-4) with the leak orifice area C_dl as an augmented
//! random-walk state (see [`crate::estimation::ekf`]). It sizes the leak: area in cm^2 and flow
//! in cm^3/s with 95 % confidence half-widths. Its flag rises when the lower 95 % bound of the
//! area has stayed above `ekf_area_min_cm2` for 5 s, after a 60 s warm-up from its start (its
//! initial covariance is wide on purpose).

use super::{Calibration, DiagnosisError, Sample};
use crate::estimation::ekf::{EkfParams, LeakEkf};

/// What stage 5 says after a sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EkfOutput {
    pub alarm: bool,
    pub armed: bool,
    pub area_cm2: f64,
    pub area_ci95_cm2: f64,
    pub flow_cm3s: f64,
    pub flow_ci95_cm3s: f64,
}

/// Stage 5.
pub struct EkfStage {
    params: EkfParams,
    ekf: Option<LeakEkf>,
    area_min_cm2: f64,
    persist: u32,
    run: u32,
    warmup: u32,
    samples: u32,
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
            ekf: None,
            area_min_cm2: cal.thresholds.ekf_area_min_cm2,
            persist: (5.0 / period_s) as u32,
            run: 0,
            warmup: (60.0 / period_s) as u32,
            samples: 0,
            out: EkfOutput::default(),
        })
    }

    /// One sample (needs Qi, and H2 in the two-tank configuration).
    pub fn update(&mut self, s: &Sample) -> EkfOutput {
        let Some(qi) = s.qi_cm3s else { return self.out };
        let h2 = match (s.h2_cm, self.params.single_tank) {
            (Some(h2), _) => h2,
            (None, true) => 0.0,
            (None, false) => return self.out,
        };
        let ekf = match &mut self.ekf {
            Some(e) => e,
            None => match LeakEkf::new(self.params.clone(), s.h1_cm, h2) {
                Ok(e) => self.ekf.insert(e),
                Err(_) => return self.out,
            },
        };
        let est = ekf.step(qi, s.h1_cm, h2);
        self.samples = self.samples.saturating_add(1);
        let lower = est.area_cm2 - est.area_ci95_cm2;
        // The interval means something once the filter has forgotten its initial covariance.
        if lower > self.area_min_cm2 && self.samples > self.warmup {
            self.run += 1;
        } else {
            self.run = 0;
        }
        self.out = EkfOutput {
            alarm: self.run >= self.persist,
            armed: true,
            area_cm2: est.area_cm2,
            area_ci95_cm2: est.area_ci95_cm2,
            flow_cm3s: est.flow_cm3s,
            flow_ci95_cm3s: est.flow_ci95_cm3s,
        };
        self.out
    }
}
