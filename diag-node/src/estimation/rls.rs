//! Recursive least squares with exponential forgetting, paper eqs. (22)-(25), in Bierman's UD
//! factorised form.
//!
//! Model (eq. 22): `y(k) = φ^T(k) θ + v(k)`. Update (eq. 23):
//! `θ̂(k+1) = θ̂(k) + K(k+1) [y(k+1) - φ^T θ̂(k)]`, with the forgetting factor λ generalising
//! eqs. (24)-(25): `K = P φ / (λ + φ^T P φ)`, `P = (P - K φ^T P) / λ` (λ = 1 gives the
//! paper's equations exactly).
//!
//! Two facts measured on this very model shaped the implementation:
//! 1. the textbook P update loses symmetry through rounding and, with λ = 0.999, diverged
//!    within an hour of samples at a steady setpoint;
//! 2. at a steady setpoint the regressors barely move, so forgetting inflates P without limit
//!    in the unexcited directions (estimator wind-up), and a and b drift along a line while
//!    their combination stays pinned.
//!
//! Hence:
//! - **Bierman UD update**: `P = U D U^T` with U unit upper triangular and D diagonal; the
//!   update acts on U and D only, so P is symmetric positive semi-definite by construction
//!   (D >= 0 always), whatever the rounding.
//! - **Covariance bound** (always on): if `trace(P) > p_max` after an update, D is scaled by
//!   `p_max / trace(P)` (P keeps its shape, loses magnitude).
//! - **Information-dependent forgetting** ("directional forgetting lite", opt-in through
//!   [`Rls::with_information_threshold`]): forgetting (λ < 1) is applied only when the sample
//!   carries information, `φ^T P φ > ε`; otherwise the update uses λ = 1 and P does not grow.
//!   With a constant regressor and forgetting always on, `φ^T P φ` settles at `(1 - λ) / λ`
//!   (information along φ is `λ |φ|² / (1 - λ)`), so `ε` a little above `(1 - λ) / λ` (e.g.
//!   1.5×) stops the forgetting once the data stop moving. But with excitation `φ^T P φ`
//!   averages only about `p (1 - λ)` for p parameters, and for small p such an ε switches
//!   forgetting off for many samples, which lowers `φ^T P φ` further and ends forgetting
//!   altogether (tracking is lost). So the default is ε = 0 (always forget) and the trace bound
//!   alone bounds P; the threshold suits long regressors or known poor excitation.

use nalgebra::{SMatrix, SVector};
use thiserror::Error;

/// Errors in the RLS design.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum RlsError {
    /// The forgetting factor is outside (0, 1].
    #[error("rls: forgetting factor lambda = {0} must be in (0, 1]")]
    InvalidLambda(f64),
    /// The trace bound is not positive, or below trace(P0).
    #[error("rls: trace bound p_max = {p_max} must be finite, > 0 and >= trace(p0) = {trace_p0}")]
    InvalidTraceBound {
        /// The bound given.
        p_max: f64,
        /// trace of the initial covariance.
        trace_p0: f64,
    },
    /// The initial covariance is not symmetric positive definite (entry index in the message).
    #[error("rls: initial covariance p0 is not symmetric positive definite ({0})")]
    InvalidCovariance(String),
    /// theta0 holds a non-finite value.
    #[error("rls: theta0[{index}] = {value} is not finite")]
    NonFiniteTheta {
        /// Index in theta0.
        index: usize,
        /// The value.
        value: f64,
    },
    /// The information threshold is negative or not finite.
    #[error("rls: information threshold {0} must be finite and >= 0")]
    InvalidThreshold(f64),
}

/// RLS estimator of `P` parameters with forgetting, UD factorised.
#[derive(Debug, Clone)]
pub struct Rls<const P: usize> {
    theta: SVector<f64, P>,
    /// Unit upper triangular factor (only the strict upper part is used).
    u: [[f64; P]; P],
    d: [f64; P],
    lambda: f64,
    p_max: f64,
    info_threshold: f64,
    forgot_last: bool,
}

