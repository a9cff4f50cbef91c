//! Stage 4: recursive least squares on the flow model (eq. 21) and the height model (eq. 20),
//! eqs. (22)-(25) with a forgetting factor, compared with the leak-free theta0 of the
//! calibration: theta_hat - theta0 is the diagnostic picture (Section V).
//!
//! - Flow model, eq. (21) with an offset: `qi(k) = a_q qi(k-1) + b_q u(k-1-d) + c_q`. Its DC
//!   gain `b_q / (1 - a_q)` against theta0's is the pump's health: a degraded pump lowers it,
//!   a flow-sensor bias moves the offset, a tank leak leaves both alone (the pump does not
//!   know about the tank). The flag `rls` rises when the gain ratio leaves
//!   `1 +- rls_gain_change` for 10 s.
//! - Height model, eq. (20) with an offset: `h1(k) = a h1(k-1) + b u(k-d_h) + c`; `a_hat`
//!   is reported (eq. 20's `a_1`; the paper: a_hat = 1 without leak in the single tank, < 1
//!   with a leak). Under closed-loop control at a steady setpoint the regressors barely move,
//!   so `a` and `c` are poorly separated (they drift along a line while their combination
//!   stays pinned): the estimate is reported, not used for decisions, and the leak size comes
//!   from stage 5.
//!
//! Excitation is handled by the estimator itself (Bierman UD update, which keeps P symmetric
//! positive definite, plus a trace bound: see [`crate::estimation::rls`]).

use super::{Calibration, DiagnosisError, Sample};
use crate::estimation::rls::Rls;

/// What stage 4 says after a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RlsOutput {
    pub alarm: bool,
    pub armed: bool,
    /// Estimated pole of the height model (eq. 20).
    pub a_hat: f64,
    /// Pump DC gain over theta0's.
    pub pump_gain_ratio: f64,
    /// Flow model DC offset change, cm^3/s.
    pub flow_offset_cm3s: f64,
}

impl Default for RlsOutput {
    fn default() -> Self {
        RlsOutput { alarm: false, armed: false, a_hat: 1.0, pump_gain_ratio: 1.0, flow_offset_cm3s: 0.0 }
    }
}

/// Stage 4.
pub struct RlsStage {
    flow: Rls<3>,
    height: Rls<3>,
    flow_theta0: [f64; 3],
    height_theta0: [f64; 3],
    gain0: f64,
    d_flow: usize,
    d_height: usize,
    u_hist: Vec<f64>,
    head: usize,
    prev_qi: Option<f64>,
    prev_h1: Option<f64>,
    gain_change: f64,
    warmup: u32,
    since_arm: u32,
    off_since: u32,
    persist: u32,
    out: RlsOutput,
}

fn theta3(v: &[f64], what: &str) -> Result<[f64; 3], DiagnosisError> {
    if v.len() != 3 {
        return Err(DiagnosisError::Design { stage: "4 (RLS)", reason: format!("{what} needs 3 values [a, b, c], got {}", v.len()) });
    }
    Ok([v[0], v[1], v[2]])
}

impl RlsStage {
    /// Build both estimators from theta0 of the calibration.
    pub fn new(cal: &Calibration, period_s: f64) -> Result<Self, DiagnosisError> {
        let t = &cal.thresholds;
        let flow_theta0 = theta3(&cal.rls.flow_theta0, "rls.flow_theta0")?;
        let height_theta0 = theta3(&cal.rls.height_theta0, "rls.height_theta0")?;
        let err = |e: crate::estimation::rls::RlsError| DiagnosisError::Design { stage: "4 (RLS)", reason: e.to_string() };
        let p0 = [1e-4, 1e-2, 1.0];
        let flow = Rls::new(flow_theta0, p0, t.rls_lambda, t.rls_trace_max).map_err(err)?;
        let height = Rls::new(height_theta0, [1e-6, 1e-8, 1e-2], t.rls_lambda, t.rls_trace_max).map_err(err)?;
        let gain0 = flow_theta0[1] / (1.0 - flow_theta0[0]);
        let d_flow = cal.rls.flow_delay;
        let d_height = cal.rls.height_delay;
        let n = d_flow.max(d_height) + 2;
        Ok(RlsStage {
            flow,
            height,
            flow_theta0,
            height_theta0,
            gain0,
            d_flow,
            d_height,
            u_hist: vec![0.0; n],
            head: 0,
            prev_qi: None,
            prev_h1: None,
            gain_change: t.rls_gain_change,
            warmup: (120.0 / period_s) as u32,
            since_arm: 0,
            off_since: 0,
            persist: (10.0 / period_s) as u32,
            out: RlsOutput::default(),
        })
    }

    /// u(k - lag) from the input history (lag 0 = the newest).
    fn u_lag(&self, lag: usize) -> f64 {
        let n = self.u_hist.len();
        self.u_hist[(self.head + n - 1 - lag.min(n - 1)) % n]
    }

    /// Every sample, armed or not: the input history, so the delayed regressors are right
    /// from the first armed sample.
    pub fn observe_input(&mut self, u_pct: f64) {
        let n = self.u_hist.len();
        self.u_hist[self.head] = u_pct;
        self.head = (self.head + 1) % n;
    }

    /// One sample (called once the diagnosis is armed, after [`RlsStage::observe_input`]).
    pub fn update(&mut self, s: &Sample) -> RlsOutput {
        let Some(qi) = s.qi_cm3s else {
            self.prev_qi = None;
            return self.out;
        };
        // The newest input is u(k) (sent in reaction to this sample): u(k-1-d) is lag d+1.
        if let Some(q_prev) = self.prev_qi {
            let phi = [q_prev, self.u_lag(self.d_flow + 1), 1.0];
            self.flow.update(&phi, qi);
        }
        if let Some(h_prev) = self.prev_h1 {
            let phi = [h_prev, self.u_lag(self.d_height), 1.0];
            self.height.update(&phi, s.h1_cm);
        }
        self.prev_qi = Some(qi);
        self.prev_h1 = Some(s.h1_cm);
        self.since_arm = self.since_arm.saturating_add(1);
        let th = self.flow.theta();
        let gain = th[1] / (1.0 - th[0]);
        let ratio = gain / self.gain0;
        let off = th[2] / (1.0 - th[0]) - self.flow_theta0[2] / (1.0 - self.flow_theta0[0]);
        let off_now = self.since_arm > self.warmup && ratio.is_finite() && (ratio - 1.0).abs() > self.gain_change;
        if off_now {
            self.off_since += 1;
        } else {
            self.off_since = 0;
        }
        let hth = self.height.theta();
        self.out = RlsOutput {
            alarm: self.off_since >= self.persist,
            armed: true,
            a_hat: if hth[0].is_finite() { hth[0] } else { self.height_theta0[0] },
            pump_gain_ratio: ratio,
            flow_offset_cm3s: off,
        };
        self.out
    }
}
