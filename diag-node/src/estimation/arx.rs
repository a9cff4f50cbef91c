//! Offline ARX identification and order selection by AIC plus pole locations (Sections V and
//! VII).
//!
//! Model ARX(na, nb, d): `y(k) = Σ_{i=1..na} a_i y(k-i) + Σ_{j=1..nb} b_j u(k-d-j+1) + c + e(k)`
//! (eq. 16 / 22 with `φ(k) = [y(k-1) .. y(k-na), u(k-d) .. u(k-d-nb+1), 1]`), e.g. eq. (20)
//! is ARX(1, 1, 50) and eq. (21) ARX(1, 1, 1). Parameters are ordered `[a_1..a_na, b_1..b_nb,
//! c]` (c only when the constant is fitted).
//!
//! Fitting: batch least squares through the normal equations, columns equilibrated, solved by
//! SVD with a rank check. For a grid of candidates all fits use the same samples
//! `k ∈ [k_start, N)`, `k_start = max(na_max, d_max + nb_max - 1)`, so their criteria compare.
//!
//! Criterion (the variant used): `AIC = N ln(σ²) + 2 p`, with N the number of fitted samples,
//! `σ² = RSS / N` the maximum-likelihood residual variance and p the number of estimated
//! parameters (na + nb, + 1 with the constant).
//!
//! Pole check (Section V: "the pole location can identify the inclusion of noise model
//! artifacts"): poles are the roots of `z^na - a_1 z^(na-1) - ... - a_na` (closed form for
//! na <= 2, companion-matrix eigenvalues above), zeros the roots of
//! `b_1 z^(nb-1) + ... + b_nb`. A candidate is rejected when it has a pole outside the unit
//! circle while the process is known to be stable, a pole near the origin while it has more
//! than one pole, or a pole that (nearly) cancels a zero. The order is then chosen by AIC among
//! the accepted candidates, and the whole table is returned for the calibration file.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::kalman::{KalmanError, StateSpace, ss_from_arx};
use super::linalg::monic_roots;
use nalgebra::{DMatrix, DVector};

/// Errors of the ARX identification.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ArxError {
    /// y and u differ in length.
    #[error("arx: y has {y} samples but u has {u}")]
    LengthMismatch {
        /// Length of y.
        y: usize,
        /// Length of u.
        u: usize,
    },
    /// Not enough samples for the requested orders.
    #[error("arx: ARX({na},{nb},{d}) needs more than {needed} samples, got {got}")]
    TooFewSamples {
        /// na.
        na: usize,
        /// nb.
        nb: usize,
        /// d.
        d: usize,
        /// Samples needed (at least).
        needed: usize,
        /// Samples given.
        got: usize,
    },
    /// A data sample is NaN or infinite.
    #[error("arx: {signal}[{index}] is not finite")]
    NonFinite {
        /// `y` or `u`.
        signal: &'static str,
        /// Sample index.
        index: usize,
    },
    /// The regressors are collinear (e.g. no excitation).
    #[error(
        "arx: ARX({na},{nb},{d}) regressors are collinear (scaled condition number {condition:e}): \
         the data do not excite the model"
    )]
    Singular {
        /// na.
        na: usize,
        /// nb.
        nb: usize,
        /// d.
        d: usize,
        /// Condition number of the scaled normal matrix.
        condition: f64,
    },
    /// nb = 0 or an empty grid.
    #[error("arx: invalid order or grid: {0}")]
    InvalidOrder(String),
}

/// Model orders of an ARX candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArxOrder {
    /// Number of autoregressive coefficients.
    pub na: usize,
    /// Number of input coefficients (>= 1).
    pub nb: usize,
    /// Input delay in samples (0 = direct feedthrough).
    pub d: usize,
}

