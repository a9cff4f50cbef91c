//! Stage 4: recursive least squares on the flow model (eq. 21), eqs. (22)-(25) with a
//! forgetting factor, compared with the leak-free theta0 of the calibration: theta_hat -
//! theta0 is the diagnostic picture of the pump and the flow sensor (Section V).
//!
//! ## Flow model (eq. 21): the pump's fingerprint
//! The calibration's flow model (eq. 21, the orders and delay the AIC chose) simulated from the
//! command, noise-free, is what a healthy pump delivers: `q_m(k)`. The RLS estimates
//! `theta = [g, c]` in `qi(k) = g q_m(k) + c` (eqs. 22-25, regressor `[q_m(k), 1]`), whose
//! theta0 is `[1, 0]` by construction: `theta_hat - theta0` is the pump's (or the flow
//! sensor's) departure from its calibration. Regressing on the model's noise-free output, not
//! the measured `qi(k-1)`, keeps the estimate free of the errors-in-variables bias a noisy
//! regressor brings in closed loop, and the calibrated model carries the pump's dynamics and
//! delay exactly as identified (a first-order theta0 fitted on an on/off run extrapolates
//! badly to a small command). The flow the pump delivers at the present operating point,
//! `g q_m + c`, against `q_m` is the pump's health: a degraded pump or a flow-sensor fault
//! moves it, a tank leak does not (the pump does not know about the tank). At a steady
//! setpoint g and c drift along a line while that combination stays pinned (the excitation
//! problem); the decision uses only the pinned combination, with its standard deviation from
//! P, so poor excitation cannot raise a false alarm. The flag `rls` rises when the delivered
//! flow differs from the model's by more than `rls_gain_change` (relative) and 4 sigma for
//! 10 s, and falls after 10 s within them; samples with the pump nearly idle (an on/off loop's
//! off phase, the single tank at rest) say nothing about its gain and leave the flag as it is.
//!
//! The flag's threshold carries the calibration's uncertainty: the model's delivered flow is
//! known to `uncertainty.pump_flow_rel` (relative standard error at the operating point), so
//! the change must also exceed `calibration_k` times that, in cm^3/s at the calibration's
//! operating flow (an absolute floor: at a small command a small offset is a large ratio).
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

use super::noise::FlowModelSim;
use super::{Calibration, DiagnosisError, Sample};
use crate::estimation::rls::Rls;

/// What stage 4 says after a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RlsOutput {
    pub alarm: bool,
    pub armed: bool,
    /// Flow the pump delivers at the present operating point over the calibrated model's.
    pub pump_gain_ratio: f64,
    /// Its standard deviation (estimation and calibration).
    pub pump_gain_sigma: f64,
    /// Measured inflow minus the calibrated model's at the present operating point, cm^3/s:
    /// the flow channel's residual (a pump delivering less, or a flow sensor reading high).
    pub flow_residual_cm3s: f64,
    /// Its standard deviation, cm^3/s.
    pub flow_residual_sigma_cm3s: f64,
    /// Measured minus modelled inflow averaged over the stage-2 window, where the fusion
    /// compares it with the mass balances (same interval, no estimator lag), and its standard
    /// deviation (noise and the model's standard error).
    pub flow_residual_window_cm3s: f64,
    pub flow_residual_window_sigma_cm3s: f64,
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
            flow_residual_window_cm3s: 0.0,
            flow_residual_window_sigma_cm3s: 0.0,
        }
    }
}

/// Stage 4.
pub struct RlsStage {
    flow: Rls<2>,
    sim: FlowModelSim,
    q_model: f64,
    /// The model's flow and the measured inflow's residual over the last stage-2 window.
    q_window: WindowMean,
    r_window: WindowMean,
    /// The spread of the window residual measured on the calibration data (floor of its
    /// standard deviation).
    r_floor: f64,
    gain_change: f64,
    cal_rel: f64,
    cal_abs: f64,
    cal_k: f64,
    warmup: u32,
    since_arm: u32,
    off_since: u32,
    on_since: u32,
    alarm: bool,
    persist: u32,
    lambda: f64,
    err_var: f64,
    q_min: f64,
    out: RlsOutput,
}

impl RlsStage {
    /// Build the estimator on the calibration's flow model.
    pub fn new(cal: &Calibration, period_s: f64) -> Result<Self, DiagnosisError> {
        let t = &cal.thresholds;
        let err = |e: crate::estimation::rls::RlsError| DiagnosisError::Design {
            stage: "4 (RLS)",
            reason: e.to_string(),
        };
        let m = &cal.flow_model;
        let flow =
            Rls::new([1.0, 0.0], [1e-4, 1e-2], t.rls_lambda, t.rls_trace_max).map_err(err)?;
        let q_op = cal.reference_inflow_cm3s(cal.setpoint_cm);
        Ok(RlsStage {
            flow,
            sim: FlowModelSim::new(&m.a, &m.b, m.c, m.d),
            q_model: 0.0,
            q_window: WindowMean::new(((t.slope_window_s / period_s).round() as usize).max(8)),
            r_window: WindowMean::new(((t.slope_window_s / period_s).round() as usize).max(8)),
            r_floor: cal.fit.flow_window_sigma_cm3s,
            gain_change: t.rls_gain_change,
            cal_rel: cal.uncertainty.pump_flow_rel,
            cal_abs: cal.uncertainty.pump_flow_rel * q_op,
            cal_k: t.calibration_k,
            warmup: (120.0 / period_s) as u32,
            since_arm: 0,
            off_since: 0,
            on_since: 0,
            alarm: false,
            persist: (10.0 / period_s) as u32,
            lambda: t.rls_lambda,
            err_var: cal.noise.flow_sigma_cm3s.powi(2),
            q_min: 5.0 * cal.rig.pump_gain_cm3s_per_pct,
            out: RlsOutput::default(),
        })
    }

