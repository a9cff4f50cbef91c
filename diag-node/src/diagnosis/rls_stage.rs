//! Stage 4: recursive least squares on the flow model (eq. 21) and the height model (eq. 20),
//! eqs. (22)-(25) with a forgetting factor, compared with the leak-free theta0 of the
//! calibration: theta_hat - theta0 is the diagnostic picture (Section V).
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
//! ## Height model (eq. 20): a_hat
//! `h1(k) = a h1(k-1) + b u(k-d) + c`, estimated in output-error form (the regressor is the
//! model's own simulated level, not the noisy measurement), so a_hat is not attenuated by the
//! level noise. a_hat is reported (the paper: a_hat = 1 without leak in the single tank, < 1
//! with one); it is weakly identified at a steady setpoint and not used for decisions: the
//! leak size comes from stage 5.
//!
//! Both estimators are Bierman UD factorised with a trace bound (P stays symmetric positive
//! definite; see [`crate::estimation::rls`]).

use super::{Calibration, DiagnosisError, Sample};
use crate::estimation::rls::Rls;

/// What stage 4 says after a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RlsOutput {
    pub alarm: bool,
    pub armed: bool,
    /// Estimated pole of the height model (eq. 20).
    pub a_hat: f64,
    /// Flow the pump delivers at the present operating point over theta0's.
    pub pump_gain_ratio: f64,
    /// Its standard deviation.
    pub pump_gain_sigma: f64,
}

impl Default for RlsOutput {
    fn default() -> Self {
        RlsOutput {
            alarm: false,
            armed: false,
            a_hat: 1.0,
            pump_gain_ratio: 1.0,
            pump_gain_sigma: 0.0,
        }
    }
}

/// Stage 4.
pub struct RlsStage {
    flow: Rls<2>,
    height: Rls<3>,
    a_q: f64,
    flow_theta0: [f64; 2],
    height_theta0: [f64; 3],
    d_flow: usize,
    d_height: usize,
    u_hist: Vec<f64>,
    head: usize,
    x_filt: f64,
    h_sim: Option<f64>,
    gain_change: f64,
    warmup: u32,
    since_arm: u32,
    off_since: u32,
    persist: u32,
    lambda: f64,
    err_var: f64,
    q_min: f64,
    out: RlsOutput,
}

fn theta3(v: &[f64], what: &str) -> Result<[f64; 3], DiagnosisError> {
    if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
        return Err(DiagnosisError::Design {
            stage: "4 (RLS)",
            reason: format!("{what} needs 3 finite values [a, b, c], got {v:?}"),
        });
    }
    Ok([v[0], v[1], v[2]])
}

impl RlsStage {
    /// Build both estimators from theta0 of the calibration.
    pub fn new(cal: &Calibration, period_s: f64) -> Result<Self, DiagnosisError> {
        let t = &cal.thresholds;
        let f0 = theta3(&cal.rls.flow_theta0, "rls.flow_theta0")?;
        let height_theta0 = theta3(&cal.rls.height_theta0, "rls.height_theta0")?;
        if f0[0].is_nan() || f0[0].abs() >= 1.0 {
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
        let height = Rls::new(
            height_theta0,
            [1e-6, 1e-8, 1e-2],
            t.rls_lambda,
            t.rls_trace_max,
        )
        .map_err(err)?;
        let d_flow = cal.rls.flow_delay;
        let d_height = cal.rls.height_delay;
        let n = d_flow.max(d_height) + 2;
        Ok(RlsStage {
            flow,
            height,
            a_q: f0[0],
            flow_theta0,
            height_theta0,
            d_flow,
            d_height,
            u_hist: vec![0.0; n],
            head: 0,
            x_filt: 0.0,
            h_sim: None,
            gain_change: t.rls_gain_change,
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
        // Height model in output-error form: the regressor is the simulated level.
        let h_prev = self.h_sim.unwrap_or(s.h1_cm);
        let phi = [h_prev, self.u_lag(self.d_height), 1.0];
        self.height.update(&phi, s.h1_cm);
        let hth = self.height.theta();
        let h_next = hth[0] * h_prev + hth[1] * phi[1] + hth[2];
        self.h_sim = Some(if h_next.is_finite() { h_next } else { s.h1_cm });

        self.since_arm = self.since_arm.saturating_add(1);
        let th = self.flow.theta();
        let p = self.flow.covariance();
        let q_now = th[0] * x + th[1];
        let q_ref = self.flow_theta0[0] * x + self.flow_theta0[1];
        // Standard deviation of b x + c: sigma_e^2 [x 1] P [x 1]'.
        let var_q = self.err_var * (x * x * p[(0, 0)] + 2.0 * x * p[(0, 1)] + p[(1, 1)]);
        let ratio = if q_ref.abs() > 1e-6 {
            q_now / q_ref
        } else {
            1.0
        };
        let sigma_ratio = if q_ref.abs() > 1e-6 {
            var_q.max(0.0).sqrt() / q_ref.abs()
        } else {
            0.0
        };
        // With the pump nearly idle (single tank at rest) the flow says nothing about its gain.
        let off_now = self.since_arm > self.warmup
            && ratio.is_finite()
            && q_ref.abs() > self.q_min
            && (ratio - 1.0).abs() > self.gain_change
            && (ratio - 1.0).abs() > 4.0 * sigma_ratio;
        if off_now {
            self.off_since += 1;
        } else {
            self.off_since = 0;
        }
        self.out = RlsOutput {
            alarm: self.off_since >= self.persist,
            armed: true,
            a_hat: if hth[0].is_finite() {
                hth[0]
            } else {
                self.height_theta0[0]
            },
            pump_gain_ratio: ratio,
            pump_gain_sigma: sigma_ratio,
        };
        self.out
    }
}