/// An identified ARX model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArxModel {
    /// Orders.
    pub order: ArxOrder,
    /// a_1..a_na.
    pub a: Vec<f64>,
    /// b_1..b_nb.
    pub b: Vec<f64>,
    /// Constant c, when fitted.
    pub constant: Option<f64>,
    /// ML residual variance RSS / N.
    pub sigma2: f64,
    /// Number of fitted samples N.
    pub n_samples: usize,
    /// Covariance of `[a.., b.., c?]`, row-major p x p (`sigma^2 G^-1`).
    pub covariance: Vec<f64>,
}

impl ArxModel {
    /// Parameters `[a.., b.., c?]`.
    pub fn params(&self) -> Vec<f64> {
        let mut p = self.a.clone();
        p.extend_from_slice(&self.b);
        p.extend(self.constant);
        p
    }

    /// Poles `(re, im)`: roots of `z^na - a_1 z^(na-1) - ... - a_na`.
    pub fn poles(&self) -> Vec<(f64, f64)> {
        let c: Vec<f64> = self.a.iter().map(|v| -v).collect();
        monic_roots(&c).unwrap_or_default()
    }

    /// Zeros `(re, im)`: roots of `b_1 z^(nb-1) + ... + b_nb` (empty if nb = 1 or b_1 = 0).
    pub fn zeros(&self) -> Vec<(f64, f64)> {
        if self.b.len() < 2 || self.b[0] == 0.0 {
            return Vec::new();
        }
        let c: Vec<f64> = self.b[1..].iter().map(|v| v / self.b[0]).collect();
        monic_roots(&c).unwrap_or_default()
    }

    /// Observable canonical state space (see [`ss_from_arx`]); needs d >= 1.
    pub fn to_state_space<const N: usize>(&self) -> Result<StateSpace<N, 1>, KalmanError> {
        ss_from_arx::<N>(&self.a, &self.b, self.order.d, self.constant.unwrap_or(0.0))
    }
}

fn check_data(y: &[f64], u: &[f64]) -> Result<(), ArxError> {
    if y.len() != u.len() {
        return Err(ArxError::LengthMismatch {
            y: y.len(),
            u: u.len(),
        });
    }
    if let Some(index) = y.iter().position(|v| !v.is_finite()) {
        return Err(ArxError::NonFinite { signal: "y", index });
    }
    if let Some(index) = u.iter().position(|v| !v.is_finite()) {
        return Err(ArxError::NonFinite { signal: "u", index });
    }
    Ok(())
}

/// The lagged second moments of (y, u): the sufficient statistics of every ARX candidate with
/// up to `na_max` output lags and input lags `0..=u_lag_max`, accumulated one sample at a time
/// (memory independent of the number of samples, so a calibration over any recording length
/// stays flat). Every candidate is fitted on the same samples: those with a full history.
///
/// Layout of the moment vector `z(k) = [y(k), y(k-1)..y(k-na_max), u(k)..u(k-u_lag_max), 1]`,
/// accumulated as `sum z z^T` on data centred at the first sample (less cancellation in the
/// sums; the fits undo the centring exactly).
#[derive(Clone, Debug)]
pub struct ArxMoments {
    na_max: usize,
    u_lag_max: usize,
    dim: usize,
    y_hist: Vec<f64>,
    u_hist: Vec<f64>,
    filled: usize,
    z: Vec<f64>,
    m: Vec<f64>,
    n: usize,
    origin: Option<(f64, f64)>,
}

impl ArxMoments {
    /// Moments for candidates with `na <= na_max` and `d + nb - 1 <= u_lag_max`.
    pub fn new(na_max: usize, u_lag_max: usize) -> Self {
        let dim = 1 + na_max + u_lag_max + 1 + 1;
        ArxMoments {
            na_max,
            u_lag_max,
            dim,
            y_hist: vec![0.0; na_max + 1],
            u_hist: vec![0.0; u_lag_max + 1],
            filled: 0,
            z: vec![0.0; dim],
            m: vec![0.0; dim * dim],
            n: 0,
            origin: None,
        }
    }

