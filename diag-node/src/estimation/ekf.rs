//! Extended Kalman filter on the nonlinear two-tank model with the leak as an augmented state
//! (beyond the paper: the extension its conclusion, Section IX, calls for).
//!
//! States `x = [H1, H2, C_dl]` (cm, cm, cm²), continuous model from eqs. (2)-(4):
//! - `A1 dH1/dt = Qi - Q_link - C_dl sqrt(2 g H1)` (eq. 3, leak flow eq. 2),
//! - `A2 dH2/dt = Q_link - C_do sqrt(2 g H2)` (eq. 4),
//! - `dC_dl/dt = w_l` (random walk, increment std `leak_walk_cm2` per √s),
//!
//! with `Q_link = sign(H1 - H2) C_db sqrt(2 g |H1 - H2|)` (signed; 0 in the single-tank
//! configuration, link valve closed). The input is the *measured* inflow Qi: its sensor noise
//! (σ_q) enters as process noise on H1, held over one sample, variance `(T σ_q / A1)²` per step.
//! An additional small level model noise (`model_sigma_cm` per √s) covers model mismatch.
//!
//! Discretisation: one classical RK4 step per sample period T; the transition Jacobian is the
//! exact derivative of that RK4 map, computed analytically by the chain rule through the four
//! stages (`F = I + T/6 (J1 + 2 J2 + 2 J3 + J4)` with `J_i` the stage Jacobians composed with
//! the stage sensitivities). The square root is replaced below `ROOT_LINEAR_BELOW_CM` by its
//! chord through the origin so the Jacobian stays finite at empty tanks / equal levels. The
//! inflow over a sample interval is the trapezoid of its two measured ends (the prediction to a
//! sample runs when that sample arrives, before its update).
//!
//! Measurements `y = [H1, H2]` with noise σ_h each. Update in Joseph form; then projection of
//! the estimate onto the constraints `C_dl >= 0`, `H1, H2 >= 0` (clamping the estimate, P
//! unchanged). Output per step: area and leak flow `Q_l = C_dl sqrt(2 g H1)` (eq. 2) with 95 %
//! half-widths `1.96 σ` (delta method for the flow), and the normalized innovation
//! `sqrt(e^T S^-1 e)`.
//!
//! Two covariances are carried. The filter's own `P` assumes the leak wanders (the random
//! walk that lets it follow a change): for a leak that stays put its real error is smaller,
//! and an interval from `P` would cover a steady leak far more often than 95 %. The second,
//! `P_c`, is the actual error covariance of this very filter (the same gains) when the leak is
//! constant: propagated with the same `F` and `K`, with the process noise but not the walk
//! (`P_c = F P_c F^T + Q_c`, `P_c = (I - K H) P_c (I - K H)^T + K R K^T`). The `*_steady`
//! intervals come from it: they hold once the estimate has caught up with a change (the
//! filter's memory, about a minute), and are what a steady leak's estimate is worth.

use nalgebra::{Matrix2, Matrix3, Matrix3x2, Vector2, Vector3};
use thiserror::Error;

/// Below this level (or level difference), cm, `sqrt(2 g h)` is replaced by its chord.
pub const ROOT_LINEAR_BELOW_CM: f64 = 0.01;

/// 97.5 % quantile of the standard normal: 95 % two-sided half-width factor.
const Z95: f64 = 1.959_963_984_540_054;

/// Errors in the EKF parameters.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum EkfError {
    /// A parameter is out of range.
    #[error("ekf parameter {field} = {value} is invalid: {reason}")]
    InvalidParameter {
        /// Field of [`EkfParams`] (or `h1_cm`/`h2_cm` for the initial levels).
        field: &'static str,
        /// Value given.
        value: f64,
        /// Valid range.
        reason: &'static str,
    },
}

