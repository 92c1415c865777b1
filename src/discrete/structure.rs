//! Structural zeros: which entries of Φ, Qd, Γ and P can be nonzero, by graph reachability.
//!
//! Owns the exact decision (never a tolerance) and the masks that set every other entry to an
//! exact 0 (`docs/models.md` §3).

use faer::MatRef;

use crate::linalg::Dense;
use crate::model::LinearModel;

/// Which entries of Φ, Qd (and P, Γ) can be nonzero, decided by graph reachability — exactly,
/// not by a tolerance (`docs/models.md` §3).
///
/// # Algorithm
/// State k *reaches* state i when there is a path k → … → i in the graph with an edge k → i for
/// every F_ik that is not identically zero (for a time-varying F, the union over F0 and the
/// varying entries). `reach` is the reflexive–transitive closure (Warshall). Then
/// e^{Ft} can be nonzero only on `reach` (every power F^j is supported on paths of length j),
/// Qd = ∫ e^{Fs} W e^{Fᵀs} ds only on reach·pattern(W)·reachᵀ (boolean product), and
/// P_k = Φ P0 Φᵀ + … only on reach·pattern(P0)·reachᵀ ∪ pattern(Qd). Every other entry is zero
/// in exact arithmetic, so it is set to exactly 0 to remove the rounding garbage (1e-17 to
/// 1e-35) that expm and Van Loan leave there.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Structure {
    n: usize,
    /// reach[i·n + k]: state k reaches state i (pattern of Φ).
    reach: Vec<bool>,
    /// Pattern of Qd.
    qd: Vec<bool>,
}

impl Structure {
    /// From the pattern of F (`f_nonzero(i, k)`: F_ik is not identically zero) and of W = GQGᵀ.
    pub fn new(n: usize, f_nonzero: impl Fn(usize, usize) -> bool, w: MatRef<'_, f64>) -> Self {
        assert!(w.nrows() == n && w.ncols() == n);
        let mut reach = vec![false; n * n];
        for i in 0..n {
            for k in 0..n {
                reach[i * n + k] = i == k || f_nonzero(i, k);
            }
        }
        // Warshall: after pass m, reach[i][k] says whether k → i through nodes ≤ m.
        for m in 0..n {
            for i in 0..n {
                if reach[i * n + m] {
                    for k in 0..n {
                        if reach[m * n + k] {
                            reach[i * n + k] = true;
                        }
                    }
                }
            }
        }
        let wpat: Vec<bool> = (0..n * n).map(|idx| w[(idx / n, idx % n)] != 0.0).collect();
        let qd = congruence_pattern(n, &reach, &wpat);
        Structure { n, reach, qd }
    }

    /// The structure of a model: F0 and every time-varying entry with a nonzero scale.
    pub fn of_model(model: &LinearModel) -> Self {
        let n = model.n();
        let f0 = model.f0();
        let mut fpat: Vec<bool> = (0..n * n)
            .map(|idx| f0[(idx / n, idx % n)] != 0.0)
            .collect();
        for e in model.f_varying() {
            if e.scale != 0.0 {
                fpat[e.row * n + e.col] = true;
            }
        }
        let mut w = gqgt_exact(model).to_mat();
        // A varying noise entry can be nonzero: mark it (its value is irrelevant here).
        for e in model.w_varying() {
            if e.scale != 0.0 {
                w[(e.row, e.col)] = 1.0;
                w[(e.col, e.row)] = 1.0;
            }
        }
        Structure::new(n, |i, k| fpat[i * n + k], w.as_ref())
    }

    /// The number of states.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Φ_ik can be nonzero (state k reaches state i).
    pub fn phi_nonzero(&self, i: usize, k: usize) -> bool {
        self.reach[i * self.n + k]
    }

    /// Qd_ij can be nonzero.
    pub fn qd_nonzero(&self, i: usize, j: usize) -> bool {
        self.qd[i * self.n + j]
    }

    /// The pattern of P_k for every k ≥ 0 given P0: reach·pattern(P0)·reachᵀ ∪ pattern(Qd),
    /// row-major n·n.
    pub fn covariance_pattern(&self, p0: MatRef<'_, f64>) -> Vec<bool> {
        let n = self.n;
        let ppat: Vec<bool> = (0..n * n)
            .map(|idx| p0[(idx / n, idx % n)] != 0.0)
            .collect();
        let mut pat = congruence_pattern(n, &self.reach, &ppat);
        for (p, q) in pat.iter_mut().zip(&self.qd) {
            *p |= *q;
        }
        pat
    }

    /// Zeroes the entries of Φ that cannot be nonzero.
    pub(crate) fn mask_phi(&self, phi: &mut Dense) {
        mask(phi, &self.reach);
    }

    /// Zeroes the entries of Qd that cannot be nonzero.
    pub(crate) fn mask_qd(&self, qd: &mut Dense) {
        mask(qd, &self.qd);
    }

    /// Zeroes the rows of Γ (n × l) of states that no input reaches, given B's pattern.
    pub(crate) fn mask_gamma(&self, gamma: &mut Dense, b: &Dense) {
        let n = self.n;
        for c in 0..b.cols() {
            for i in 0..n {
                let reached = (0..n).any(|k| self.reach[i * n + k] && b[(k, c)] != 0.0);
                if !reached {
                    gamma[(i, c)] = 0.0;
                }
            }
        }
    }
}

/// Boolean R·A·Rᵀ.
pub(crate) fn congruence_pattern(n: usize, reach: &[bool], a: &[bool]) -> Vec<bool> {
    // ra[i][l] = ∃k: reach[i][k] ∧ a[k][l]
    let mut ra = vec![false; n * n];
    for i in 0..n {
        for k in 0..n {
            if reach[i * n + k] {
                for l in 0..n {
                    if a[k * n + l] {
                        ra[i * n + l] = true;
                    }
                }
            }
        }
    }
    let mut out = vec![false; n * n];
    for i in 0..n {
        for j in 0..n {
            out[i * n + j] = (0..n).any(|l| ra[i * n + l] && reach[j * n + l]);
        }
    }
    out
}

fn mask(a: &mut Dense, pattern: &[bool]) {
    for (v, &keep) in a.data_mut().iter_mut().zip(pattern) {
        if !keep {
            *v = 0.0;
        }
    }
}

/// W = G Q Gᵀ with the small-matrix kernel (exact zeros stay exact), exactly symmetric.
pub(crate) fn gqgt_exact(model: &LinearModel) -> Dense {
    let g = Dense::from_mat(model.g().as_ref());
    let q = Dense::from_mat(model.q().as_ref());
    let gq = Dense::matmul(&g, &q);
    let mut w = Dense::zeros(g.rows(), g.rows());
    Dense::matmul_bt_into(&mut w, &gq, &g);
    w.symmetrize();
    w
}