    /// Samples accumulated (those with a full history).
    pub fn samples(&self) -> usize {
        self.n
    }

    /// A break in the data (a gap, a restart): no regressor reaches across it.
    pub fn break_history(&mut self) {
        self.filled = 0;
    }

    /// Add sample k; non-finite values break the history instead of entering the sums.
    pub fn push(&mut self, y: f64, u: f64) {
        if !(y.is_finite() && u.is_finite()) {
            self.break_history();
            return;
        }
        let (y0, u0) = *self.origin.get_or_insert((y, u));
        self.y_hist.rotate_right(1);
        self.y_hist[0] = y - y0;
        self.u_hist.rotate_right(1);
        self.u_hist[0] = u - u0;
        self.filled += 1;
        if self.filled <= self.na_max.max(self.u_lag_max) {
            return;
        }
        let (ny, nu) = (self.na_max + 1, self.u_lag_max + 1);
        self.z[..ny].copy_from_slice(&self.y_hist);
        self.z[ny..ny + nu].copy_from_slice(&self.u_hist);
        self.z[ny + nu] = 1.0;
        let d = self.dim;
        for r in 0..d {
            let zr = self.z[r];
            let row = &mut self.m[r * d..(r + 1) * d];
            for (c, zc) in self.z.iter().enumerate().skip(r) {
                row[c] += zr * zc;
            }
        }
        self.n += 1;
    }

    fn idx_y(&self, lag: usize) -> usize {
        lag
    }
    fn idx_u(&self, lag: usize) -> usize {
        self.na_max + 1 + lag
    }
    fn idx_c(&self) -> usize {
        self.dim - 1
    }

    /// The centred moment `sum z_i z_j`.
    fn centred(&self, i: usize, j: usize) -> f64 {
        let (r, c) = if i <= j { (i, j) } else { (j, i) };
        self.m[r * self.dim + c]
    }

    /// The moment of the raw data: `z = z~ + z0` with `z0` the origin (0 for the constant).
    fn raw(&self, i: usize, j: usize) -> f64 {
        let (y0, u0) = self.origin.unwrap_or((0.0, 0.0));
        let c = self.idx_c();
        let off = |k: usize| {
            if k == c {
                0.0
            } else if k <= self.na_max {
                y0
            } else {
                u0
            }
        };
        let (oi, oj) = (off(i), off(j));
        self.centred(i, j)
            + oj * self.centred(i, c)
            + oi * self.centred(c, j)
            + oi * oj * self.centred(c, c)
    }

