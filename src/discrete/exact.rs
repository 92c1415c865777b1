//! The exact Φ and Qd of one step with constant F (and the audit approximations).
//!
//! Owns the algorithms of `docs/models.md` §2: Φ = e^{FT} by expm, Qd by the balanced series plus
//! doubling (the engine's choice) or by Van Loan (4.113–4.116), the Taylor (4.119) and
//! first-order (4.111) audit forms, and Γ = ∫ e^{Fs} ds B. Every function is a pure function of
//! F, W = G Q Gᵀ (or B) and the step length.

use faer::{Mat, MatRef};

use super::ExactPath;
use super::structure::Structure;
use crate::linalg::{Dense, balance, expm_dense};

/// The base step of the series path has ‖F_b h‖₁ ≤ SERIES_THETA (F_b balanced). The series
/// terms then shrink at least like 1/(k+1)! (‖L‖ ≤ 2‖F_b‖, L(X) = FX + XFᵀ), so ~18 terms reach
/// the unit roundoff, and e^{−F_b h} stays below e^{1/2}: no cancellation in the sum.
pub(crate) const SERIES_THETA: f64 = 0.5;

/// Cap on the number of series terms (convergence needs ≈ 18 at SERIES_THETA).
pub(crate) const SERIES_MAX_TERMS: usize = 60;

/// Power series of the Qd integral on one base step h:
/// Qd(h) = Σ_{k≥0} h^{k+1}/(k+1)! · L^k(W), L(X) = F X + X Fᵀ.
/// `max_terms` = Some(4) gives Farrell's (4.119) truncation; None sums to convergence, judged
/// entrywise on the covariance scale |term_ij| ≤ 2⁻⁵⁶ √(S_ii S_jj).
pub(crate) fn qd_series(f: &Dense, w: &Dense, h: f64, max_terms: Option<usize>) -> Dense {
    let n = f.rows();
    let mut sum = w.clone();
    sum.scale(h);
    let mut term = sum.clone();
    let mut ft = Dense::zeros(n, n);
    let limit = max_terms.unwrap_or(SERIES_MAX_TERMS);
    for k in 1..limit {
        // term_k = h/(k+1) · (F term + (F term)ᵀ); term is symmetric.
        Dense::matmul_into(&mut ft, f, &term);
        let c = h / (k as f64 + 1.0);
        for i in 0..n {
            for j in 0..=i {
                let v = c * (ft[(i, j)] + ft[(j, i)]);
                term[(i, j)] = v;
                term[(j, i)] = v;
            }
        }
        sum.axpy(1.0, &term);
        if max_terms.is_none() && series_converged(&term, &sum) {
            break;
        }
    }
    sum
}

pub(crate) fn series_converged(term: &Dense, sum: &Dense) -> bool {
    let n = sum.rows();
    const TOL: f64 = 1.0 / (1u64 << 56) as f64;
    for i in 0..n {
        for j in 0..n {
            let t = term[(i, j)].abs();
            if t == 0.0 {
                continue;
            }
            let scale = (sum[(i, i)].abs() * sum[(j, j)].abs()).sqrt();
            // A NaN term (overflow) never counts as converged.
            if t.is_nan() || t > TOL * scale {
                return false;
            }
        }
    }
    true
}

/// Number of doubling levels the series path needs for ‖F_b‖₁·T.
pub(crate) fn doubling_levels(fb_norm_t: f64) -> u32 {
    if fb_norm_t <= SERIES_THETA {
        0
    } else {
        (fb_norm_t / SERIES_THETA).log2().ceil().clamp(0.0, 1100.0) as u32
    }
}

