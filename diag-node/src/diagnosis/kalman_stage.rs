//! Stage 3: the Kalman filter designed for leak-free operation (Section IV, eqs. 8-15, and
//! Section VII, eqs. 18-19), with the likelihood-ratio test and a CUSUM on its residual.
//!
//! ## The model (A0, B0, C0)
//! The identified leak-free flow model u -> Qi (eq. 21, orders and delay d from the AIC; the
//! pump's pure delay is the filter's input delay, eq. 12's u(k - d)) in series with the tanks
//! linearised at the operating point (eqs. 5-6, alpha = 0: no leak), discretised at the
//! sample period:
//!
//! ```text
//! x = [x_flow (3, padded), h1, h2]            increments about (u0, Q0, H1_0, H2_0)
//! dh1/dt = (qi - k_l (h1 - h2)) / A1           k_l = C_db g / sqrt(2 g (H1_0 - H2_0))
//! dh2/dt = (k_l (h1 - h2) - k_o h2) / A2       k_o = C_do g / sqrt(2 g H2_0)
//! y = [Qi, H1, H2]
//! ```
//!
//! Q and R: R from the calibrated sensor noise (eq. 11); Q (eq. 10) has a fixed shape (flow
//! states 0.05 cm^3/s, levels 0.002 cm per sample) scaled by `kalman_q_scale`, which
//! `bench calibrate` picks by maximising the innovation likelihood on leak-free data. The gain
//! K0 is the Riccati solution (the paper's K0 = 25 would make the error loop unstable).
//!
//! ## Decisions
//! - LRT (eqs. 14-15) on the normalised H1 residual: a window mean that is significantly
//!   negative (the level is below what the inflow explains) raises `kalman_lrt`;
//! - a one-sided CUSUM on the same residual raises `cusum`;
//! - an LRT on the normalised Qi residual (either sign) raises the flow-channel flag used by
//!   the isolation (pump or flow-sensor fault).
//!
//! ## Thresholds that carry what is not known
//! The tests assume white unit-variance residuals. Three things break that, and each widens
//! the test by what it is measured to be:
//! - colour (the linearisation, the nonlinearity under on/off): the long-run variance of the
//!   normalised level residual on the calibration data (`fit.kalman_residual_lrv`) divides
//!   the residual by its square root;
//! - noise above the calibrated: the residual is divided by the measured over calibrated
//!   noise ratio when that exceeds 1 ([`KalmanStage::set_noise_ratio`]);
//! - the calibration's error: a C_db off by `calibration_k` standard errors is a constant
//!   flow error into tank 1, which leaves a steady residual the filter computes exactly
//!   ([`KalmanFilter::steady_normalized_innovation`]); the LRT threshold grows by that bias
//!   times sqrt(N) and the CUSUM drift by the bias. The flow channel gets the same from the
//!   pump model's standard error.
//!
//! The filter starts when the diagnosis arms (the loop has been near the setpoint for `arm_s`:
//! the linearisation holds there), and its decisions wait 30 s for the filter transient.

use nalgebra::{SMatrix, SVector};

use super::{Calibration, DiagnosisError, Sample};
use crate::control::ControllerParams;
use crate::estimation::detect::{Cusum, LrtDetector};
use crate::estimation::kalman::{KalmanDesign, KalmanFilter, StateSpace, ss_from_arx};

const NQ: usize = 3;
const N: usize = NQ + 2;
const M: usize = 3;

/// What stage 3 says after a sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct KalmanOutput {
    pub armed: bool,
    pub lrt_alarm: bool,
    pub cusum_alarm: bool,
    /// Flow channel (Qi residual) LRT alarm, either direction.
    pub flow_alarm: bool,
    /// Normalised H1 residual e(k)/sigma (eq. 13).
    pub residual_norm: f64,
    /// Normalised Qi residual.
    pub flow_residual_norm: f64,
    /// CUSUM statistic (lower side), sigma units.
    pub cusum_stat: f64,
    /// LRT statistic of the H1 channel.
    pub lrt_stat: f64,
    /// Normalised innovation squared e' S^-1 e of the latest sample (chi-square, 3 d.o.f.).
    pub nis: f64,
}

/// Stage 3.
pub struct KalmanStage {
    filter: KalmanFilter<N, M>,
    /// 1 / sqrt(long-run variance) of the level residual.
    level_scale: f64,
    level_noise_ratio: f64,
    flow_noise_ratio: f64,
    lrt: LrtDetector,
    flow_lrt: LrtDetector,
    cusum: Cusum,
    cusum_h: f64,
    warmup_samples: u32,
    since_arm: u32,
    armed: bool,
    u0: f64,
    q0: f64,
    h1_0: f64,
    h2_0: f64,
    single_tank: bool,
    out: KalmanOutput,
}

