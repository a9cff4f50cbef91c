//! Stage 2: the knowledge-based plausibility check (paper Section III, Fig. 4).
//!
//! "From the equation governing the fluid system, it can be deduced that the derivative of the
//! height changes and the time constant with the onset of leakage." The knowledge used here is
//! the mass balance of eq. (3) and the Torricelli law of the link valve, nothing identified:
//! over a sliding window, the level's slope (the storage term A1 dH1/dt) and the measured
//! inflow give the water that actually left tank 1,
//!
//!   q_out = mean(Qi) - A1 * slope(H1),
//!
//! and the leak-free knowledge says it should have left through the link valve only,
//! q_link = mean(C_db sqrt(2g (H1 - H2))) (zero in the single-tank configuration). The
//! excess `eps1 = q_out - q_link` is the water that disappeared: the leak flow. A changed
//! slope with an unchanged inflow, or an inflow risen to hold an unchanged level (what PI and
//! PID do), both show as a positive excess, so the check works under all four controllers.
//! The change of the time constant appears the same way: Torricelli's outflow no longer
//! explains the level's response.
//!
//! The same window gives a cross-check through tank 2 (eq. 4): the link flow seen from tank 2
//! is `q_link2 = mean(C_do sqrt(2g H2)) + A2 * slope(H2)`, and `eps12 = q_out - q_link2`
//! equals the leak flow too. A level-sensor fault on H1 moves `eps1` but not `eps12`; a
//! flow-sensor bias moves both (the Kalman flow channel then tells it from a leak).
//!
//! The level change is taken from the means of the first and last quarter of the window (less
//! noise than two samples), with the flows integrated over exactly the same intervals, so the
//! balance is exact for any trajectory. It is evaluated once per second.
//!
//! ## Samples that did not arrive
//! A sensor frame lost on the bus leaves a hole, never a stale value: a sample without Qi has
//! no flow, a period without H1 has no sample at all (the window keeps its place in time by
//! the samples' `t_s`). Inside the window a hole is bridged by the straight line between its
//! valid neighbours, and the threshold of that evaluation grows by what the line can miss: a
//! flow that steps anywhere inside a hole of L periods between valid values q0 and q1 is off
//! by at most |q1 - q0| (L + 1) T / 2 in the integral. A window whose first or last sample is
//! missing, with more than half of its flows missing, or with a hole longer than a quarter
//! window is not evaluated; a gap longer than that in time restarts the window.
//!
//! ## The threshold carries what is not known
//! The standard deviation of `eps1` follows from the noise levels (the calibrated ones, or the
//! measured ones once they are higher: [`SlopeCheck::set_noise`]) and the window, and is never
//! below the spread measured on the calibration data. On top of the noise, the calibration's
//! own error is a bias: C_db is known to its standard error, so the link flow C_db sqrt(2g(H1 -
//! H2)) is off by up to `calibration_k` times `SE(C_db) sqrt(2g(H1 - H2))`. The alarm threshold
//! is `slope_sigma * sigma + calibration_k * bias_se`: a calibration error inside its own
//! interval raises no alarm. The same holds for `eps12` (with C_do's standard error).

use super::{Calibration, Sample};

/// What stage 2 says after a sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SlopeOutput {
    /// "Possible leak": the excess has stayed above the threshold.
    pub alarm: bool,
    /// True once a full window has been seen since arming.
    pub valid: bool,
    /// True on the samples where a new window was evaluated (once per second).
    pub fresh: bool,
    /// Mass-balance excess of tank 1, cm^3/s (eq. 3).
    pub eps1_cm3s: f64,
    /// The same seen through both tanks (eq. 3 + eq. 4, no link flow involved), cm^3/s; NaN
    /// in the single-tank configuration.
    pub eps12_cm3s: f64,
    /// Noise standard deviation of `eps1`, cm^3/s.
    pub sigma_cm3s: f64,
    /// Noise standard deviation of `eps12`, cm^3/s.
    pub sigma12_cm3s: f64,
    /// Standard error of the calibration's bias on `eps1` (C_db) and `eps12` (C_do), cm^3/s.
    pub bias_se_cm3s: f64,
    pub bias12_se_cm3s: f64,
    /// The alarm threshold on `eps1`, cm^3/s (with the holes' bound of this window).
    pub threshold_cm3s: f64,
    /// What bridging the window's holes can miss in `eps1` and `eps12`, cm^3/s (0 without
    /// holes).
    pub hole_bound_cm3s: f64,
    pub hole_bound12_cm3s: f64,
    /// Mean H1 and Qi over the window.
    pub h1_mean_cm: f64,
    pub qi_mean_cm3s: f64,
}