/// Qd by the balanced series on T/2ˢ followed by s doublings; returns (Qd, s).
pub(crate) fn doubling_dense(f: &Dense, w: &Dense, t: f64) -> (Dense, u32) {
    let n = f.rows();
    // Balance F by powers of two (exact): Qd = D Qd_b D with F_b = D⁻¹FD, W_b = D⁻¹WD⁻¹.
    // covrel is invariant under D, so accuracy in balanced coordinates is accuracy in ours.
    let d = balance(f);
    let fb = Dense::from_fn(n, n, |i, j| f[(i, j)] * d[j] / d[i]);
    let wb = Dense::from_fn(n, n, |i, j| w[(i, j)] / (d[i] * d[j]));
    let s = doubling_levels(fb.norm1() * t);
    let h = t * 2f64.powi(-(s as i32));
    let mut q = qd_series(&fb, &wb, h, None);
    let mut a = Dense::zeros(n, n);
    for level in 0..s {
        // Φ at this level from expm (not by squaring the previous one), as in the reference.
        let hl = h * 2f64.powi(level as i32);
        for (dst, src) in a.data_mut().iter_mut().zip(fb.data()) {
            *dst = src * hl;
        }
        let phi = expm_dense(&a);
        let add = Dense::sandwich(&phi, &q);
        q.axpy(1.0, &add);
    }
    let mut qd = Dense::from_fn(n, n, |i, j| q[(i, j)] * d[i] * d[j]);
    qd.symmetrize();
    (qd, s)
}

/// Van Loan (4.113–4.116): Υ = e^Ξ, Ξ = [[−F, W], [0, Fᵀ]]·T, Qd = Φ·Υ₁₂ with Φ = e^{FT}.
pub(crate) fn van_loan_dense(f: &Dense, w: &Dense, t: f64, phi: &Dense) -> Dense {
    let n = f.rows();
    let xi = Dense::from_fn(2 * n, 2 * n, |i, j| match (i < n, j < n) {
        (true, true) => -f[(i, j)] * t,
        (true, false) => w[(i, j - n)] * t,
        (false, true) => 0.0,
        (false, false) => f[(j - n, i - n)] * t,
    });
    let ups = expm_dense(&xi);
    let u12 = Dense::from_fn(n, n, |i, j| ups[(i, j + n)]);
    let mut qd = Dense::matmul(phi, &u12);
    qd.symmetrize();
    qd
}

/// How the exact Qd of a step is computed.
///
/// # Choice (measured, see `docs/models.md`)
/// The doubling path sums positive semi-definite terms only, so its error stays at a few units
/// of roundoff on the covariance scale for stable, unstable, stiff, non-normal and long steps
/// alike; Van Loan's error grows with ‖e^{−FT}‖·‖e^{FT}‖ (the product Φ·Υ₁₂ cancels e^{−FT}) and
/// with the squarings of a 2n×2n exponential. Measured against 60-digit and double-double
/// references: doubling ≤ 7e-15 covariance-scaled on every case (golden and stress); Van Loan
/// is within 1e-15 of it on the benign cases, ~1000× worse on a 5000 s Schuler step (9e-13),
/// garbage (6e4) on a stiff non-normal F and overflows when fast modes meet a long step.
/// Doubling is also about twice as fast (n×n instead of 2n×2n products). So [`ExactChoice::Auto`] always takes it; no
/// threshold on ‖FT‖ has to be tuned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExactChoice {
    /// The engine's choice (see above).
    Auto,
    /// Force Van Loan (for comparisons and the audit).
    VanLoan,
    /// Force the series + doubling path.
    Doubling,
}

/// Exact Qd of one step of length `dt_s` for constant F and W = GQGᵀ, with the path used.
/// `phi` must be e^{F·dt_s} (used by Van Loan). No structural masking here.
pub(crate) fn exact_dense(
    f: &Dense,
    w: &Dense,
    dt_s: f64,
    phi: &Dense,
    choice: ExactChoice,
) -> (Dense, ExactPath) {
    match choice {
        ExactChoice::VanLoan => (van_loan_dense(f, w, dt_s, phi), ExactPath::VanLoan),
        ExactChoice::Auto | ExactChoice::Doubling => {
            let (qd, levels) = doubling_dense(f, w, dt_s);
            (qd, ExactPath::Doubling { levels })
        }
    }
}

/// Φ = e^{F·dt_s} and the exact Qd = ∫₀^dt e^{Fs} W e^{Fᵀs} ds of one step (constant F), with
/// structural zeros exact and Qd exactly symmetric; `choice` selects the path (see
/// [`ExactChoice`]).
pub fn exact_qd(
    f: MatRef<'_, f64>,
    w: MatRef<'_, f64>,
    dt_s: f64,
    choice: ExactChoice,
) -> (Mat<f64>, Mat<f64>, ExactPath) {
    let (fd, wd) = (Dense::from_mat(f), Dense::from_mat(w));
    let structure = Structure::new(f.nrows(), |i, k| f[(i, k)] != 0.0, w);
    let mut phi = expm_scaled(&fd, dt_s);
    structure.mask_phi(&mut phi);
    let (mut qd, path) = exact_dense(&fd, &wd, dt_s, &phi, choice);
    structure.mask_qd(&mut qd);
    (phi.to_mat(), qd.to_mat(), path)
}

