//! Exact discretization of a [`LinearModel`] on a [`TimeGrid`] (SPEC §1.2, Farrell 4.103–4.119).
//!
//! Owns Φ_k, Qd_k, the sampling factor L_k (L Lᵀ = Qd_k) and the known-input increment Γ_k u_k
//! for every step, computed once and shared by the analytic propagator and the simulator, so both
//! use the *same* matrices. No sampling and no I/O here. The steps of a time-varying model are
//! independent and are computed in parallel on the ambient rayon pool (the caller's pool when it
//! `install`s one); they are merged in step order, so the result is bit for bit that of a serial
//! loop, whatever the number of threads.
//!
//! # Algorithm
//! Per step of length T (or per sub-step h = T/m of a time-varying model, F held at the left
//! end or midpoint of the sub-step and the sub-steps chained by Φ ← Φ_i Φ, Qd ← Φ_i Qd Φ_iᵀ + Qd_i,
//! Farrell 4.107):
//! - Φ = e^{FT} from [`expm`](crate::linalg::expm) directly (never from the Van Loan block).
//! - Qd = ∫₀ᵀ e^{Fs} W e^{Fᵀs} ds with W = G Q Gᵀ (4.110), by one of two exact paths:
//!   [`doubling_qd`] (balanced power series on T/2ˢ, then s doublings
//!   Qd ← Qd + Φ_h Qd Φ_hᵀ with Φ_h from expm at each level) or [`van_loan_qd`] (4.113–4.116).
//!   [`exact_qd`] picks the path; see its documentation and `docs/models.md` for the measured
//!   reasons.
//! - [`taylor_qd`] (4.119, terms to T⁴) and [`first_order_qd`] (GQGᵀT, 4.111) for the audit.
//! - Γ = ∫₀ᵀ e^{Fs} ds B from an augmented exponential ([`input_gamma`]).
//! - Structural zeros are exact: [`Structure`] computes by graph reachability which entries of
//!   Φ, Qd, Γ and P can be nonzero, and everything else is set to exactly 0.
//! - L_k = [`psd_factor`](crate::linalg::psd_factor)(Qd_k).

use faer::{Mat, MatRef};
use rayon::prelude::*;

use crate::error::NumericalError;
use crate::linalg::{Dense, balance, expm_dense, psd_factor_dense};
use crate::model::{Evaluate, LinearModel, TimeGrid};

/// How Qd is computed (`--qd`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QdMethod {
    /// Van Loan, or the robust doubling path when the step is stiff or long (chosen automatically).
    Exact,
    /// Taylor series to 4th order in T (4.119): audit only.
    Taylor,
    /// Qd ≈ G Q Gᵀ T (4.111): audit only.
    FirstOrder,
}

impl QdMethod {
    pub fn as_str(&self) -> &'static str {
        match self {
            QdMethod::Exact => "exact",
            QdMethod::Taylor => "taylor",
            QdMethod::FirstOrder => "first-order",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "exact" => Some(QdMethod::Exact),
            "taylor" => Some(QdMethod::Taylor),
            "first-order" | "first_order" => Some(QdMethod::FirstOrder),
            _ => None,
        }
    }
}

/// The algorithm the exact path actually used (reported to the user and logged as `qd_method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExactPath {
    VanLoan,
    /// Taylor on T/2^levels then doubling with Φ from expm at each level.
    Doubling {
        levels: u32,
    },
}

/// Matrices of one step k → k+1.
#[derive(Debug, Clone)]
pub struct Step {
    pub phi: Mat<f64>,
    pub qd: Mat<f64>,
    /// n × n factor with L Lᵀ = Qd (zero columns where Qd is rank deficient).
    pub factor: Mat<f64>,
}

/// What was done, for reports and logs.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscretizationReport {
    pub method: QdMethod,
    /// Paths used by the exact method over the steps (e.g. Van Loan for all).
    pub paths: Vec<ExactPath>,
    /// A one-line human description, e.g. "exact (Van Loan), 1 substep, F at left end".
    pub description: String,
}

/// Φ_k, Qd_k, L_k and Γ_k u_k for every step of a grid.
#[derive(Debug, Clone)]
pub struct DiscreteModel {
    n: usize,
    n_steps: usize,
    /// One entry when the model is LTI (shared by every step), else one per step.
    steps: Vec<Step>,
    /// Γ_k u_k per step when there is a known input.
    input: Option<Vec<Vec<f64>>>,
    report: DiscretizationReport,
}

