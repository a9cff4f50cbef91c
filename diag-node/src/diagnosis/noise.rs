//! Sensor noise measured from the data, the same way in the calibration and in the running
//! rig check (so their ratio is about 1 when nothing changed, whatever the controller).
//!
//! The noise of a signal is taken from its second differences: for white noise of standard
//! deviation s on a smooth signal, `y(k) - 2 y(k-1) + y(k-2)` has standard deviation
//! `sqrt(6) s`. Per block of [`BLOCK`] samples the standard deviation is estimated robustly:
//! the [`TRIM`] smallest and largest second differences of the block are dropped (the pump's
//! switching and a level step are single outliers) and the standard deviation of the rest is
//! divided by that of a normal variable trimmed the same way, then by `sqrt(6)`. (A median
//! absolute deviation would be as robust, but on a quantised sensor it moves in steps of
//! half a quantum and missed its own standard error; the trimmed standard deviation is
//! continuous in the data.) The blocks are combined:
//! - the calibration takes the mean of all blocks and its standard error from their spread
//!   ([`NoiseEstimator::mean`], [`NoiseEstimator::standard_error`]);
//! - the running check takes the median of the last [`RECENT`] blocks
//!   ([`NoiseEstimator::recent`]).
//!
//! The level is smooth at the sample scale (tank time constants of tens of seconds), so its
//! second differences are noise, except while the pump's flow changes (the level's curvature
//! is then `T dQ/A1` per sample). The measured inflow is not smooth: the pump answers the
//! command within a fraction of a second. The flow noise is therefore measured on the
//! residual of the calibrated flow model simulated from the command (`Qi - Qi_model(u)`),
//! which removes the pump's own response under any controller. [`NoiseMeter`] does both the
//! same way for the calibration and the rig check, and leaves out the second differences
//! where the model's own motion is not negligible (more than a quarter of the noise: the
//! level's curvature from the modelled flow, or the modelled flow's curvature, where a small
//! error of the pump model would show as noise).
//!
//! Memory is fixed: one block of samples and [`RECENT`] block values.

/// Samples per block.
pub const BLOCK: usize = 256;
/// Blocks of the running estimate.
pub const RECENT: usize = 8;

/// Second differences dropped at each end of a block (2.3 %).
pub const TRIM: usize = 6;

/// Streaming robust noise estimate of one signal.
#[derive(Clone, Debug)]
pub struct NoiseEstimator {
    prev: [f64; 2],
    have: usize,
    buf: Vec<f64>,
    recent: [f64; RECENT],
    recent_n: usize,
    recent_head: usize,
    /// The median of the recent blocks, computed when a block closes.
    recent_median: f64,
    blocks: u64,
    sum: f64,
    sum2: f64,
}

impl Default for NoiseEstimator {
    fn default() -> Self {
        Self::new()
    }
}

impl NoiseEstimator {
    /// An estimator with no data.
    pub fn new() -> Self {
        NoiseEstimator {
            prev: [0.0; 2],
            have: 0,
            buf: Vec::with_capacity(BLOCK),
            recent: [f64::NAN; RECENT],
            recent_n: 0,
            recent_head: 0,
            recent_median: f64::NAN,
            blocks: 0,
            sum: 0.0,
            sum2: 0.0,
        }
    }

    /// A break in the signal (gap, missing value): no difference reaches across it.
    pub fn break_history(&mut self) {
        self.have = 0;
    }

    /// Add one sample (non-finite values break the history).
    pub fn push(&mut self, y: f64) {
        self.push_masked(y, true);
    }

    /// Add one sample; its second difference counts only when `use_difference`.
    pub fn push_masked(&mut self, y: f64, use_difference: bool) {
        if !y.is_finite() {
            self.break_history();
            return;
        }
        if self.have >= 2 && use_difference {
            let d2 = y - 2.0 * self.prev[1] + self.prev[0];
            self.buf.push(d2);
            if self.buf.len() == BLOCK {
                self.close_block();
            }
        }
        self.prev = [self.prev[1], y];
        self.have = (self.have + 1).min(2);
    }