impl SlopeOutput {
    /// `eps1` is significant at `k` noise sigmas plus the allowed calibration error.
    pub fn eps1_significant(&self, k: f64, cal_k: f64) -> bool {
        self.valid
            && self.eps1_cm3s.abs()
                > k * self.sigma_cm3s + cal_k * self.bias_se_cm3s + self.hole_bound_cm3s
    }

    /// The tolerance on `eps12` at `k` sigmas plus the allowed calibration error.
    pub fn tol12(&self, k: f64, cal_k: f64) -> f64 {
        k * self.sigma12_cm3s + cal_k * self.bias12_se_cm3s + self.hole_bound12_cm3s
    }
}

/// Stage 2.
#[derive(Clone, Debug)]
pub struct SlopeCheck {
    area1: f64,
    area2: f64,
    c_db: f64,
    c_do: f64,
    two_g: f64,
    single_tank: bool,
    n: usize,
    quarter: usize,
    // Ring buffers of per-sample values.
    h1: Vec<f64>,
    h2: Vec<f64>,
    qi: Vec<f64>,
    /// Qi - Q_link (tank 1's net inflow without storage) per sample.
    f1: Vec<f64>,
    /// Qi - Q_out (both tanks' net inflow without storage) per sample.
    f12: Vec<f64>,
    /// Per slot: the levels arrived (a sample), and its flows are known (Qi arrived too).
    valid_h: Vec<bool>,
    valid_f: Vec<bool>,
    /// Time of the last sample, s.
    last_t_s: Option<f64>,
    k: usize,
    filled: usize,
    period_s: f64,
    span_s: f64,
    // Noise geometry: var(eps1) = g_q sq^2 + g_h sh^2, var(eps12) = g_q sq^2 + g12_h sh^2.
    g_q: f64,
    g_h: f64,
    g12_h: f64,
    sigma_floor: f64,
    sigma: f64,
    sigma12: f64,
    bias_se: f64,
    bias12_se: f64,
    slope_sigma: f64,
    cal_k: f64,
    threshold: f64,
    lin_h1: Vec<f64>,
    lin_h2: Vec<f64>,
    lin_f1: Vec<f64>,
    lin_f12: Vec<f64>,
    eval_every: usize,
    since_eval: usize,
    persist: u32,
    run: u32,
    alarm: bool,
    quiet: usize,
    out: SlopeOutput,
}

impl SlopeCheck {
    /// Window and threshold from the calibration, at the operating level `h1_op_cm` (the
    /// node's setpoint).
    pub fn new(cal: &Calibration, period_s: f64, h1_op_cm: f64) -> Self {
        let n = ((cal.thresholds.slope_window_s / period_s).round() as usize).max(8);
        let quarter = n / 4;
        let span_s = (n - quarter) as f64 * period_s;
        let r = &cal.rig;
        let two_g = 2.0 * r.g_cm_s2;
        // sigma of eps1: flow noise averaged over n, level noise through the slope (difference
        // of two quarter means over span_s, times A1), level noise through Torricelli.
        let (h2_op, q_op) = cal.operating_point(h1_op_cm);
        let (dqdh, dq2dh2) = if r.single_tank || q_op <= 0.0 {
            (0.0, 0.0)
        } else {
            (
                q_op / (2.0 * (h1_op_cm - h2_op).max(1e-6)),
                q_op / (2.0 * h2_op.max(1e-6)),
            )
        };
        let g_q = 1.0 / n as f64;
        let g_h =
            (r.area1_cm2 / span_s).powi(2) * 2.0 / quarter as f64 + dqdh * dqdh * 2.0 / n as f64;
        let g12_h = (r.area1_cm2.powi(2) + r.area2_cm2.powi(2)) / (span_s * span_s) * 2.0
            / quarter as f64
            + dq2dh2 * dq2dh2 * 2.0 / n as f64;
        let bias_se = cal.link_flow_se_cm3s(h1_op_cm);
        let bias12_se = if r.single_tank {
            0.0
        } else {
            cal.uncertainty.c_do_cm2 * (two_g * h2_op.max(0.0)).sqrt()
        };
        let t = &cal.thresholds;
        let mut s = SlopeCheck {
            area1: r.area1_cm2,
            area2: r.area2_cm2,
            c_db: r.c_db_cm2,
            c_do: r.c_do_cm2,
            two_g,
            single_tank: r.single_tank,
            n,
            quarter,
            h1: vec![0.0; n],
            h2: vec![0.0; n],
            qi: vec![0.0; n],
            f1: vec![0.0; n],
            f12: vec![0.0; n],
            valid_h: vec![false; n],
            valid_f: vec![false; n],
            last_t_s: None,
            k: 0,
            filled: 0,
            period_s,
            span_s,
            g_q,
            g_h,
            g12_h,
            sigma_floor: cal.fit.eps1_sigma_cm3s,
            sigma: 0.0,
            sigma12: 0.0,
            bias_se,
            bias12_se,
            slope_sigma: t.slope_sigma,
            cal_k: t.calibration_k,
            threshold: 0.0,
            lin_h1: vec![0.0; n],
            lin_h2: vec![0.0; n],
            lin_f1: vec![0.0; n],
            lin_f12: vec![0.0; n],
            eval_every: ((1.0 / period_s).round() as usize).max(1),
            since_eval: 0,
            persist: (quarter as u32).max(1),
            run: 0,
            alarm: false,
            quiet: 0,
            out: SlopeOutput {
                eps12_cm3s: f64::NAN,
                ..Default::default()
            },
        };
        s.set_noise(cal.noise.level_sigma_cm, cal.noise.flow_sigma_cm3s);
        s
    }

