//! Steady-state Kalman filter for the leak-free model, paper eqs. (8)-(13) and (18)-(19).
//!
//! Model (eqs. 8-9): `x(k+1) = A0 x(k) + B0 u(k-d) + w(k)`, `y(k) = C0 x(k) + v(k)`, with
//! `Q = E[w w^T]` (eq. 10) and `R = E[v v^T]` (eq. 11). The filter is the predictor form of
//! eq. (12): `x̂(k+1) = A0 x̂(k) + B0 u(k-d) + K0 (y(k) - C0 x̂(k))`, residual
//! `e(k) = y(k) - C0 x̂(k)` (eq. 13).
//!
//! **Delay.** The pure delay `d` is handled with a ring buffer of the last `d + 1` inputs
//! (allocated once at construction), not by augmenting the state: the state dimension and the
//! Riccati problem stay small whatever the delay (the paper's `d = 30`..`50` samples).
//!
//! **Gain.** `K0` is the predictor gain `K0 = A0 P C0^T (C0 P C0^T + R)^-1`, with `P` the
//! stabilising solution of the discrete algebraic Riccati equation
//! `P = A0 P A0^T - A0 P C0^T (C0 P C0^T + R)^-1 C0 P A0^T + Q`, computed by the
//! structure-preserving doubling algorithm (quadratic convergence, checked), then verified by
//! its residual. The error loop `A0 - K0 C0` must then have spectral radius < 1, otherwise
//! [`KalmanError::UnstableErrorLoop`].
//!
//! **About the paper's gain.** Section VII reports `A0 = 1, B0 = 0.0033, K0 = 25` (and
//! `C0 = 1`). In the predictor form (12) that gives the error loop `A0 - K0 C0 = 1 - 25 = -24`,
//! which is unstable: the estimate would diverge. We take the paper's structure, not that gain;
//! [`KalmanFilter::with_gain`] rejects it (see the unit test).
//!
//! **Normalisation.** The innovation covariance is `S = C0 P C0^T + R` (constant in steady
//! state); each step reports `e`, `e_i / sqrt(S_ii)` and `e^T S^-1 e`.

use nalgebra::{SMatrix, SVector};
use thiserror::Error;

use super::linalg::{is_spd, is_spsd, spectral_radius};

/// Largest input delay accepted (samples); bounds the ring buffer allocated at construction.
pub const MAX_DELAY_SAMPLES: usize = 1_000_000;

/// Errors of the Kalman filter design and of the noise covariance estimation.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum KalmanError {
    /// A model or covariance matrix holds NaN or infinity.
    #[error("kalman design: {field} has a non-finite entry")]
    NonFinite {
        /// The offending field (`a0`, `b0`, `c0`, `q`, `r`, `k0`, ...).
        field: &'static str,
    },
    /// A covariance that must be symmetric positive definite is not.
    #[error("kalman design: {field} must be symmetric positive definite")]
    NotPositiveDefinite {
        /// The offending field (`r`, ...).
        field: &'static str,
    },
    /// A covariance that must be symmetric positive semi-definite is not.
    #[error("kalman design: {field} must be symmetric positive semi-definite")]
    NotPositiveSemiDefinite {
        /// The offending field (`q`, ...).
        field: &'static str,
    },
    /// The Riccati doubling iteration did not converge.
    #[error(
        "kalman design: Riccati doubling did not converge in {iterations} iterations \
         (relative change {relative_change:e}, DARE residual {residual:e})"
    )]
    RiccatiNotConverged {
        /// Iterations performed.
        iterations: usize,
        /// Last relative change of the covariance.
        relative_change: f64,
        /// Relative residual of the DARE at the last iterate.
        residual: f64,
    },
    /// A matrix that must be inverted is singular.
    #[error("kalman design: singular matrix in {context}")]
    Singular {
        /// Where the inversion failed.
        context: &'static str,
    },
    /// The error loop `A0 - K0 C0` is not asymptotically stable.
    #[error(
        "kalman design: error loop A0 - K0 C0 is unstable (spectral radius {spectral_radius} \
         >= 1): the state estimate would diverge"
    )]
    UnstableErrorLoop {
        /// Spectral radius of `A0 - K0 C0`.
        spectral_radius: f64,
    },
    /// Eigenvalues could not be computed.
    #[error("kalman design: eigenvalues of {context} could not be computed")]
    EigenFailure {
        /// The matrix concerned.
        context: &'static str,
    },
    /// A per-sample input or measurement is NaN or infinite (the filter state is unchanged).
    #[error("kalman step: sample {field} is not finite ({value})")]
    NonFiniteSample {
        /// `u` or `y[i]`.
        field: &'static str,
        /// The value received.
        value: f64,
    },
    /// The input delay exceeds [`MAX_DELAY_SAMPLES`].
    #[error("kalman design: delay {delay} samples exceeds the maximum {max}")]
    DelayTooLong {
        /// Requested delay.
        delay: usize,
        /// [`MAX_DELAY_SAMPLES`].
        max: usize,
    },
    /// The const-generic state dimension does not match the model being built.
    #[error("kalman model: {context}: state dimension N = {n}, needs {needed}")]
    DimensionMismatch {
        /// What was being built.
        context: &'static str,
        /// The const-generic N.
        n: usize,
        /// The dimension required.
        needed: usize,
    },
    /// A transfer-function / ARX description is not usable.
    #[error("kalman model: {0}")]
    InvalidModel(String),
    /// Noise covariance estimation could not run on the data given.
    #[error("noise covariance estimation: {0}")]
    InvalidData(String),
}

/// Discrete LTI model `x(k+1) = a x(k) + b u(k - delay) + offset`, `y(k) = c x(k)`
/// (eqs. 8-9 without the noises; `offset` carries an ARX constant term, zero otherwise).
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpace<const N: usize, const M: usize> {
    /// State matrix A0.
    pub a: SMatrix<f64, N, N>,
    /// Input vector B0 (single input).
    pub b: SVector<f64, N>,
    /// Output matrix C0.
    pub c: SMatrix<f64, M, N>,
    /// Constant term added to the state update (zero unless the model has a constant).
    pub offset: SVector<f64, N>,
    /// Pure input delay d in samples (eq. 8's `u(k-d)`).
    pub delay: usize,
}