/// Van Loan's Qd (4.113–4.116) with Φ = expm(F·dt_s), structural zeros exact.
pub fn van_loan_qd(f: MatRef<'_, f64>, w: MatRef<'_, f64>, dt_s: f64) -> Mat<f64> {
    exact_qd(f, w, dt_s, ExactChoice::VanLoan).1
}

/// Qd by the balanced series on dt/2ˢ plus s doublings; returns (Qd, s). Structural zeros exact.
pub fn doubling_qd(f: MatRef<'_, f64>, w: MatRef<'_, f64>, dt_s: f64) -> (Mat<f64>, u32) {
    let (_, qd, path) = exact_qd(f, w, dt_s, ExactChoice::Doubling);
    let ExactPath::Doubling { levels } = path else {
        unreachable!()
    };
    (qd, levels)
}

/// Farrell (4.119): Qd ≈ Σ_{k=0}^{3} T^{k+1}/(k+1)! L^k(W), L(X) = FX + XFᵀ — the Taylor
/// series to 4th order in T. Audit only: for a chain of c integrators the series is exact only
/// from order 2c − 1, so it misses the gyro→position T⁵ term of the INS.
pub fn taylor_qd(f: MatRef<'_, f64>, w: MatRef<'_, f64>, dt_s: f64) -> Mat<f64> {
    let mut qd = qd_series(&Dense::from_mat(f), &Dense::from_mat(w), dt_s, Some(4));
    qd.symmetrize();
    qd.to_mat()
}

/// Farrell (4.111): Qd ≈ G Q Gᵀ T. Audit only: ignores the correlations built up within a step.
pub fn first_order_qd(w: MatRef<'_, f64>, dt_s: f64) -> Mat<f64> {
    let mut qd = Dense::from_mat(w);
    qd.scale(dt_s);
    qd.symmetrize();
    qd.to_mat()
}

/// e^{F t} without forming F t in a faer matrix.
pub(crate) fn expm_scaled(f: &Dense, t: f64) -> Dense {
    let mut a = f.clone();
    a.scale(t);
    expm_dense(&a)
}

/// Γ = ∫₀ᵀ e^{Fs} ds · B (zero-order hold), the top-right block of
/// exp([[F, B], [0, 0]]·T).
///
/// The columns of B are first scaled by powers of two (exact) so that ‖b_j‖₁·T is not larger than
/// max(‖F T‖₁, 1): a large B would otherwise inflate the norm of the augmented matrix and with it
/// the number of squarings. Γ is linear in B, so the scaling is undone exactly afterwards.
pub fn input_gamma(f: MatRef<'_, f64>, b: MatRef<'_, f64>, dt_s: f64) -> Mat<f64> {
    let fd = Dense::from_mat(f);
    let bd = Dense::from_mat(b);
    let structure = Structure::new(
        f.nrows(),
        |i, k| f[(i, k)] != 0.0,
        Mat::<f64>::zeros(f.nrows(), f.nrows()).as_ref(),
    );
    let mut g = gamma_dense(&fd, &bd, dt_s);
    structure.mask_gamma(&mut g, &bd);
    g.to_mat()
}

pub(crate) fn gamma_dense(f: &Dense, b: &Dense, t: f64) -> Dense {
    let n = f.rows();
    let l = b.cols();
    let target = f.norm1().max(1.0 / t);
    let scales: Vec<f64> = (0..l)
        .map(|c| {
            let norm: f64 = (0..n).map(|i| b[(i, c)].abs()).sum();
            if norm > target && norm.is_finite() {
                2f64.powi((norm / target).log2().ceil() as i32)
            } else {
                1.0
            }
        })
        .collect();
    let aug = Dense::from_fn(n + l, n + l, |i, j| {
        if i < n && j < n {
            f[(i, j)] * t
        } else if i < n {
            b[(i, j - n)] / scales[j - n] * t
        } else {
            0.0
        }
    });
    let e = expm_dense(&aug);
    Dense::from_fn(n, l, |i, c| e[(i, n + c)] * scales[c])
}
