//! The fast exact path for the short steps of time-varying models: Φ = e^{Fh},
//! Qd = ∫₀ʰ e^{Fs} W e^{Fᵀs} ds and Ψ = ∫₀ʰ e^{Fs} ds by power series in a *sparse* F, then a
//! few squarings.
//!
//! Owns [`SparseF`] (F(t) on a fixed pattern: F0's nonzeros and every time-varying entry) and
//! [`short_step`]. It is chosen per (sub-)step when ‖F h‖₁ is small (`docs/models.md` §2.3), which
//! is what the time-varying models of this field have (an INS error model at 100 Hz:
//! ‖F h‖₁ ≈ 0.1); longer or stiffer steps go through the balanced series and doubling of
//! [`super::exact`].
//!
//! # Algorithm
//! With h' = h/2ˢ and A = F h' (s the fewest squarings that bring ‖A‖₁ to at most
//! [`SERIES_THETA`]):
//! - Φ(h') = Σ_{j≥0} Aʲ/j!, truncated a priori at the first J with θ^{J+1}/(J+1)! ≤ 2⁻⁵⁶,
//!   θ = ‖A‖₁ (the remainder is bounded by θ^{J+1}/(J+1)!·e^θ relative to ‖Φ‖ ≥ e^{−θ});
//! - Ψ(h') = h' Σ_{j≥0} Aʲ/(j+1)!, from the same terms;
//! - Qd(h') = Σ_{j≥0} h'^{j+1}/(j+1)! Lʲ(W), L(X) = F X + X Fᵀ, summed until every term is below
//!   2⁻⁵⁶ on the covariance scale — the same series and stopping rule as the exact path's base
//!   step;
//! - then s times: Qd ← Qd + Φ Qd Φᵀ, Ψ ← Ψ + Φ Ψ, Φ ← Φ².
//!
//! Every product F·X costs nnz(F)·n instead of n³: at n = 15 with 21 nonzeros a step takes a
//! few microseconds.
//!
//! # Correctness
//! All terms of the Φ and Ψ series shrink geometrically from the first (θ ≤ ½), and the Qd series
//! sums positive semi-definite terms, so there is no cancellation; the squarings are few
//! ([`MAX_SQUARINGS`]). `tests/discretization.rs` holds the path against the exact one (expm and
//! series + doubling) on time-varying models to a few units of roundoff.

use super::exact::{SERIES_MAX_TERMS, SERIES_THETA, series_converged};
use crate::linalg::Dense;
use crate::model::{LinearModel, Profile};

/// Most squarings the short-step path takes; a step that needs more uses the exact path's
/// expm-based doubling instead.
pub(crate) const MAX_SQUARINGS: u32 = 4;

/// Largest ‖F h‖₁ the short-step path takes: [`SERIES_THETA`] · 2^[`MAX_SQUARINGS`].
pub(crate) const MAX_NORM: f64 = 8.0;
const _: () = assert!(MAX_NORM == SERIES_THETA * (1u32 << MAX_SQUARINGS) as f64);

/// F(t) = F0 + Σ scale · profile(t) on a fixed sparse pattern (row-compressed).
#[derive(Debug, Clone)]
pub(crate) struct SparseF<'m> {
    n: usize,
    row_ptr: Vec<usize>,
    col: Vec<usize>,
    /// F0 at the pattern's entries.
    base: Vec<f64>,
    /// (entry index, scale, profile) of each time-varying term, in the model's order.
    varying: Vec<(usize, f64, &'m Profile)>,
}

impl<'m> SparseF<'m> {
    /// The pattern of `model`'s F: F0's nonzero entries and every time-varying entry.
    pub(crate) fn new(model: &'m LinearModel) -> Self {
        let n = model.n();
        let f0 = model.f0();
        let mut on = vec![false; n * n];
        for i in 0..n {
            for j in 0..n {
                on[i * n + j] = f0[(i, j)] != 0.0;
            }
        }
        for e in model.f_varying() {
            on[e.row * n + e.col] = true;
        }
        let mut row_ptr = vec![0];
        let mut col = Vec::new();
        let mut base = Vec::new();
        let mut index = vec![usize::MAX; n * n];
        for i in 0..n {
            for j in 0..n {
                if on[i * n + j] {
                    index[i * n + j] = col.len();
                    col.push(j);
                    base.push(f0[(i, j)]);
                }
            }
            row_ptr.push(col.len());
        }
        let varying = model
            .f_varying()
            .iter()
            .map(|e| (index[e.row * n + e.col], e.scale, &e.profile))
            .collect();
        SparseF {
            n,
            row_ptr,
            col,
            base,
            varying,
        }
    }