impl<const N: usize, const M: usize> StateSpace<N, M> {
    /// Model without constant term.
    pub fn new(
        a: SMatrix<f64, N, N>,
        b: SVector<f64, N>,
        c: SMatrix<f64, M, N>,
        delay: usize,
    ) -> Self {
        Self {
            a,
            b,
            c,
            offset: SVector::zeros(),
            delay,
        }
    }

    /// Steady-state gain from u to y, `C (I - A)^-1 B`, `None` if `A` has an eigenvalue 1
    /// (integrating model).
    pub fn dc_gain(&self) -> Option<SVector<f64, M>> {
        let ia = SMatrix::<f64, N, N>::identity() - self.a;
        ia.try_inverse().map(|inv| self.c * inv * self.b)
    }
}

/// Observable canonical form of the ARX model
/// `y(k) = Σ_{i=1..na} a_i y(k-i) + Σ_{j=1..nb} b_j u(k-d-j+1) + constant`
/// (the convention of [`crate::estimation::arx`], e.g. eq. (20) with `d = 50`, eq. (21) with
/// `d = 1`).
///
/// `A` has `a_i` in its first column and ones on the super-diagonal, `B = [b_1..b_n]^T`,
/// `C = [1 0 .. 0]`, `offset = [constant, 0, ..]`. Because `y(k) = C x(k)` cannot depend on
/// `u(k)`, the ARX delay must be `d >= 1`; the state-space delay is `d - 1`. `N` must be at
/// least `max(na, nb)`; extra states are padded with zero coefficients (poles at the origin).
pub fn ss_from_arx<const N: usize>(
    a: &[f64],
    b: &[f64],
    delay_samples: usize,
    constant: f64,
) -> Result<StateSpace<N, 1>, KalmanError> {
    if b.is_empty() {
        return Err(KalmanError::InvalidModel(
            "ARX model needs at least one input coefficient b_1".into(),
        ));
    }
    if delay_samples == 0 {
        return Err(KalmanError::InvalidModel(
            "ARX delay d = 0 (direct feedthrough) cannot be put in the form y = C x; need d >= 1"
                .into(),
        ));
    }
    if a.iter().chain(b).any(|v| !v.is_finite()) || !constant.is_finite() {
        return Err(KalmanError::NonFinite {
            field: "ARX coefficients",
        });
    }
    let needed = a.len().max(b.len());
    if N < needed || N == 0 {
        return Err(KalmanError::DimensionMismatch {
            context: "ss_from_arx",
            n: N,
            needed,
        });
    }
    let mut am = SMatrix::<f64, N, N>::zeros();
    let mut bv = SVector::<f64, N>::zeros();
    for (i, &ai) in a.iter().enumerate() {
        am[(i, 0)] = ai;
    }
    for i in 0..N.saturating_sub(1) {
        am[(i, i + 1)] = 1.0;
    }
    for (j, &bj) in b.iter().enumerate() {
        bv[j] = bj;
    }
    let mut c = SMatrix::<f64, 1, N>::zeros();
    c[(0, 0)] = 1.0;
    let mut offset = SVector::<f64, N>::zeros();
    offset[0] = constant;
    Ok(StateSpace {
        a: am,
        b: bv,
        c,
        offset,
        delay: delay_samples - 1,
    })
}

/// Two SISO models in series: `flow` (u -> qi) feeding `tank` (qi -> h1), as one model with
/// outputs `y = [qi, h1]` and the input delay of `flow`.
///
/// The tank's own input delay `d2` is realised by a delay line of `d2` states holding
/// `qi(k-1) .. qi(k-d2)`. State order: `[x_flow (N1), delay line (d2), x_tank (N2)]`, so `N`
/// must equal `N1 + d2 + N2` (checked: [`KalmanError::DimensionMismatch`]).
pub fn series<const N1: usize, const N2: usize, const N: usize>(
    flow: &StateSpace<N1, 1>,
    tank: &StateSpace<N2, 1>,
) -> Result<StateSpace<N, 2>, KalmanError> {
    let d2 = tank.delay;
    let needed = N1 + d2 + N2;
    if N != needed {
        return Err(KalmanError::DimensionMismatch {
            context: "series(flow, tank): N1 + tank delay + N2",
            n: N,
            needed,
        });
    }
    let mut a = SMatrix::<f64, N, N>::zeros();
    let mut b = SVector::<f64, N>::zeros();
    let mut c = SMatrix::<f64, 2, N>::zeros();
    let mut offset = SVector::<f64, N>::zeros();
    // Flow block.
    for i in 0..N1 {
        for j in 0..N1 {
            a[(i, j)] = flow.a[(i, j)];
        }
        b[i] = flow.b[i];
        offset[i] = flow.offset[i];
        c[(0, i)] = flow.c[(0, i)];
    }
    let t0 = N1 + d2; // first tank state
    if d2 > 0 {
        // z_1(k+1) = qi(k) = C1 x_flow(k); z_i(k+1) = z_{i-1}(k).
        for j in 0..N1 {
            a[(N1, j)] = flow.c[(0, j)];
        }
        for i in 1..d2 {
            a[(N1 + i, N1 + i - 1)] = 1.0;
        }
    }
    for i in 0..N2 {
        for j in 0..N2 {
            a[(t0 + i, t0 + j)] = tank.a[(i, j)];
        }
        offset[t0 + i] = tank.offset[i];
        c[(1, t0 + i)] = tank.c[(0, i)];
        // Tank input qi(k - d2): the last delay-line state, or C1 x_flow(k) when d2 = 0.
        if d2 > 0 {
            a[(t0 + i, N1 + d2 - 1)] += tank.b[i];
        } else {
            for j in 0..N1 {
                a[(t0 + i, j)] += tank.b[i] * flow.c[(0, j)];
            }
        }
    }
    Ok(StateSpace {
        a,
        b,
        c,
        offset,
        delay: flow.delay,
    })
}

