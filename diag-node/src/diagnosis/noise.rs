//! Sensor noise measured from the data, the same way in the calibration and in the running
//! rig check (so their ratio is about 1 when nothing changed, whatever the controller).
//!
//! The noise of a signal is taken from its second differences: for white noise of standard
//! deviation s on a smooth signal, `y(k) - 2 y(k-1) + y(k-2)` has standard deviation
//! `sqrt(6) s`. Per block of [`BLOCK`] samples the standard deviation is estimated robustly,
//! `1.4826 MAD / sqrt(6)` (the pump's switching and a level step are single outliers the
//! median ignores), and the blocks are combined:
//! - the calibration takes the mean of all blocks and its standard error from their spread
//!   ([`NoiseEstimator::mean`], [`NoiseEstimator::standard_error`]);
//! - the running check takes the median of the last [`RECENT`] blocks
//!   ([`NoiseEstimator::recent`]).
//!
//! The level is smooth at the sample scale (tank time constants of tens of seconds), so its
//! second differences are noise. The measured inflow is not: the pump answers the command
//! within a fraction of a second. The flow noise is therefore measured on the residual of the
//! calibrated flow model simulated from the command (`Qi - Qi_model(u)`), which removes the
//! pump's own response under any controller.
//!
//! Memory is fixed: one block of samples and [`RECENT`] block values.

/// Samples per block.
pub const BLOCK: usize = 256;
/// Blocks of the running estimate.
pub const RECENT: usize = 8;

/// 1 / Phi^-1(3/4): the MAD of a normal variable times this is its standard deviation.
const MAD_TO_SIGMA: f64 = 1.482_602_218_505_602;

/// Streaming robust noise estimate of one signal.
#[derive(Clone, Debug)]
pub struct NoiseEstimator {
    prev: [f64; 2],
    have: usize,
    buf: Vec<f64>,
    recent: [f64; RECENT],
    recent_n: usize,
    recent_head: usize,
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
        if !y.is_finite() {
            self.break_history();
            return;
        }
        if self.have >= 2 {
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
        let med = median_in_place(&mut self.buf);
        for v in self.buf.iter_mut() {
            *v = (*v - med).abs();
        }
        let mad = median_in_place(&mut self.buf);
        self.buf.clear();
        let s = MAD_TO_SIGMA * mad / 6f64.sqrt();
        self.recent[self.recent_head] = s;
        self.recent_head = (self.recent_head + 1) % RECENT;
        self.recent_n = (self.recent_n + 1).min(RECENT);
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
        if self.recent_n == 0 {
            return f64::NAN;
        }
        let mut v = [0.0; RECENT];
        let n = self.recent_n;
        v[..n].copy_from_slice(&self.recent[..n]);
        median_in_place(&mut v[..n])
    }

    /// True once [`RECENT`] blocks have been seen (the running estimate is settled).
    pub fn recent_full(&self) -> bool {
        self.recent_n == RECENT
    }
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
