//! Decisions on the normalized Kalman residual: H0 `e(k) = v(k)` (eq. 14) against H1
//! `e(k) = v(k) + c` (eq. 15).
//!
//! The paper's per-sample rule `|e(k)| >= σ -> leak` fires on about 32 % of leak-free samples
//! (`2 (1 - Φ(1)) = 0.317`). Two usable tests are given here, both on the residual normalized
//! to unit variance (`e / sqrt(S)` from the Kalman filter):
//!
//! - [`LrtDetector`]: the likelihood ratio test for a mean change `c` of unknown sign over a
//!   sliding window of `N` samples. With white Gaussian `v`, the window mean is the sufficient
//!   statistic and the generalized LRT reduces to `|mean| sqrt(N) >= threshold`; the threshold
//!   is the Gaussian quantile `Φ^-1(1 - p_fa / 2)` for a per-decision false-alarm probability
//!   `p_fa`, and a persistence count asks for that many consecutive exceedances.
//! - [`Cusum`]: Page's two-sided CUSUM with drift ν and threshold h, with the change time
//!   estimate, and [`cusum_arl0_two_sided`] (Siegmund's approximation) to pick h.
//!
//! Both ignore non-finite inputs (the state is unchanged and the last decision is returned).

use thiserror::Error;

/// Errors in detector parameters.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum DetectError {
    /// A parameter is out of its valid range.
    #[error("detector parameter {field} = {value} is invalid: {reason}")]
    InvalidParameter {
        /// Parameter name.
        field: &'static str,
        /// Value given.
        value: f64,
        /// Valid range.
        reason: &'static str,
    },
}

/// Outcome of one detector update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// H1 declared (leak / fault present).
    pub alarm: bool,
    /// Test statistic (LRT: `|mean| sqrt(n)`; CUSUM: `max(g+, g-)`).
    pub statistic: f64,
    /// Sign of the estimated change `c` while alarmed (+1 up, -1 down), 0 without alarm.
    pub direction: i8,
}

impl Decision {
    const NONE: Decision = Decision {
        alarm: false,
        statistic: 0.0,
        direction: 0,
    };
}

/// Standard normal CDF Φ(x) via the complementary error function (Taylor series of erf for
/// |x| < 2, continued fraction of erfc beyond; about 1e-14 relative accuracy).
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * erfc(-x / std::f64::consts::SQRT_2)
}