    /// Every sample, armed or not: the flow model's output for the command just sent (its
    /// delay line is then right from the first armed sample). Returns it.
    pub fn observe_input(&mut self, u_pct: f64) -> f64 {
        self.q_model = self.sim.step(u_pct);
        self.q_window.push(self.q_model);
        self.q_model
    }

    /// A sample period that brought no sample: the pump model advances with the command the
    /// actuator held, the window gets a hole for the measurement. Returns the model's inflow.
    pub fn lost_period(&mut self, u_pct: f64) -> f64 {
        let q = self.observe_input(u_pct);
        self.r_window.push(f64::NAN);
        q
    }

    /// One sample (called once the diagnosis is armed, after [`RlsStage::observe_input`]).
    pub fn update(&mut self, s: &Sample) -> RlsOutput {
        let Some(qi) = s.qi_cm3s else {
            self.r_window.push(f64::NAN);
            return self.out;
        };
        let q_ref = self.q_model;
        self.r_window.push(qi - q_ref);
        let e = self.flow.update(&[q_ref, 1.0], qi);
        if e.is_finite() {
            // Prediction-error variance with the estimator's memory.
            self.err_var = self.lambda * self.err_var + (1.0 - self.lambda) * e * e;
        }
        self.since_arm = self.since_arm.saturating_add(1);
        let th = self.flow.theta();
        let p = self.flow.covariance();
        let q_now = th[0] * q_ref + th[1];
        // Standard deviation of g q + c: sigma_e^2 [q 1] P [q 1]', and the model's own.
        let var_q =
            self.err_var * (q_ref * q_ref * p[(0, 0)] + 2.0 * q_ref * p[(0, 1)] + p[(1, 1)]);
        let sigma_q = var_q.max(0.0).sqrt();
        let sigma_cal = (self.cal_rel * q_ref.abs()).max(self.cal_abs);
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
        // With the pump nearly idle the flow says nothing about its gain: no change either way.
        let informative =
            self.since_arm > self.warmup && ratio.is_finite() && q_ref.abs() > self.q_min;
        if informative {
            let dev = (q_now - q_ref).abs();
            let allowed = self.cal_k * sigma_cal;
            let off_now =
                dev > self.gain_change * q_ref.abs() + allowed && dev > 4.0 * sigma_q + allowed;
            if off_now {
                self.off_since += 1;
                self.on_since = 0;
            } else {
                self.on_since += 1;
                self.off_since = 0;
            }
            if self.off_since >= self.persist {
                self.alarm = true;
            } else if self.on_since >= self.persist {
                self.alarm = false;
            }
        }
        // The window residual: measured minus modelled inflow averaged over the stage-2
        // window, with the noise's standard deviation (never below the spread measured on the
        // calibration data) and the model's.
        let qw = self.q_window.mean().unwrap_or(q_ref);
        let (rw, nw) = (
            self.r_window.mean().unwrap_or(0.0),
            self.r_window.count().max(1) as f64,
        );
        let sigma_noise_w = (self.err_var.sqrt() / nw.sqrt()).max(self.r_floor);
        let sigma_cal_w = (self.cal_rel * qw.abs()).max(self.cal_abs);
        self.out = RlsOutput {
            alarm: self.alarm,
            armed: true,
            pump_gain_ratio: ratio,
            pump_gain_sigma: sigma_ratio,
            flow_residual_cm3s: q_now - q_ref,
            flow_residual_sigma_cm3s: sigma_q.hypot(sigma_cal),
            flow_residual_window_cm3s: rw,
            flow_residual_window_sigma_cm3s: sigma_noise_w.hypot(sigma_cal_w),
        };
        self.out
    }
}

/// A mean over the last `n` values (NaN: missing), in fixed memory.
#[derive(Clone, Debug)]
struct WindowMean {
    ring: Vec<f64>,
    head: usize,
    sum: f64,
    count: usize,
}

impl WindowMean {
    fn new(n: usize) -> Self {
        WindowMean {
            ring: vec![f64::NAN; n],
            head: 0,
            sum: 0.0,
            count: 0,
        }
    }

    fn push(&mut self, v: f64) {
        let old = std::mem::replace(&mut self.ring[self.head], v);
        self.head = (self.head + 1) % self.ring.len();
        if !old.is_nan() {
            self.sum -= old;
            self.count -= 1;
        }
        if !v.is_nan() {
            self.sum += v;
            self.count += 1;
        }
        // Re-sum once per window against rounding drift.
        if self.head == 0 {
            self.sum = self.ring.iter().filter(|x| !x.is_nan()).sum();
        }
    }

    fn count(&self) -> usize {
        self.count
    }

    fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }
}
