//! Correlation-scaled whitening of an analytic covariance: the range/null split every ensemble
//! test runs on (`docs/statistics.md` §2, "Null space" and "Whitening").
//!
//! Owns the map z = Λ_r^{-1/2} U_rᵀ D⁻¹ (x − μ) from the active (non-deterministic) states to
//! the r whitened range coordinates, and the null directions the structural check inspects.
//! Pure linear algebra on small dense matrices (faer, sequential); no statistics, no I/O.
//!
//! # Algorithm
//!
//! Over the active states a (those with a resolvable analytic variance), D = diag(√P_ii) and
//! the correlation matrix R = D⁻¹ P D⁻¹ has a unit diagonal, so its eigenvalues λ₁ ≥ … lie in
//! [0, a] whatever the units of the states (P spans 1e6 m² to 1e-6 rad² in the Schuler model:
//! thresholds on the eigenvalues of P itself would be meaningless). Eigenvalues with
//! λ ≤ `null_rel` · λ_max span the numerical null space; the rest, the range, of dimension
//! r = rank, are whitened: under H0 the whitened z has identity covariance.
//!
//! # Correctness
//!
//! Symmetric eigendecomposition is backward stable: the computed eigenvalues of R are exact for
//! R + E with ‖E‖ ≈ ε ‖R‖ ≤ ε a, so a threshold of 1e-10 λ_max is far above rounding and far
//! below any eigenvalue a real model produces on purpose.

use faer::{Mat, Side};

/// The whitening of one analytic covariance (a checkpoint, or a stack of checkpoints).
#[derive(Debug, Clone)]
pub(crate) struct Whitening {
    /// Indices (into the full state vector) of the active states.
    pub active: Vec<usize>,
    /// √P_ii of the active states.
    pub scale: Vec<f64>,
    /// Eigenvalues of the correlation matrix, descending.
    pub eigenvalues: Vec<f64>,
    /// Eigenvectors, `vectors[i * a + j]` = component i of eigenvector j (same order).
    pub vectors: Vec<f64>,
    /// Number of range directions (λ > null_rel · λ_max).
    pub rank: usize,
}

impl Whitening {
    /// Whitening of the `n × n` row-major covariance `p` restricted to `active`.
    ///
    /// Errors (with a reason) when the correlation matrix is clearly indefinite
    /// (λ_min < −1e-8 λ_max): that is an invalid analytic covariance, not a statistical finding.
    pub fn new(p: &[f64], n: usize, active: Vec<usize>, null_rel: f64) -> Result<Self, String> {
        assert_eq!(p.len(), n * n);
        let a = active.len();
        let scale: Vec<f64> = active.iter().map(|&i| p[i * n + i].sqrt()).collect();
        if a == 0 {
            return Ok(Whitening {
                active,
                scale,
                eigenvalues: Vec::new(),
                vectors: Vec::new(),
                rank: 0,
            });
        }
        let corr = Mat::<f64>::from_fn(a, a, |r, c| {
            if r == c {
                1.0
            } else {
                let (i, j) = (active[r], active[c]);
                // Symmetrize: the caller's P may carry rounding asymmetry.
                0.5 * (p[i * n + j] + p[j * n + i]) / (scale[r] * scale[c])
            }
        });
        let evd = corr
            .self_adjoint_eigen(Side::Lower)
            .map_err(|e| format!("eigendecomposition failed: {e:?}"))?;
        let s = evd.S().column_vector();
        let u = evd.U();
        // faer returns ascending order; store descending.
        let mut eigenvalues = Vec::with_capacity(a);
        let mut vectors = vec![0.0; a * a];
        for j in 0..a {
            let src = a - 1 - j;
            eigenvalues.push(s[src]);
            for i in 0..a {
                vectors[i * a + j] = u[(i, src)];
            }
        }
        let lambda_max = eigenvalues[0];
        let lambda_min = eigenvalues[a - 1];
        if lambda_max.is_nan() || lambda_max <= 0.0 || lambda_min < -1e-8 * lambda_max {
            return Err(format!(
                "the analytic covariance is not positive semi-definite: its correlation matrix \
                 has eigenvalues {lambda_min:.3e} … {lambda_max:.3e}"
            ));
        }
        let rank = eigenvalues
            .iter()
            .filter(|&&l| l > null_rel * lambda_max)
            .count();
        Ok(Whitening {
            active,
            scale,
            eigenvalues,
            vectors,
            rank,
        })
    }

    pub fn lambda_max(&self) -> f64 {
        self.eigenvalues.first().copied().unwrap_or(0.0)
    }

    /// Row j of the whitening matrix over the active states: W_j,i = U_ij / (D_i √λ_j), for a
    /// range direction j < rank; for a null direction, the unscaled U_ij / D_i.
    fn row(&self, j: usize) -> Vec<f64> {
        let a = self.active.len();
        let norm = if j < self.rank {
            self.eigenvalues[j].sqrt()
        } else {
            1.0
        };
        (0..a)
            .map(|i| self.vectors[i * a + j] / (self.scale[i] * norm))
            .collect()
    }