    /// Least-squares fit of one candidate from the moments, with the parameter covariance
    /// `sigma^2 G^-1` (`sigma^2 = RSS / (N - p)`).
    pub fn fit(&self, o: ArxOrder, constant: bool) -> Result<ArxModel, ArxError> {
        if o.nb == 0 {
            return Err(ArxError::InvalidOrder("nb must be >= 1".into()));
        }
        if o.na > self.na_max || o.d + o.nb - 1 > self.u_lag_max {
            return Err(ArxError::InvalidOrder(format!(
                "ARX({},{},{}) exceeds the accumulated lags (na <= {}, d + nb - 1 <= {})",
                o.na, o.nb, o.d, self.na_max, self.u_lag_max
            )));
        }
        let p = o.na + o.nb + usize::from(constant);
        if self.n <= p + 1 {
            return Err(ArxError::TooFewSamples {
                na: o.na,
                nb: o.nb,
                d: o.d,
                needed: self.na_max.max(self.u_lag_max) + p + 2,
                got: self.n + self.na_max.max(self.u_lag_max),
            });
        }
        let mut idx = Vec::with_capacity(p);
        idx.extend((1..=o.na).map(|i| self.idx_y(i)));
        idx.extend((0..o.nb).map(|j| self.idx_u(o.d + j)));
        if constant {
            idx.push(self.idx_c());
        }
        // With a constant the fit is done on the centred data (the constant absorbs the
        // origin exactly); without one it needs the raw moments.
        let mom = |i: usize, j: usize| {
            if constant {
                self.centred(i, j)
            } else {
                self.raw(i, j)
            }
        };
        let g = DMatrix::from_fn(p, p, |r, c| mom(idx[r], idx[c]));
        let h = DVector::from_fn(p, |r, _| mom(idx[r], 0));
        let yy = mom(0, 0);
        let singular = |condition: f64| ArxError::Singular {
            na: o.na,
            nb: o.nb,
            d: o.d,
            condition,
        };
        if !(g.iter().all(|v| v.is_finite()) && h.iter().all(|v| v.is_finite())) {
            return Err(singular(f64::INFINITY));
        }
        // Equilibrate: G_s = D^-1 G D^-1, D = sqrt(diag G).
        let scale: Vec<f64> = (0..p).map(|i| g[(i, i)].sqrt()).collect();
        if scale.iter().any(|s| s.is_nan() || *s <= 1e-300) {
            return Err(singular(f64::INFINITY));
        }
        let gs = DMatrix::from_fn(p, p, |r, c| g[(r, c)] / (scale[r] * scale[c]));
        let hs = DVector::from_fn(p, |r, _| h[r] / scale[r]);
        // nalgebra's SVD can iterate forever on degenerate input: bounded iterations.
        let svd = nalgebra::linalg::SVD::try_new(gs, true, true, f64::EPSILON, 500)
            .ok_or_else(|| singular(f64::INFINITY))?;
        let sv = &svd.singular_values;
        let (smax, smin) = (sv.max(), sv.min());
        let condition = if smin > 0.0 {
            smax / smin
        } else {
            f64::INFINITY
        };
        if condition.is_nan() || condition >= 1e13 {
            return Err(singular(condition));
        }
        let ts = svd.solve(&hs, 0.0).map_err(|_| singular(condition))?;
        let mut theta: Vec<f64> = (0..p).map(|i| ts[i] / scale[i]).collect();
        let gt = &g * DVector::from_column_slice(&theta);
        let th = DVector::from_column_slice(&theta);
        let rss = (yy - 2.0 * th.dot(&h) + th.dot(&gt)).max(0.0);
        let n = self.n;
        let sigma2 = rss / n as f64;
        // Covariance sigma^2 G^-1 with the unbiased sigma^2; G^-1 = D^-1 Gs^-1 D^-1.
        let gs_inv = svd.pseudo_inverse(0.0).map_err(|_| singular(condition))?;
        let s2 = rss / (n - p) as f64;
        let mut cov: Vec<f64> = (0..p * p)
            .map(|k| {
                let (r, c) = (k / p, k % p);
                s2 * gs_inv[(r, c)] / (scale[r] * scale[c])
            })
            .collect();
        if constant {
            // Undo the centring: c = c' + y0 (1 - sum a) - u0 sum b, a linear map J of theta
            // (identity but the last row), so the covariance becomes J cov J^T.
            let (y0, u0) = self.origin.unwrap_or((0.0, 0.0));
            let sa: f64 = theta[..o.na].iter().sum();
            let sb: f64 = theta[o.na..o.na + o.nb].iter().sum();
            theta[p - 1] += y0 * (1.0 - sa) - u0 * sb;
            let mut jac = DMatrix::<f64>::identity(p, p);
            for i in 0..o.na {
                jac[(p - 1, i)] = -y0;
            }
            for j in 0..o.nb {
                jac[(p - 1, o.na + j)] = -u0;
            }
            let c0 = DMatrix::from_row_slice(p, p, &cov);
            let c1 = &jac * c0 * jac.transpose();
            for r in 0..p {
                for c in 0..p {
                    cov[r * p + c] = c1[(r, c)];
                }
            }
        }
        Ok(ArxModel {
            order: o,
            a: theta[..o.na].to_vec(),
            b: theta[o.na..o.na + o.nb].to_vec(),
            constant: constant.then(|| theta[p - 1]),
            sigma2,
            n_samples: n,
            covariance: cov,
        })
    }
}