/// Parameters of the leak EKF (rig parameters from calibration, noise levels, tuning).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EkfParams {
    /// Sample period T, s.
    pub period_s: f64,
    /// Tank 1 cross-section A1, cm².
    pub area1_cm2: f64,
    /// Tank 2 cross-section A2, cm².
    pub area2_cm2: f64,
    /// Link valve discharge coefficient × area C_db, cm² (eq. 3).
    pub c_db_cm2: f64,
    /// Tank 2 outlet discharge coefficient × area C_do, cm² (eq. 4).
    pub c_do_cm2: f64,
    /// Gravitational acceleration g, cm/s² (980 in the paper).
    pub g_cm_s2: f64,
    /// Single-tank configuration: link valve closed, no C_db flow.
    pub single_tank: bool,
    /// Level sensor noise σ (H1 and H2), cm.
    pub level_sigma_cm: f64,
    /// Inflow sensor noise σ, cm³/s (enters as process noise on H1).
    pub flow_sigma_cm3s: f64,
    /// Random-walk intensity of C_dl: std of its increment over one second, cm² (per-step
    /// variance `leak_walk_cm2² T`).
    pub leak_walk_cm2: f64,
    /// Level model noise intensity: std of the level increment over one second, cm.
    pub model_sigma_cm: f64,
    /// Initial standard deviation of C_dl, cm² (initial estimate 0).
    pub initial_leak_sigma_cm2: f64,
}

impl Default for EkfParams {
    /// The bench's nominal rig: A1 = A2 = 100 cm², C_db = C_do = 0.25 cm², g = 980 cm/s²,
    /// T = 0.1 s, σ_h = 0.05 cm, σ_q = 0.3 cm³/s; tuning leak walk 2e-4 cm²/√s, model noise
    /// 1e-3 cm/√s, initial leak σ 0.05 cm².
    fn default() -> Self {
        Self {
            period_s: 0.1,
            area1_cm2: 100.0,
            area2_cm2: 100.0,
            c_db_cm2: 0.25,
            c_do_cm2: 0.25,
            g_cm_s2: 980.0,
            single_tank: false,
            level_sigma_cm: 0.05,
            flow_sigma_cm3s: 0.3,
            leak_walk_cm2: 2e-4,
            model_sigma_cm: 1e-3,
            initial_leak_sigma_cm2: 0.05,
        }
    }
}

impl EkfParams {
    /// Checks every field; the error names the first one at fault.
    pub fn validate(&self) -> Result<(), EkfError> {
        let positive = [
            ("period_s", self.period_s),
            ("area1_cm2", self.area1_cm2),
            ("area2_cm2", self.area2_cm2),
            ("g_cm_s2", self.g_cm_s2),
            ("level_sigma_cm", self.level_sigma_cm),
            ("initial_leak_sigma_cm2", self.initial_leak_sigma_cm2),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(EkfError::InvalidParameter {
                    field,
                    value,
                    reason: "must be finite and > 0",
                });
            }
        }
        let non_negative = [
            ("c_db_cm2", self.c_db_cm2),
            ("c_do_cm2", self.c_do_cm2),
            ("flow_sigma_cm3s", self.flow_sigma_cm3s),
            ("leak_walk_cm2", self.leak_walk_cm2),
            ("model_sigma_cm", self.model_sigma_cm),
        ];
        for (field, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(EkfError::InvalidParameter {
                    field,
                    value,
                    reason: "must be finite and >= 0",
                });
            }
        }
        Ok(())
    }
}

/// The EKF's output for one sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LeakEstimate {
    /// Estimated leak orifice area C_dl, cm² (>= 0).
    pub area_cm2: f64,
    /// 95 % half-width of the area, cm².
    pub area_ci95_cm2: f64,
    /// Estimated leak flow `C_dl sqrt(2 g H1)` (eq. 2), cm³/s.
    pub flow_cm3s: f64,
    /// 95 % half-width of the leak flow (delta method), cm³/s.
    pub flow_ci95_cm3s: f64,
    /// The same two half-widths for a leak that stays constant (from `P_c`, module docs).
    pub area_ci95_steady_cm2: f64,
    pub flow_ci95_steady_cm3s: f64,
    /// Normalized innovation `sqrt(e^T S^-1 e)` of this sample's levels.
    pub innovation_norm: f64,
    /// Filtered H1, cm.
    pub h1_cm: f64,
    /// Filtered H2, cm.
    pub h2_cm: f64,
}