    /// The noise levels the threshold uses (the calibrated ones, or the measured ones when
    /// they are higher).
    pub fn set_noise(&mut self, level_sigma_cm: f64, flow_sigma_cm3s: f64) {
        let (sh2, sq2) = (level_sigma_cm.powi(2), flow_sigma_cm3s.powi(2));
        self.sigma = (self.g_q * sq2 + self.g_h * sh2)
            .sqrt()
            .max(self.sigma_floor);
        self.sigma12 = (self.g_q * sq2 + self.g12_h * sh2).sqrt();
        self.threshold = self.slope_sigma * self.sigma + self.cal_k * self.bias_se;
        self.out.sigma_cm3s = self.sigma;
        self.out.sigma12_cm3s = self.sigma12;
        self.out.bias_se_cm3s = self.bias_se;
        self.out.bias12_se_cm3s = self.bias12_se;
        self.out.threshold_cm3s = self.threshold;
    }

    /// The window length, s.
    pub fn window_s(&self) -> f64 {
        self.n as f64 * self.period_s
    }

    /// Forget the window (at arming, or after a gap in the data).
    pub fn reset(&mut self) {
        self.filled = 0;
        self.k = 0;
        self.last_t_s = None;
        self.run = 0;
        self.since_eval = 0;
        self.out.valid = false;
        self.out.fresh = false;
    }

    /// The latest output.
    pub fn output(&self) -> &SlopeOutput {
        &self.out
    }