    /// The values of F(t) on the pattern: F0 plus each varying term, added in the model's
    /// order (the same arithmetic as filling a dense F).
    pub(crate) fn fill(&self, t: f64, vals: &mut Vec<f64>) {
        vals.clear();
        vals.extend_from_slice(&self.base);
        for &(e, scale, profile) in &self.varying {
            vals[e] += scale * profile.eval(t);
        }
    }

    /// ‖F‖₁ (largest column sum of |F_ij|) for the values `vals`.
    pub(crate) fn norm1(&self, vals: &[f64], colsum: &mut [f64]) -> f64 {
        colsum.fill(0.0);
        for (&c, v) in self.col.iter().zip(vals) {
            colsum[c] += v.abs();
        }
        colsum.iter().copied().fold(0.0, f64::max)
    }

    /// The dense F for the values `vals`.
    pub(crate) fn to_dense(&self, vals: &[f64], f: &mut Dense) {
        f.data_mut().fill(0.0);
        for i in 0..self.n {
            for e in self.row_ptr[i]..self.row_ptr[i + 1] {
                f[(i, self.col[e])] = vals[e];
            }
        }
    }

    /// out = c · F x for an n × n row-major x.
    fn mul_into(&self, vals: &[f64], c: f64, x: &Dense, out: &mut Dense) {
        let n = self.n;
        let xd = x.data();
        let od = out.data_mut();
        for i in 0..n {
            let row = &mut od[i * n..(i + 1) * n];
            row.fill(0.0);
            for e in self.row_ptr[i]..self.row_ptr[i + 1] {
                let a = c * vals[e];
                let src = &xd[self.col[e] * n..(self.col[e] + 1) * n];
                // A product and a sum, not a fused multiply-add: this code is compiled for the
                // baseline instruction set, where `mul_add` is a library call.
                for (o, s) in row.iter_mut().zip(src) {
                    *o += a * s;
                }
            }
        }
    }
}

/// Squarings the short-step path needs for ‖F h‖₁ = `theta`, or None when it needs more than
/// [`MAX_SQUARINGS`] (or the norm is not finite).
pub(crate) fn squarings(theta: f64) -> Option<u32> {
    if !theta.is_finite() {
        return None;
    }
    let mut s = 0;
    let mut t = theta;
    while t > SERIES_THETA {
        s += 1;
        t *= 0.5;
        if s > MAX_SQUARINGS {
            return None;
        }
    }
    Some(s)
}

/// Reusable buffers of [`short_step`] (one per thread).
#[derive(Debug, Clone)]
pub(crate) struct Workspace {
    term: Dense,
    next: Dense,
    fq: Dense,
    qterm: Dense,
    tmp: Dense,
    tmp2: Dense,
    /// Φ, Qd and Ψ of the last call.
    pub(crate) phi: Dense,
    pub(crate) qd: Dense,
    pub(crate) psi: Dense,
}

impl Workspace {
    /// Buffers for n states.
    pub(crate) fn new(n: usize) -> Self {
        Workspace {
            term: Dense::zeros(n, n),
            next: Dense::zeros(n, n),
            fq: Dense::zeros(n, n),
            qterm: Dense::zeros(n, n),
            tmp: Dense::zeros(n, n),
            tmp2: Dense::zeros(n, n),
            phi: Dense::zeros(n, n),
            qd: Dense::zeros(n, n),
            psi: Dense::zeros(n, n),
        }
    }
}

/// Number of Φ-series terms after the identity for θ = ‖A‖₁: the first J with
/// θ^{J+1}/(J+1)! ≤ 2⁻⁵⁶.
fn phi_terms(theta: f64) -> usize {
    const TOL: f64 = 1.0 / (1u64 << 56) as f64;
    let mut bound = theta; // θ^{j}/j! at j = 1
    let mut j = 1;
    while bound > TOL && j < SERIES_MAX_TERMS {
        j += 1;
        bound *= theta / j as f64;
    }
    j - 1
}