/// Validated Kalman filter design problem: model (eqs. 8-9) plus `Q` (eq. 10) and `R` (eq. 11).
#[derive(Debug, Clone, PartialEq)]
pub struct KalmanDesign<const N: usize, const M: usize> {
    ss: StateSpace<N, M>,
    q: SMatrix<f64, N, N>,
    r: SMatrix<f64, M, M>,
}

/// Stabilising solution of the filter Riccati equation.
#[derive(Debug, Clone, PartialEq)]
pub struct RiccatiSolution<const N: usize, const M: usize> {
    /// Steady-state prior (one-step prediction) error covariance P.
    pub p: SMatrix<f64, N, N>,
    /// Predictor gain K0 = A0 P C0^T (C0 P C0^T + R)^-1.
    pub k0: SMatrix<f64, N, M>,
    /// Doubling iterations used.
    pub iterations: usize,
    /// Relative DARE residual `|P - Ric(P)|_F / |P|_F` of the returned P.
    pub residual: f64,
}

fn check_finite<const R: usize, const C: usize>(
    m: &SMatrix<f64, R, C>,
    field: &'static str,
) -> Result<(), KalmanError> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(KalmanError::NonFinite { field })
    }
}

impl<const N: usize, const M: usize> KalmanDesign<N, M> {
    /// Checks the model and covariances: all finite, `q` symmetric PSD, `r` symmetric PD,
    /// `delay <= MAX_DELAY_SAMPLES`.
    pub fn new(
        a0: SMatrix<f64, N, N>,
        b0: SVector<f64, N>,
        c0: SMatrix<f64, M, N>,
        q: SMatrix<f64, N, N>,
        r: SMatrix<f64, M, M>,
        delay: usize,
    ) -> Result<Self, KalmanError> {
        Self::from_state_space(StateSpace::new(a0, b0, c0, delay), q, r)
    }

    /// Same as [`KalmanDesign::new`] from a [`StateSpace`] (keeps its `offset`).
    pub fn from_state_space(
        ss: StateSpace<N, M>,
        q: SMatrix<f64, N, N>,
        r: SMatrix<f64, M, M>,
    ) -> Result<Self, KalmanError> {
        check_finite(&ss.a, "a0")?;
        check_finite(&ss.b, "b0")?;
        check_finite(&ss.c, "c0")?;
        check_finite(&ss.offset, "offset")?;
        check_finite(&q, "q")?;
        check_finite(&r, "r")?;
        if ss.delay > MAX_DELAY_SAMPLES {
            return Err(KalmanError::DelayTooLong {
                delay: ss.delay,
                max: MAX_DELAY_SAMPLES,
            });
        }
        if !is_spsd(&q) {
            return Err(KalmanError::NotPositiveSemiDefinite { field: "q" });
        }
        if !is_spd(&r) {
            return Err(KalmanError::NotPositiveDefinite { field: "r" });
        }
        Ok(Self { ss, q, r })
    }

    /// The model.
    pub fn model(&self) -> &StateSpace<N, M> {
        &self.ss
    }

    /// Process noise covariance Q (eq. 10).
    pub fn q(&self) -> &SMatrix<f64, N, N> {
        &self.q
    }

    /// Measurement noise covariance R (eq. 11).
    pub fn r(&self) -> &SMatrix<f64, M, M> {
        &self.r
    }

    /// Riccati map `Ric(P) = A P A^T - A P C^T (C P C^T + R)^-1 C P A^T + Q`.
    fn riccati_map(&self, p: &SMatrix<f64, N, N>) -> Option<SMatrix<f64, N, N>> {
        let (a, c) = (&self.ss.a, &self.ss.c);
        let s = c * p * c.transpose() + self.r;
        let s_inv = s.try_inverse()?;
        let apc = a * p * c.transpose();
        Some(a * p * a.transpose() - apc * s_inv * apc.transpose() + self.q)
    }

    /// Solves the filter DARE by structure-preserving doubling:
    /// `A_{k+1} = A_k W^-1 A_k`, `G_{k+1} = G_k + A_k W^-1 G_k A_k^T`,
    /// `H_{k+1} = H_k + A_k^T H_k W^-1 A_k`, `W = I + G_k H_k`, from `A_0 = A0^T`,
    /// `G_0 = C0^T R^-1 C0`, `H_0 = Q`; `H_k -> P`.
    pub fn solve_riccati(&self) -> Result<RiccatiSolution<N, M>, KalmanError> {
        const MAX_ITER: usize = 200;
        const TOL: f64 = 1e-14;
        let eye = SMatrix::<f64, N, N>::identity();
        let r_inv = self
            .r
            .try_inverse()
            .ok_or(KalmanError::Singular { context: "R^-1" })?;
        let mut ak = self.ss.a.transpose();
        let mut gk = self.ss.c.transpose() * r_inv * self.ss.c;
        let mut hk = self.q;
        let mut rel = f64::INFINITY;
        let mut iterations = 0;
        while iterations < MAX_ITER {
            iterations += 1;
            let w_inv = (eye + gk * hk).try_inverse().ok_or(KalmanError::Singular {
                context: "I + G H in the Riccati doubling",
            })?;
            let a_next = ak * w_inv * ak;
            let g_next = gk + ak * w_inv * gk * ak.transpose();
            let h_next = hk + ak.transpose() * hk * w_inv * ak;
            let h_next = 0.5 * (h_next + h_next.transpose());
            let g_next = 0.5 * (g_next + g_next.transpose());
            if !h_next.iter().all(|v| v.is_finite()) {
                break;
            }
            let diff = (h_next - hk).norm();
            let scale = h_next.norm();
            rel = if scale > 0.0 { diff / scale } else { diff };
            ak = a_next;
            gk = g_next;
            hk = h_next;
            if rel <= TOL || ak.norm() <= TOL {
                break;
            }
        }
        let p = hk;
        let ric = self.riccati_map(&p).ok_or(KalmanError::Singular {
            context: "C P C^T + R",
        })?;
        let residual = (ric - p).norm() / p.norm().max(self.q.norm()).max(1e-300);
        let converged = rel <= 1e-9 && residual <= 1e-8 && p.iter().all(|v| v.is_finite());
        if !converged {
            return Err(KalmanError::RiccatiNotConverged {
                iterations,
                relative_change: rel,
                residual,
            });
        }
        let c = &self.ss.c;
        let s_inv =
            (c * p * c.transpose() + self.r)
                .try_inverse()
                .ok_or(KalmanError::Singular {
                    context: "C P C^T + R",
                })?;
        let k0 = self.ss.a * p * c.transpose() * s_inv;
        Ok(RiccatiSolution {
            p,
            k0,
            iterations,
            residual,
        })
    }