impl KalmanStage {
    /// Build the filter for the controller's setpoint.
    pub fn new(
        cal: &Calibration,
        ctrl: &ControllerParams,
        period_s: f64,
    ) -> Result<Self, DiagnosisError> {
        let design_err = |reason: String| DiagnosisError::Design {
            stage: "3 (Kalman)",
            reason,
        };
        let fm = &cal.flow_model;
        if fm.na > NQ || fm.nb > NQ {
            return Err(design_err(format!(
                "flow model order na={} nb={} exceeds {NQ}",
                fm.na, fm.nb
            )));
        }
        let flow: StateSpace<NQ, 1> =
            ss_from_arx(&fm.a, &fm.b, fm.d.max(1), 0.0).map_err(|e| design_err(e.to_string()))?;
        let r = &cal.rig;
        let h1_0 = ctrl.setpoint_cm;
        let (h2_0, q0) = cal.operating_point(h1_0);
        let g = r.g_cm_s2;
        let (k_l, k_o) = if r.single_tank {
            (0.0, 0.01 * r.area2_cm2)
        } else {
            (
                r.c_db_cm2 * g / (2.0 * g * (h1_0 - h2_0)).sqrt(),
                r.c_do_cm2 * g / (2.0 * g * h2_0).sqrt(),
            )
        };
        // Continuous tank matrices (eqs. 5-6 with alpha = 0), discretised by 16 Euler
        // sub-steps composed (error O(T^2/16) against time constants of ~100 s).
        let ac = SMatrix::<f64, 2, 2>::new(
            -k_l / r.area1_cm2,
            k_l / r.area1_cm2,
            k_l / r.area2_cm2,
            -(k_l + k_o) / r.area2_cm2,
        );
        let bc = SVector::<f64, 2>::new(1.0 / r.area1_cm2, 0.0);
        let sub = 16;
        let h = period_s / sub as f64;
        let step = SMatrix::<f64, 2, 2>::identity() + ac * h;
        let mut ad = SMatrix::<f64, 2, 2>::identity();
        let mut bd = SVector::<f64, 2>::zeros();
        for _ in 0..sub {
            bd = step * bd + bc * h;
            ad = step * ad;
        }
        let mut a = SMatrix::<f64, N, N>::zeros();
        let mut b = SVector::<f64, N>::zeros();
        let mut c = SMatrix::<f64, M, N>::zeros();
        for i in 0..NQ {
            for j in 0..NQ {
                a[(i, j)] = flow.a[(i, j)];
            }
            b[i] = flow.b[i];
            c[(0, i)] = flow.c[(0, i)];
        }
        for i in 0..2 {
            for j in 0..2 {
                a[(NQ + i, NQ + j)] = ad[(i, j)];
            }
            for j in 0..NQ {
                a[(NQ + i, j)] = bd[i] * flow.c[(0, j)];
            }
        }
        c[(1, NQ)] = 1.0;
        c[(2, NQ + 1)] = 1.0;
        let ss = StateSpace::new(a, b, c, flow.delay);
        let qs = cal.thresholds.kalman_q_scale;
        let mut q = SMatrix::<f64, N, N>::zeros();
        for i in 0..fm.na.max(fm.nb) {
            q[(i, i)] = qs * 0.05f64.powi(2);
        }
        q[(NQ, NQ)] = qs * 0.002f64.powi(2);
        q[(NQ + 1, NQ + 1)] = qs * 0.002f64.powi(2);
        let (sq, sh) = (cal.noise.flow_sigma_cm3s, cal.noise.level_sigma_cm);
        let h2_var = if r.single_tank { 1e6 } else { sh * sh };
        let rr =
            SMatrix::<f64, M, M>::from_diagonal(&SVector::<f64, M>::new(sq * sq, sh * sh, h2_var));
        let filter = KalmanDesign::from_state_space(ss, q, rr)
            .and_then(|d| d.design())
            .map_err(|e| design_err(e.to_string()))?;
        let t = &cal.thresholds;
        let level_scale = 1.0 / cal.fit.kalman_residual_lrv.max(1.0).sqrt();
        // The steady residual a calibration error leaves (module docs): C_db off by k SE is a
        // link flow off by flow_err, taken from tank 1 and given to tank 2 every sample.
        let flow_err = t.calibration_k * cal.link_flow_se_cm3s(h1_0);
        let mut w = SVector::<f64, N>::zeros();
        w[NQ] = -period_s / r.area1_cm2;
        w[NQ + 1] = period_s / r.area2_cm2;
        let bias_h = filter
            .steady_normalized_innovation(&(w * flow_err))
            .map(|z| z[1].abs() * level_scale)
            .unwrap_or(0.0);
        let s_q = filter.innovation_covariance()[(0, 0)].sqrt();
        // The flow channel is judged against the pump model at the operating point, which is
        // known to its standard error (relative, at the calibration's operating flow; the
        // single tank idles at the setpoint, so its reference flow is the nominal inflow).
        let q_ref = q0.abs().max(cal.reference_inflow_cm3s(h1_0));
        let bias_q = t.calibration_k * cal.uncertainty.pump_flow_rel * q_ref / s_q;
        let z0 = crate::estimation::detect::inverse_normal_cdf(1.0 - t.lrt_pfa / 2.0);
        let sqrt_n = (t.lrt_window as f64).sqrt();
        let lrt = LrtDetector::with_threshold(t.lrt_window, z0 + bias_h * sqrt_n, 1)
            .map_err(|e| design_err(e.to_string()))?;
        let flow_lrt = LrtDetector::with_threshold(t.lrt_window, z0 + bias_q * sqrt_n, 1)
            .map_err(|e| design_err(e.to_string()))?;
        let cusum =
            Cusum::new(t.cusum_drift + bias_h, t.cusum_h).map_err(|e| design_err(e.to_string()))?;
        let u0 = (q0 - fm.c / (1.0 - fm.a.iter().sum::<f64>())) / fm.dc_gain();
        Ok(KalmanStage {
            filter,
            level_scale,
            level_noise_ratio: 1.0,
            flow_noise_ratio: 1.0,
            lrt,
            flow_lrt,
            cusum,
            cusum_h: t.cusum_h,
            warmup_samples: (30.0 / period_s) as u32,
            since_arm: 0,
            armed: false,
            u0,
            q0,
            h1_0,
            h2_0,
            single_tank: r.single_tank,
            out: KalmanOutput::default(),
        })
    }

