//! Stage 1: limit checks (model-free, fast; paper Section III and Fig. 3).
//!
//! Each sample is checked against absolute limits on H1, H2, Qi and the pump command, and the
//! rates of change of H1 and Qi are checked over a one-second span on the sensor grid (the
//! sample index, not the arrival time, so a late frame followed by an early one cannot fake a
//! rate). A violation must persist for `persist` samples to raise the flag, which clears after
//! `clear_s` without violations.

use super::{Calibration, Sample};

/// What stage 1 says about the latest sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LimitOutput {
    pub alarm: bool,
    /// Bit set of the violated checks (see the `V_*` constants).
    pub violations: u8,
}

pub const V_H1: u8 = 1;
pub const V_H2: u8 = 2;
pub const V_QI: u8 = 4;
pub const V_U: u8 = 8;
pub const V_H1_RATE: u8 = 16;
pub const V_QI_RATE: u8 = 32;
/// H1 jumped between two samples by more than physics and noise allow (a level-sensor step).
pub const V_H1_STEP: u8 = 64;

/// Stage 1.
#[derive(Clone, Debug)]
pub struct LimitChecks {
    h_min_cm: f64,
    h1_max_cm: f64,
    h2_max_cm: f64,
    qi_min_cm3s: f64,
    qi_max_cm3s: f64,
    h1_rate_max_cm_s: f64,
    qi_rate_max_cm3s2: f64,
    h1_step_max_cm: f64,
    q_max: f64,
    area1: f64,
    slew: f64,
    period_s: f64,
    span: usize,
    span_s: f64,
    persist: u32,
    clear_samples: u32,
    h1_hist: Vec<f64>,
    qi_hist: Vec<Option<f64>>,
    k: usize,
    run: u32,
    quiet: u32,
    alarm: bool,
}

impl LimitChecks {
    /// Limits from the rig knowledge in the calibration: levels within [-1 cm, tank top],
    /// inflow within [-5 cm^3/s, 1.2 x the pump's maximum], H1 rate below the fastest
    /// physical fill (1.1 Qmax / A1) plus a 6-sigma noise margin over the span, Qi rate below
    /// the pump's fastest slew (the calibrated flow model's largest change over the span for a
    /// full-range command step, plus 20 %) plus a 6-sigma noise margin.
    pub fn new(cal: &Calibration, period_s: f64) -> Self {
        let rig = &cal.rig;
        let span = ((1.0 / period_s).round() as usize).max(1);
        let span_s = span as f64 * period_s;
        let q_max = rig.pump_gain_cm3s_per_pct * 100.0;
        let m = &cal.flow_model;
        let mut sim = super::noise::FlowModelSim::new(&m.a, &m.b, 0.0, m.d);
        let n_sim = m.d + span + ((20.0 / period_s) as usize).max(10);
        let step: Vec<f64> = std::iter::once(sim.step(0.0))
            .chain((0..n_sim).map(|_| sim.step(100.0)))
            .collect();
        let max_change = step
            .windows(span + 1)
            .map(|w| (w[span] - w[0]).abs())
            .fold(0.0, f64::max);
        let slew = 1.2 * max_change / span_s;
        let mut l = LimitChecks {
            h_min_cm: -1.0,
            h1_max_cm: rig.height1_cm,
            h2_max_cm: rig.height2_cm,
            qi_min_cm3s: -5.0,
            qi_max_cm3s: 1.2 * q_max,
            h1_rate_max_cm_s: 0.0,
            qi_rate_max_cm3s2: 0.0,
            h1_step_max_cm: 0.0,
            q_max,
            area1: rig.area1_cm2,
            slew,
            period_s,
            span,
            span_s,
            persist: 3,
            clear_samples: (10.0 / period_s) as u32,
            h1_hist: vec![f64::NAN; span + 1],
            qi_hist: vec![None; span + 1],
            k: 0,
            run: 0,
            quiet: 0,
            alarm: false,
        };
        l.set_noise(cal.noise.level_sigma_cm, cal.noise.flow_sigma_cm3s);
        l
    }

    /// The noise levels the rate and step limits allow for (the calibrated ones, or the
    /// measured ones when they are higher).
    pub fn set_noise(&mut self, level_sigma_cm: f64, flow_sigma_cm3s: f64) {
        let noise_h = 6.0 * std::f64::consts::SQRT_2 * level_sigma_cm / self.span_s;
        let noise_q = 6.0 * std::f64::consts::SQRT_2 * flow_sigma_cm3s / self.span_s;
        self.h1_rate_max_cm_s = 1.1 * self.q_max / self.area1 + noise_h;
        self.qi_rate_max_cm3s2 = self.slew + noise_q;
        // 8 sigma of the difference of two noisy samples plus the fastest fill in one period.
        self.h1_step_max_cm = 8.0 * std::f64::consts::SQRT_2 * level_sigma_cm
            + 1.1 * self.q_max / self.area1 * self.period_s;
    }