impl DiscreteModel {
    /// Discretizes `model` on `grid` with `method`.
    ///
    /// An LTI model gets one [`Step`] shared by all steps (sub-steps do not change an exact LTI
    /// step; they only refine how a known input is sampled). A time-varying model gets one step
    /// per grid step, each the chain of `grid.substeps()` sub-steps with F held at
    /// `grid.evaluate()`. A known input u is sampled at the same points (the left end or the
    /// midpoint of each sub-step) and held over the sub-step (zero-order hold). The report lists
    /// each distinct exact path once, in order of first use.
    ///
    /// # Errors
    /// A non-finite Φ or Qd (the model grows by more than ~e^709 over a step), or a Qd that is
    /// significantly indefinite (only possible with the audit methods' truncated series — the
    /// exact paths sum positive semi-definite terms).
    pub fn new(
        model: &LinearModel,
        grid: &TimeGrid,
        method: QdMethod,
    ) -> Result<Self, NumericalError> {
        discretize(model, grid, method)
    }

    /// Assembles a discrete model from given matrices (tests and mutations). `steps` has one
    /// entry (LTI) or `n_steps` entries.
    pub fn from_parts(
        n_steps: usize,
        steps: Vec<Step>,
        input: Option<Vec<Vec<f64>>>,
        report: DiscretizationReport,
    ) -> Self {
        assert!(!steps.is_empty() && (steps.len() == 1 || steps.len() == n_steps));
        let n = steps[0].phi.nrows();
        DiscreteModel {
            n,
            n_steps,
            steps,
            input,
            report,
        }
    }

    pub fn n(&self) -> usize {
        self.n
    }
    /// Number of steps K (epochs 0..=K).
    pub fn n_steps(&self) -> usize {
        self.n_steps
    }
    /// True when every step shares one Φ, Qd, L.
    pub fn is_constant(&self) -> bool {
        self.steps.len() == 1
    }
    /// Matrices of step k (k → k+1), k < n_steps.
    pub fn step(&self, k: usize) -> &Step {
        debug_assert!(k < self.n_steps);
        if self.steps.len() == 1 {
            &self.steps[0]
        } else {
            &self.steps[k]
        }
    }
    /// Γ_k u_k of step k, None without a known input.
    pub fn input(&self, k: usize) -> Option<&[f64]> {
        self.input.as_ref().map(|v| v[k].as_slice())
    }
    /// What was done, for reports and logs.
    pub fn report(&self) -> &DiscretizationReport {
        &self.report
    }

    /// The one-step innovations w = x_{k+1} − Φ_k x_k − Γ_k u_k of runs given as rows of n
    /// states (`xk`, `xk1`: runs × n row-major, the same runs in the same order); under the
    /// model each w is N(0, Qd_k). Returns runs × n values.
    pub fn innovations(&self, k: usize, xk: &[f64], xk1: &[f64]) -> Vec<f64> {
        let n = self.n;
        assert_eq!(
            xk.len(),
            xk1.len(),
            "innovations: x_k and x_k+1 differ in length"
        );
        let phi = Dense::from_mat(self.step(k).phi.as_ref());
        let phi = phi.data();
        let input = self.input(k);
        let mut w = Vec::with_capacity(xk.len());
        for (a, b) in xk.chunks_exact(n).zip(xk1.chunks_exact(n)) {
            for i in 0..n {
                let row = &phi[i * n..(i + 1) * n];
                let predicted: f64 = row.iter().zip(a).map(|(p, x)| p * x).sum();
                w.push(b[i] - predicted - input.map_or(0.0, |g| g[i]));
            }
        }
        w
    }

    /// The magnitude on which rounding of x (or of its text) acts in each innovation
    /// component: w_i is the difference of x_{k+1,i} and Σ_j Φ_ij x_{k,j}, so its rounding
    /// scales with |x_{k+1,i}| + Σ_j |Φ_ij x_{k,j}|; `magnitude_k[j]`, `magnitude_k1[i]` stand
    /// for |x| (e.g. |μ| + σ).
    pub fn innovation_scale(
        &self,
        k: usize,
        magnitude_k: &[f64],
        magnitude_k1: &[f64],
    ) -> Vec<f64> {
        let n = self.n;
        let phi = Dense::from_mat(self.step(k).phi.as_ref());
        let phi = phi.data();
        (0..n)
            .map(|i| {
                let row = &phi[i * n..(i + 1) * n];
                let predicted: f64 = (0..n).map(|j| row[j].abs() * magnitude_k[j]).sum();
                magnitude_k1[i] + predicted
            })
            .collect()
    }
}

// ------------------------------------------------------------------------------------------------
// Structural zeros
// ------------------------------------------------------------------------------------------------