    /// The r × a whitening matrix (row-major).
    pub fn matrix(&self) -> Vec<f64> {
        let mut w = Vec::with_capacity(self.rank * self.active.len());
        for j in 0..self.rank {
            w.extend(self.row(j));
        }
        w
    }

    /// Whitened coordinates of a full-length deviation vector `dx` (= x − μ).
    pub fn whiten(&self, w: &[f64], dx: &[f64]) -> Vec<f64> {
        let a = self.active.len();
        (0..self.rank)
            .map(|j| {
                let row = &w[j * a..(j + 1) * a];
                row.iter()
                    .zip(&self.active)
                    .map(|(wi, &i)| wi * dx[i])
                    .sum()
            })
            .collect()
    }

    /// W M Wᵀ (r × r, row-major) for a full `n × n` row-major symmetric matrix `m`.
    pub fn congruence(&self, w: &[f64], m: &[f64], n: usize) -> Vec<f64> {
        let a = self.active.len();
        let r = self.rank;
        // T = W M_a (r × a), then T Wᵀ.
        let mut t = vec![0.0; r * a];
        for j in 0..r {
            for c in 0..a {
                let mut s = 0.0;
                for k in 0..a {
                    s += w[j * a + k] * m[self.active[k] * n + self.active[c]];
                }
                t[j * a + c] = s;
            }
        }
        let mut out = vec![0.0; r * r];
        for j in 0..r {
            for l in 0..=j {
                let s: f64 = (0..a).map(|c| t[j * a + c] * w[l * a + c]).sum();
                out[j * r + l] = s;
                out[l * r + j] = s;
            }
        }
        out
    }

    /// For each null direction j ≥ rank, uⱼᵀ D⁻¹ M D⁻¹ uⱼ: the sample second moment carried by
    /// that direction, on the same scale as the eigenvalues.
    pub fn null_moments(&self, m: &[f64], n: usize) -> Vec<(usize, f64)> {
        let a = self.active.len();
        (self.rank..a)
            .map(|j| {
                let v = self.row(j);
                let mut s = 0.0;
                for (k, vk) in v.iter().enumerate() {
                    for (c, vc) in v.iter().enumerate() {
                        s += vk * m[self.active[k] * n + self.active[c]] * vc;
                    }
                }
                (j, s)
            })
            .collect()
    }
}

/// Eigenvalues of a symmetric r × r row-major matrix (ascending).
pub(crate) fn symmetric_eigenvalues(s: &[f64], r: usize) -> Option<Vec<f64>> {
    if r == 0 {
        return Some(Vec::new());
    }
    let m = Mat::<f64>::from_fn(r, r, |i, j| 0.5 * (s[i * r + j] + s[j * r + i]));
    m.self_adjoint_eigenvalues(Side::Lower).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whitens_a_badly_scaled_correlated_covariance_to_identity() {
        // P = D R D with scales 1e3, 1, 1e-3 and correlations 0.9, −0.4, −0.2 (det R = 0.134).
        let d = [1e3, 1.0, 1e-3];
        let r = [1.0, 0.9, -0.4, 0.9, 1.0, -0.2, -0.4, -0.2, 1.0];
        let mut p = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                p[i * 3 + j] = d[i] * r[i * 3 + j] * d[j];
            }
        }
        let w = Whitening::new(&p, 3, vec![0, 1, 2], 1e-10).unwrap();
        assert_eq!(w.rank, 3);
        let wm = w.matrix();
        let id = w.congruence(&wm, &p, 3);
        for i in 0..3 {
            for j in 0..3 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((id[i * 3 + j] - want).abs() < 1e-12, "{id:?}");
            }
        }
    }

    #[test]
    fn identical_states_have_a_one_dimensional_null_space() {
        let p = [4.0, 4.0, 4.0, 4.0];
        let w = Whitening::new(&p, 2, vec![0, 1], 1e-10).unwrap();
        assert_eq!(w.rank, 1);
        assert!((w.eigenvalues[0] - 2.0).abs() < 1e-14);
        // The null direction is (1, −1)/√2 scaled by 1/2: a moment of x1 − x2 shows up there.
        let m = [4.0, 3.0, 3.0, 4.0]; // var(x1 − x2) = 2
        let nm = w.null_moments(&m, 2);
        assert_eq!(nm.len(), 1);
        assert!((nm[0].1 - 0.25).abs() < 1e-14, "{nm:?}");
    }

    #[test]
    fn indefinite_covariance_is_an_error() {
        let p = [1.0, 2.0, 2.0, 1.0];
        assert!(Whitening::new(&p, 2, vec![0, 1], 1e-10).is_err());
    }
}