    /// Designs the steady-state filter: Riccati gain, then the error-loop stability check.
    pub fn design(&self) -> Result<KalmanFilter<N, M>, KalmanError> {
        let sol = self.solve_riccati()?;
        KalmanFilter::build(&self.ss, sol.k0, sol.p, &self.r)
    }

    /// Filter with a user-given gain `k0` (e.g. a hand-tuned one as in Section VII). Checks
    /// that `A0 - k0 C0` is stable, then computes the actual prior covariance of that
    /// (sub-optimal) filter from the Lyapunov equation
    /// `P = F P F^T + Q + k0 R k0^T`, `F = A0 - k0 C0` (doubling), for `S = C0 P C0^T + R`.
    pub fn with_gain(&self, k0: SMatrix<f64, N, M>) -> Result<KalmanFilter<N, M>, KalmanError> {
        check_finite(&k0, "k0")?;
        let f = self.ss.a - k0 * self.ss.c;
        let rho = spectral_radius(&f).ok_or(KalmanError::EigenFailure {
            context: "A0 - K0 C0",
        })?;
        if rho >= 1.0 {
            return Err(KalmanError::UnstableErrorLoop {
                spectral_radius: rho,
            });
        }
        let mut p = self.q + k0 * self.r * k0.transpose();
        let mut fk = f;
        for _ in 0..200 {
            let next = p + fk * p * fk.transpose();
            let done = (next - p).norm() <= 1e-15 * next.norm().max(1e-300);
            p = 0.5 * (next + next.transpose());
            fk *= fk;
            if done {
                break;
            }
        }
        KalmanFilter::build(&self.ss, k0, p, &self.r)
    }
}

/// One filter step's residual information.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation<const M: usize> {
    /// Residual `e(k) = y(k) - C0 x̂(k)` (eq. 13 / 19).
    pub residual: SVector<f64, M>,
    /// Per-output normalized residual `e_i / sqrt(S_ii)`, N(0, 1) under H0 (eq. 14).
    pub normalized: SVector<f64, M>,
    /// Innovation covariance `S = C0 P C0^T + R`.
    pub s_cov: SMatrix<f64, M, M>,
    /// Normalized innovation squared `e^T S^-1 e`, chi-square with M d.o.f. under H0.
    pub nis: f64,
}

/// Steady-state Kalman filter in predictor form (eq. 12), with the input delay line.
#[derive(Debug, Clone)]
pub struct KalmanFilter<const N: usize, const M: usize> {
    a0: SMatrix<f64, N, N>,
    b0: SVector<f64, N>,
    c0: SMatrix<f64, M, N>,
    offset: SVector<f64, N>,
    k0: SMatrix<f64, N, M>,
    p: SMatrix<f64, N, N>,
    s_cov: SMatrix<f64, M, M>,
    s_inv: SMatrix<f64, M, M>,
    inv_sqrt_s_diag: SVector<f64, M>,
    spectral_radius: f64,
    x_hat: SVector<f64, N>,
    /// Ring buffer of the last `delay + 1` inputs.
    u_hist: Vec<f64>,
    head: usize,
}

impl KalmanFilter<1, 1> {
    /// Scalar filter with a given gain, no delay, `Q = 0`, `R = 1` (the normalisation then
    /// uses S in units of R). Used to check a published gain such as the paper's
    /// `A0 = 1, B0 = 0.0033, C0 = 1, K0 = 25`, which is rejected: `1 - 25 = -24`.
    pub fn with_gain(a0: f64, b0: f64, c0: f64, k0: f64) -> Result<Self, KalmanError> {
        KalmanDesign::<1, 1>::new(
            SMatrix::<f64, 1, 1>::new(a0),
            SVector::<f64, 1>::new(b0),
            SMatrix::<f64, 1, 1>::new(c0),
            SMatrix::<f64, 1, 1>::zeros(),
            SMatrix::<f64, 1, 1>::identity(),
            0,
        )?
        .with_gain(SMatrix::<f64, 1, 1>::new(k0))
    }
}

impl<const N: usize, const M: usize> KalmanFilter<N, M> {
    fn build(
        ss: &StateSpace<N, M>,
        k0: SMatrix<f64, N, M>,
        p: SMatrix<f64, N, N>,
        r: &SMatrix<f64, M, M>,
    ) -> Result<Self, KalmanError> {
        let f = ss.a - k0 * ss.c;
        let rho = spectral_radius(&f).ok_or(KalmanError::EigenFailure {
            context: "A0 - K0 C0",
        })?;
        if rho >= 1.0 {
            return Err(KalmanError::UnstableErrorLoop {
                spectral_radius: rho,
            });
        }
        let s_cov = ss.c * p * ss.c.transpose() + r;
        let s_cov = 0.5 * (s_cov + s_cov.transpose());
        if !is_spd(&s_cov) {
            return Err(KalmanError::NotPositiveDefinite {
                field: "innovation covariance S",
            });
        }
        let s_inv = s_cov.try_inverse().ok_or(KalmanError::Singular {
            context: "innovation covariance S",
        })?;
        let inv_sqrt_s_diag = SVector::<f64, M>::from_fn(|i, _| 1.0 / s_cov[(i, i)].sqrt());
        Ok(Self {
            a0: ss.a,
            b0: ss.b,
            c0: ss.c,
            offset: ss.offset,
            k0,
            p,
            s_cov,
            s_inv,
            inv_sqrt_s_diag,
            spectral_radius: rho,
            x_hat: SVector::zeros(),
            u_hist: vec![0.0; ss.delay + 1],
            head: 0,
        })
    }

    /// Restarts from state estimate `x0` with the input history filled with `u0` (e.g. the
    /// operating point before the filter starts).
    pub fn reset(&mut self, x0: SVector<f64, N>, u0: f64) {
        self.x_hat = x0;
        self.u_hist.iter_mut().for_each(|v| *v = u0);
        self.head = 0;
    }