    /// The mass balances over the window, exact for any trajectory: the level change is the
    /// mean over the q pairs (i, i + s) of H(i + s) - H(i) (first and last quarter, s = n - q),
    /// and the flows are integrated over exactly the same intervals (trapezoid rule per sample
    /// interval, weighted by how many pairs span it). Returns (eps1, eps12) in cm^3/s.
    /// With holes, also the bound of what the bridging lines can miss in eps1 and eps12
    /// (module docs); `None` when the window cannot be evaluated.
    #[allow(clippy::needless_range_loop)]
    fn evaluate(&mut self) -> Option<(f64, f64, f64, f64)> {
        let n = self.n;
        let q = self.quarter;
        let s = n - q;
        // Unroll the ring (oldest first) into scratch buffers: contiguous loops below.
        let start = self.k % n;
        for (dst, src) in [(&mut self.lin_h1, &self.h1), (&mut self.lin_h2, &self.h2)] {
            dst[..n - start].copy_from_slice(&src[start..]);
            dst[n - start..].copy_from_slice(&src[..start]);
        }
        for (dst, src) in [(&mut self.lin_f1, &self.f1), (&mut self.lin_f12, &self.f12)] {
            dst[..n - start].copy_from_slice(&src[start..]);
            dst[n - start..].copy_from_slice(&src[..start]);
        }
        let (mut bound1, mut bound12) = (0.0, 0.0);
        if self.valid_f.iter().any(|v| !v) {
            let at = |i: usize| (start + i) % n;
            let (vh, vf) = (&self.valid_h, &self.valid_f);
            if !vf[at(0)] || !vf[at(n - 1)] {
                return None;
            }
            let missing = (0..n).filter(|&i| !vf[at(i)]).count();
            if 2 * missing > n {
                return None;
            }
            // Bridge each hole in the flows (no Qi, or no sample at all).
            let mut i = 1;
            while i < n {
                if vf[at(i)] {
                    i += 1;
                    continue;
                }
                let j0 = i - 1;
                let mut j1 = i;
                while !vf[at(j1)] {
                    j1 += 1;
                }
                let len = j1 - j0;
                if len - 1 > q {
                    return None;
                }
                for j in j0 + 1..j1 {
                    let w = (j - j0) as f64 / len as f64;
                    self.lin_f1[j] = self.lin_f1[j0] + w * (self.lin_f1[j1] - self.lin_f1[j0]);
                    self.lin_f12[j] = self.lin_f12[j0] + w * (self.lin_f12[j1] - self.lin_f12[j0]);
                }
                bound1 += (self.lin_f1[j1] - self.lin_f1[j0]).abs() * len as f64;
                bound12 += (self.lin_f12[j1] - self.lin_f12[j0]).abs() * len as f64;
                i = j1 + 1;
            }
            // The levels of the periods that brought no sample, bridged the same way (the
            // window's ends hold samples: their flows are valid).
            let mut i = 1;
            while i < n {
                if vh[at(i)] {
                    i += 1;
                    continue;
                }
                let j0 = i - 1;
                let mut j1 = i;
                while !vh[at(j1)] {
                    j1 += 1;
                }
                let len = (j1 - j0) as f64;
                for j in j0 + 1..j1 {
                    let w = (j - j0) as f64 / len;
                    self.lin_h1[j] = self.lin_h1[j0] + w * (self.lin_h1[j1] - self.lin_h1[j0]);
                    self.lin_h2[j] = self.lin_h2[j0] + w * (self.lin_h2[j1] - self.lin_h2[j0]);
                }
                i = j1 + 1;
            }
            // Each bridged interval counts at most once in the integrals below (q pairs, each
            // divided by q): T / 2 per interval, over the span.
            let scale = 0.5 * self.period_s / self.span_s;
            bound1 *= scale;
            bound12 *= scale;
        }
        // Interval weights: w(j) = #{i in [0, q): i <= j < i + s}, for interval j..j+1, with
        // the trapezoid rule on each interval.
        let (mut in1, mut in12) = (0.0, 0.0);
        for j in 0..n - 1 {
            let lo = (j + 1).saturating_sub(s);
            let hi = j.min(q - 1);
            if hi < lo {
                continue;
            }
            let w = (hi - lo + 1) as f64;
            in1 += w * (self.lin_f1[j] + self.lin_f1[j + 1]);
            in12 += w * (self.lin_f12[j] + self.lin_f12[j + 1]);
        }
        let dt = self.period_s;
        let span_s = self.span_s;
        let inv_q = 1.0 / q as f64;
        in1 *= 0.5 * dt * inv_q;
        in12 *= 0.5 * dt * inv_q;
        let dh1: f64 =
            (self.lin_h1[s..].iter().sum::<f64>() - self.lin_h1[..q].iter().sum::<f64>()) * inv_q;
        let dh2: f64 =
            (self.lin_h2[s..].iter().sum::<f64>() - self.lin_h2[..q].iter().sum::<f64>()) * inv_q;
        let eps1 = (in1 - self.area1 * dh1) / span_s;
        let eps12 = if self.single_tank {
            f64::NAN
        } else {
            (in12 - self.area1 * dh1 - self.area2 * dh2) / span_s
        };
        Some((eps1, eps12, bound1, bound12))
    }

    /// Mean H1 and Qi over the samples that arrived.
    fn means(&self) -> (f64, f64) {
        let mean = |v: &[f64], ok: &[bool]| {
            let (sum, n) = v
                .iter()
                .zip(ok)
                .filter(|(_, o)| **o)
                .fold((0.0, 0usize), |(s, n), (x, _)| (s + x, n + 1));
            sum / n.max(1) as f64
        };
        (mean(&self.h1, &self.valid_h), mean(&self.qi, &self.valid_f))
    }