    /// Measured over calibrated noise (level, flow); ratios above 1 widen the tests.
    pub fn set_noise_ratio(&mut self, level: f64, flow: f64) {
        if level.is_finite() {
            self.level_noise_ratio = level.max(1.0);
        }
        if flow.is_finite() {
            self.flow_noise_ratio = flow.max(1.0);
        }
    }

    /// The designed filter (for the calibration report and tests).
    pub fn filter(&self) -> &KalmanFilter<N, M> {
        &self.filter
    }

    /// A sample period that brought no sample (its H1 frame lost): the filter predicts
    /// through it with the pump command the actuator held (eq. 12 without the correction),
    /// so the next sample is compared with the state of its own period. The tests see
    /// nothing of it.
    pub fn predict_lost(&mut self, u_pct: f64) {
        if self.armed {
            let y = self.filter.predicted_output();
            // A residual of zero: eq. (12) without the K0 e(k) term.
            let _ = self.filter.step(u_pct - self.u0, &y);
        }
    }

    /// One sample (called once the diagnosis is armed). A sample without Qi (its frame
    /// lost) corrects the filter with the levels only and leaves the flow channel's test
    /// alone; the filter never starts on one.
    pub fn update(&mut self, s: &Sample) -> KalmanOutput {
        let Some(h2) = s.h2_cm.or(if self.single_tank { Some(0.0) } else { None }) else {
            return self.out;
        };
        let qi = match s.qi_cm3s {
            Some(q) => q,
            None if self.armed => self.q0 + self.filter.predicted_output()[0],
            None => return self.out,
        };
        let qi_measured = s.qi_cm3s.is_some();
        if !self.armed {
            // First sample after arming: start the filter at the measured state.
            self.armed = true;
            let mut x0 = SVector::<f64, N>::zeros();
            x0[0] = qi - self.q0;
            x0[NQ] = s.h1_cm - self.h1_0;
            x0[NQ + 1] = if self.single_tank {
                0.0
            } else {
                h2 - self.h2_0
            };
            self.filter.reset(x0, s.u_pct - self.u0);
        }
        let y = SVector::<f64, M>::new(
            qi - self.q0,
            s.h1_cm - self.h1_0,
            if self.single_tank {
                0.0
            } else {
                h2 - self.h2_0
            },
        );
        let Ok(inn) = self.filter.step(s.u_pct - self.u0, &y) else {
            return self.out;
        };
        self.since_arm = self.since_arm.saturating_add(1);
        let z_h = inn.normalized[1] * self.level_scale / self.level_noise_ratio;
        let z_q = inn.normalized[0] / self.flow_noise_ratio;
        let mut out = KalmanOutput {
            armed: true,
            residual_norm: z_h,
            flow_residual_norm: z_q,
            nis: inn.nis,
            ..self.out
        };
        if self.since_arm > self.warmup_samples {
            let d = self.lrt.update(z_h);
            out.lrt_alarm = d.alarm && d.direction < 0;
            out.lrt_stat = d.statistic;
            // One-sided: a leak pulls the level residual down.
            self.cusum.update(z_h);
            let (_, g_minus) = self.cusum.sums();
            out.cusum_stat = g_minus;
            out.cusum_alarm = g_minus > self.cusum_h;
            if qi_measured {
                out.flow_alarm = self.flow_lrt.update(z_q).alarm;
            }
        }
        self.out = out;
        out
    }
}
