//! Stage 4: recursive least squares on the flow model (eq. 21), eqs. (22)-(25) with a
//! forgetting factor, compared with the leak-free theta0 of the calibration: theta_hat -
//! theta0 is the diagnostic picture of the pump and the flow sensor (Section V).
//!
//! ## Flow model (eq. 21): the pump's fingerprint
//! `qi(k) = a_q qi(k-1) + b_q u(k-1-d) + c_q`. Regressing on the *measured* qi(k-1) biases the
//! estimate in closed loop: at a steady setpoint Qi varies by less than its sensor noise, and
//! a noisy regressor attenuates a_q (errors in variables), which moves the DC gain. So the
//! pole a_q stays at its calibrated value and the RLS estimates `theta = [b_q, c_q]` on the
//! noise-free filtered input `x(k) = a_q x(k-1) + u(k-1-d)`: `qi(k) = b_q x(k) + c_q`. The
//! flow the pump delivers at the present operating point, `b_q x + c_q`, against theta0's is
//! the pump's health: a degraded pump or a flow-sensor fault moves it, a tank leak does not
//! (the pump does not know about the tank). Along the steady operating point b_q and c_q drift
//! along a line while that combination stays pinned (the excitation problem); the decision
//! uses only the pinned combination, with its standard deviation from P, so poor excitation
//! cannot raise a false alarm. The flag `rls` rises when the delivered flow differs from
//! theta0's by more than `rls_gain_change` (relative) and 4 sigma, for 10 s.
//!
//! The flag's threshold carries the calibration's uncertainty: theta0's delivered flow is
//! known to `uncertainty.pump_flow_rel` (relative standard error), so the change must also
//! exceed `calibration_k` times that.
//!
//! ## Why no height model here
//! Eq. (20)'s height model `h1(k) = a h1(k-1) + b u(k-d) + c` is not identified at a steady
//! setpoint (a and c trade along a line), and its RLS estimate drifted to its floor in
//! leak-free P/PI/PID runs. The pole the paper reads the leak from is published instead from
//! the leak estimate itself (stage 5: [`super::ekf_stage`]), where it is 1 without a leak at
//! any operating point.
//!
//! The estimator is Bierman UD factorised with a trace bound (P stays symmetric positive
//! definite; see [`crate::estimation::rls`]).

use super::{Calibration, DiagnosisError, Sample};
use crate::estimation::rls::Rls;

/// What stage 4 says after a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RlsOutput {
    pub alarm: bool,
    pub armed: bool,
    /// Flow the pump delivers at the present operating point over theta0's.
    pub pump_gain_ratio: f64,
    /// Its standard deviation (estimation and calibration).
    pub pump_gain_sigma: f64,
    /// Measured inflow minus theta0's flow at the present operating point, cm^3/s: the flow
    /// channel's residual (a pump delivering less, or a flow sensor reading high).
    pub flow_residual_cm3s: f64,
    /// Its standard deviation, cm^3/s.
    pub flow_residual_sigma_cm3s: f64,
}

impl Default for RlsOutput {
    fn default() -> Self {
        RlsOutput {
            alarm: false,
            armed: false,
            pump_gain_ratio: 1.0,
            pump_gain_sigma: 0.0,
            flow_residual_cm3s: 0.0,
            flow_residual_sigma_cm3s: 0.0,
        }
    }
}

/// Stage 4.
pub struct RlsStage {
    flow: Rls<2>,
    a_q: f64,
    flow_theta0: [f64; 2],
    d_flow: usize,
    u_hist: Vec<f64>,
    head: usize,
    x_filt: f64,
    gain_change: f64,
    cal_rel: f64,
    cal_k: f64,
    warmup: u32,
    since_arm: u32,
    off_since: u32,
    persist: u32,
    lambda: f64,
    err_var: f64,
    q_min: f64,
    out: RlsOutput,
}