    fn close_block(&mut self) {
        self.buf.sort_unstable_by(f64::total_cmp);
        let kept = &self.buf[TRIM..self.buf.len() - TRIM];
        let n = kept.len() as f64;
        let mean = kept.iter().sum::<f64>() / n;
        let var = kept.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
        self.buf.clear();
        let s = (var / trimmed_normal_variance()).sqrt() / 6f64.sqrt();
        self.recent[self.recent_head] = s;
        self.recent_head = (self.recent_head + 1) % RECENT;
        self.recent_n = (self.recent_n + 1).min(RECENT);
        let mut v = [0.0; RECENT];
        let n = self.recent_n;
        v[..n].copy_from_slice(&self.recent[..n]);
        self.recent_median = median_in_place(&mut v[..n]);
        self.blocks += 1;
        self.sum += s;
        self.sum2 += s * s;
    }

    /// Completed blocks.
    pub fn blocks(&self) -> u64 {
        self.blocks
    }

    /// Mean of the block estimates (NaN before the first block).
    pub fn mean(&self) -> f64 {
        if self.blocks == 0 {
            f64::NAN
        } else {
            self.sum / self.blocks as f64
        }
    }

    /// Standard error of [`NoiseEstimator::mean`] from the spread of the blocks (NaN with
    /// fewer than two blocks).
    pub fn standard_error(&self) -> f64 {
        if self.blocks < 2 {
            return f64::NAN;
        }
        let n = self.blocks as f64;
        let var = ((self.sum2 - self.sum * self.sum / n) / (n - 1.0)).max(0.0);
        (var / n).sqrt()
    }

    /// Median of the last [`RECENT`] blocks (NaN before the first block).
    pub fn recent(&self) -> f64 {
        self.recent_median
    }
}

/// Samples of the model's output the masks look at (two either side of the difference).
const MASK_SPAN: usize = 6;

/// The noise of a rig's sensors, measured the same way in the calibration and in the rig
/// check (module docs): H1 and H2 pooled, and the flow model's residual.
#[derive(Clone, Debug)]
pub struct NoiseMeter {
    level1: NoiseEstimator,
    level2: NoiseEstimator,
    flow: NoiseEstimator,
    /// The model's last outputs, oldest first.
    q_model: [f64; MASK_SPAN],
    have: usize,
    /// Largest model flow change per sample (cm^3/s) whose level curvature is negligible.
    level_dq_max: f64,
    /// Largest model flow curvature (cm^3/s per sample^2) that is negligible.
    flow_d2_max: f64,
    single_tank: bool,
}

impl NoiseMeter {
    /// For a rig with tank 1's area `area1_cm2` sampled every `period_s`, whose noise is
    /// about `level_sigma_cm` and `flow_sigma_cm3s` (the negligible model motion is a quarter
    /// of it).
    pub fn new(
        level_sigma_cm: f64,
        flow_sigma_cm3s: f64,
        area1_cm2: f64,
        period_s: f64,
        single_tank: bool,
    ) -> Self {
        NoiseMeter {
            level1: NoiseEstimator::new(),
            level2: NoiseEstimator::new(),
            flow: NoiseEstimator::new(),
            q_model: [0.0; MASK_SPAN],
            have: 0,
            level_dq_max: 0.25 * level_sigma_cm * area1_cm2 / period_s,
            flow_d2_max: 0.25 * flow_sigma_cm3s,
            single_tank,
        }
    }