/// Complementary error function: Taylor series for |x| < 2, Lentz continued fraction beyond.
fn erfc(x: f64) -> f64 {
    if x.is_nan() {
        return f64::NAN;
    }
    if x < 0.0 {
        return 2.0 - erfc(-x);
    }
    if x < 2.0 {
        // erf(x) = 2/sqrt(pi) Σ (-1)^n x^(2n+1) / (n! (2n+1))
        let x2 = x * x;
        let mut term = x;
        let mut sum = x;
        let mut n = 0.0;
        while term.abs() > 1e-17 * sum.abs() {
            n += 1.0;
            term *= -x2 / n;
            sum += term / (2.0 * n + 1.0);
        }
        1.0 - sum * std::f64::consts::FRAC_2_SQRT_PI
    } else {
        if x > 27.0 {
            return 0.0;
        }
        // erfc(x) = exp(-x^2)/sqrt(pi) * 1/(x + 1/2/(x + 1/(x + 3/2/(x + ...)))) (Lentz)
        let tiny = 1e-300;
        let mut f = x;
        let mut c = x;
        let mut d = 0.0;
        for k in 1..300 {
            let a = k as f64 / 2.0;
            d = x + a * d;
            d = if d.abs() < tiny { tiny } else { d };
            c = x + a / c;
            c = if c.abs() < tiny { tiny } else { c };
            d = 1.0 / d;
            let delta = c * d;
            f *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        (-x * x).exp() / std::f64::consts::PI.sqrt() / f
    }
}

/// Inverse standard normal CDF Φ^-1(p) for p in (0, 1): P. J. Acklam's rational
/// approximation (relative error 1.15e-9) refined by one Halley step on [`normal_cdf`]
/// (then about 1e-15). Returns ±inf at p = 0 / 1 and NaN outside [0, 1].
pub fn inverse_normal_cdf(p: f64) -> f64 {
    if !(0.0..=1.0).contains(&p) || p.is_nan() {
        return f64::NAN;
    }
    if p == 0.0 {
        return f64::NEG_INFINITY;
    }
    if p == 1.0 {
        return f64::INFINITY;
    }
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    const P_LOW: f64 = 0.02425;
    let x = if p < P_LOW {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - P_LOW {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        let q = (-2.0 * (1.0 - p).ln()).sqrt();
        -(((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    // One Halley step: e = Φ(x) - p, u = e sqrt(2π) exp(x²/2), x -= u / (1 + x u / 2).
    let e = normal_cdf(x) - p;
    let u = e * (2.0 * std::f64::consts::PI).sqrt() * (x * x / 2.0).exp();
    x - u / (1.0 + x * u / 2.0)
}

/// Sliding-window likelihood ratio test for a mean change of unknown sign (eqs. 14-15).
#[derive(Debug, Clone)]
pub struct LrtDetector {
    window: Vec<f64>,
    head: usize,
    filled: usize,
    sum: f64,
    since_resum: usize,
    threshold: f64,
    persistence: u32,
    run: u32,
    last: Decision,
}

impl LrtDetector {
    /// Window of `window_n` samples, threshold `Φ^-1(1 - p_false_alarm / 2)` (two-sided, per
    /// decision under H0 with unit-variance white residuals), alarm after `persistence`
    /// consecutive exceedances (>= 1). Note that consecutive window statistics are strongly
    /// correlated, so `p_false_alarm` is a per-decision probability, not a rate of alarms.
    pub fn new(window_n: usize, p_false_alarm: f64, persistence: u32) -> Result<Self, DetectError> {
        if !(p_false_alarm > 0.0 && p_false_alarm < 1.0) {
            return Err(DetectError::InvalidParameter {
                field: "p_false_alarm",
                value: p_false_alarm,
                reason: "must be in (0, 1)",
            });
        }
        Self::with_threshold(
            window_n,
            inverse_normal_cdf(1.0 - p_false_alarm / 2.0),
            persistence,
        )
    }

    /// Same with an explicit threshold on `|mean| sqrt(N)` (in σ units).
    pub fn with_threshold(
        window_n: usize,
        threshold: f64,
        persistence: u32,
    ) -> Result<Self, DetectError> {
        if window_n == 0 {
            return Err(DetectError::InvalidParameter {
                field: "window_n",
                value: 0.0,
                reason: "must be >= 1",
            });
        }
        if !(threshold.is_finite() && threshold > 0.0) {
            return Err(DetectError::InvalidParameter {
                field: "threshold",
                value: threshold,
                reason: "must be finite and > 0",
            });
        }
        if persistence == 0 {
            return Err(DetectError::InvalidParameter {
                field: "persistence",
                value: 0.0,
                reason: "must be >= 1",
            });
        }
        Ok(Self {
            window: vec![0.0; window_n],
            head: 0,
            filled: 0,
            sum: 0.0,
            since_resum: 0,
            threshold,
            persistence,
            run: 0,
            last: Decision::NONE,
        })
    }

    /// Threshold on `|mean| sqrt(N)`.
    pub fn threshold(&self) -> f64 {
        self.threshold
    }

    /// Window length N.
    pub fn window_len(&self) -> usize {
        self.window.len()
    }

    /// Clears the window and the persistence counter.
    pub fn reset(&mut self) {
        self.window.iter_mut().for_each(|v| *v = 0.0);
        self.head = 0;
        self.filled = 0;
        self.sum = 0.0;
        self.since_resum = 0;
        self.run = 0;
        self.last = Decision::NONE;
    }

    /// Adds one normalized residual `z` and tests. Until the window is full the statistic uses
    /// the `n < N` samples available (`|sum| / sqrt(n)`, still N(0, 1) under H0).
    #[inline]
    pub fn update(&mut self, z: f64) -> Decision {
        if !z.is_finite() {
            return self.last;
        }
        let n = self.window.len();
        let old = self.window[self.head];
        self.window[self.head] = z;
        self.head += 1;
        if self.head == n {
            self.head = 0;
        }
        if self.filled < n {
            self.filled += 1;
            self.sum += z;
        } else {
            self.sum += z - old;
        }
        // Re-sum once per window length to stop rounding drift of the running sum.
        self.since_resum += 1;
        if self.since_resum >= n {
            self.since_resum = 0;
            self.sum = self.window.iter().sum();
        }
        let mean = self.sum / self.filled as f64;
        let statistic = mean.abs() * (self.filled as f64).sqrt();
        if statistic >= self.threshold {
            self.run = self.run.saturating_add(1);
        } else {
            self.run = 0;
        }
        let alarm = self.run >= self.persistence;
        self.last = Decision {
            alarm,
            statistic,
            direction: if alarm {
                if mean >= 0.0 { 1 } else { -1 }
            } else {
                0
            },
        };
        self.last
    }

    /// Current window mean: the ML estimate of `c` (in σ units).
    pub fn mean(&self) -> f64 {
        if self.filled == 0 {
            0.0
        } else {
            self.sum / self.filled as f64
        }
    }
}

/// Page's two-sided CUSUM on the normalized residual:
/// `g+(k) = max(0, g+(k-1) + z(k) - ν)`, `g-(k) = max(0, g-(k-1) - z(k) - ν)`, alarm when
/// either exceeds `h`. The alarm latches until [`Cusum::reset`]; the change time estimate is
/// the sample after the last time the alarming side was at zero.
#[derive(Debug, Clone)]
pub struct Cusum {
    drift: f64,
    threshold: f64,
    g_pos: f64,
    g_neg: f64,
    k: u64,
    last_zero_pos: u64,
    last_zero_neg: u64,
    alarm: Option<CusumAlarm>,
    last: Decision,
}

/// A latched CUSUM alarm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CusumAlarm {
    /// Sample index (0-based count of updates since reset) at which `h` was crossed.
    pub alarm_sample: u64,
    /// Estimated change time: first sample after the alarming sum was last zero.
    pub change_sample: u64,
    /// +1 for an upward mean shift, -1 for downward.
    pub direction: i8,
}

impl Cusum {
    /// Drift `ν >= 0` (about half the smallest shift to detect, in σ) and threshold `h > 0`.
    pub fn new(drift: f64, threshold: f64) -> Result<Self, DetectError> {
        if !(drift.is_finite() && drift >= 0.0) {
            return Err(DetectError::InvalidParameter {
                field: "drift",
                value: drift,
                reason: "must be finite and >= 0",
            });
        }
        if !(threshold.is_finite() && threshold > 0.0) {
            return Err(DetectError::InvalidParameter {
                field: "threshold",
                value: threshold,
                reason: "must be finite and > 0",
            });
        }
        Ok(Self {
            drift,
            threshold,
            g_pos: 0.0,
            g_neg: 0.0,
            k: 0,
            last_zero_pos: 0,
            last_zero_neg: 0,
            alarm: None,
            last: Decision::NONE,
        })
    }

    /// Clears the sums, the sample counter and a latched alarm.
    pub fn reset(&mut self) {
        self.g_pos = 0.0;
        self.g_neg = 0.0;
        self.k = 0;
        self.last_zero_pos = 0;
        self.last_zero_neg = 0;
        self.alarm = None;
        self.last = Decision::NONE;
    }

    /// Adds one normalized residual.
    #[inline]
    pub fn update(&mut self, z: f64) -> Decision {
        if !z.is_finite() {
            return self.last;
        }
        let k = self.k;
        self.k += 1;
        self.g_pos = (self.g_pos + z - self.drift).max(0.0);
        self.g_neg = (self.g_neg - z - self.drift).max(0.0);
        if self.g_pos == 0.0 {
            self.last_zero_pos = k + 1;
        }
        if self.g_neg == 0.0 {
            self.last_zero_neg = k + 1;
        }
        if self.alarm.is_none() {
            if self.g_pos > self.threshold && self.g_pos >= self.g_neg {
                self.alarm = Some(CusumAlarm {
                    alarm_sample: k,
                    change_sample: self.last_zero_pos,
                    direction: 1,
                });
            } else if self.g_neg > self.threshold {
                self.alarm = Some(CusumAlarm {
                    alarm_sample: k,
                    change_sample: self.last_zero_neg,
                    direction: -1,
                });
            }
        }
        self.last = Decision {
            alarm: self.alarm.is_some(),
            statistic: self.g_pos.max(self.g_neg),
            direction: self.alarm.map_or(0, |a| a.direction),
        };
        self.last
    }

    /// The latched alarm, if any.
    pub fn alarm(&self) -> Option<CusumAlarm> {
        self.alarm
    }

    /// Current sums `(g+, g-)`.
    pub fn sums(&self) -> (f64, f64) {
        (self.g_pos, self.g_neg)
    }
}

/// Siegmund's approximation of the average run length of a one-sided CUSUM
/// `g = max(0, g + z - ν)`, `z ~ N(μ, 1)`, threshold h:
/// `ARL = (exp(-2 Δ b) + 2 Δ b - 1) / (2 Δ²)` with `Δ = μ - ν` and `b = h + 1.166`
/// (the 1.166 = 2 × 0.583 corrects for the overshoot of the threshold); `ARL = b²` at `Δ = 0`.
/// Under H0 (`μ = 0`) this is the mean time between false alarms in samples.
pub fn siegmund_arl(drift: f64, threshold: f64, shift: f64) -> f64 {
    let delta = shift - drift;
    let b = threshold + 1.166;
    if delta.abs() < 1e-9 {
        return b * b;
    }
    ((-2.0 * delta * b).exp() + 2.0 * delta * b - 1.0) / (2.0 * delta * delta)
}

/// ARL0 of the two-sided CUSUM (both sides with drift ν, threshold h) under H0:
/// `1 / ARL0 = 1 / ARL+ + 1 / ARL-`, i.e. half the one-sided [`siegmund_arl`] at μ = 0.
pub fn cusum_arl0_two_sided(drift: f64, threshold: f64) -> f64 {
    siegmund_arl(drift, threshold, 0.0) / 2.0
}

/// Threshold h giving a two-sided ARL0 of `arl0_samples` for drift ν (bisection on
/// [`cusum_arl0_two_sided`], which increases with h).
pub fn cusum_threshold_for_arl0(drift: f64, arl0_samples: f64) -> Result<f64, DetectError> {
    if !(drift.is_finite() && drift > 0.0) {
        return Err(DetectError::InvalidParameter {
            field: "drift",
            value: drift,
            reason: "must be finite and > 0",
        });
    }
    let at_zero = cusum_arl0_two_sided(drift, 0.0);
    if !(arl0_samples.is_finite() && arl0_samples > at_zero) {
        return Err(DetectError::InvalidParameter {
            field: "arl0_samples",
            value: arl0_samples,
            reason: "must be finite and above the ARL0 of h = 0",
        });
    }
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    while cusum_arl0_two_sided(drift, hi) < arl0_samples {
        hi *= 2.0;
        if hi > 1e6 {
            return Err(DetectError::InvalidParameter {
                field: "arl0_samples",
                value: arl0_samples,
                reason: "needs an unreasonably large threshold",
            });
        }
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if cusum_arl0_two_sided(drift, mid) < arl0_samples {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-12 * hi {
            break;
        }
    }
    Ok(0.5 * (lo + hi))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn inverse_normal_cdf_matches_reference_quantiles_to_1e_12() {
        let refs = [
            (0.5, 0.0),
            (0.975, 1.959_963_984_540_054),
            (0.999, 3.090_232_306_167_813_5),
            (0.841_344_746_068_542_9, 1.0),
            (1e-6, -4.753_424_308_822_899),
            (1e-12, -7.034_483_825_301_131),
            (0.01, -2.326_347_874_040_841),
        ];
        for (p, x) in refs {
            let got = inverse_normal_cdf(p);
            assert!(
                (got - x).abs() < 1e-12 * x.abs().max(1.0),
                "p {p}: {got} vs {x}"
            );
        }
        assert!(inverse_normal_cdf(1.5).is_nan());
        assert_eq!(inverse_normal_cdf(0.0), f64::NEG_INFINITY);
    }

    #[test]
    fn paper_one_sigma_rule_false_alarm_rate_is_32_percent() {
        let p = 2.0 * (1.0 - normal_cdf(1.0));
        assert!((p - 0.3173).abs() < 1e-4, "{p}");
    }

    proptest! {
        // Upper range limited to 3: beyond it 1 - p has too few significant bits in f64.
        #[test]
        fn inverse_normal_cdf_inverts_normal_cdf(x in -8.0f64..3.0) {
            let p = normal_cdf(x);
            prop_assert!((inverse_normal_cdf(p) - x).abs() < 1e-9);
        }
    }

    fn noise(seed: u64, n: usize) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
    }

    #[test]
    fn lrt_false_alarm_fraction_matches_design_probability() {
        // Window 50, p_fa 1e-2, persistence 1: per-decision exceedance ~1 %.
        let mut lrt = LrtDetector::new(50, 0.01, 1).unwrap();
        assert!((lrt.threshold() - 2.575_829_303_548_9).abs() < 1e-9);
        let z = noise(1, 400_000);
        let alarms = z.iter().filter(|&&v| lrt.update(v).alarm).count();
        let frac = alarms as f64 / z.len() as f64;
        assert!(
            (0.007..0.013).contains(&frac),
            "false alarm fraction {frac}"
        );
    }

    #[test]
    fn lrt_detects_half_sigma_shift_with_sign_and_not_before() {
        let mut lrt = LrtDetector::new(100, 1e-4, 5).unwrap();
        let z = noise(2, 3000);
        let mut first = None;
        for (k, v) in z.iter().enumerate() {
            let shifted = if k >= 2000 { v - 0.5 } else { *v };
            let d = lrt.update(shifted);
            if d.alarm && first.is_none() {
                first = Some((k, d.direction));
            }
        }
        let (k, dir) = first.expect("no alarm");
        assert!((2000..2100).contains(&k), "alarm at {k}");
        assert_eq!(dir, -1);
        lrt.reset();
        assert_eq!(lrt.mean(), 0.0);
    }

    #[test]
    fn lrt_persistence_delays_alarm_by_count() {
        let mut a = LrtDetector::with_threshold(1, 3.0, 1).unwrap();
        let mut b = LrtDetector::with_threshold(1, 3.0, 4).unwrap();
        let seq = [0.0, 5.0, 5.0, 5.0, 5.0, 0.0];
        let ra: Vec<bool> = seq.iter().map(|&z| a.update(z).alarm).collect();
        let rb: Vec<bool> = seq.iter().map(|&z| b.update(z).alarm).collect();
        assert_eq!(ra, [false, true, true, true, true, false]);
        assert_eq!(rb, [false, false, false, false, true, false]);
    }

    #[test]
    fn detectors_reject_bad_parameters_with_field_names() {
        let e = LrtDetector::new(0, 0.01, 1).unwrap_err();
        assert!(e.to_string().contains("window_n"));
        assert!(LrtDetector::new(10, 1.5, 1).is_err());
        assert!(LrtDetector::new(10, 0.01, 0).is_err());
        let e = Cusum::new(-1.0, 5.0).unwrap_err();
        assert!(e.to_string().contains("drift"));
        assert!(Cusum::new(0.5, 0.0).is_err());
        assert!(cusum_threshold_for_arl0(0.5, 1.0).is_err());
    }

    #[test]
    fn cusum_estimates_change_time_and_direction() {
        let mut c = Cusum::new(0.5, 8.0).unwrap();
        let z = noise(3, 3000);
        for (k, v) in z.iter().enumerate() {
            let shifted = if k >= 1500 { v + 1.0 } else { *v };
            c.update(shifted);
        }
        let a = c.alarm().expect("no alarm");
        assert_eq!(a.direction, 1);
        assert!((1500..1560).contains(&a.alarm_sample), "{a:?}");
        assert!(a.change_sample.abs_diff(1500) <= 15, "{a:?}");
        assert!(c.update(0.0).alarm, "alarm latches");
        c.reset();
        assert!(c.alarm().is_none() && !c.update(0.0).alarm);
    }

    #[test]
    fn cusum_ignores_non_finite_input() {
        let mut c = Cusum::new(0.5, 4.0).unwrap();
        c.update(2.0);
        let before = c.sums();
        let d = c.update(f64::NAN);
        assert_eq!(before, c.sums());
        assert!(!d.alarm);
    }

    #[test]
    fn siegmund_arl0_matches_monte_carlo_within_10_percent() {
        let (nu, h) = (0.5, 4.0);
        let predicted = cusum_arl0_two_sided(nu, h);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let runs = 3000;
        let mut total = 0u64;
        let mut c = Cusum::new(nu, h).unwrap();
        for _ in 0..runs {
            c.reset();
            loop {
                let z: f64 = StandardNormal.sample(&mut rng);
                if c.update(z).alarm {
                    total += c.alarm().unwrap().alarm_sample + 1;
                    break;
                }
            }
        }
        let mc = total as f64 / runs as f64;
        assert!(
            (mc / predicted - 1.0).abs() < 0.10,
            "MC {mc} vs Siegmund {predicted}"
        );
        let h_back = cusum_threshold_for_arl0(nu, predicted).unwrap();
        assert!((h_back - h).abs() < 1e-9);
    }
}