    /// Check one sample.
    pub fn update(&mut self, s: &Sample) -> LimitOutput {
        let n = self.span + 1;
        let slot = self.k % n;
        self.h1_hist[slot] = s.h1_cm;
        self.qi_hist[slot] = s.qi_cm3s;
        let old = (self.k + 1) % n;
        let mut v = 0u8;
        if !(self.h_min_cm..=self.h1_max_cm).contains(&s.h1_cm) {
            v |= V_H1;
        }
        if let Some(h2) = s.h2_cm
            && !(self.h_min_cm..=self.h2_max_cm).contains(&h2)
        {
            v |= V_H2;
        }
        if let Some(q) = s.qi_cm3s
            && !(self.qi_min_cm3s..=self.qi_max_cm3s).contains(&q)
        {
            v |= V_QI;
        }
        if !(0.0..=100.0).contains(&s.u_pct) {
            v |= V_U;
        }
        if self.k >= 1 {
            let prev = self.h1_hist[(self.k + n - 1) % n];
            if (s.h1_cm - prev).abs() > self.h1_step_max_cm {
                v |= V_H1_STEP;
            }
        }
        if self.k >= self.span {
            // The rate per second over `span` samples of the sensor grid.
            let dh = (s.h1_cm - self.h1_hist[old]) / self.span_s;
            if dh.abs() > self.h1_rate_max_cm_s {
                v |= V_H1_RATE;
            }
            if let (Some(q), Some(q_old)) = (s.qi_cm3s, self.qi_hist[old])
                && ((q - q_old) / self.span_s).abs() > self.qi_rate_max_cm3s2
            {
                v |= V_QI_RATE;
            }
        }
        self.k += 1;
        if v != 0 {
            self.run += 1;
            self.quiet = 0;
            // A step is a single event: it alarms at once; the others must persist.
            if self.run >= self.persist || v & V_H1_STEP != 0 {
                self.alarm = true;
            }
        } else {
            self.run = 0;
            self.quiet += 1;
            if self.quiet >= self.clear_samples {
                self.alarm = false;
            }
        }
        LimitOutput {
            alarm: self.alarm,
            violations: v,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t: f64, h1: f64, qi: f64) -> Sample {
        Sample {
            t_s: t,
            h1_cm: h1,
            h2_cm: Some(15.0),
            qi_cm3s: Some(qi),
            u_pct: 43.0,
            loop_closed: true,
        }
    }

    #[test]
    fn steady_noisy_operation_raises_no_limit_alarm() {
        let cal = Calibration::nominal();
        let mut l = LimitChecks::new(&cal, 0.1);
        let mut x = 1u64;
        for k in 0..10_000 {
            // Deterministic pseudo-noise of +-3 sigma.
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let r = ((x >> 33) as f64 / (1u64 << 31) as f64) * 2.0 - 1.0;
            let out = l.update(&sample(k as f64 * 0.1, 30.0 + 0.15 * r, 42.9 + 0.9 * r));
            assert!(!out.alarm, "false alarm at sample {k}");
        }
    }

    #[test]
    fn level_above_the_tank_top_for_three_samples_raises_the_alarm() {
        let cal = Calibration::nominal();
        let mut l = LimitChecks::new(&cal, 0.1);
        let top = cal.rig.height1_cm;
        assert!(!l.update(&sample(0.0, top + 1.0, 40.0)).alarm);
        assert!(!l.update(&sample(0.1, top + 1.0, 40.0)).alarm);
        let out = l.update(&sample(0.2, top + 1.0, 40.0));
        assert!(out.alarm && out.violations & V_H1 != 0);
    }

    #[test]
    fn a_level_jump_faster_than_physics_raises_the_rate_alarm() {
        let cal = Calibration::nominal();
        let mut l = LimitChecks::new(&cal, 0.1);
        for k in 0..20 {
            l.update(&sample(k as f64 * 0.1, 30.0, 43.0));
        }
        let mut last = LimitOutput::default();
        for k in 20..25 {
            last = l.update(&sample(k as f64 * 0.1, 35.0, 43.0));
        }
        assert!(last.alarm && last.violations & V_H1_RATE != 0);
    }
}