/// Batch least-squares fit of one ARX model on samples `k >= max(na, d + nb - 1)`.
pub fn fit_arx(
    y: &[f64],
    u: &[f64],
    order: ArxOrder,
    with_constant: bool,
) -> Result<ArxModel, ArxError> {
    check_data(y, u)?;
    if order.nb == 0 {
        return Err(ArxError::InvalidOrder("nb must be >= 1".into()));
    }
    let mut m = ArxMoments::new(order.na, order.d + order.nb - 1);
    for (&yk, &uk) in y.iter().zip(u) {
        m.push(yk, uk);
    }
    m.fit(order, with_constant)
}

/// Pole-location rules for accepting a candidate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoleCheck {
    /// The process is known to be stable: reject poles with `|p| > 1 + unit_circle_tol`.
    /// (False for the leak-free single tank, an integrator: Section VII.)
    pub process_stable: bool,
    /// Tolerance on the unit circle.
    pub unit_circle_tol: f64,
    /// With na > 1, a pole with `|p| < origin_radius` is a noise-model artifact.
    pub origin_radius: f64,
    /// A pole within this distance of a zero cancels it.
    pub cancel_distance: f64,
}

impl Default for PoleCheck {
    /// Stable process, tolerance 1e-3, origin radius 0.1, cancellation distance 0.05.
    fn default() -> Self {
        Self {
            process_stable: true,
            unit_circle_tol: 1e-3,
            origin_radius: 0.1,
            cancel_distance: 0.05,
        }
    }
}

impl PoleCheck {
    /// `Ok(())` if the model passes, else the reason.
    pub fn check(&self, m: &ArxModel) -> Result<(), String> {
        let poles = m.poles();
        if poles.len() != m.a.len() {
            return Err("poles could not be computed".into());
        }
        let modulus = |p: &(f64, f64)| p.0.hypot(p.1);
        if self.process_stable
            && let Some(p) = poles
                .iter()
                .find(|p| modulus(p) > 1.0 + self.unit_circle_tol)
        {
            return Err(format!(
                "pole {:.4}{:+.4}i outside the unit circle (|p| = {:.4}) for a stable process",
                p.0,
                p.1,
                modulus(p)
            ));
        }
        if poles.len() > 1
            && let Some(p) = poles.iter().find(|p| modulus(p) < self.origin_radius)
        {
            return Err(format!(
                "pole {:.4}{:+.4}i near the origin: noise-model artifact",
                p.0, p.1
            ));
        }
        for p in &poles {
            for z in m.zeros() {
                if (p.0 - z.0).hypot(p.1 - z.1) < self.cancel_distance {
                    return Err(format!(
                        "pole {:.4}{:+.4}i cancels zero {:.4}{:+.4}i",
                        p.0, p.1, z.0, z.1
                    ));
                }
            }
        }
        Ok(())
    }
}

/// One candidate of the order selection (a row of the calibration file's AIC table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AicRow {
    /// na.
    pub na: usize,
    /// nb.
    pub nb: usize,
    /// d.
    pub d: usize,
    /// `[a.., b.., c?]` (empty if the fit failed).
    pub params: Vec<f64>,
    /// Whether the last parameter is the constant c.
    pub constant: bool,
    /// ML residual variance (NaN if the fit failed).
    pub sigma2: f64,
    /// `N ln(σ²) + 2 p` (NaN if the fit failed).
    pub aic: f64,
    /// Identified poles `(re, im)`.
    pub poles: Vec<(f64, f64)>,
    /// Identified zeros `(re, im)`.
    pub zeros: Vec<(f64, f64)>,
    /// Passed the fit and the pole check.
    pub accepted: bool,
    /// "ok", the pole-check reason, or the fit error.
    pub note: String,
}