    /// One sample: the levels, the measured inflow (None: missing) and the flow model's
    /// output for this sample.
    pub fn push(&mut self, h1_cm: f64, h2_cm: Option<f64>, qi_cm3s: Option<f64>, q_model: f64) {
        self.q_model.rotate_left(1);
        self.q_model[MASK_SPAN - 1] = q_model;
        self.have = (self.have + 1).min(MASK_SPAN);
        let (level_ok, flow_ok) = if self.have < MASK_SPAN {
            (false, false)
        } else {
            // A model a sample early or late still masks its own motion: the level's test
            // looks at every flow change of the span, the flow's at every curvature.
            let q = &self.q_model;
            (
                q.windows(2)
                    .all(|w| (w[1] - w[0]).abs() <= self.level_dq_max),
                q.windows(3)
                    .all(|w| (w[2] - 2.0 * w[1] + w[0]).abs() <= self.flow_d2_max),
            )
        };
        self.level1.push_masked(h1_cm, level_ok);
        match h2_cm {
            Some(h) if !self.single_tank => self.level2.push_masked(h, level_ok),
            _ => self.level2.break_history(),
        }
        match qi_cm3s {
            Some(q) => self.flow.push_masked(q - q_model, flow_ok),
            None => self.flow.break_history(),
        }
    }

    /// A break in the data.
    pub fn break_history(&mut self) {
        self.level1.break_history();
        self.level2.break_history();
        self.flow.break_history();
        self.have = 0;
    }

    fn pooled(&self, l1: f64, l2: f64) -> f64 {
        if self.single_tank || self.level2.blocks() == 0 {
            l1
        } else {
            ((l1 * l1 + l2 * l2) / 2.0).sqrt()
        }
    }

    /// Blocks closed so far, over the three signals.
    pub fn blocks(&self) -> u64 {
        self.level1.blocks() + self.level2.blocks() + self.flow.blocks()
    }

    /// Level noise over everything seen: (mean, standard error), cm.
    pub fn level(&self) -> (f64, f64) {
        let (m1, s1) = (self.level1.mean(), self.level1.standard_error());
        if self.single_tank || self.level2.blocks() < 2 {
            return (m1, s1);
        }
        let (m2, s2) = (self.level2.mean(), self.level2.standard_error());
        (self.pooled(m1, m2), 0.5 * s1.hypot(s2))
    }

    /// Flow noise over everything seen: (mean, standard error), cm^3/s.
    pub fn flow(&self) -> (f64, f64) {
        (self.flow.mean(), self.flow.standard_error())
    }

    /// The recent noise levels once `min_blocks` blocks are measured: (level cm, flow
    /// cm^3/s).
    pub fn recent(&self, min_blocks: u64) -> (Option<f64>, Option<f64>) {
        let level = (self.level1.blocks() >= min_blocks).then(|| {
            let l2 = if self.level2.blocks() >= min_blocks {
                self.level2.recent()
            } else {
                self.level1.recent()
            };
            self.pooled(self.level1.recent(), l2)
        });
        let flow = (self.flow.blocks() >= min_blocks).then(|| self.flow.recent());
        (level, flow)
    }
}

/// The variance of a standard normal variable with [`TRIM`] of [`BLOCK`] values dropped at
/// each end: `1 - 2 c phi(c) / (1 - 2 alpha)`, `c = Phi^-1(1 - alpha)`, `alpha = TRIM / BLOCK`.
fn trimmed_normal_variance() -> f64 {
    let alpha = TRIM as f64 / BLOCK as f64;
    let c = crate::estimation::detect::inverse_normal_cdf(1.0 - alpha);
    let phi = (-0.5 * c * c).exp() / (2.0 * std::f64::consts::PI).sqrt();
    1.0 - 2.0 * c * phi / (1.0 - 2.0 * alpha)
}

/// Median of a slice, reordering it (mean of the middle two for an even length).
fn median_in_place(v: &mut [f64]) -> f64 {
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    let (_, &mut hi, _) = v.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        hi
    } else {
        let lo = v[..n / 2].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lo + hi)
    }
}