    /// One sample: residual against the prediction (eq. 13), then the predictor update
    /// (eq. 12) with the delayed input `u(k-d)`. Non-finite `u` or `y` leave the state
    /// unchanged and return [`KalmanError::NonFiniteSample`].
    #[inline]
    pub fn step(&mut self, u: f64, y: &SVector<f64, M>) -> Result<Innovation<M>, KalmanError> {
        if !u.is_finite() {
            return Err(KalmanError::NonFiniteSample {
                field: "u",
                value: u,
            });
        }
        if let Some(&v) = y.iter().find(|v| !v.is_finite()) {
            return Err(KalmanError::NonFiniteSample {
                field: "y",
                value: v,
            });
        }
        // eq. (13): e(k) = y(k) - C0 x̂(k)
        let residual = y - self.c0 * self.x_hat;
        // Ring buffer: write u(k); the next slot holds u(k-d).
        let len = self.u_hist.len();
        self.u_hist[self.head] = u;
        self.head += 1;
        if self.head == len {
            self.head = 0;
        }
        let u_delayed = self.u_hist[self.head];
        // eq. (12): x̂(k+1) = A0 x̂(k) + B0 u(k-d) + K0 e(k)
        self.x_hat = self.a0 * self.x_hat + self.b0 * u_delayed + self.k0 * residual + self.offset;
        let normalized = residual.component_mul(&self.inv_sqrt_s_diag);
        let nis = residual.dot(&(self.s_inv * residual));
        Ok(Innovation {
            residual,
            normalized,
            s_cov: self.s_cov,
            nis,
        })
    }

    /// Current one-step-ahead state estimate x̂(k|k-1).
    pub fn state(&self) -> &SVector<f64, N> {
        &self.x_hat
    }

    /// Predicted output `C0 x̂(k|k-1)` for the next measurement.
    pub fn predicted_output(&self) -> SVector<f64, M> {
        self.c0 * self.x_hat
    }

    /// Gain K0.
    pub fn gain(&self) -> &SMatrix<f64, N, M> {
        &self.k0
    }

    /// Steady-state prior error covariance P.
    pub fn prior_covariance(&self) -> &SMatrix<f64, N, N> {
        &self.p
    }

    /// Innovation covariance S = C0 P C0^T + R.
    pub fn innovation_covariance(&self) -> &SMatrix<f64, M, M> {
        &self.s_cov
    }

    /// The steady normalised innovation `e_i / sqrt(S_ii)` a constant unmodelled disturbance
    /// `w` (entering the state as `x(k+1) = A0 x + B0 u + w`) leaves once the filter has
    /// settled: the error obeys `e(k+1) = (A0 - K0 C0) e(k) + w`, so `e = (I - A0 + K0 C0)^-1
    /// w` and the innovation is `C0 e`. None if `I - A0 + K0 C0` is singular.
    pub fn steady_normalized_innovation(&self, w: &SVector<f64, N>) -> Option<SVector<f64, M>> {
        let f = SMatrix::<f64, N, N>::identity() - self.a0 + self.k0 * self.c0;
        let e = f.try_inverse()? * w;
        let inn = self.c0 * e;
        Some(inn.component_mul(&self.inv_sqrt_s_diag))
    }

    /// Spectral radius of the error loop A0 - K0 C0 (< 1 by construction).
    pub fn error_loop_spectral_radius(&self) -> f64 {
        self.spectral_radius
    }

    /// Input delay d in samples.
    pub fn delay(&self) -> usize {
        self.u_hist.len() - 1
    }
}

/// Measurement noise variance from a record of one measured signal: the variance of its
/// second difference divided by 6. The second difference is a high-pass filter that removes
/// constants and ramps exactly (the leak-free tank level is a ramp, Fig. 5) and maps white
/// noise of variance σ² to variance 6σ². Slow process variation inflates the figure slightly
/// (a random walk with step variance q adds q/3). Needs at least 4 finite samples.
pub fn measurement_noise_variance(y: &[f64]) -> Result<f64, KalmanError> {
    if y.len() < 4 {
        return Err(KalmanError::InvalidData(format!(
            "measurement_noise_variance needs at least 4 samples, got {}",
            y.len()
        )));
    }
    if let Some(i) = y.iter().position(|v| !v.is_finite()) {
        return Err(KalmanError::InvalidData(format!(
            "measurement_noise_variance: sample {i} is not finite"
        )));
    }
    let n = (y.len() - 2) as f64;
    let (mut sum, mut sum2) = (0.0, 0.0);
    for w in y.windows(3) {
        let d2 = w[2] - 2.0 * w[1] + w[0];
        sum += d2;
        sum2 += d2 * d2;
    }
    let mean = sum / n;
    let var = (sum2 / n - mean * mean).max(0.0);
    Ok(var / 6.0)
}

/// Result of the maximum-likelihood grid search for Q.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcessNoiseEstimate<const N: usize> {
    /// Selected scale per shape (`Q = r_ref Σ scales[i] shapes[i]`).
    pub scales: Vec<f64>,
    /// Selected Q.
    pub q: SMatrix<f64, N, N>,
    /// Negative log-likelihood of the innovations at the selected Q (constant dropped).
    pub neg_log_likelihood: f64,
    /// Every grid point: scales and negative log-likelihood (`inf` when the design failed).
    pub grid: Vec<(Vec<f64>, f64)>,
}

/// Logarithmic grid of `n` values from `lo` to `hi` (both > 0).
pub fn log_grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if n <= 1 {
        return vec![lo];
    }
    let (l0, l1) = (lo.ln(), hi.ln());
    (0..n)
        .map(|i| (l0 + (l1 - l0) * i as f64 / (n - 1) as f64).exp())
        .collect()
}

