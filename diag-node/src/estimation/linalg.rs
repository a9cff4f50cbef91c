//! Small design-time linear-algebra helpers shared by the estimation blocks (eigenvalues,
//! spectral radius, polynomial roots, definiteness checks). Not used on per-sample paths.

use nalgebra::{DMatrix, SMatrix};

/// Relative tolerance used for symmetry checks of covariance matrices.
pub(crate) const SYMMETRY_TOL: f64 = 1e-9;

/// Eigenvalues `(re, im)` of a square matrix via a real Schur decomposition, `None` if the
/// matrix holds non-finite entries or the QR iteration does not converge.
pub(crate) fn eigenvalues(m: DMatrix<f64>) -> Option<Vec<(f64, f64)>> {
    if m.nrows() != m.ncols() || m.iter().any(|v| !v.is_finite()) {
        return None;
    }
    match m.nrows() {
        0 => Some(Vec::new()),
        1 => Some(vec![(m[(0, 0)], 0.0)]),
        _ => {
            let schur = nalgebra::Schur::try_new(m, 1e-14, 10_000)?;
            Some(
                schur
                    .complex_eigenvalues()
                    .iter()
                    .map(|c| (c.re, c.im))
                    .collect(),
            )
        }
    }
}

/// Spectral radius (largest eigenvalue modulus) of a fixed-size square matrix.
pub(crate) fn spectral_radius<const N: usize>(m: &SMatrix<f64, N, N>) -> Option<f64> {
    let d = DMatrix::from_fn(N, N, |i, j| m[(i, j)]);
    let ev = eigenvalues(d)?;
    Some(ev.iter().map(|(re, im)| re.hypot(*im)).fold(0.0, f64::max))
}

/// Roots `(re, im)` of the monic polynomial `z^n + c[0] z^(n-1) + ... + c[n-1]`.
/// Closed form for n <= 2, companion-matrix eigenvalues otherwise.
pub(crate) fn monic_roots(c: &[f64]) -> Option<Vec<(f64, f64)>> {
    if c.iter().any(|v| !v.is_finite()) {
        return None;
    }
    match c.len() {
        0 => Some(Vec::new()),
        1 => Some(vec![(-c[0], 0.0)]),
        2 => {
            // z^2 + p z + q = 0
            let (p, q) = (c[0], c[1]);
            let disc = p * p / 4.0 - q;
            if disc >= 0.0 {
                let s = disc.sqrt();
                Some(vec![(-p / 2.0 + s, 0.0), (-p / 2.0 - s, 0.0)])
            } else {
                let s = (-disc).sqrt();
                Some(vec![(-p / 2.0, s), (-p / 2.0, -s)])
            }
        }
        n => {
            // Companion matrix: first row -c, ones on the sub-diagonal.
            let m = DMatrix::from_fn(n, n, |i, j| {
                if i == 0 {
                    -c[j]
                } else if i == j + 1 {
                    1.0
                } else {
                    0.0
                }
            });
            eigenvalues(m)
        }
    }
}

/// True when `m` is symmetric within [`SYMMETRY_TOL`] (relative to its largest entry).
pub(crate) fn is_symmetric<const N: usize>(m: &SMatrix<f64, N, N>) -> bool {
    let scale = m.amax().max(1e-300);
    (m - m.transpose()).amax() <= SYMMETRY_TOL * scale
}

/// True when `m` is symmetric positive definite (Cholesky succeeds).
pub(crate) fn is_spd<const N: usize>(m: &SMatrix<f64, N, N>) -> bool {
    m.iter().all(|v| v.is_finite()) && is_symmetric(m) && m.cholesky().is_some()
}

/// True when `m` is symmetric positive semi-definite (smallest eigenvalue >= -tol * scale).
pub(crate) fn is_spsd<const N: usize>(m: &SMatrix<f64, N, N>) -> bool {
    if !m.iter().all(|v| v.is_finite()) || !is_symmetric(m) {
        return false;
    }
    let d = DMatrix::from_fn(N, N, |i, j| 0.5 * (m[(i, j)] + m[(j, i)]));
    let scale = m.amax();
    d.symmetric_eigenvalues()
        .iter()
        .all(|&l| l >= -1e-12 * scale.max(1e-300))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monic_roots_of_cubic_match_known_roots() {
        // (z - 0.5)(z - 0.8)(z + 0.3) = z^3 - 1.0 z^2 + 0.01 z + 0.12
        let mut r = monic_roots(&[-1.0, 0.01, 0.12]).unwrap();
        r.sort_by(|a, b| a.0.total_cmp(&b.0));
        let expect = [-0.3, 0.5, 0.8];
        for (got, want) in r.iter().zip(expect) {
            assert!(
                (got.0 - want).abs() < 1e-10 && got.1.abs() < 1e-10,
                "{got:?}"
            );
        }
    }

    #[test]
    fn quadratic_roots_complex_pair_has_right_modulus() {
        // z^2 - 1.2 z + 0.72: roots 0.6 +- 0.6i, modulus sqrt(0.72)
        let r = monic_roots(&[-1.2, 0.72]).unwrap();
        for (re, im) in r {
            assert!((re - 0.6).abs() < 1e-12 && (im.abs() - 0.6).abs() < 1e-12);
        }
    }

    #[test]
    fn spectral_radius_of_rotation_scaled_is_scale() {
        let m = SMatrix::<f64, 2, 2>::new(0.0, -0.9, 0.9, 0.0);
        assert!((spectral_radius(&m).unwrap() - 0.9).abs() < 1e-12);
    }

    #[test]
    fn definiteness_checks_reject_indefinite_and_asymmetric() {
        let spd = SMatrix::<f64, 2, 2>::new(2.0, 0.5, 0.5, 1.0);
        let indef = SMatrix::<f64, 2, 2>::new(1.0, 2.0, 2.0, 1.0);
        let asym = SMatrix::<f64, 2, 2>::new(1.0, 0.5, 0.0, 1.0);
        let psd = SMatrix::<f64, 2, 2>::new(1.0, 1.0, 1.0, 1.0);
        assert!(is_spd(&spd) && !is_spd(&indef) && !is_spd(&asym));
        assert!(is_spsd(&psd) && !is_spd(&psd) && !is_spsd(&indef));
    }
}