/// `sqrt(2 g h)` with the chord below [`ROOT_LINEAR_BELOW_CM`], and its derivative.
#[inline]
fn root(h: f64, two_g: f64) -> (f64, f64) {
    if h >= ROOT_LINEAR_BELOW_CM {
        let s = (two_g * h).sqrt();
        (s, 0.5 * two_g / s)
    } else if h > 0.0 {
        let slope = (two_g / ROOT_LINEAR_BELOW_CM).sqrt();
        (slope * h, slope)
    } else {
        (0.0, 0.0)
    }
}

/// Leak EKF (states H1, H2, C_dl).
#[derive(Debug, Clone)]
pub struct LeakEkf {
    p: EkfParams,
    two_g: f64,
    x: Vector3<f64>,
    cov: Matrix3<f64>,
    /// The error covariance for a constant leak (module docs).
    cov_const: Matrix3<f64>,
    q: Matrix3<f64>,
    r: Matrix2<f64>,
    last: LeakEstimate,
    /// The previous sample's measured inflow (the start of the next interval's trapezoid).
    qi_prev: Option<f64>,
}

impl LeakEkf {
    /// Filter starting at the measured levels `h1_cm`, `h2_cm` (>= 0) with no leak.
    pub fn new(params: EkfParams, h1_cm: f64, h2_cm: f64) -> Result<Self, EkfError> {
        params.validate()?;
        for (field, value) in [("h1_cm", h1_cm), ("h2_cm", h2_cm)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(EkfError::InvalidParameter {
                    field,
                    value,
                    reason: "initial level must be finite and >= 0",
                });
            }
        }
        let t = params.period_s;
        let var_h = params.level_sigma_cm * params.level_sigma_cm;
        // Qi noise held over the sample: ΔH1 = T δQi / A1.
        let q_inflow = (t * params.flow_sigma_cm3s / params.area1_cm2).powi(2);
        let q_model = params.model_sigma_cm * params.model_sigma_cm * t;
        let q = Matrix3::from_diagonal(&Vector3::new(
            q_inflow + q_model,
            q_model,
            params.leak_walk_cm2 * params.leak_walk_cm2 * t,
        ));
        let cov = Matrix3::from_diagonal(&Vector3::new(
            var_h,
            var_h,
            params.initial_leak_sigma_cm2 * params.initial_leak_sigma_cm2,
        ));
        let two_g = 2.0 * params.g_cm_s2;
        let mut ekf = Self {
            p: params,
            two_g,
            x: Vector3::new(h1_cm, h2_cm, 0.0),
            cov,
            cov_const: cov,
            q,
            r: Matrix2::from_diagonal(&Vector2::new(var_h, var_h)),
            last: LeakEstimate::default(),
            qi_prev: None,
        };
        ekf.last = ekf.estimate(0.0);
        Ok(ekf)
    }

    /// Parameters.
    pub fn params(&self) -> &EkfParams {
        &self.p
    }

    /// New sensor noise levels (R and the inflow part of Q), e.g. measured ones higher than
    /// the calibrated; the state and its covariance carry on.
    pub fn set_noise(&mut self, level_sigma_cm: f64, flow_sigma_cm3s: f64) {
        if !(level_sigma_cm.is_finite()
            && level_sigma_cm > 0.0
            && flow_sigma_cm3s.is_finite()
            && flow_sigma_cm3s >= 0.0)
        {
            return;
        }
        self.p.level_sigma_cm = level_sigma_cm;
        self.p.flow_sigma_cm3s = flow_sigma_cm3s;
        let t = self.p.period_s;
        let var_h = level_sigma_cm * level_sigma_cm;
        let q_inflow = (t * flow_sigma_cm3s / self.p.area1_cm2).powi(2);
        let q_model = self.p.model_sigma_cm * self.p.model_sigma_cm * t;
        self.q[(0, 0)] = q_inflow + q_model;
        self.r = Matrix2::from_diagonal(&Vector2::new(var_h, var_h));
    }

    /// Continuous dynamics f(x, Qi) and its Jacobian ∂f/∂x.
    #[inline]
    fn dynamics(&self, x: &Vector3<f64>, qi: f64) -> (Vector3<f64>, Matrix3<f64>) {
        let p = &self.p;
        let h1 = x[0].max(0.0);
        let h2 = x[1].max(0.0);
        // C_dl is kept >= 0 by the projection and constant over the RK4 stages: no clamp here,
        // so that ∂f/∂C_dl does not vanish at C_dl = 0 (the leak must stay observable).
        let c = x[2];
        let (s1, ds1) = root(h1, self.two_g);
        let (s2, ds2) = root(h2, self.two_g);
        let (q_link, dq_link) = if p.single_tank {
            (0.0, 0.0)
        } else {
            let dh = h1 - h2;
            let (s, ds) = root(dh.abs(), self.two_g);
            (p.c_db_cm2 * s.copysign(dh), p.c_db_cm2 * ds)
        };
        // d/dh of max(h, 0): 0 below zero.
        let g1 = if x[0] > 0.0 { 1.0 } else { 0.0 };
        let g2 = if x[1] > 0.0 { 1.0 } else { 0.0 };
        let (a1, a2) = (p.area1_cm2, p.area2_cm2);
        // eq. (3) with eq. (2), eq. (4)
        let f = Vector3::new(
            (qi - q_link - c * s1) / a1,
            (q_link - p.c_do_cm2 * s2) / a2,
            0.0,
        );
        let j = Matrix3::new(
            (-dq_link - c * ds1) * g1 / a1,
            dq_link * g2 / a1,
            -s1 / a1,
            dq_link * g1 / a2,
            (-dq_link - p.c_do_cm2 * ds2) * g2 / a2,
            0.0,
            0.0,
            0.0,
            0.0,
        );
        (f, j)
    }

    /// One RK4 step over T and the exact Jacobian of the RK4 map.
    #[inline]
    fn rk4(&self, x: &Vector3<f64>, qi: f64) -> (Vector3<f64>, Matrix3<f64>) {
        let t = self.p.period_s;
        let eye = Matrix3::identity();
        let (k1, j1) = self.dynamics(x, qi);
        let (k2, j2) = self.dynamics(&(x + k1 * (0.5 * t)), qi);
        let d2 = j2 * (eye + j1 * (0.5 * t));
        let (k3, j3) = self.dynamics(&(x + k2 * (0.5 * t)), qi);
        let d3 = j3 * (eye + d2 * (0.5 * t));
        let (k4, j4) = self.dynamics(&(x + k3 * t), qi);
        let d4 = j4 * (eye + d3 * t);
        let x_next = x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (t / 6.0);
        let f = eye + (j1 + d2 * 2.0 + d3 * 2.0 + d4) * (t / 6.0);
        (x_next, f)
    }

    fn estimate(&self, innovation_norm: f64) -> LeakEstimate {
        let (s1, ds1) = root(self.x[0].max(0.0), self.two_g);
        let c = self.x[2];
        let var_c = self.cov[(2, 2)].max(0.0);
        // Delta method: ∇Q_l = [C_dl d sqrt(2gH1)/dH1, 0, sqrt(2gH1)].
        let grad = Vector3::new(c * ds1, 0.0, s1);
        let var_q = (grad.transpose() * self.cov * grad)[(0, 0)].max(0.0);
        let var_c_steady = self.cov_const[(2, 2)].max(0.0);
        let var_q_steady = (grad.transpose() * self.cov_const * grad)[(0, 0)].max(0.0);
        LeakEstimate {
            area_cm2: c,
            area_ci95_cm2: Z95 * var_c.sqrt(),
            flow_cm3s: c * s1,
            flow_ci95_cm3s: Z95 * var_q.sqrt(),
            area_ci95_steady_cm2: Z95 * var_c_steady.sqrt(),
            flow_ci95_steady_cm3s: Z95 * var_q_steady.sqrt(),
            innovation_norm,
            h1_cm: self.x[0],
            h2_cm: self.x[1],
        }
    }

    /// One sample: the RK4 prediction over the interval that just ended, with the inflow
    /// averaged over it (the trapezoid of the previous and this sample's measured inflow: a
    /// pump that switches inside the interval is integrated to O(T^3), where holding the
    /// interval's first sample would leave an error of (T/2) times each switch's flow step in
    /// tank 1, correlated with the switching), then the measurement update with the levels
    /// `h1_cm`, `h2_cm` and the projection onto `C_dl, H1, H2 >= 0`. The first sample only
    /// updates. Non-finite inputs leave the filter unchanged and return the previous estimate.
    #[inline]
    pub fn step(&mut self, qi_cm3s: f64, h1_cm: f64, h2_cm: f64) -> LeakEstimate {
        if !(qi_cm3s.is_finite() && h1_cm.is_finite() && h2_cm.is_finite()) {
            return self.last;
        }
        self.predict(qi_cm3s);
        // Measurement update, y = [H1, H2] = H x.
        let e = Vector2::new(h1_cm - self.x[0], h2_cm - self.x[1]);
        let s = self.cov.fixed_view::<2, 2>(0, 0) + self.r;
        let Some(s_inv) = s.try_inverse() else {
            return self.last;
        };
        let pht: Matrix3x2<f64> = self.cov.fixed_view::<3, 2>(0, 0).into_owned();
        let k = pht * s_inv;
        self.x += k * e;
        // Joseph form: (I - K H) P (I - K H)^T + K R K^T.
        let mut ikh: Matrix3<f64> = Matrix3::identity();
        for r in 0..3 {
            for c in 0..2 {
                ikh[(r, c)] -= k[(r, c)];
            }
        }
        let cov: Matrix3<f64> = ikh * self.cov * ikh.transpose() + k * self.r * k.transpose();
        self.cov = (cov + cov.transpose()) * 0.5;
        let krk = k * self.r * k.transpose();
        let cc: Matrix3<f64> = ikh * self.cov_const * ikh.transpose() + krk;
        self.cov_const = (cc + cc.transpose()) * 0.5;
        // Projection onto the constraints.
        for i in 0..3 {
            if self.x[i] < 0.0 {
                self.x[i] = 0.0;
            }
        }
        let nis = (e.transpose() * s_inv * e)[(0, 0)];
        self.last = self.estimate(nis.max(0.0).sqrt());
        self.last
    }

    /// A sample period without a measurement (its frames lost): the prediction over it with
    /// the inflow `qi_cm3s` (the calibrated pump model's, the sensor's being lost), no update.
    /// The estimate stays the last one published.
    pub fn predict(&mut self, qi_cm3s: f64) {
        if !qi_cm3s.is_finite() {
            return;
        }
        if let Some(q_prev) = self.qi_prev {
            let (x_next, f) = self.rk4(&self.x, 0.5 * (q_prev + qi_cm3s));
            self.x = x_next;
            let cov = f * self.cov * f.transpose() + self.q;
            self.cov = (cov + cov.transpose()) * 0.5;
            let mut q_c = self.q;
            q_c[(2, 2)] = 0.0;
            let cc = f * self.cov_const * f.transpose() + q_c;
            self.cov_const = (cc + cc.transpose()) * 0.5;
        }
        self.qi_prev = Some(qi_cm3s);
    }

    /// State estimate `[H1, H2, C_dl]` (after the latest sample's update).
    pub fn state(&self) -> Vector3<f64> {
        self.x
    }

    /// State covariance (after the latest sample's update).
    pub fn covariance(&self) -> Matrix3<f64> {
        self.cov
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// Reference plant: eqs. (2)-(4) with exact square roots, RK4 with 10 sub-steps per sample.
    struct Plant {
        h1: f64,
        h2: f64,
        p: EkfParams,
    }

    impl Plant {
        fn deriv(&self, h1: f64, h2: f64, qi: f64, c_dl: f64) -> (f64, f64) {
            let tg = 2.0 * self.p.g_cm_s2;
            let (h1, h2) = (h1.max(0.0), h2.max(0.0));
            let dh = h1 - h2;
            let q_link = if self.p.single_tank {
                0.0
            } else {
                self.p.c_db_cm2 * (tg * dh.abs()).sqrt().copysign(dh)
            };
            let q_out = self.p.c_do_cm2 * (tg * h2).sqrt();
            let q_leak = c_dl * (tg * h1).sqrt();
            (
                (qi - q_link - q_leak) / self.p.area1_cm2,
                (q_link - q_out) / self.p.area2_cm2,
            )
        }

        fn advance(&mut self, qi: f64, c_dl: f64) {
            let dt = self.p.period_s / 10.0;
            for _ in 0..10 {
                let (a1, a2) = self.deriv(self.h1, self.h2, qi, c_dl);
                let (b1, b2) =
                    self.deriv(self.h1 + 0.5 * dt * a1, self.h2 + 0.5 * dt * a2, qi, c_dl);
                let (c1, c2) =
                    self.deriv(self.h1 + 0.5 * dt * b1, self.h2 + 0.5 * dt * b2, qi, c_dl);
                let (d1, d2) = self.deriv(self.h1 + dt * c1, self.h2 + dt * c2, qi, c_dl);
                self.h1 += dt / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1);
                self.h2 += dt / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2);
            }
        }
    }

    /// Runs plant + EKF for `n` samples; leak area `leak(t_s)`; returns (t, truth, estimate).
    fn run(
        seed: u64,
        n: usize,
        leak: impl Fn(f64) -> f64,
        single_tank: bool,
    ) -> Vec<(f64, f64, LeakEstimate)> {
        let params = EkfParams {
            single_tank,
            ..EkfParams::default()
        };
        // Two tanks: leak-free steady state at H1 = 30 cm (H2 = 15 cm, Qi = C_do sqrt(2 g H2)).
        // Single tank: tank 1 has no outflow but the leak, a constant 5 cm^3/s makes the
        // leak-free level a ramp (Fig. 5); tank 2 stays empty.
        let tg = 2.0 * params.g_cm_s2;
        let (h1, h2, qi) = if single_tank {
            (30.0, 0.0, 5.0)
        } else {
            (30.0, 15.0, params.c_do_cm2 * (tg * 15.0f64).sqrt())
        };
        let mut plant = Plant {
            h1,
            h2,
            p: params.clone(),
        };
        let mut ekf = LeakEkf::new(params.clone(), h1, h2).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let hn = Normal::new(0.0, 0.05).unwrap();
        let qn = Normal::new(0.0, 0.3).unwrap();
        let mut out = Vec::with_capacity(n);
        for k in 0..n {
            let t = k as f64 * params.period_s;
            let c_dl = leak(t);
            let est = ekf.step(
                qi + qn.sample(&mut rng),
                plant.h1 + hn.sample(&mut rng),
                plant.h2 + hn.sample(&mut rng),
            );
            out.push((t, c_dl, est));
            plant.advance(qi, c_dl);
        }
        out
    }

    #[test]
    fn leak_of_0_02_cm2_is_sized_within_10_percent_in_under_120_s_and_ci_covers_truth() {
        let truth = 0.02;
        let trace = run(21, 9000, |t| if t >= 300.0 { truth } else { 0.0 }, false);
        // Convergence time: after it, the estimate stays within 10 % to the end (600 s later).
        let last_out = trace
            .iter()
            .rposition(|(t, _, e)| *t >= 300.0 && (e.area_cm2 / truth - 1.0).abs() > 0.10)
            .unwrap();
        let t_conv = trace[last_out + 1].0 - 300.0;
        assert!(t_conv < 120.0, "converged {t_conv} s after onset");
        let after: Vec<_> = trace.iter().filter(|(t, _, _)| *t >= 420.0).collect();
        let covered = after
            .iter()
            .filter(|(_, c, e)| (e.area_cm2 - c).abs() <= e.area_ci95_cm2)
            .count() as f64
            / after.len() as f64;
        assert!(covered >= 0.9, "CI coverage {covered}");
        // Flow: Q_l = C_dl sqrt(2 g H1) at the (falling) level; check against the truth.
        let (_, _, e) = trace.last().unwrap();
        let q_true = truth * (2.0 * 980.0 * e.h1_cm).sqrt();
        assert!((e.flow_cm3s - q_true).abs() <= e.flow_ci95_cm3s.max(0.05 * q_true));
        assert!(e.flow_ci95_cm3s > 0.0 && e.flow_ci95_cm3s < 0.5 * q_true);
    }

    #[test]
    fn leak_free_estimate_stays_within_its_ci_of_zero() {
        let trace = run(22, 18_000, |_| 0.0, false);
        let after: Vec<_> = trace.iter().filter(|(t, _, _)| *t >= 60.0).collect();
        let inside = after
            .iter()
            .filter(|(_, _, e)| e.area_cm2 <= e.area_ci95_cm2)
            .count() as f64
            / after.len() as f64;
        assert!(inside >= 0.95, "inside CI of 0: {inside}");
        let max_area = after.iter().map(|(_, _, e)| e.area_cm2).fold(0.0, f64::max);
        assert!(max_area < 0.004, "max leak-free area {max_area}");
        // Normalized innovation ~ chi with 2 dof: mean of its square ~ 2.
        let nis: f64 = after
            .iter()
            .map(|(_, _, e)| e.innovation_norm.powi(2))
            .sum::<f64>()
            / after.len() as f64;
        assert!((nis - 2.0).abs() < 0.2, "mean NIS {nis}");
    }

    #[test]
    fn single_tank_leak_is_sized() {
        let truth = 0.01;
        let trace = run(23, 6000, |t| if t >= 100.0 { truth } else { 0.0 }, true);
        let (_, _, e) = trace.last().unwrap();
        assert!(
            (e.area_cm2 / truth - 1.0).abs() < 0.1,
            "area {}",
            e.area_cm2
        );
        assert!((e.area_cm2 - truth).abs() <= e.area_ci95_cm2 * 1.5);
    }

    #[test]
    fn rk4_jacobian_matches_finite_differences() {
        let ekf = LeakEkf::new(EkfParams::default(), 30.0, 15.0).unwrap();
        let x = Vector3::new(28.0, 16.0, 0.02);
        let (_, f) = ekf.rk4(&x, 40.0);
        for j in 0..3 {
            let h = 1e-6;
            let mut xp = x;
            let mut xm = x;
            xp[j] += h;
            xm[j] -= h;
            let col = (ekf.rk4(&xp, 40.0).0 - ekf.rk4(&xm, 40.0).0) / (2.0 * h);
            for i in 0..3 {
                assert!((col[i] - f[(i, j)]).abs() < 1e-7, "F[{i},{j}]");
            }
        }
    }

    #[test]
    fn bad_parameters_and_samples_are_handled() {
        let e = LeakEkf::new(
            EkfParams {
                area1_cm2: 0.0,
                ..EkfParams::default()
            },
            1.0,
            1.0,
        )
        .unwrap_err();
        assert!(e.to_string().contains("area1_cm2"), "{e}");
        assert!(LeakEkf::new(EkfParams::default(), -1.0, 0.0).is_err());
        let mut ekf = LeakEkf::new(EkfParams::default(), 30.0, 15.0).unwrap();
        let a = ekf.step(42.9, 30.0, 15.0);
        let before = ekf.state();
        let b = ekf.step(f64::NAN, 30.0, 15.0);
        assert_eq!(a, b);
        assert_eq!(before, ekf.state());
    }
}