impl RlsStage {
    /// Build the estimator from theta0 of the calibration.
    pub fn new(cal: &Calibration, period_s: f64) -> Result<Self, DiagnosisError> {
        let t = &cal.thresholds;
        let f0 = &cal.rls.flow_theta0;
        if f0.len() != 3 || f0.iter().any(|x| !x.is_finite()) {
            return Err(DiagnosisError::Design {
                stage: "4 (RLS)",
                reason: format!("rls.flow_theta0 needs 3 finite values [a, b, c], got {f0:?}"),
            });
        }
        if f0[0].abs() >= 1.0 {
            return Err(DiagnosisError::Design {
                stage: "4 (RLS)",
                reason: format!(
                    "rls.flow_theta0 pole a = {} must be inside the unit circle",
                    f0[0]
                ),
            });
        }
        let err = |e: crate::estimation::rls::RlsError| DiagnosisError::Design {
            stage: "4 (RLS)",
            reason: e.to_string(),
        };
        let flow_theta0 = [f0[1], f0[2]];
        let flow =
            Rls::new(flow_theta0, [1e-4, 1e-2], t.rls_lambda, t.rls_trace_max).map_err(err)?;
        let d_flow = cal.rls.flow_delay;
        Ok(RlsStage {
            flow,
            a_q: f0[0],
            flow_theta0,
            d_flow,
            u_hist: vec![0.0; d_flow + 2],
            head: 0,
            x_filt: 0.0,
            gain_change: t.rls_gain_change,
            cal_rel: cal.uncertainty.pump_flow_rel,
            cal_k: t.calibration_k,
            warmup: (120.0 / period_s) as u32,
            since_arm: 0,
            off_since: 0,
            persist: (10.0 / period_s) as u32,
            lambda: t.rls_lambda,
            err_var: cal.noise.flow_sigma_cm3s.powi(2),
            q_min: 5.0 * cal.rig.pump_gain_cm3s_per_pct,
            out: RlsOutput::default(),
        })
    }

    /// u(k - lag) from the input history (lag 0 = the newest).
    fn u_lag(&self, lag: usize) -> f64 {
        let n = self.u_hist.len();
        self.u_hist[(self.head + n - 1 - lag.min(n - 1)) % n]
    }

    /// Every sample, armed or not: the input history and the filtered input, so the delayed
    /// regressors are right from the first armed sample.
    pub fn observe_input(&mut self, u_pct: f64) {
        let n = self.u_hist.len();
        self.u_hist[self.head] = u_pct;
        self.head = (self.head + 1) % n;
        // u(k-1-d) is lag d+1 once u(k) is in the history.
        self.x_filt = self.a_q * self.x_filt + self.u_lag(self.d_flow + 1);
    }

    /// One sample (called once the diagnosis is armed, after [`RlsStage::observe_input`]).
    pub fn update(&mut self, s: &Sample) -> RlsOutput {
        let Some(qi) = s.qi_cm3s else {
            return self.out;
        };
        let x = self.x_filt;
        let e = self.flow.update(&[x, 1.0], qi);
        if e.is_finite() {
            // Prediction-error variance with the estimator's memory.
            self.err_var = self.lambda * self.err_var + (1.0 - self.lambda) * e * e;
        }
        self.since_arm = self.since_arm.saturating_add(1);
        let th = self.flow.theta();
        let p = self.flow.covariance();
        let q_now = th[0] * x + th[1];
        let q_ref = self.flow_theta0[0] * x + self.flow_theta0[1];
        // Standard deviation of b x + c: sigma_e^2 [x 1] P [x 1]', and theta0's own.
        let var_q = self.err_var * (x * x * p[(0, 0)] + 2.0 * x * p[(0, 1)] + p[(1, 1)]);
        let sigma_q = var_q.max(0.0).sqrt();
        let sigma_cal = self.cal_rel * q_ref.abs();
        let ratio = if q_ref.abs() > 1e-6 {
            q_now / q_ref
        } else {
            1.0
        };
        let sigma_ratio = if q_ref.abs() > 1e-6 {
            sigma_q.hypot(sigma_cal) / q_ref.abs()
        } else {
            0.0
        };
        // With the pump nearly idle (single tank at rest) the flow says nothing about its gain.
        let dev = (ratio - 1.0).abs();
        let off_now = self.since_arm > self.warmup
            && ratio.is_finite()
            && q_ref.abs() > self.q_min
            && dev > self.gain_change + self.cal_k * self.cal_rel
            && dev > 4.0 * (sigma_q / q_ref.abs()) + self.cal_k * self.cal_rel;
        if off_now {
            self.off_since += 1;
        } else {
            self.off_since = 0;
        }
        self.out = RlsOutput {
            alarm: self.off_since >= self.persist,
            armed: true,
            pump_gain_ratio: ratio,
            pump_gain_sigma: sigma_ratio,
            flow_residual_cm3s: q_now - q_ref,
            flow_residual_sigma_cm3s: sigma_q.hypot(sigma_cal),
        };
        self.out
    }
}