/// Q by maximising the innovation likelihood on leak-free data over a 1-D or 2-D grid.
///
/// Parametrisation: `Q = r_ref Σ_i s_i shapes[i]` with `r_ref = trace(R) / M` (the grid is
/// scaled from R) and one shape (1-D grid over `scales`) or two shapes (2-D grid, every pair
/// from `scales`). For each grid point the steady-state filter is designed and run over the
/// record from `x0` (input history filled with `u[0]`); the score is the Gaussian negative
/// log-likelihood of the innovations `0.5 Σ_{k >= burn_in} (ln det S + e^T S^-1 e)`.
/// Grid points whose design fails (e.g. unstable error loop) score `inf`.
#[allow(clippy::too_many_arguments)]
pub fn estimate_process_noise<const N: usize, const M: usize>(
    ss: &StateSpace<N, M>,
    r: &SMatrix<f64, M, M>,
    shapes: &[SMatrix<f64, N, N>],
    scales: &[f64],
    u: &[f64],
    y: &[SVector<f64, M>],
    x0: &SVector<f64, N>,
    burn_in: usize,
) -> Result<ProcessNoiseEstimate<N>, KalmanError> {
    if shapes.is_empty() || shapes.len() > 2 {
        return Err(KalmanError::InvalidData(format!(
            "estimate_process_noise takes 1 or 2 Q shapes, got {}",
            shapes.len()
        )));
    }
    if scales.is_empty() || scales.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
        return Err(KalmanError::InvalidData(
            "estimate_process_noise: scales must be non-empty, finite and >= 0".into(),
        ));
    }
    if u.len() != y.len() || u.len() <= burn_in {
        return Err(KalmanError::InvalidData(format!(
            "estimate_process_noise: u ({}) and y ({}) must have equal length > burn_in ({burn_in})",
            u.len(),
            y.len()
        )));
    }
    let r_ref = r.trace() / M as f64;
    let points: Vec<Vec<f64>> = if shapes.len() == 1 {
        scales.iter().map(|&s| vec![s]).collect()
    } else {
        scales
            .iter()
            .flat_map(|&s1| scales.iter().map(move |&s2| vec![s1, s2]))
            .collect()
    };
    let mut best: Option<(usize, f64, SMatrix<f64, N, N>)> = None;
    let mut grid = Vec::with_capacity(points.len());
    for (idx, pt) in points.iter().enumerate() {
        let mut q = SMatrix::<f64, N, N>::zeros();
        for (s, shape) in pt.iter().zip(shapes) {
            q += shape * (s * r_ref);
        }
        let nll = match KalmanDesign::from_state_space(ss.clone(), q, *r).and_then(|d| d.design()) {
            Ok(mut kf) => {
                kf.reset(*x0, u[0]);
                let log_det = match kf.s_cov.cholesky() {
                    Some(ch) => 2.0 * ch.l_dirty().diagonal().iter().map(|v| v.ln()).sum::<f64>(),
                    None => f64::NAN,
                };
                let mut acc = 0.0;
                for (k, (uk, yk)) in u.iter().zip(y).enumerate() {
                    let inn = kf.step(*uk, yk)?;
                    if k >= burn_in {
                        acc += log_det + inn.nis;
                    }
                }
                0.5 * acc
            }
            Err(_) => f64::INFINITY,
        };
        grid.push((pt.clone(), nll));
        if nll.is_finite() && best.as_ref().is_none_or(|b| nll < b.1) {
            best = Some((idx, nll, q));
        }
    }
    let (idx, nll, q) = best.ok_or_else(|| {
        KalmanError::InvalidData(
            "estimate_process_noise: no grid point gave a stable filter".into(),
        )
    })?;
    Ok(ProcessNoiseEstimate {
        scales: points[idx].clone(),
        q,
        neg_log_likelihood: nll,
        grid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    type M1 = SMatrix<f64, 1, 1>;

    fn scalar_design(q: f64, r: f64, delay: usize) -> KalmanDesign<1, 1> {
        KalmanDesign::new(
            M1::new(1.0),
            SVector::<f64, 1>::new(0.0033),
            M1::new(1.0),
            M1::new(q),
            M1::new(r),
            delay,
        )
        .unwrap()
    }

    #[test]
    fn paper_gain_25_is_rejected_as_unstable_error_loop() {
        let err = KalmanFilter::with_gain(1.0, 0.0033, 1.0, 25.0).unwrap_err();
        match err {
            KalmanError::UnstableErrorLoop { spectral_radius } => {
                assert!((spectral_radius - 24.0).abs() < 1e-9, "{spectral_radius}")
            }
            e => panic!("wrong error {e}"),
        }
        // A stable hand gain is accepted.
        let kf = KalmanFilter::with_gain(1.0, 0.0033, 1.0, 0.25).unwrap();
        assert!((kf.error_loop_spectral_radius() - 0.75).abs() < 1e-12);
    }

    #[test]
    fn scalar_integrator_riccati_matches_closed_form() {
        // A = C = 1: P^2 = Q (P + R) -> P = (Q + sqrt(Q^2 + 4 Q R)) / 2, K = P / (P + R).
        for (q, r) in [(1e-6, 0.0025), (1e-3, 1.0), (1.0, 1e-4), (1e-10, 1.0)] {
            let sol = scalar_design(q, r, 0).solve_riccati().unwrap();
            let p = (q + (q * q + 4.0 * q * r).sqrt()) / 2.0;
            let p_got = sol.p[(0, 0)];
            assert!((p_got - p).abs() <= 1e-9 * p, "q {q} r {r}: {p_got} vs {p}");
            let k = p / (p + r);
            assert!((sol.k0[(0, 0)] - k).abs() <= 1e-9 * k);
        }
    }

    #[test]
    fn zero_process_noise_on_integrator_is_rejected() {
        // Q = 0 with an integrator gives K0 = 0 and error loop 1 - 0 = 1: not stable.
        let err = scalar_design(0.0, 1.0, 0).design().unwrap_err();
        assert!(
            matches!(err, KalmanError::UnstableErrorLoop { .. }),
            "{err}"
        );
    }

    #[test]
    fn bad_covariances_are_named_in_errors() {
        let e = KalmanDesign::<1, 1>::new(
            M1::new(1.0),
            SVector::<f64, 1>::new(1.0),
            M1::new(1.0),
            M1::new(1.0),
            M1::new(0.0),
            0,
        )
        .unwrap_err();
        assert_eq!(e, KalmanError::NotPositiveDefinite { field: "r" });
        assert!(e.to_string().contains("r must be"));
        let e = KalmanDesign::<1, 1>::new(
            M1::new(1.0),
            SVector::<f64, 1>::new(1.0),
            M1::new(1.0),
            M1::new(-1.0),
            M1::new(1.0),
            0,
        )
        .unwrap_err();
        assert_eq!(e, KalmanError::NotPositiveSemiDefinite { field: "q" });
        let e = KalmanDesign::<1, 1>::new(
            M1::new(f64::NAN),
            SVector::<f64, 1>::new(1.0),
            M1::new(1.0),
            M1::new(1.0),
            M1::new(1.0),
            0,
        )
        .unwrap_err();
        assert_eq!(e, KalmanError::NonFinite { field: "a0" });
    }

    #[test]
    fn multi_output_riccati_solution_satisfies_dare_and_stable_loop() {
        // Flow (u -> qi) first order, tank integrator (qi -> h1), series, y = [qi, h1].
        let flow = ss_from_arx::<1>(&[0.9], &[0.5], 1, 0.0).unwrap();
        let tank = ss_from_arx::<1>(&[1.0], &[0.01], 3, 0.0).unwrap();
        let ss: StateSpace<4, 2> = series(&flow, &tank).unwrap();
        let q =
            SMatrix::<f64, 4, 4>::from_diagonal(&SVector::<f64, 4>::new(0.01, 1e-9, 1e-9, 1e-6));
        let r = SMatrix::<f64, 2, 2>::from_diagonal(&SVector::<f64, 2>::new(0.09, 0.0025));
        let design = KalmanDesign::from_state_space(ss, q, r).unwrap();
        let sol = design.solve_riccati().unwrap();
        let ric = design.riccati_map(&sol.p).unwrap();
        assert!((ric - sol.p).norm() <= 1e-10 * sol.p.norm());
        let kf = design.design().unwrap();
        assert!(kf.error_loop_spectral_radius() < 1.0);
        assert!(is_spd(kf.innovation_covariance()));
    }

    #[test]
    fn series_model_reproduces_cascade_of_difference_equations() {
        let flow = ss_from_arx::<1>(&[0.8], &[0.4], 2, 0.0).unwrap();
        let tank = ss_from_arx::<2>(&[1.2, -0.3], &[0.05, 0.02], 3, 0.0).unwrap();
        let ss: StateSpace<5, 2> = series(&flow, &tank).unwrap();
        // Direct simulation of the ARX equations.
        let n = 60;
        let u: Vec<f64> = (0..n).map(|k| ((k * 7) % 5) as f64 - 2.0).collect();
        let mut qi = vec![0.0; n];
        let mut h = vec![0.0; n];
        for k in 0..n {
            let at = |v: &Vec<f64>, i: isize| if i >= 0 { v[i as usize] } else { 0.0 };
            let ki = k as isize;
            qi[k] = 0.8 * at(&qi, ki - 1) + 0.4 * at(&u, ki - 2);
            h[k] = 1.2 * at(&h, ki - 1) - 0.3 * at(&h, ki - 2)
                + 0.05 * at(&qi, ki - 3)
                + 0.02 * at(&qi, ki - 4);
        }
        // State-space simulation with the input delay.
        let mut x = SVector::<f64, 5>::zeros();
        for k in 0..n {
            let y = ss.c * x;
            assert!((y[0] - qi[k]).abs() < 1e-12, "qi at {k}");
            assert!((y[1] - h[k]).abs() < 1e-12, "h at {k}");
            let ud = if k >= ss.delay { u[k - ss.delay] } else { 0.0 };
            x = ss.a * x + ss.b * ud + ss.offset;
        }
    }

    #[test]
    fn series_rejects_wrong_state_dimension() {
        let flow = ss_from_arx::<1>(&[0.8], &[0.4], 1, 0.0).unwrap();
        let tank = ss_from_arx::<1>(&[1.0], &[0.05], 3, 0.0).unwrap();
        let e = series::<1, 1, 2>(&flow, &tank).unwrap_err();
        assert!(matches!(
            e,
            KalmanError::DimensionMismatch { needed: 4, .. }
        ));
        assert!(ss_from_arx::<1>(&[0.9], &[1.0], 0, 0.0).is_err());
    }

    #[test]
    fn filter_handles_input_delay_and_tracks_noisy_integrator() {
        // Plant: h(k+1) = h(k) + 0.0033 u(k - 30) + w, y = h + v (eq. 17 discretised).
        let (q, r, d) = (1e-6, 0.0025, 30);
        let mut kf = scalar_design(q, r, d).design().unwrap();
        assert_eq!(kf.delay(), d);
        kf.reset(SVector::<f64, 1>::new(10.0), 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let wn = Normal::new(0.0, q.sqrt()).unwrap();
        let vn = Normal::new(0.0, r.sqrt()).unwrap();
        let mut h = 10.0;
        let mut u_hist = vec![0.0; d + 1];
        let (mut sum, mut sum2, mut count) = (0.0, 0.0, 0.0);
        for k in 0..20_000 {
            let u = if (k / 2000) % 2 == 0 { 60.0 } else { 0.0 };
            let y = h + vn.sample(&mut rng);
            let inn = kf.step(u, &SVector::<f64, 1>::new(y)).unwrap();
            if k > 500 {
                sum += inn.normalized[0];
                sum2 += inn.normalized[0] * inn.normalized[0];
                count += 1.0;
            }
            u_hist.rotate_right(1);
            u_hist[0] = u;
            h += 0.0033 * u_hist[d] + wn.sample(&mut rng);
        }
        let mean = sum / count;
        let var = sum2 / count - mean * mean;
        assert!(mean.abs() < 0.05, "normalized residual mean {mean}");
        assert!(
            (var - 1.0).abs() < 0.05,
            "normalized residual variance {var}"
        );
    }

    #[test]
    fn wrong_delay_shows_up_as_residual_bias() {
        // Same plant, filter without delay: during input changes the residual is biased.
        let mut good = scalar_design(1e-6, 0.0025, 30).design().unwrap();
        let mut bad = scalar_design(1e-6, 0.0025, 0).design().unwrap();
        good.reset(SVector::<f64, 1>::zeros(), 0.0);
        bad.reset(SVector::<f64, 1>::zeros(), 0.0);
        let mut h = 0.0;
        let mut u_hist = [0.0; 31];
        let (mut e_good, mut e_bad) = (0.0f64, 0.0f64);
        for k in 0..400 {
            let u = if k >= 100 { 60.0 } else { 0.0 };
            let y = SVector::<f64, 1>::new(h);
            e_good = e_good.max(good.step(u, &y).unwrap().residual[0].abs());
            e_bad = e_bad.max(bad.step(u, &y).unwrap().residual[0].abs());
            u_hist.rotate_right(1);
            u_hist[0] = u;
            h += 0.0033 * u_hist[30];
        }
        assert!(e_good < 1e-9, "{e_good}");
        assert!(e_bad > 0.1, "{e_bad}");
    }

    #[test]
    fn non_finite_measurement_is_rejected_without_state_change() {
        let mut kf = scalar_design(1e-4, 1.0, 2).design().unwrap();
        kf.reset(SVector::<f64, 1>::new(3.0), 1.0);
        let before = *kf.state();
        assert!(kf.step(1.0, &SVector::<f64, 1>::new(f64::NAN)).is_err());
        assert!(
            kf.step(f64::INFINITY, &SVector::<f64, 1>::new(1.0))
                .is_err()
        );
        assert_eq!(before, *kf.state());
    }

    #[test]
    fn measurement_noise_variance_ignores_ramp() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = Normal::new(0.0, 0.05).unwrap();
        let y: Vec<f64> = (0..50_000)
            .map(|k| 5.0 + 0.002 * k as f64 + n.sample(&mut rng))
            .collect();
        let r = measurement_noise_variance(&y).unwrap();
        assert!((r / 0.0025 - 1.0).abs() < 0.03, "{r}");
        assert!(measurement_noise_variance(&[1.0, 2.0]).is_err());
    }

    #[test]
    fn ml_grid_recovers_process_noise_within_grid_step() {
        let (q_true, r_true): (f64, f64) = (4e-5, 0.0025);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let wn = Normal::new(0.0, q_true.sqrt()).unwrap();
        let vn = Normal::new(0.0, r_true.sqrt()).unwrap();
        let mut h = 20.0;
        let (mut u, mut y) = (Vec::new(), Vec::new());
        for k in 0..20_000 {
            let uk = if (k / 1000) % 2 == 0 { 30.0 } else { -30.0 };
            u.push(uk);
            y.push(SVector::<f64, 1>::new(h + vn.sample(&mut rng)));
            h += 0.0033 * uk + wn.sample(&mut rng);
        }
        let ys: Vec<f64> = y.iter().map(|v| v[0]).collect();
        let r_hat = measurement_noise_variance(&ys).unwrap();
        assert!((r_hat / r_true - 1.0).abs() < 0.05, "{r_hat}");
        let ss = StateSpace::new(
            M1::new(1.0),
            SVector::<f64, 1>::new(0.0033),
            M1::new(1.0),
            0,
        );
        let scales = log_grid(1e-5, 1.0, 26); // 5 points per decade
        let est = estimate_process_noise(
            &ss,
            &M1::new(r_hat),
            &[M1::identity()],
            &scales,
            &u,
            &y,
            &SVector::<f64, 1>::new(20.0),
            200,
        )
        .unwrap();
        let ratio = est.q[(0, 0)] / q_true;
        assert!((0.6..1.7).contains(&ratio), "q ratio {ratio}");
        assert_eq!(est.grid.len(), 26);
    }

    #[test]
    fn ml_2d_grid_recovers_flow_and_level_process_noise() {
        // Flow qi(k+1) = 0.9 qi(k) + 0.5 u(k) + w1, level h(k+1) = h(k) + 0.01 qi(k) + w2.
        let (q1, q2): (f64, f64) = (0.01, 1e-4);
        let r = SMatrix::<f64, 2, 2>::from_diagonal(&SVector::<f64, 2>::new(0.09, 0.0025));
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let w1 = Normal::new(0.0, q1.sqrt()).unwrap();
        let w2 = Normal::new(0.0, q2.sqrt()).unwrap();
        let v1 = Normal::new(0.0, 0.3).unwrap();
        let v2 = Normal::new(0.0, 0.05).unwrap();
        let (mut qi, mut h) = (0.0, 0.0);
        let (mut u, mut y) = (Vec::new(), Vec::new());
        for k in 0..8_000 {
            let uk = if (k / 500) % 2 == 0 { 1.0 } else { -1.0 };
            u.push(uk);
            y.push(SVector::<f64, 2>::new(
                qi + v1.sample(&mut rng),
                h + v2.sample(&mut rng),
            ));
            let qn = 0.9 * qi + 0.5 * uk + w1.sample(&mut rng);
            h += 0.01 * qi + w2.sample(&mut rng);
            qi = qn;
        }
        let flow = ss_from_arx::<1>(&[0.9], &[0.5], 1, 0.0).unwrap();
        let tank = ss_from_arx::<1>(&[1.0], &[0.01], 1, 0.0).unwrap();
        let ss: StateSpace<2, 2> = series(&flow, &tank).unwrap();
        let mut e1 = SMatrix::<f64, 2, 2>::zeros();
        e1[(0, 0)] = 1.0;
        let mut e2 = SMatrix::<f64, 2, 2>::zeros();
        e2[(1, 1)] = 1.0;
        let scales = log_grid(1e-4, 1.0, 9); // 2 points per decade
        let est = estimate_process_noise(
            &ss,
            &r,
            &[e1, e2],
            &scales,
            &u,
            &y,
            &SVector::<f64, 2>::zeros(),
            200,
        )
        .unwrap();
        assert_eq!(est.grid.len(), 81);
        let (g1, g2) = (est.q[(0, 0)] / q1, est.q[(1, 1)] / q2);
        assert!((0.4..2.5).contains(&g1), "q1 ratio {g1}");
        assert!((0.4..2.5).contains(&g2), "q2 ratio {g2}");
    }
}