/// One step's length, squarings and whether Ψ is wanted (the arguments of [`short_step`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ShortStep {
    /// Step length (s).
    pub h: f64,
    /// Squarings (from [`squarings`]).
    pub s: u32,
    /// Whether to form Ψ too.
    pub want_psi: bool,
}

/// Φ = e^{F h}, Qd and (when `want_psi`) Ψ = ∫₀ʰ e^{Fs} ds of one step with F given by
/// `vals` on `f`'s pattern and W = `w`, with `s` squarings (from [`squarings`]). The results
/// are left in `ws.phi`, `ws.qd` (exactly symmetric) and `ws.psi`. No structural masking here.
pub(crate) fn short_step(
    f: &SparseF<'_>,
    vals: &[f64],
    theta: f64,
    w: &Dense,
    step: ShortStep,
    ws: &mut Workspace,
) {
    let ShortStep { h, s, want_psi } = step;
    let n = f.n;
    let hs = h * 2f64.powi(-(s as i32));
    let theta_s = theta * 2f64.powi(-(s as i32));

    // Φ and Ψ: term_j = A^j / j!, Φ = Σ term_j, Ψ = h' Σ term_j / (j + 1).
    ws.term.data_mut().fill(0.0);
    for i in 0..n {
        ws.term[(i, i)] = 1.0;
    }
    ws.phi.data_mut().copy_from_slice(ws.term.data());
    if want_psi {
        ws.psi.data_mut().copy_from_slice(ws.term.data());
        ws.psi.scale(hs);
    }
    for j in 1..=phi_terms(theta_s) {
        f.mul_into(vals, hs / j as f64, &ws.term, &mut ws.next);
        std::mem::swap(&mut ws.term, &mut ws.next);
        ws.phi.axpy(1.0, &ws.term);
        if want_psi {
            ws.psi.axpy(hs / (j + 1) as f64, &ws.term);
        }
    }

    // Qd: term_0 = W h', term_j = h'/(j + 1) · (F term + (F term)ᵀ).
    ws.qterm.data_mut().copy_from_slice(w.data());
    ws.qterm.scale(hs);
    ws.qd.data_mut().copy_from_slice(ws.qterm.data());
    for j in 1..SERIES_MAX_TERMS {
        f.mul_into(vals, 1.0, &ws.qterm, &mut ws.fq);
        let c = hs / (j as f64 + 1.0);
        for i in 0..n {
            for k in 0..=i {
                let v = c * (ws.fq[(i, k)] + ws.fq[(k, i)]);
                ws.qterm[(i, k)] = v;
                ws.qterm[(k, i)] = v;
            }
        }
        ws.qd.axpy(1.0, &ws.qterm);
        if series_converged(&ws.qterm, &ws.qd) {
            break;
        }
    }

    // Squarings: Qd(2h) = Qd(h) + Φ(h) Qd(h) Φ(h)ᵀ, Ψ(2h) = Ψ(h) + Φ(h) Ψ(h), Φ(2h) = Φ(h)².
    for _ in 0..s {
        Dense::sandwich_into(&mut ws.tmp, &mut ws.tmp2, &ws.phi, &ws.qd);
        ws.qd.axpy(1.0, &ws.tmp);
        if want_psi {
            Dense::matmul_into(&mut ws.tmp, &ws.phi, &ws.psi);
            ws.psi.axpy(1.0, &ws.tmp);
        }
        Dense::matmul_into(&mut ws.tmp, &ws.phi, &ws.phi);
        std::mem::swap(&mut ws.phi, &mut ws.tmp);
    }
    ws.qd.symmetrize();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phi_terms_meet_the_bound() {
        assert_eq!(phi_terms(0.0), 0);
        for theta in [1e-6, 1e-3, 0.1, 0.25, 0.5] {
            let j = phi_terms(theta);
            let mut b = 1.0;
            for k in 1..=j + 1 {
                b *= theta / k as f64;
            }
            assert!(b <= 2f64.powi(-56), "θ = {theta}: J = {j}");
        }
        assert!(phi_terms(0.5) <= 16);
    }

    #[test]
    fn squarings_bring_the_norm_to_the_base_step() {
        assert_eq!(squarings(0.3), Some(0));
        assert_eq!(squarings(0.5), Some(0));
        assert_eq!(squarings(0.9), Some(1));
        assert_eq!(squarings(8.0), Some(4));
        assert_eq!(squarings(8.1), None);
        assert_eq!(squarings(f64::NAN), None);
    }
}