/// The noise-free simulation of the calibrated flow model from the pump command (output-error
/// form), whose residual `Qi - Qi_model` carries the flow sensor's noise.
#[derive(Clone, Debug)]
pub struct FlowModelSim {
    a: Vec<f64>,
    b: Vec<f64>,
    c: f64,
    d: usize,
    y_hist: Vec<f64>,
    u_hist: Vec<f64>,
    started: bool,
}

impl FlowModelSim {
    /// From the ARX coefficients `y(k) = sum a_i y(k-i) + sum b_j u(k-d-j+1) + c`.
    pub fn new(a: &[f64], b: &[f64], c: f64, d: usize) -> Self {
        FlowModelSim {
            a: a.to_vec(),
            b: b.to_vec(),
            c,
            d,
            y_hist: vec![0.0; a.len().max(1)],
            u_hist: vec![0.0; d + b.len()],
            started: false,
        }
    }

    /// Push u(k); returns the model's y(k). The first call starts the model at its steady
    /// state for that command.
    pub fn step(&mut self, u: f64) -> f64 {
        if !self.started {
            self.started = true;
            let sa: f64 = self.a.iter().sum();
            let sb: f64 = self.b.iter().sum();
            let y0 = (sb * u + self.c) / (1.0 - sa);
            self.y_hist.fill(if y0.is_finite() { y0 } else { 0.0 });
            self.u_hist.fill(u);
        }
        self.u_hist.rotate_right(1);
        self.u_hist[0] = u;
        let mut y = self.c;
        for (i, ai) in self.a.iter().enumerate() {
            y += ai * self.y_hist[i];
        }
        for (j, bj) in self.b.iter().enumerate() {
            y += bj * self.u_hist[self.d + j];
        }
        if !y.is_finite() {
            y = self.y_hist[0];
        }
        self.y_hist.rotate_right(1);
        self.y_hist[0] = y;
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn white_noise_on_a_smooth_signal_is_measured_within_its_standard_error() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let n = Normal::new(0.0, 0.2).unwrap();
        let mut e = NoiseEstimator::new();
        for k in 0..100_000 {
            let t = k as f64 * 0.1;
            // A slow sine and steps every 20 s (the pump switching in the level's slope).
            let smooth = 30.0 + 2.0 * (t / 50.0).sin() + 0.01 * (t / 20.0).floor();
            e.push(smooth + n.sample(&mut rng));
        }
        let (m, se) = (e.mean(), e.standard_error());
        assert!(se > 0.0 && se < 0.002, "se {se}");
        assert!((m - 0.2).abs() < 4.0 * se + 0.002, "{m} +- {se}");
        assert!((e.recent() / 0.2 - 1.0).abs() < 0.1, "{}", e.recent());
    }

    #[test]
    fn breaks_and_non_finite_values_do_not_enter_the_differences() {
        let mut e = NoiseEstimator::new();
        for k in 0..(3 * BLOCK) {
            // A huge jump at every break would be a huge second difference.
            if k % 10 == 0 {
                e.break_history();
            }
            e.push((k / 10) as f64 * 1000.0);
        }
        e.push(f64::NAN);
        assert!(e.blocks() >= 1);
        assert_eq!(e.mean(), 0.0);
    }

    #[test]
    fn flow_model_simulation_follows_the_arx_recursion() {
        let mut s = FlowModelSim::new(&[0.8], &[0.2], 1.0, 2);
        // Steady state at u = 10: y = (0.2 * 10 + 1) / 0.2 = 15.
        assert!((s.step(10.0) - 15.0).abs() < 1e-12);
        assert!((s.step(20.0) - 15.0).abs() < 1e-12);
        assert!((s.step(20.0) - 15.0).abs() < 1e-12);
        // u(k-2) = 20 from now: y = 0.8 * 15 + 0.2 * 20 + 1 = 17.
        assert!((s.step(20.0) - 17.0).abs() < 1e-12);
    }
}