impl<const P: usize> Rls<P> {
    /// Estimator with initial estimate `theta0`, diagonal initial covariance `p0_diag`,
    /// forgetting factor `lambda` in (0, 1] and trace bound `p_max >= trace(P0)`.
    pub fn new(
        theta0: impl Into<SVector<f64, P>>,
        p0_diag: impl Into<SVector<f64, P>>,
        lambda: f64,
        p_max: f64,
    ) -> Result<Self, RlsError> {
        let p0 = SMatrix::<f64, P, P>::from_diagonal(&p0_diag.into());
        Self::with_covariance(theta0, p0, lambda, p_max)
    }

    /// Same with a full symmetric positive definite initial covariance.
    pub fn with_covariance(
        theta0: impl Into<SVector<f64, P>>,
        p0: SMatrix<f64, P, P>,
        lambda: f64,
        p_max: f64,
    ) -> Result<Self, RlsError> {
        let theta: SVector<f64, P> = theta0.into();
        if let Some((index, &value)) = theta.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(RlsError::NonFiniteTheta { index, value });
        }
        if !(lambda > 0.0 && lambda <= 1.0) {
            return Err(RlsError::InvalidLambda(lambda));
        }
        let (u, d) = ud_decompose(&p0)?;
        let trace_p0 = p0.trace();
        if !(p_max.is_finite() && p_max > 0.0 && p_max >= trace_p0 * (1.0 - 1e-12)) {
            return Err(RlsError::InvalidTraceBound { p_max, trace_p0 });
        }
        Ok(Self {
            theta,
            u,
            d,
            lambda,
            p_max,
            info_threshold: 0.0,
            forgot_last: false,
        })
    }

    /// Sets the information threshold ε of the forgetting (forget only if `φ^T P φ > ε`);
    /// 0 (the default) means always forget. See the module docs for choosing ε.
    pub fn with_information_threshold(mut self, epsilon: f64) -> Result<Self, RlsError> {
        if !(epsilon.is_finite() && epsilon >= 0.0) {
            return Err(RlsError::InvalidThreshold(epsilon));
        }
        self.info_threshold = epsilon;
        Ok(self)
    }

    /// One sample `(φ(k), y(k))`: returns the a-priori prediction error `y - φ^T θ̂` (eq. 23's
    /// bracket) and updates θ̂, U, D. Non-finite inputs leave the estimator unchanged and
    /// return NaN.
    #[inline]
    #[allow(clippy::needless_range_loop)] // index form mirrors Bierman's algorithm
    pub fn update(&mut self, phi: &[f64; P], y: f64) -> f64 {
        if !y.is_finite() || phi.iter().any(|v| !v.is_finite()) {
            return f64::NAN;
        }
        let mut pred = 0.0;
        for j in 0..P {
            pred += phi[j] * self.theta[j];
        }
        let err = y - pred;
        // f = U^T φ, g = D f; φ^T P φ = Σ f_j g_j.
        let mut f = [0.0; P];
        let mut g = [0.0; P];
        let mut info = 0.0;
        for j in 0..P {
            let mut fj = phi[j];
            for i in 0..j {
                fj += self.u[i][j] * phi[i];
            }
            f[j] = fj;
            g[j] = self.d[j] * fj;
            info += fj * g[j];
        }
        let lam = if info > self.info_threshold {
            self.lambda
        } else {
            1.0
        };
        self.forgot_last = lam < 1.0;
        // Bierman's UD measurement update with forgetting (unit noise weight, eqs. 24-25).
        let mut k = [0.0; P];
        let mut beta = lam;
        for j in 0..P {
            let beta_prev = beta;
            beta += f[j] * g[j];
            self.d[j] *= beta_prev / (beta * lam);
            k[j] = g[j];
            let mu = -f[j] / beta_prev;
            for i in 0..j {
                let uij = self.u[i][j];
                self.u[i][j] = uij + k[i] * mu;
                k[i] += uij * g[j];
            }
        }
        // eq. (23): θ̂ += K e, K = k / β (= P φ / (λ + φ^T P φ)).
        let scale = err / beta;
        for j in 0..P {
            self.theta[j] += k[j] * scale;
        }
        // Covariance bound.
        let tr = self.trace();
        if tr > self.p_max {
            let s = self.p_max / tr;
            self.d.iter_mut().for_each(|dj| *dj *= s);
        }
        err
    }

    /// Current estimate θ̂.
    pub fn theta(&self) -> SVector<f64, P> {
        self.theta
    }

    /// Prediction `φ^T θ̂` for a regressor.
    pub fn predict(&self, phi: &[f64; P]) -> f64 {
        (0..P).map(|j| phi[j] * self.theta[j]).sum()
    }

    /// Covariance `P = U D U^T` (symmetric by construction).
    pub fn covariance(&self) -> SMatrix<f64, P, P> {
        let mut p = SMatrix::<f64, P, P>::zeros();
        for r in 0..P {
            for c in r..P {
                // P_rc = Σ_{j >= max(r,c)} U_rj D_j U_cj
                let mut acc = 0.0;
                for j in c..P {
                    let urj = if r == j { 1.0 } else { self.u[r][j] };
                    let ucj = if c == j { 1.0 } else { self.u[c][j] };
                    acc += urj * self.d[j] * ucj;
                }
                p[(r, c)] = acc;
                p[(c, r)] = acc;
            }
        }
        p
    }

    /// `trace(P) = Σ_j D_j (1 + Σ_{i<j} U_ij²)`.
    pub fn trace(&self) -> f64 {
        let mut tr = 0.0;
        for j in 0..P {
            let mut s = 1.0;
            for i in 0..j {
                s += self.u[i][j] * self.u[i][j];
            }
            tr += self.d[j] * s;
        }
        tr
    }

    /// The diagonal factor D (all >= 0).
    pub fn d_factor(&self) -> [f64; P] {
        self.d
    }

    /// Whether the last update applied forgetting (φ^T P φ above the threshold).
    pub fn forgot_last(&self) -> bool {
        self.forgot_last
    }

    /// Forgetting factor λ.
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// Restarts from `theta0` and the diagonal covariance `p0_diag` (design parameters kept).
    pub fn reset(
        &mut self,
        theta0: impl Into<SVector<f64, P>>,
        p0_diag: impl Into<SVector<f64, P>>,
    ) -> Result<(), RlsError> {
        let fresh = Self::new(theta0, p0_diag, self.lambda, self.p_max)?
            .with_information_threshold(self.info_threshold)?;
        *self = fresh;
        Ok(())
    }
}