/// Which entries of Φ, Qd (and P, Γ) can be nonzero, decided by graph reachability — exactly,
/// not by a tolerance (SPEC §1.2).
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
        let w = gqgt_exact(model);
        Structure::new(n, |i, k| fpat[i * n + k], w.to_mat().as_ref())
    }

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
fn congruence_pattern(n: usize, reach: &[bool], a: &[bool]) -> Vec<bool> {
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
fn gqgt_exact(model: &LinearModel) -> Dense {
    let g = Dense::from_mat(model.g().as_ref());
    let q = Dense::from_mat(model.q().as_ref());
    let gq = Dense::matmul(&g, &q);
    let mut w = Dense::zeros(g.rows(), g.rows());
    Dense::matmul_bt_into(&mut w, &gq, &g);
    w.symmetrize();
    w
}

// ------------------------------------------------------------------------------------------------
// Qd algorithms
// ------------------------------------------------------------------------------------------------

/// The base step of the series path has ‖F_b h‖₁ ≤ SERIES_THETA (F_b balanced). The series
/// terms then shrink at least like 1/(k+1)! (‖L‖ ≤ 2‖F_b‖, L(X) = FX + XFᵀ), so ~18 terms reach
/// the unit roundoff, and e^{−F_b h} stays below e^{1/2}: no cancellation in the sum.
const SERIES_THETA: f64 = 0.5;

/// Cap on the number of series terms (convergence needs ≈ 18 at SERIES_THETA).
const SERIES_MAX_TERMS: usize = 60;

/// Power series of the Qd integral on one base step h:
/// Qd(h) = Σ_{k≥0} h^{k+1}/(k+1)! · L^k(W), L(X) = F X + X Fᵀ.
/// `max_terms` = Some(4) gives Farrell's (4.119) truncation; None sums to convergence, judged
/// entrywise on the covariance scale |term_ij| ≤ 2⁻⁵⁶ √(S_ii S_jj).
fn qd_series(f: &Dense, w: &Dense, h: f64, max_terms: Option<usize>) -> Dense {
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

fn series_converged(term: &Dense, sum: &Dense) -> bool {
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
fn doubling_levels(fb_norm_t: f64) -> u32 {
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
fn expm_scaled(f: &Dense, t: f64) -> Dense {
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

// ------------------------------------------------------------------------------------------------
// The discretization driver
// ------------------------------------------------------------------------------------------------

/// One (sub-)step with constant F: Φ and Qd by `method`, not yet masked.
struct Piece {
    phi: Dense,
    qd: Dense,
    path: Option<ExactPath>,
}

fn piece(f: &Dense, w: &Dense, h: f64, method: QdMethod) -> Piece {
    let phi = expm_scaled(f, h);
    match method {
        QdMethod::Exact => {
            let (qd, path) = exact_dense(f, w, h, &phi, ExactChoice::Auto);
            Piece {
                phi,
                qd,
                path: Some(path),
            }
        }
        QdMethod::Taylor => {
            let qd = qd_series(f, w, h, Some(4));
            Piece {
                phi,
                qd,
                path: None,
            }
        }
        QdMethod::FirstOrder => {
            let mut qd = w.clone();
            qd.scale(h);
            Piece {
                phi,
                qd,
                path: None,
            }
        }
    }
}

/// Fills `f` with F(t) = F0 + Σ scale·profile(t).
fn fill_f(model: &LinearModel, f0: &Dense, t: f64, f: &mut Dense) {
    f.data_mut().copy_from_slice(f0.data());
    for e in model.f_varying() {
        f[(e.row, e.col)] += e.scale * e.profile.eval(t);
    }
}

fn push_path(paths: &mut Vec<ExactPath>, p: Option<ExactPath>) {
    if let Some(p) = p
        && !paths.contains(&p)
    {
        paths.push(p);
    }
}

fn check_finite(k: usize, what: &str, a: &Dense, h: f64, f: &Dense) -> Result<(), NumericalError> {
    if a.is_finite() {
        Ok(())
    } else {
        Err(NumericalError::new(
            format!("discretization step {k}"),
            format!(
                "{what} is not finite (‖F·h‖₁ = {:.3e} over h = {h} s): the model grows beyond \
                 double range within one step",
                f.norm1() * h
            ),
        ))
    }
}

/// The factor of a Qd; the audit methods' truncated Qd may be indefinite, then the factor of its
/// positive part is used and the report says so.
fn factor_of(
    qd: &Dense,
    method: QdMethod,
    k: usize,
    notes: &mut Vec<String>,
) -> Result<Dense, NumericalError> {
    match psd_factor_dense(qd) {
        Ok(l) => Ok(l),
        Err(e) if method == QdMethod::Exact => Err(NumericalError::new(
            format!("discretization step {k}"),
            format!("exact Qd is not positive semi-definite: {}", e.reason),
        )),
        Err(e) => {
            if notes.is_empty() {
                notes.push(format!(
                    "{} Qd is not positive semi-definite from step {k} on ({}); sampling uses its \
                     positive part",
                    method.as_str(),
                    e.reason
                ));
            }
            Ok(crate::linalg::psd_part_factor(qd))
        }
    }
}

/// One time-varying step: its matrices, the exact paths it used (distinct, in order of use) and
/// the note its factor produced, if any.
type StepResult = Result<(Step, Vec<ExactPath>, Option<String>), NumericalError>;

/// Fewest steps a rayon task of the time-varying discretization takes (a step costs a few µs).
const PAR_MIN_STEPS: usize = 64;

fn discretize(
    model: &LinearModel,
    grid: &TimeGrid,
    method: QdMethod,
) -> Result<DiscreteModel, NumericalError> {
    let n = model.n();
    let n_steps = grid.steps();
    let dt = grid.dt_s();
    let m = grid.substeps();
    let h = dt / m as f64;
    let offset = match grid.evaluate() {
        Evaluate::Left => 0.0,
        Evaluate::Midpoint => 0.5,
    };
    let structure = Structure::of_model(model);
    let w = gqgt_exact(model);
    let f0 = Dense::from_mat(model.f0().as_ref());
    let mut paths = Vec::new();
    let mut notes = Vec::new();

    let finish = |mut phi: Dense, mut qd: Dense, k: usize, notes: &mut Vec<String>| {
        structure.mask_phi(&mut phi);
        qd.symmetrize();
        structure.mask_qd(&mut qd);
        let factor = factor_of(&qd, method, k, notes)?;
        Ok::<Step, NumericalError>(Step {
            phi: phi.to_mat(),
            qd: qd.to_mat(),
            factor: factor.to_mat(),
        })
    };

    let steps = if !model.is_time_varying() {
        let p = piece(&f0, &w, dt, method);
        check_finite(0, "Φ", &p.phi, dt, &f0)?;
        check_finite(0, "Qd", &p.qd, dt, &f0)?;
        push_path(&mut paths, p.path);
        vec![finish(p.phi, p.qd, 0, &mut notes)?]
    } else {
        // Every step depends only on k: compute them in parallel on the ambient rayon pool, then
        // merge in step order, so the paths (in order of first use), the first note and the first
        // error (smallest k) are those of the serial loop over k.
        let one_step = |f: &mut Dense, tmp: &mut Dense, k: usize| -> StepResult {
            let tk = grid.time(k);
            let mut local_paths = Vec::new();
            let mut local_notes = Vec::new();
            let mut chain: Option<(Dense, Dense)> = None;
            for i in 0..m {
                fill_f(model, &f0, tk + (i as f64 + offset) * h, f);
                let p = piece(f, &w, h, method);
                check_finite(k, "Φ", &p.phi, h, f)?;
                check_finite(k, "Qd", &p.qd, h, f)?;
                push_path(&mut local_paths, p.path);
                chain = Some(match chain {
                    None => (p.phi, p.qd),
                    Some((mut phi, qd)) => {
                        Dense::matmul_into(tmp, &p.phi, &phi);
                        std::mem::swap(&mut phi, tmp);
                        let mut next = Dense::sandwich(&p.phi, &qd);
                        next.axpy(1.0, &p.qd);
                        (phi, next)
                    }
                });
            }
            let (phi, qd) = chain.unwrap_or_else(|| (Dense::identity(n), Dense::zeros(n, n)));
            check_finite(k, "Φ", &phi, dt, f)?;
            check_finite(k, "Qd", &qd, dt, f)?;
            let step = finish(phi, qd, k, &mut local_notes)?;
            Ok((step, local_paths, local_notes.pop()))
        };
        // The smallest step known to have failed: later steps are not computed (the merge
        // below stops at the first error in step order, which is at or before it).
        let failed = std::sync::atomic::AtomicUsize::new(usize::MAX);
        let results: Vec<StepResult> = (0..n_steps)
            .into_par_iter()
            .with_min_len(PAR_MIN_STEPS)
            .map_init(
                || (f0.clone(), Dense::zeros(n, n)),
                |(f, tmp), k| {
                    use std::sync::atomic::Ordering::Relaxed;
                    if k > failed.load(Relaxed) {
                        return Err(NumericalError::new(
                            format!("step {k}"),
                            "not computed: an earlier step failed",
                        ));
                    }
                    let r = one_step(f, tmp, k);
                    if r.is_err() {
                        failed.fetch_min(k, Relaxed);
                    }
                    r
                },
            )
            .collect();
        let mut steps = Vec::with_capacity(n_steps);
        for r in results {
            let (step, local_paths, note) = r?;
            for p in local_paths {
                push_path(&mut paths, Some(p));
            }
            if notes.is_empty()
                && let Some(note) = note
            {
                notes.push(note);
            }
            steps.push(step);
        }
        steps
    };

    let input = match model.input() {
        None => None,
        Some(inp) => Some(input_increments(model, grid, &structure, &inp.b)?),
    };

    let path_text = match method {
        QdMethod::Exact => {
            let names: Vec<String> = paths
                .iter()
                .map(|p| match p {
                    ExactPath::VanLoan => "Van Loan".to_string(),
                    ExactPath::Doubling { levels: 0 } => "series".to_string(),
                    ExactPath::Doubling { levels: 1 } => "series + 1 doubling".to_string(),
                    ExactPath::Doubling { levels } => format!("series + {levels} doublings"),
                })
                .collect();
            format!("exact ({})", names.join(", "))
        }
        QdMethod::Taylor => "taylor (4.119, to T^4)".to_string(),
        QdMethod::FirstOrder => "first-order (GQG^T T, 4.111)".to_string(),
    };
    let mut description = if model.is_time_varying() {
        format!(
            "{path_text}, {m} substep{}, F at {}",
            if m == 1 { "" } else { "s" },
            match grid.evaluate() {
                Evaluate::Left => "left end",
                Evaluate::Midpoint => "midpoint",
            }
        )
    } else {
        format!("{path_text}, LTI")
    };
    for note in &notes {
        description.push_str("; ");
        description.push_str(note);
    }
    Ok(DiscreteModel {
        n,
        n_steps,
        steps,
        input,
        report: DiscretizationReport {
            method,
            paths,
            description,
        },
    })
}

/// Γ_k u_k for every step: over each sub-step i of step k, u is evaluated at the sub-step's
/// evaluation point (left end or midpoint, as F) and held, and the increments are chained,
/// g ← Φ_i g + Γ_i u_i.
fn input_increments(
    model: &LinearModel,
    grid: &TimeGrid,
    structure: &Structure,
    b: &Mat<f64>,
) -> Result<Vec<Vec<f64>>, NumericalError> {
    let n = model.n();
    let bd = Dense::from_mat(b.as_ref());
    let l = bd.cols();
    let m = grid.substeps();
    let h = grid.dt_s() / m as f64;
    let offset = match grid.evaluate() {
        Evaluate::Left => 0.0,
        Evaluate::Midpoint => 0.5,
    };
    let f0 = Dense::from_mat(model.f0().as_ref());
    let lti = !model.is_time_varying();
    let mut f = f0.clone();
    let mut cached: Option<(Dense, Dense)> = None;
    let mut out = Vec::with_capacity(grid.steps());
    let mut u = vec![0.0; l];
    for k in 0..grid.steps() {
        let tk = grid.time(k);
        let mut g = vec![0.0; n];
        for i in 0..m {
            let te = tk + (i as f64 + offset) * h;
            let (phi_i, gamma_i) = if lti {
                &*cached.get_or_insert_with(|| {
                    let mut phi = expm_scaled(&f0, h);
                    structure.mask_phi(&mut phi);
                    let mut gamma = gamma_dense(&f0, &bd, h);
                    structure.mask_gamma(&mut gamma, &bd);
                    (phi, gamma)
                })
            } else {
                fill_f(model, &f0, te, &mut f);
                let mut phi = expm_scaled(&f, h);
                structure.mask_phi(&mut phi);
                let mut gamma = gamma_dense(&f, &bd, h);
                structure.mask_gamma(&mut gamma, &bd);
                cached = Some((phi, gamma));
                cached.as_ref().unwrap()
            };
            if !gamma_i.is_finite() {
                return Err(NumericalError::new(
                    format!("discretization step {k}"),
                    "the input matrix Γ is not finite",
                ));
            }
            if let Some(inp) = model.input() {
                for (c, p) in inp.u.iter().enumerate() {
                    u[c] = p.eval(te);
                }
            }
            let mut next = vec![0.0; n];
            for r in 0..n {
                let mut s = 0.0;
                if i > 0 {
                    for c in 0..n {
                        s += phi_i[(r, c)] * g[c];
                    }
                }
                for c in 0..l {
                    s += gamma_i[(r, c)] * u[c];
                }
                next[r] = s;
            }
            g = next;
        }
        out.push(g);
    }
    Ok(out)
}
