//! Dense linear algebra for the small matrices of truth models (n ≲ 30, and correct beyond).
//!
//! ```text
//! dense     the row-major Dense workhorse; symmetrize, sandwich, matmul on faer matrices
//! expm      e^A by scaling and squaring (Higham 2005), exact balancing
//! psd       L Lᵀ = A for PSD A: the eigen route (Qd) and the semidefinite Cholesky (P0, R)
//! metrics   norms and the reference data's metrics (normrel, covrel, zero_abs)
//! ```
//!
//! The public functions take and return faer matrices; the work is done on `Dense`. Nothing here
//! knows about models, time grids or sampling.

mod dense;
mod expm;
mod metrics;
mod psd;

pub(crate) use dense::Dense;
pub use dense::{matmul, sandwich, symmetrize};
pub use expm::expm;
pub(crate) use expm::{balance, expm_dense};
pub use metrics::{covrel, norm_max, norm1, normrel, zero_abs};
pub use psd::{PSD_TOL, cholesky_semidefinite, psd_factor};
pub(crate) use psd::{cholesky_semidefinite_into, psd_factor_dense, psd_part_factor};

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;

    fn mat(rows: &[&[f64]]) -> Mat<f64> {
        Mat::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
    }

    #[test]
    fn expm_of_zero_and_diagonal() {
        let z = Mat::<f64>::zeros(3, 3);
        let e = expm(z.as_ref());
        assert_eq!(
            normrel(e.as_ref(), Mat::<f64>::identity(3, 3).as_ref()),
            0.0
        );
        // One diagonal value per Padé degree / scaling regime.
        for &x in &[1e-3, 0.2, 0.9, 2.0, 5.0, 30.0, -30.0, 300.0] {
            let a = mat(&[&[x, 0.0], &[0.0, -x / 3.0]]);
            let e = expm(a.as_ref());
            let want = mat(&[&[x.exp(), 0.0], &[0.0, (-x / 3.0).exp()]]);
            assert!((e[(0, 0)] / want[(0, 0)] - 1.0).abs() < 1e-14 * x.abs().max(1.0));
            assert!((e[(1, 1)] / want[(1, 1)] - 1.0).abs() < 1e-14 * x.abs().max(1.0));
            assert_eq!(e[(0, 1)], 0.0);
        }
    }

    #[test]
    fn expm_rotation() {
        for &w in &[0.01, 1.0, 7.0, 100.0] {
            let a = mat(&[&[0.0, w], &[-w, 0.0]]);
            let e = expm(a.as_ref());
            let want = mat(&[&[w.cos(), w.sin()], &[-w.sin(), w.cos()]]);
            assert!(
                normrel(e.as_ref(), want.as_ref()) < 1e-14 * w.max(1.0),
                "w = {w}"
            );
        }
    }

    #[test]
    fn solve_matches_inverse() {
        let a = Dense::from_fn(3, 3, |i, j| {
            [[0.0, 2.0, 1.0], [1.0, 1.0, 0.0], [3.0, 0.0, 1.0]][i][j]
        });
        let mut b = Dense::identity(3);
        assert!(Dense::solve_in_place(a.clone(), &mut b));
        let p = Dense::matmul(&a, &b);
        for i in 0..3 {
            for j in 0..3 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((p[(i, j)] - want).abs() < 1e-15);
            }
        }
        assert!(!Dense::solve_in_place(
            Dense::zeros(2, 2),
            &mut Dense::identity(2)
        ));
    }

    #[test]
    fn balance_is_exact_powers_of_two() {
        let f = Dense::from_fn(3, 3, |i, j| {
            [
                [0.0, 1.0, 0.0],
                [0.0, 0.0, -9.81],
                [0.0, 1.0 / 6.378e6, 0.0],
            ][i][j]
        });
        let d = balance(&f);
        for &di in &d {
            assert_eq!(di.log2().fract(), 0.0);
        }
        let b = Dense::from_fn(3, 3, |i, j| f[(i, j)] * d[j] / d[i]);
        assert!(b.norm1() < 0.01, "balanced norm {}", b.norm1());
    }

    #[test]
    fn psd_factor_semidefinite_and_zero_rows() {
        // Rank 1 with a zero-variance state in the middle.
        let a = mat(&[&[4.0, 0.0, 2.0], &[0.0, 0.0, 0.0], &[2.0, 0.0, 1.0]]);
        let l = psd_factor(a.as_ref()).unwrap();
        for j in 0..3 {
            assert_eq!(l[(1, j)], 0.0);
        }
        let r = &l * l.transpose();
        assert!(covrel(r.as_ref(), a.as_ref()) < 1e-15);
        // Two zero columns (rank 1).
        let zero_cols = (0..3).filter(|&j| (0..3).all(|i| l[(i, j)] == 0.0)).count();
        assert_eq!(zero_cols, 2);
    }

    #[test]
    fn psd_factor_rejects_indefinite() {
        let a = mat(&[&[1.0, 2.0], &[2.0, 1.0]]);
        assert!(psd_factor(a.as_ref()).is_err());
        let b = mat(&[&[1.0, 0.0], &[0.0, -1e-30]]);
        assert!(psd_factor(b.as_ref()).is_err());
        let c = mat(&[&[1.0, 1e-20], &[1e-20, 0.0]]);
        assert!(psd_factor(c.as_ref()).is_err());
        // Rounding-level indefiniteness is clamped.
        let e = 1e-14;
        let d = mat(&[&[1.0, 1.0 + e], &[1.0 + e, 1.0]]);
        let l = psd_factor(d.as_ref()).unwrap();
        let r = &l * l.transpose();
        assert!(covrel(r.as_ref(), d.as_ref()) < 1e-13);
    }

    #[test]
    fn metrics_never_pass_nan() {
        let b = mat(&[&[1.0, 0.0], &[0.0, 1.0]]);
        let a = mat(&[&[f64::NAN, 0.0], &[0.0, 1.0]]);
        assert_eq!(normrel(a.as_ref(), b.as_ref()), f64::INFINITY);
        assert_eq!(covrel(a.as_ref(), b.as_ref()), f64::INFINITY);
        let z = mat(&[&[1.0, f64::NAN], &[0.0, 1.0]]);
        assert_eq!(zero_abs(z.as_ref(), b.as_ref()), f64::INFINITY);
    }

    #[test]
    fn psd_factor_badly_scaled() {
        let a = mat(&[&[1e6, 0.5], &[0.5, 1e-6]]);
        let l = psd_factor(a.as_ref()).unwrap();
        let r = &l * l.transpose();
        assert!(covrel(r.as_ref(), a.as_ref()) < 1e-15);
    }
}