    /// One slot of the ring: a sample's values, or a hole.
    fn push_slot(&mut self, h: Option<(f64, f64)>, qi: Option<f64>) {
        let slot = self.k % self.n;
        if self.filled < self.n {
            self.filled += 1;
        }
        self.valid_h[slot] = h.is_some();
        self.valid_f[slot] = h.is_some() && qi.is_some();
        if let (Some((h1, h2)), Some(qi)) = (h, qi) {
            let qlink = if self.single_tank {
                0.0
            } else {
                let dh = h1 - h2;
                dh.signum() * self.c_db * (self.two_g * dh.abs()).sqrt()
            };
            let qout2 = self.c_do * (self.two_g * h2.max(0.0)).sqrt();
            self.qi[slot] = qi;
            self.f1[slot] = qi - qlink;
            self.f12[slot] = qi - qout2;
        }
        if let Some((h1, h2)) = h {
            self.h1[slot] = h1;
            self.h2[slot] = h2;
        }
        self.k += 1;
    }

    /// Add one sample. A sample without Qi (or, with two tanks, without H2) is a hole in the
    /// flows, periods without a sample are holes in everything (module docs): no stale value
    /// is reused.
    pub fn update(&mut self, s: &Sample) -> SlopeOutput {
        // Periods since the last sample: the ones in between never came.
        if let Some(t0) = self.last_t_s {
            let periods = ((s.t_s - t0) / self.period_s).round();
            if periods.is_nan() || periods < 1.0 || periods > (self.quarter + 1) as f64 {
                self.reset();
            } else {
                for _ in 1..periods as usize {
                    self.push_slot(None, None);
                }
            }
        }
        self.last_t_s = Some(s.t_s);
        let h2 = if self.single_tank { Some(0.0) } else { s.h2_cm };
        let qi = s.qi_cm3s.filter(|_| h2.is_some());
        self.push_slot(Some((s.h1_cm, h2.unwrap_or(0.0))), qi);
        self.out.fresh = false;
        if self.filled < self.n {
            return self.out;
        }
        // Evaluate every `eval_every` samples (the windows overlap heavily anyway).
        self.since_eval += 1;
        if self.since_eval < self.eval_every {
            return self.out;
        }
        self.since_eval = 0;
        let Some((eps1, eps12, bound1, bound12)) = self.evaluate() else {
            return self.out;
        };
        if eps1 > self.threshold + bound1 {
            self.run += self.eval_every as u32;
            self.quiet = 0;
            if self.run >= self.persist {
                self.alarm = true;
            }
        } else {
            self.run = 0;
            if eps1 < 0.5 * self.threshold {
                self.quiet += self.eval_every;
                if self.quiet >= self.n {
                    self.alarm = false;
                }
            }
        }
        let (h1_mean_cm, qi_mean_cm3s) = self.means();
        self.out = SlopeOutput {
            alarm: self.alarm,
            valid: true,
            fresh: true,
            eps1_cm3s: eps1,
            eps12_cm3s: eps12,
            threshold_cm3s: self.threshold + bound1,
            hole_bound_cm3s: bound1,
            hole_bound12_cm3s: bound12,
            h1_mean_cm,
            qi_mean_cm3s,
            ..self.out
        };
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Euler simulation of the nonlinear tanks with a constant inflow and an optional leak,
    /// sampled every 0.1 s (10 sub-steps), noise-free.
    fn simulate(leak_area_cm2: f64, leak_at_s: f64, seconds: f64) -> Vec<Sample> {
        let (a1, a2, cdb, cdo, g2) = (100.0, 100.0, 0.25, 0.25, 1960.0f64);
        let (mut h1, mut h2) = (30.0f64, 15.0f64);
        let qi = 0.25 * (g2 * 15.0).sqrt();
        let mut out = vec![];
        let dt = 0.01;
        for k in 0..(seconds / 0.1) as usize {
            let t = k as f64 * 0.1;
            out.push(Sample {
                t_s: t,
                h1_cm: h1,
                h2_cm: Some(h2),
                qi_cm3s: Some(qi),
                u_pct: qi,
                loop_closed: true,
            });
            for j in 0..10 {
                let tt = t + j as f64 * dt;
                let leak = if tt >= leak_at_s { leak_area_cm2 } else { 0.0 };
                let ql = cdb * (g2 * (h1 - h2)).sqrt();
                h1 += dt * (qi - ql - leak * (g2 * h1).sqrt()) / a1;
                h2 += dt * (ql - cdo * (g2 * h2).sqrt()) / a2;
            }
        }
        out
    }

    #[test]
    fn excess_equals_the_true_leak_flow_on_noise_free_data() {
        let cal = Calibration::nominal();
        let mut s = SlopeCheck::new(&cal, 0.1, 30.0);
        let area = 0.01;
        let samples = simulate(area, 100.0, 200.0);
        let mut last = SlopeOutput::default();
        for x in &samples {
            last = s.update(x);
        }
        let h1 = samples.last().unwrap().h1_cm;
        let leak_flow = area * (1960.0 * h1).sqrt();
        assert!(last.valid);
        assert!(
            (last.eps1_cm3s - leak_flow).abs() < 0.05 * leak_flow,
            "eps1 {} vs {leak_flow}",
            last.eps1_cm3s
        );
        assert!(
            (last.eps12_cm3s - leak_flow).abs() < 0.1 * leak_flow,
            "eps12 {} vs {leak_flow}",
            last.eps12_cm3s
        );
        assert!(last.alarm, "a 2.4 cm^3/s leak must raise possible leak");
    }

    #[test]
    fn leak_free_steady_state_gives_zero_excess_and_no_alarm() {
        let cal = Calibration::nominal();
        let mut s = SlopeCheck::new(&cal, 0.1, 30.0);
        let mut last = SlopeOutput::default();
        for x in &simulate(0.0, 0.0, 100.0) {
            last = s.update(x);
            assert!(!last.alarm);
        }
        assert!(last.eps1_cm3s.abs() < 0.01, "{}", last.eps1_cm3s);
    }

    /// A fifth of the sensor frames lost (Qi missing in some samples, whole samples missing
    /// in others): the holes are bridged, never filled with a stale value, the leak-free
    /// balance stays inside its threshold and a leak still raises the alarm with its flow.
    #[test]
    fn lost_sensor_frames_are_holes_bridged_within_a_bound_and_a_leak_is_still_seen() {
        let cal = Calibration::nominal();
        // A fixed pseudo-random fifth of Qi values and of whole samples dropped.
        let lossy = |samples: Vec<Sample>| -> Vec<Sample> {
            let mut x = 0x2545_f491_4f6c_dd1du64;
            let mut next = move || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x % 10
            };
            samples
                .into_iter()
                .filter_map(|mut s| match next() {
                    0 | 1 => None,
                    2 | 3 => {
                        s.qi_cm3s = None;
                        Some(s)
                    }
                    _ => Some(s),
                })
                .collect()
        };
        let mut s = SlopeCheck::new(&cal, 0.1, 30.0);
        let mut evaluated = 0;
        for x in &lossy(simulate(0.0, 0.0, 120.0)) {
            let o = s.update(x);
            assert!(!o.alarm, "leak-free at {} s: {o:?}", x.t_s);
            evaluated += usize::from(o.fresh);
        }
        assert!(
            evaluated > 30,
            "only {evaluated} windows evaluated under loss"
        );
        let mut s = SlopeCheck::new(&cal, 0.1, 30.0);
        let area = 0.01;
        let mut last = SlopeOutput::default();
        for x in &lossy(simulate(area, 60.0, 160.0)) {
            last = s.update(x);
        }
        let leak_flow = area * (1960.0f64 * 30.0).sqrt();
        assert!(last.alarm, "{last:?}");
        assert!(
            (last.eps1_cm3s - leak_flow).abs() < 0.1 * leak_flow,
            "eps1 {} vs {leak_flow}",
            last.eps1_cm3s
        );
    }

    /// A gap longer than a quarter window (the sensor silent for seconds) restarts the
    /// window: nothing is bridged over it.
    #[test]
    fn a_gap_longer_than_a_quarter_window_restarts_it() {
        let cal = Calibration::nominal();
        let mut s = SlopeCheck::new(&cal, 0.1, 30.0);
        let samples = simulate(0.0, 0.0, 60.0);
        for x in &samples[..300] {
            s.update(x);
        }
        assert!(s.output().valid);
        // 10 s silent, then the sensor comes back: the window starts over.
        assert!(!s.update(&samples[400]).valid);
        for x in &samples[401..500] {
            assert!(!s.update(x).valid);
        }
    }
}