/// `P = U D U^T` for a symmetric positive definite P (backward recursion over the columns).
fn ud_decompose<const P: usize>(
    p: &SMatrix<f64, P, P>,
) -> Result<([[f64; P]; P], [f64; P]), RlsError> {
    if let Some((i, v)) = p.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(RlsError::InvalidCovariance(format!(
            "entry {i} = {v} is not finite"
        )));
    }
    for r in 0..P {
        for c in 0..r {
            let (a, b) = (p[(r, c)], p[(c, r)]);
            if (a - b).abs() > 1e-12 * a.abs().max(b.abs()).max(1e-300) {
                return Err(RlsError::InvalidCovariance(format!(
                    "p0[({r},{c})] = {a} differs from p0[({c},{r})] = {b}"
                )));
            }
        }
    }
    let mut u = [[0.0; P]; P];
    let mut d = [0.0; P];
    for j in (0..P).rev() {
        let mut dj = p[(j, j)];
        for k in j + 1..P {
            dj -= d[k] * u[j][k] * u[j][k];
        }
        if dj.is_nan() || dj <= 0.0 {
            return Err(RlsError::InvalidCovariance(format!(
                "pivot {j} = {dj} is not > 0"
            )));
        }
        d[j] = dj;
        u[j][j] = 1.0;
        for i in 0..j {
            let mut v = p[(i, j)];
            for k in j + 1..P {
                v -= d[k] * u[i][k] * u[j][k];
            }
            u[i][j] = v / dj;
        }
    }
    Ok((u, d))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal, StandardNormal};

    /// Textbook covariance-form RLS with forgetting (reference for a few well-conditioned steps).
    fn textbook_step<const P: usize>(
        theta: &mut SVector<f64, P>,
        p: &mut SMatrix<f64, P, P>,
        phi: &SVector<f64, P>,
        y: f64,
        lambda: f64,
    ) {
        let pphi = *p * phi;
        let denom = lambda + phi.dot(&pphi);
        let k = pphi / denom;
        *theta += k * (y - phi.dot(theta));
        *p = (*p - k * pphi.transpose()) / lambda;
    }

    #[test]
    fn ud_update_matches_textbook_on_well_conditioned_data() {
        let p0 = SMatrix::<f64, 3, 3>::new(2.0, 0.3, 0.1, 0.3, 1.0, -0.2, 0.1, -0.2, 0.5);
        let mut rls = Rls::with_covariance([0.1, -0.2, 0.3], p0, 0.98, 1e9)
            .unwrap()
            .with_information_threshold(0.0)
            .unwrap();
        let mut theta = SVector::<f64, 3>::new(0.1, -0.2, 0.3);
        let mut p = p0;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..200 {
            let phi: [f64; 3] = std::array::from_fn(|_| StandardNormal.sample(&mut rng));
            let y = 0.5 * phi[0] - phi[1] + 2.0 * phi[2] + 0.1 * rng_sample(&mut rng);
            rls.update(&phi, y);
            textbook_step(&mut theta, &mut p, &SVector::from(phi), y, 0.98);
        }
        assert!((rls.theta() - theta).amax() < 1e-10);
        assert!((rls.covariance() - p).amax() < 1e-10 * p.amax());
    }

    fn rng_sample(rng: &mut ChaCha8Rng) -> f64 {
        StandardNormal.sample(rng)
    }

    proptest! {
        #[test]
        fn ud_decomposition_recomposes_spd_matrix(a in proptest::array::uniform9(-1.0f64..1.0)) {
            let m = SMatrix::<f64, 3, 3>::from_row_slice(&a);
            let p0 = m * m.transpose() + SMatrix::<f64, 3, 3>::identity() * 0.1;
            let rls = Rls::with_covariance([0.0; 3], p0, 1.0, 1e9).unwrap();
            prop_assert!((rls.covariance() - p0).amax() < 1e-12 * p0.amax().max(1.0));
            prop_assert!((rls.trace() - p0.trace()).abs() < 1e-12 * p0.trace());
        }
    }

    #[test]
    fn converges_to_true_arx_parameters_within_1_percent() {
        // y(k) = 0.95 y(k-1) + 0.2 u(k-1) + 0.5 + v, u a random binary signal.
        let truth = [0.95, 0.2, 0.5];
        let mut rls = Rls::new([0.0, 0.0, 0.0], [100.0, 100.0, 100.0], 1.0, 1e6).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let noise = Normal::new(0.0, 0.05).unwrap();
        let (mut y, mut u) = (0.0, 0.0);
        for k in 0..20_000 {
            let phi = [y, u, 1.0];
            let y_new = truth[0] * y + truth[1] * u + truth[2] + noise.sample(&mut rng);
            rls.update(&phi, y_new);
            y = y_new;
            if k % 20 == 0 {
                u = if rng_sample(&mut rng) > 0.0 {
                    10.0
                } else {
                    -10.0
                };
            }
        }
        for (got, want) in rls.theta().iter().zip(truth) {
            assert!((got / want - 1.0).abs() < 0.01, "{got} vs {want}");
        }
    }

    #[test]
    fn tracks_parameter_jump_with_forgetting() {
        // Gain b jumps from 0.2 to 0.1 at k = 10,000 (e.g. a degraded pump); λ = 0.995.
        let mut rls = Rls::new([0.9, 0.2], [1.0, 1.0], 0.995, 100.0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let noise = Normal::new(0.0, 0.02).unwrap();
        let (mut y, mut u) = (0.0, 1.0);
        for k in 0..12_000 {
            let b = if k < 10_000 { 0.2 } else { 0.1 };
            let phi = [y, u];
            let y_new = 0.9 * y + b * u + noise.sample(&mut rng);
            rls.update(&phi, y_new);
            y = y_new;
            if k % 25 == 0 {
                u = if rng_sample(&mut rng) > 0.0 {
                    1.0
                } else {
                    -1.0
                };
            }
            if k == 9_999 {
                assert!((rls.theta()[1] - 0.2).abs() < 0.01);
            }
        }
        let th = rls.theta();
        assert!((th[1] - 0.1).abs() < 0.005, "b after jump {}", th[1]);
        assert!((th[0] - 0.9).abs() < 0.005, "a after jump {}", th[0]);
    }

    fn assert_symmetric_psd<const P: usize>(p: &SMatrix<f64, P, P>) {
        assert!(p.iter().all(|v| v.is_finite()));
        assert!((p - p.transpose()).amax() <= 1e-12 * p.amax());
        let ev = nalgebra::DMatrix::from_fn(P, P, |i, j| p[(i, j)]).symmetric_eigenvalues();
        assert!(ev.iter().all(|&l| l >= -1e-12 * p.amax()), "{ev:?}");
    }

    #[test]
    fn hour_at_steady_input_with_lambda_0_999_stays_bounded_symmetric_psd() {
        // Closed loop at a steady setpoint: h ~ 30 cm, u ~ 45 %, tiny noise on both; 36,000
        // samples (one hour at 100 ms) with λ = 0.999, regressor [h(k-1), u(k-d), 1].
        let p_max = 10.0;
        for epsilon in [None, Some(1.5 * 0.001 / 0.999)] {
            let mut rls = Rls::new([0.998, 0.0068, 0.0], [1e-6, 1e-8, 1e-2], 0.999, p_max).unwrap();
            if let Some(e) = epsilon {
                rls = rls.with_information_threshold(e).unwrap();
            }
            let mut rng = ChaCha8Rng::seed_from_u64(10);
            let hn = Normal::new(0.0, 0.05).unwrap();
            let un = Normal::new(0.0, 0.01).unwrap();
            let mut h_prev: f64 = 30.0;
            let mut max_trace: f64 = 0.0;
            for k in 0..36_000 {
                let u = 45.0 + un.sample(&mut rng);
                let h = 30.0 + hn.sample(&mut rng);
                let e = rls.update(&[h_prev, u, 1.0], h);
                assert!(e.is_finite(), "prediction error at {k}");
                h_prev = h;
                max_trace = max_trace.max(rls.trace());
                if k % 6000 == 0 {
                    assert_symmetric_psd(&rls.covariance());
                }
            }
            assert!(max_trace <= p_max * (1.0 + 1e-9), "trace {max_trace}");
            assert_symmetric_psd(&rls.covariance());
            assert!(rls.theta().iter().all(|v| v.is_finite()));
            assert!(rls.d_factor().iter().all(|&d| d >= 0.0));
            // The combination the data pins down: the one-step prediction at the operating point.
            let pred = rls.predict(&[30.0, 45.0, 1.0]);
            assert!((pred - 30.0).abs() < 0.05, "prediction {pred}");
        }
    }

    #[test]
    fn information_threshold_stops_forgetting_without_excitation() {
        let lambda: f64 = 0.99;
        let eps = 1.5 * (1.0 - lambda) / lambda;
        let mut always = Rls::new([0.0, 0.0], [1.0, 1.0], lambda, 1e12).unwrap();
        let mut lite = always.clone().with_information_threshold(eps).unwrap();
        for _ in 0..5000 {
            always.update(&[1.0, 1.0], 2.0);
            lite.update(&[1.0, 1.0], 2.0);
        }
        // Constant regressor: with ε above (1 - λ)/λ forgetting stops after a few dozen samples
        // and P stays O(trace P0); always forgetting winds up to the trace bound.
        assert!(!lite.forgot_last());
        assert!(lite.trace() < 5.0, "{}", lite.trace());
        assert!(always.forgot_last());
        assert!(
            (always.trace() / 1e12 - 1.0).abs() < 1e-9,
            "{}",
            always.trace()
        );
        assert!((lite.predict(&[1.0, 1.0]) - 2.0).abs() < 1e-3);
    }

    #[test]
    fn bad_designs_and_samples_are_rejected() {
        assert_eq!(
            Rls::new([0.0], [1.0], 1.5, 10.0).unwrap_err(),
            RlsError::InvalidLambda(1.5)
        );
        assert!(matches!(
            Rls::new([0.0], [-1.0], 0.99, 10.0).unwrap_err(),
            RlsError::InvalidCovariance(_)
        ));
        assert!(matches!(
            Rls::new([0.0, 0.0], [1.0, 1.0], 0.99, 1.0).unwrap_err(),
            RlsError::InvalidTraceBound { .. }
        ));
        assert!(matches!(
            Rls::new([f64::NAN], [1.0], 0.99, 10.0).unwrap_err(),
            RlsError::NonFiniteTheta { index: 0, .. }
        ));
        let mut rls = Rls::new([1.0], [1.0], 0.99, 10.0).unwrap();
        assert!(rls.update(&[f64::NAN], 1.0).is_nan());
        assert!(rls.update(&[1.0], f64::INFINITY).is_nan());
        assert_eq!(rls.theta()[0], 1.0);
        assert_eq!(rls.trace(), 1.0);
    }
}