/// Candidate grid (inclusive ranges).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArxGrid {
    /// na values.
    pub na: Vec<usize>,
    /// nb values (>= 1).
    pub nb: Vec<usize>,
    /// d values.
    pub d: Vec<usize>,
}

/// The order selection result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AicTable {
    /// Every candidate in grid order (na, then nb, then d).
    pub rows: Vec<AicRow>,
    /// Index in `rows` of the selected candidate (lowest AIC among the accepted).
    pub best: Option<usize>,
    /// Samples fitted per candidate.
    pub n_samples: usize,
}

impl AicTable {
    /// The selected row.
    pub fn best_row(&self) -> Option<&AicRow> {
        self.best.map(|i| &self.rows[i])
    }

    /// The row of given orders.
    pub fn row(&self, na: usize, nb: usize, d: usize) -> Option<&AicRow> {
        self.rows
            .iter()
            .find(|r| r.na == na && r.nb == nb && r.d == d)
    }
}

/// Fits every candidate of `grid` on the same samples, applies the pole check and selects the
/// order by AIC among accepted candidates. Returns the full table (also the failed fits, with
/// `accepted = false` and the reason in `note`).
pub fn select_order(
    y: &[f64],
    u: &[f64],
    grid: &ArxGrid,
    with_constant: bool,
    check: &PoleCheck,
) -> Result<AicTable, ArxError> {
    check_data(y, u)?;
    if grid.na.is_empty() || grid.nb.is_empty() || grid.d.is_empty() {
        return Err(ArxError::InvalidOrder("empty candidate grid".into()));
    }
    if grid.nb.contains(&0) {
        return Err(ArxError::InvalidOrder("nb values must be >= 1".into()));
    }
    let na_max = grid.na.iter().copied().max().unwrap_or(0);
    let nb_max = grid.nb.iter().copied().max().unwrap_or(1);
    let d_max = grid.d.iter().copied().max().unwrap_or(0);
    let mut moments = ArxMoments::new(na_max, d_max + nb_max - 1);
    for (&yk, &uk) in y.iter().zip(u) {
        moments.push(yk, uk);
    }
    Ok(select_order_from(&moments, grid, with_constant, check))
}

/// [`select_order`] on accumulated moments (every candidate on the same samples).
pub fn select_order_from(
    moments: &ArxMoments,
    grid: &ArxGrid,
    with_constant: bool,
    check: &PoleCheck,
) -> AicTable {
    let mut rows = Vec::new();
    let mut best: Option<(usize, f64)> = None;
    let mut n_samples = moments.samples();
    for &na in &grid.na {
        for &nb in &grid.nb {
            for &d in &grid.d {
                let o = ArxOrder { na, nb, d };
                let row = match moments.fit(o, with_constant) {
                    Ok(m) => {
                        n_samples = m.n_samples;
                        let p = m.params().len() as f64;
                        let aic = m.n_samples as f64 * m.sigma2.ln() + 2.0 * p;
                        let (accepted, note) = match check.check(&m) {
                            Ok(()) if aic.is_finite() => (true, "ok".to_string()),
                            Ok(()) => (false, "non-finite AIC (perfect fit?)".to_string()),
                            Err(reason) => (false, reason),
                        };
                        AicRow {
                            na,
                            nb,
                            d,
                            params: m.params(),
                            constant: with_constant,
                            sigma2: m.sigma2,
                            aic,
                            poles: m.poles(),
                            zeros: m.zeros(),
                            accepted,
                            note,
                        }
                    }
                    Err(e) => AicRow {
                        na,
                        nb,
                        d,
                        params: Vec::new(),
                        constant: with_constant,
                        sigma2: f64::NAN,
                        aic: f64::NAN,
                        poles: Vec::new(),
                        zeros: Vec::new(),
                        accepted: false,
                        note: e.to_string(),
                    },
                };
                if row.accepted && best.is_none_or(|(_, a)| row.aic < a) {
                    best = Some((rows.len(), row.aic));
                }
                rows.push(row);
            }
        }
    }
    AicTable {
        rows,
        best: best.map(|b| b.0),
        n_samples,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal, StandardNormal};

    /// y(k) = 1.5 y(k-1) - 0.56 y(k-2) + 0.5 u(k-3) + 0.2 + e, poles 0.8 and 0.7.
    fn simulate(seed: u64, n: usize, sigma: f64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        let mut u = vec![0.0; n];
        let mut level = 1.0;
        for (k, uk) in u.iter_mut().enumerate() {
            if k % 10 == 0 {
                let s: f64 = StandardNormal.sample(&mut rng);
                level = if s > 0.0 { 1.0 } else { -1.0 };
            }
            *uk = level;
        }
        let mut y = vec![0.0; n];
        for k in 3..n {
            y[k] = 1.5 * y[k - 1] - 0.56 * y[k - 2] + 0.5 * u[k - 3] + 0.2 + noise.sample(&mut rng);
        }
        (y, u)
    }

    fn grid() -> ArxGrid {
        ArxGrid {
            na: vec![1, 2, 3],
            nb: vec![1, 2, 3],
            d: vec![1, 2, 3, 4, 5],
        }
    }

    #[test]
    fn aic_picks_true_order_and_delay_with_estimates_within_2_percent() {
        let (y, u) = simulate(1, 5000, 0.05);
        let table = select_order(&y, &u, &grid(), true, &PoleCheck::default()).unwrap();
        assert_eq!(table.rows.len(), 45);
        let best = table.best_row().unwrap();
        assert_eq!((best.na, best.nb, best.d), (2, 1, 3), "{best:?}");
        let truth = [1.5, -0.56, 0.5, 0.2];
        for (got, want) in best.params.iter().zip(truth) {
            assert!((got / want - 1.0).abs() < 0.02, "{got} vs {want}");
        }
        let mut poles = best.poles.clone();
        poles.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert!((poles[0].0 - 0.7).abs() < 0.01 && (poles[1].0 - 0.8).abs() < 0.01);
        assert!(poles.iter().all(|p| p.1.abs() < 1e-9));
        assert!((best.sigma2 / 0.0025 - 1.0).abs() < 0.1, "{}", best.sigma2);
    }

    #[test]
    fn over_parametrised_fit_is_rejected_by_aic() {
        let (y, u) = simulate(2, 5000, 0.05);
        let table = select_order(&y, &u, &grid(), true, &PoleCheck::default()).unwrap();
        let best = table.row(2, 1, 3).unwrap();
        for (na, nb) in [(3, 1), (2, 2), (3, 2), (3, 3)] {
            let over = table.row(na, nb, 3).unwrap();
            // Smaller residual variance, but not enough to pay for the extra parameters.
            assert!(over.sigma2 <= best.sigma2);
            assert!(
                over.aic > best.aic,
                "ARX({na},{nb},3) AIC {} <= {}",
                over.aic,
                best.aic
            );
        }
        // Too small an order or a wrong delay fits much worse.
        assert!(table.row(1, 1, 3).unwrap().aic > best.aic + 100.0);
        assert!(table.row(2, 1, 2).unwrap().aic > best.aic + 100.0);
    }

    #[test]
    fn pole_check_flags_cancellation_origin_and_unstable_poles() {
        let model = |a: Vec<f64>, b: Vec<f64>| ArxModel {
            order: ArxOrder {
                na: a.len(),
                nb: b.len(),
                d: 1,
            },
            a,
            b,
            constant: None,
            sigma2: 1.0,
            n_samples: 100,
            covariance: vec![],
        };
        let check = PoleCheck::default();
        // Poles 0.9 and 0.5, zero at 0.51: cancellation.
        let m = model(vec![1.4, -0.45], vec![1.0, -0.51]);
        assert!(check.check(&m).unwrap_err().contains("cancels"));
        // Poles 0.9 and 0.02: near the origin.
        let m = model(vec![0.92, -0.018], vec![1.0]);
        assert!(check.check(&m).unwrap_err().contains("origin"));
        // Pole 1.05: unstable for a stable process, accepted when the process may integrate.
        let m = model(vec![1.05], vec![1.0]);
        assert!(check.check(&m).unwrap_err().contains("outside"));
        let integrating = PoleCheck {
            process_stable: false,
            ..check
        };
        assert!(integrating.check(&m).is_ok());
        assert!(check.check(&model(vec![0.9], vec![1.0])).is_ok());
    }

    #[test]
    fn cubic_poles_come_from_companion_eigenvalues() {
        // (z - 0.9)(z^2 - 1.2 z + 0.72): a = [2.1, -1.8, 0.648]
        let m = ArxModel {
            order: ArxOrder { na: 3, nb: 1, d: 1 },
            a: vec![2.1, -1.8, 0.648],
            b: vec![1.0],
            constant: None,
            sigma2: 1.0,
            n_samples: 10,
            covariance: vec![],
        };
        let mut p = m.poles();
        p.sort_by(|a, b| a.1.total_cmp(&b.1));
        assert!((p[0].0 - 0.6).abs() < 1e-9 && (p[0].1 + 0.6).abs() < 1e-9);
        assert!((p[1].0 - 0.9).abs() < 1e-9 && p[1].1.abs() < 1e-9);
        assert!((p[2].0 - 0.6).abs() < 1e-9 && (p[2].1 - 0.6).abs() < 1e-9);
    }

    #[test]
    fn paper_eq_20_leak_model_is_identified_and_converts_to_state_space() {
        // h(k) = 0.998 h(k-1) + 0.0068 u(k-50) (eq. 20), u switching 0..100 %.
        let n = 20_000;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let noise = Normal::new(0.0, 0.001).unwrap();
        let u: Vec<f64> = (0..n)
            .map(|k| if (k / 700) % 2 == 0 { 80.0 } else { 20.0 })
            .collect();
        let mut y = vec![0.0; n];
        for k in 50..n {
            y[k] = 0.998 * y[k - 1] + 0.0068 * u[k - 50] + noise.sample(&mut rng);
        }
        let m = fit_arx(
            &y,
            &u,
            ArxOrder {
                na: 1,
                nb: 1,
                d: 50,
            },
            false,
        )
        .unwrap();
        assert!((m.a[0] - 0.998).abs() < 1e-4 && (m.b[0] / 0.0068 - 1.0).abs() < 0.02);
        let ss = m.to_state_space::<1>().unwrap();
        assert_eq!(ss.delay, 49);
        assert!((ss.a[(0, 0)] - m.a[0]).abs() < 1e-15);
    }

    #[test]
    fn bad_data_gives_named_errors() {
        let y = vec![1.0; 100];
        let u = vec![1.0; 99];
        assert_eq!(
            fit_arx(&y, &u, ArxOrder { na: 1, nb: 1, d: 1 }, false).unwrap_err(),
            ArxError::LengthMismatch { y: 100, u: 99 }
        );
        let mut u = vec![1.0; 100];
        u[7] = f64::NAN;
        assert_eq!(
            fit_arx(&y, &u, ArxOrder { na: 1, nb: 1, d: 1 }, false).unwrap_err(),
            ArxError::NonFinite {
                signal: "u",
                index: 7
            }
        );
        // Constant data with a constant term: the columns are collinear.
        let u = vec![1.0; 100];
        assert!(matches!(
            fit_arx(&y, &u, ArxOrder { na: 1, nb: 1, d: 1 }, true).unwrap_err(),
            ArxError::Singular { .. }
        ));
        assert!(matches!(
            fit_arx(&y[..3], &u[..3], ArxOrder { na: 2, nb: 1, d: 1 }, false).unwrap_err(),
            ArxError::TooFewSamples { .. }
        ));
    }
}
