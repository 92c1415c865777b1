//! [`Discretizer`]: the matrices of any range of steps, computed when they are needed.
//!
//! Owns the per-step driver of the discretization — F(t) at the sub-steps, the choice of path
//! per sub-step, the chaining of sub-steps, structural masking, the sampling factor, the known
//! input increment — and hands the steps k0 … k1 − 1 out as one [`Segment`], so a long run keeps
//! only the steps it is working on (`docs/models.md` §5). The steps of a segment are independent
//! and are computed in parallel on the ambient rayon pool, each into its own slot: the result
//! does not depend on the pool (bit for bit, tested). No sampling, no I/O.
//!
//! # Paths
//! - An LTI model has one step, computed once by [`Discretizer::new`] exactly as
//!   [`super::exact`] describes (expm, series + doubling; eigen-route factor).
//! - A time-varying model's exact sub-steps take the short-step series of
//!   [`super::short_step`] when ‖F(t) h‖₁ allows at most a few squarings, and the balanced
//!   series + doubling otherwise; its factor is the semidefinite Cholesky
//!   ([`crate::linalg::cholesky_semidefinite`]), a few hundred flops instead of an
//!   eigendecomposition.
//! - The audit methods (`taylor`, `first-order`) take the dense path of every sub-step.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use super::exact::{ExactChoice, exact_dense, expm_scaled, gamma_dense, qd_series};
use super::short_step::{ShortStep, SparseF, Workspace, short_step, squarings};
use super::structure::{Structure, gqgt_exact};
use super::{DiscretizationReport, ExactPath, QdMethod};
use crate::error::NumericalError;
use crate::linalg::{Dense, cholesky_semidefinite_into, psd_factor_dense, psd_part_factor};
use crate::model::{Evaluate, LinearModel, TimeGrid};

/// One step's output slices, as the parallel loop hands them out: (index, ((Φ, Qd), (L, Γ))).
type StepSlices<'a> = (
    usize,
    (
        (&'a mut [f64], &'a mut [f64]),
        (&'a mut [f64], &'a mut [f64]),
    ),
);

/// Fewest steps a rayon task of a segment takes (a step costs a few µs).
const PAR_MIN_STEPS: usize = 64;

/// The matrices of one step, row-major n × n each.
#[derive(Debug, Clone, PartialEq)]
pub struct StepData {
    /// Φ_k.
    pub phi: Vec<f64>,
    /// Qd_k (exactly symmetric).
    pub qd: Vec<f64>,
    /// L_k with L_k L_kᵀ = Qd_k (zero columns where Qd_k is rank deficient).
    pub factor: Vec<f64>,
}

/// A borrowed view of step k: Φ_k, Qd_k, L_k (row-major n × n) and Γ_k u_k.
#[derive(Debug, Clone, Copy)]
pub struct StepRef<'a> {
    /// Φ_k.
    pub phi: &'a [f64],
    /// Qd_k.
    pub qd: &'a [f64],
    /// L_k.
    pub factor: &'a [f64],
    /// Γ_k u_k (n values), None without a known input.
    pub input: Option<&'a [f64]>,
}

/// The matrices of the steps k0 … k0 + len − 1 (step k maps epoch k to epoch k + 1).
#[derive(Debug, Clone)]
pub struct Segment {
    k0: usize,
    len: usize,
    n: usize,
    /// The one step of an LTI model, shared by every step.
    lti: Option<Arc<StepData>>,
    /// Time-varying: Φ, Qd, L of every step, n² each, step after step.
    phi: Vec<f64>,
    qd: Vec<f64>,
    factor: Vec<f64>,
    /// Γ_k u_k of every step, n each, with a known input.
    input: Option<Vec<f64>>,
}

impl Segment {
    /// A segment from its parts (`lti` for an LTI model, else `len` steps in `phi`, `qd`,
    /// `factor`).
    pub(crate) fn from_parts(
        k0: usize,
        len: usize,
        n: usize,
        lti: Option<Arc<StepData>>,
        steps: (Vec<f64>, Vec<f64>, Vec<f64>),
        input: Option<Vec<f64>>,
    ) -> Segment {
        let (phi, qd, factor) = steps;
        let nn = n * n;
        assert!(lti.is_some() || (phi.len() == len * nn && qd.len() == phi.len()));
        assert!(lti.is_some() || factor.len() == phi.len());
        assert!(input.as_ref().is_none_or(|g| g.len() == len * n));
        Segment {
            k0,
            len,
            n,
            lti,
            phi,
            qd,
            factor,
            input,
        }
    }

    /// The first step k0.
    pub fn k0(&self) -> usize {
        self.k0
    }
    /// One past the last step.
    pub fn k1(&self) -> usize {
        self.k0 + self.len
    }
    /// The number of steps.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True for a segment of no steps.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// The number of states.
    pub fn n(&self) -> usize {
        self.n
    }
    /// True when every step is the same (an LTI model).
    pub fn is_constant(&self) -> bool {
        self.lti.is_some()
    }

    /// The one step of an LTI model (without its input), None for a time-varying one.
    pub fn lti_step(&self) -> Option<StepRef<'_>> {
        self.lti.as_ref().map(|s| StepRef {
            phi: &s.phi,
            qd: &s.qd,
            factor: &s.factor,
            input: None,
        })
    }

    /// Step k (absolute index, k0 ≤ k < k1).
    pub fn step(&self, k: usize) -> StepRef<'_> {
        assert!(
            (self.k0..self.k1()).contains(&k),
            "step {k} is not in the segment {}..{}",
            self.k0,
            self.k1()
        );
        let i = k - self.k0;
        let nn = self.n * self.n;
        let input = self
            .input
            .as_ref()
            .map(|g| &g[i * self.n..(i + 1) * self.n]);
        match &self.lti {
            Some(s) => StepRef {
                phi: &s.phi,
                qd: &s.qd,
                factor: &s.factor,
                input,
            },
            None => StepRef {
                phi: &self.phi[i * nn..(i + 1) * nn],
                qd: if self.qd.is_empty() {
                    &[]
                } else {
                    &self.qd[i * nn..(i + 1) * nn]
                },
                factor: &self.factor[i * nn..(i + 1) * nn],
                input,
            },
        }
    }

    /// Γ_k u_k of every step, n each, step after step (None without a known input).
    pub fn inputs(&self) -> Option<&[f64]> {
        self.input.as_deref()
    }

    /// The same steps with each step's matrices replaced by `f(step)` (the input kept).
    ///
    /// # Errors
    /// The first error of `f`, in step order.
    pub fn map_steps<E>(
        &self,
        mut f: impl FnMut(StepRef<'_>) -> Result<StepData, E>,
    ) -> Result<Segment, E> {
        let n = self.n;
        if let Some(lti) = self.lti_step() {
            let data = f(lti)?;
            return Ok(Segment::from_parts(
                self.k0,
                self.len,
                n,
                Some(Arc::new(data)),
                (Vec::new(), Vec::new(), Vec::new()),
                self.input.clone(),
            ));
        }
        let nn = n * n;
        let (mut phi, mut qd, mut factor) = (
            Vec::with_capacity(self.len * nn),
            Vec::with_capacity(self.len * nn),
            Vec::with_capacity(self.len * nn),
        );
        for k in self.k0..self.k1() {
            let d = f(self.step(k))?;
            phi.extend(d.phi);
            qd.extend(d.qd);
            factor.extend(d.factor);
        }
        Ok(Segment::from_parts(
            self.k0,
            self.len,
            n,
            None,
            (phi, qd, factor),
            self.input.clone(),
        ))
    }

    /// Bytes the segment holds (its per-step matrices and inputs).
    pub fn bytes(&self) -> usize {
        8 * (self.phi.len()
            + self.qd.len()
            + self.factor.len()
            + self.input.as_ref().map_or(0, Vec::len))
    }
}

/// What a segment's computation reported: the exact paths its steps took (distinct, in order
/// of first use) and the first note a step's factor produced (the audit methods'
/// positive-part fallback).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SegmentReport {
    /// The paths, in order of first use.
    pub paths: Vec<ExactPath>,
    /// The first note, with its step in the text.
    pub note: Option<String>,
}

impl SegmentReport {
    /// Adds a later segment's report (its new paths after these, its note if none yet).
    pub fn absorb(&mut self, later: &SegmentReport) {
        for &p in &later.paths {
            push_path(&mut self.paths, p);
        }
        if self.note.is_none() {
            self.note.clone_from(&later.note);
        }
    }
}

/// A known input in discretizer form.
#[derive(Debug, Clone)]
struct InputPlan {
    b: Dense,
    /// LTI: Φ and Γ of one sub-step h, masked (the same for every sub-step).
    lti: Option<(Dense, Dense)>,
}

/// The per-step source of Φ_k, Qd_k, L_k and Γ_k u_k of a model on a grid (see the module doc).
#[derive(Debug, Clone)]
pub struct Discretizer<'m> {
    model: &'m LinearModel,
    grid: TimeGrid,
    method: QdMethod,
    n: usize,
    structure: Structure,
    w: Dense,
    f0: Dense,
    sparse: Option<SparseF<'m>>,
    lti: Option<Arc<StepData>>,
    input: Option<InputPlan>,
    paths: Vec<ExactPath>,
    /// The first note a factor produced, with its step (audit methods only).
    lti_note: Option<String>,
}

/// Per-thread buffers of the time-varying steps.
#[derive(Debug, Clone)]
struct StepWork {
    f: Dense,
    vals: Vec<f64>,
    colsum: Vec<f64>,
    ws: Workspace,
    phi: Dense,
    qd: Dense,
    tmp: Dense,
    factor: Dense,
    g: Vec<f64>,
    next: Vec<f64>,
    u: Vec<f64>,
    /// W(t) of the sub-step when the noise input varies (else unused).
    wt: Dense,
    /// The paths this worker has reported (a worker's steps come in increasing order).
    seen: Vec<ExactPath>,
}

/// One sub-step's Φ, Qd (not masked), its path, and its Γ (masked) when there is an input.
struct Piece {
    phi: Dense,
    qd: Dense,
    path: Option<ExactPath>,
}

fn piece(f: &Dense, w: &Dense, h: f64, method: QdMethod) -> Piece {
    let phi = expm_scaled(f, h);
    let (qd, path) = match method {
        QdMethod::Exact => {
            let (qd, path) = exact_dense(f, w, h, &phi, ExactChoice::Auto);
            (qd, Some(path))
        }
        QdMethod::Taylor => (qd_series(f, w, h, Some(4)), None),
        QdMethod::FirstOrder => {
            let mut qd = w.clone();
            qd.scale(h);
            (qd, None)
        }
    };
    Piece { phi, qd, path }
}

fn check_finite(
    k: usize,
    what: &str,
    a: &Dense,
    norm_h: f64,
    h: f64,
) -> Result<(), NumericalError> {
    if a.is_finite() {
        Ok(())
    } else {
        Err(NumericalError::new(
            format!("discretization step {k}"),
            format!(
                "{what} is not finite (‖F·h‖₁ = {norm_h:.3e} over h = {h} s): the model grows \
                 beyond double range within one step"
            ),
        ))
    }
}

/// The eigen-route factor of a Qd (LTI steps, and every step of the audit methods): the audit
/// methods' truncated Qd may be indefinite, then the factor of its positive part is used and a
/// note says so.
fn factor_of(
    qd: &Dense,
    method: QdMethod,
    k: usize,
) -> Result<(Dense, Option<String>), NumericalError> {
    match psd_factor_dense(qd) {
        Ok(l) => Ok((l, None)),
        Err(e) if method == QdMethod::Exact => Err(NumericalError::new(
            format!("discretization step {k}"),
            format!("exact Qd is not positive semi-definite: {}", e.reason),
        )),
        Err(e) => Ok((
            psd_part_factor(qd),
            Some(format!(
                "{} Qd is not positive semi-definite from step {k} on ({}); sampling uses its \
                 positive part",
                method.as_str(),
                e.reason
            )),
        )),
    }
}

fn push_path(paths: &mut Vec<ExactPath>, p: ExactPath) {
    if !paths.contains(&p) {
        paths.push(p);
    }
}

impl<'m> Discretizer<'m> {
    /// The discretizer of `model` on `grid` with `method`. An LTI model's step is computed
    /// here; a time-varying model's paths are decided for every step in one cheap pass over
    /// F(t) (its norm only), so the report is known before any step is computed.
    ///
    /// # Errors
    /// A non-finite Φ or Qd of the LTI step, or an exact Qd that is not positive semi-definite.
    pub fn new(
        model: &'m LinearModel,
        grid: &TimeGrid,
        method: QdMethod,
    ) -> Result<Self, NumericalError> {
        let n = model.n();
        let structure = Structure::of_model(model);
        let w = gqgt_exact(model);
        let f0 = Dense::from_mat(model.f0().as_ref());
        let h = grid.dt_s() / grid.substeps() as f64;
        let input = model.input().map(|inp| {
            let b = Dense::from_mat(inp.b.as_ref());
            let lti = (!model.is_time_varying()).then(|| {
                let mut phi = expm_scaled(&f0, h);
                structure.mask_phi(&mut phi);
                let mut gamma = gamma_dense(&f0, &b, h);
                structure.mask_gamma(&mut gamma, &b);
                (phi, gamma)
            });
            InputPlan { b, lti }
        });
        let mut d = Discretizer {
            model,
            grid: grid.clone(),
            method,
            n,
            structure,
            w,
            f0,
            sparse: None,
            lti: None,
            input,
            paths: Vec::new(),
            lti_note: None,
        };
        if let Some(inp) = &d.input
            && let Some((_, gamma)) = &inp.lti
            && !gamma.is_finite()
        {
            return Err(NumericalError::new(
                "discretization step 0",
                "the input matrix Γ is not finite",
            ));
        }
        if model.is_time_varying() {
            if method == QdMethod::Exact {
                d.sparse = Some(SparseF::new(model));
            }
        } else {
            let dt = grid.dt_s();
            let p = piece(&d.f0, &d.w, dt, method);
            let norm = d.f0.norm1() * dt;
            check_finite(0, "Φ", &p.phi, norm, dt)?;
            check_finite(0, "Qd", &p.qd, norm, dt)?;
            if let Some(path) = p.path {
                push_path(&mut d.paths, path);
            }
            let (mut phi, mut qd) = (p.phi, p.qd);
            d.structure.mask_phi(&mut phi);
            qd.symmetrize();
            d.structure.mask_qd(&mut qd);
            let (factor, note) = factor_of(&qd, method, 0)?;
            d.lti_note = note;
            d.lti = Some(Arc::new(StepData {
                phi: phi.into_data(),
                qd: qd.into_data(),
                factor: factor.into_data(),
            }));
        }
        Ok(d)
    }

    fn offset(&self) -> f64 {
        match self.grid.evaluate() {
            Evaluate::Left => 0.0,
            Evaluate::Midpoint => 0.5,
        }
    }

    /// The number of states.
    pub fn n(&self) -> usize {
        self.n
    }
    /// The number of steps K.
    pub fn n_steps(&self) -> usize {
        self.grid.steps()
    }
    /// True for an LTI model (one step shared by all).
    pub fn is_constant(&self) -> bool {
        self.lti.is_some()
    }
    /// The grid.
    pub fn grid(&self) -> &TimeGrid {
        &self.grid
    }
    /// The model.
    pub fn model(&self) -> &'m LinearModel {
        self.model
    }
    /// The method.
    pub fn method(&self) -> QdMethod {
        self.method
    }
    /// The LTI step (None for a time-varying model).
    pub fn lti_step(&self) -> Option<&Arc<StepData>> {
        self.lti.as_ref()
    }

    /// What is done, for reports and logs: the method, the exact paths and a one-line
    /// description. A time-varying model chooses its path per step, so before its steps are
    /// computed the report names the rule; `done` gives what the segments computed so far
    /// reported (their paths, in order of first use, and the first note), which the report then
    /// names instead.
    pub fn report(&self, done: Option<&SegmentReport>) -> DiscretizationReport {
        let mut paths = self.paths.clone();
        if let Some(r) = done {
            for &p in &r.paths {
                push_path(&mut paths, p);
            }
        }
        let path_text = match self.method {
            QdMethod::Exact if paths.is_empty() => format!(
                "exact (short-step series; series + doublings where ‖F h‖₁ > {})",
                super::short_step::MAX_NORM
            ),
            QdMethod::Exact => {
                let names: Vec<String> = paths.iter().map(ExactPath::describe).collect();
                format!("exact ({})", names.join(", "))
            }
            QdMethod::Taylor => "taylor (4.119, to T^4)".to_string(),
            QdMethod::FirstOrder => "first-order (GQG^T T, 4.111)".to_string(),
        };
        let m = self.grid.substeps();
        let mut description = if self.model.is_time_varying() {
            format!(
                "{path_text}, {m} substep{}, F at {}",
                if m == 1 { "" } else { "s" },
                match self.grid.evaluate() {
                    Evaluate::Left => "left end",
                    Evaluate::Midpoint => "midpoint",
                }
            )
        } else {
            format!("{path_text}, LTI")
        };
        if let Some(note) = self
            .lti_note
            .as_deref()
            .or(done.and_then(|r| r.note.as_deref()))
        {
            description.push_str("; ");
            description.push_str(note);
        }
        DiscretizationReport {
            method: self.method,
            paths,
            description,
        }
    }

    /// The steps k0 … k1 − 1, with what their computation reported.
    ///
    /// # Errors
    /// The error of the first failing step (smallest k): a non-finite Φ, Qd or Γ.
    pub fn segment(
        &self,
        k0: usize,
        k1: usize,
    ) -> Result<(Segment, SegmentReport), NumericalError> {
        self.segment_into(k0, k1, None)
    }

    /// [`segment`](Self::segment) into the buffers of `reuse` (a segment that is done): a long
    /// run computes its segments in the same memory instead of faulting fresh pages in for each.
    ///
    /// # Errors
    /// As [`segment`](Self::segment).
    pub fn segment_into(
        &self,
        k0: usize,
        k1: usize,
        reuse: Option<Segment>,
    ) -> Result<(Segment, SegmentReport), NumericalError> {
        assert!(
            k0 <= k1 && k1 <= self.grid.steps(),
            "segment {k0}..{k1} is out of range"
        );
        let (n, len) = (self.n, k1 - k0);
        let (phi, qd, factor, old_input) = match reuse {
            Some(r) => (r.phi, r.qd, r.factor, r.input),
            None => (Vec::new(), Vec::new(), Vec::new(), None),
        };
        let sized = |mut v: Vec<f64>, len: usize| {
            // Every entry is written below: only the length matters. A fresh buffer comes zeroed
            // from the allocator (untouched pages), so its first touch happens in the parallel
            // fill below rather than in a serial memset here.
            if v.capacity() < len {
                return vec![0.0; len];
            }
            v.resize(len, 0.0);
            v
        };
        let mut input = self
            .input
            .as_ref()
            .map(|_| sized(old_input.unwrap_or_default(), len * n));
        if let Some(lti) = &self.lti {
            if let Some(g) = &mut input {
                self.lti_inputs(k0, g)?;
            }
            let seg = Segment::from_parts(
                k0,
                len,
                n,
                Some(lti.clone()),
                (Vec::new(), Vec::new(), Vec::new()),
                input,
            );
            return Ok((seg, SegmentReport::default()));
        }
        let nn = n * n;
        let (mut phi, mut qd, mut factor) = (
            sized(phi, len * nn),
            sized(qd, len * nn),
            sized(factor, len * nn),
        );
        let mut g_dummy = Vec::new();
        let g_rows: &mut [f64] = match &mut input {
            Some(g) => g,
            None => &mut g_dummy,
        };
        // The smallest step known to have failed: later steps are not computed (the result is
        // the first error in step order, which is at or before it).
        let failed = AtomicUsize::new(usize::MAX);
        let first = std::sync::Mutex::new(None::<(usize, Result<String, NumericalError>)>);
        // Each path with the first step that took it.
        let used = std::sync::Mutex::new(Vec::<(ExactPath, usize)>::new());
        let g_chunk = if self.input.is_some() { n } else { 0 };
        let work = || self.step_work();
        let body = |ws: &mut StepWork, (i, ((p, q), (l, g))): StepSlices<'_>| {
            let k = k0 + i;
            if k > failed.load(Ordering::Relaxed) {
                return;
            }
            let outcome = match self.time_varying_step(k, ws, p, q, l, g, &used) {
                Ok(None) => return,
                Ok(Some(note)) => Ok(note),
                Err(e) => {
                    failed.fetch_min(k, Ordering::Relaxed);
                    Err(e)
                }
            };
            let mut slot = first
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            if slot.as_ref().is_none_or(|(j, _)| k < *j) {
                *slot = Some((k, outcome));
            }
        };
        let g_iter: Vec<&mut [f64]> = if g_chunk > 0 {
            g_rows.chunks_mut(g_chunk).collect()
        } else {
            (0..len).map(|_| <&mut [f64]>::default()).collect()
        };
        phi.par_chunks_mut(nn)
            .zip(qd.par_chunks_mut(nn))
            .zip(factor.par_chunks_mut(nn).zip(g_iter.into_par_iter()))
            .enumerate()
            .with_min_len(PAR_MIN_STEPS)
            .for_each_init(work, body);
        let note = match first.into_inner().unwrap_or_else(|p| p.into_inner()) {
            Some((_, Err(e))) => return Err(e),
            Some((_, Ok(note))) => Some(note),
            None => None,
        };
        let mut used = used.into_inner().unwrap_or_else(|p| p.into_inner());
        used.sort_by_key(|&(_, k)| k);
        Ok((
            Segment::from_parts(k0, len, n, None, (phi, qd, factor), input),
            SegmentReport {
                paths: used.into_iter().map(|(p, _)| p).collect(),
                note,
            },
        ))
    }

    fn step_work(&self) -> StepWork {
        let n = self.n;
        StepWork {
            f: self.f0.clone(),
            vals: Vec::new(),
            colsum: vec![0.0; n],
            ws: Workspace::new(n),
            phi: Dense::zeros(n, n),
            qd: Dense::zeros(n, n),
            tmp: Dense::zeros(n, n),
            factor: Dense::zeros(n, n),
            g: vec![0.0; n],
            next: vec![0.0; n],
            u: vec![0.0; self.model.input().map_or(0, |i| i.u.len())],
            wt: Dense::zeros(n, n),
            seen: Vec::new(),
        }
    }

    /// Fills F(t) densely: F0 plus each varying term in the model's order.
    fn fill_f(&self, t: f64, f: &mut Dense) {
        f.data_mut().copy_from_slice(self.f0.data());
        for e in self.model.f_varying() {
            f[(e.row, e.col)] += e.scale * e.profile.eval(t);
        }
    }

    /// W(t) = G Q Gᵀ plus the varying noise entries (mirrored) into `w`.
    fn fill_w(&self, t: f64, w: &mut Dense) {
        w.data_mut().copy_from_slice(self.w.data());
        for e in self.model.w_varying() {
            let v = e.scale * e.profile.eval(t);
            w[(e.row, e.col)] += v;
            if e.row != e.col {
                w[(e.col, e.row)] += v;
            }
        }
    }

    /// u at t into `u`.
    fn fill_u(&self, t: f64, u: &mut [f64]) {
        if let Some(inp) = self.model.input() {
            for (c, p) in inp.u.iter().enumerate() {
                u[c] = p.eval(t);
            }
        }
    }

    /// g ← Φ_i g + Γ_i u (Φ_i only after the first sub-step), the zero-order-hold chain of the
    /// known input over the sub-steps of one step.
    fn chain_input(
        first: bool,
        phi_i: &Dense,
        gamma_i: &Dense,
        u: &[f64],
        g: &mut [f64],
        next: &mut [f64],
    ) {
        let n = g.len();
        let l = u.len();
        for r in 0..n {
            let mut s = 0.0;
            if !first {
                for c in 0..n {
                    s += phi_i[(r, c)] * g[c];
                }
            }
            for c in 0..l {
                s += gamma_i[(r, c)] * u[c];
            }
            next[r] = s;
        }
        g.copy_from_slice(next);
    }

    /// Γ_k u_k of steps k0 … of an LTI model into `out` (n per step).
    fn lti_inputs(&self, k0: usize, out: &mut [f64]) -> Result<(), NumericalError> {
        let inp = self.input.as_ref().expect("a known input");
        let (phi_h, gamma_h) = inp.lti.as_ref().expect("an LTI input plan");
        let n = self.n;
        let m = self.grid.substeps();
        let h = self.grid.dt_s() / m as f64;
        let offset = self.offset();
        let mut u = vec![0.0; gamma_h.cols()];
        let mut next = vec![0.0; n];
        for (i, g) in out.chunks_mut(n).enumerate() {
            let tk = self.grid.time(k0 + i);
            g.fill(0.0);
            for sub in 0..m {
                self.fill_u(tk + (sub as f64 + offset) * h, &mut u);
                Self::chain_input(sub == 0, phi_h, gamma_h, &u, g, &mut next);
            }
        }
        Ok(())
    }

    /// Step k of a time-varying model into the slots `phi`, `qd`, `factor` (n² each) and `g`
    /// (n, or empty without an input); each path it takes goes into `used` with the smallest
    /// step that took it. Returns the note its factor produced, if any.
    #[allow(clippy::too_many_arguments)]
    fn time_varying_step(
        &self,
        k: usize,
        w: &mut StepWork,
        phi_out: &mut [f64],
        qd_out: &mut [f64],
        factor_out: &mut [f64],
        g_out: &mut [f64],
        used: &std::sync::Mutex<Vec<(ExactPath, usize)>>,
    ) -> Result<Option<String>, NumericalError> {
        let note_path = |path: ExactPath, w: &mut StepWork| {
            // This worker's first step on this path is the only one that can be a new minimum.
            if !w.seen.contains(&path) {
                w.seen.push(path);
                let mut u = used
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
                match u.iter_mut().find(|(p, _)| *p == path) {
                    Some((_, first)) => *first = (*first).min(k),
                    None => u.push((path, k)),
                }
            }
        };
        let m = self.grid.substeps();
        let dt = self.grid.dt_s();
        let h = dt / m as f64;
        let offset = self.offset();
        let tk = self.grid.time(k);
        let has_input = self.input.is_some();
        w.g.fill(0.0);
        let mut last_norm = 0.0;
        for i in 0..m {
            let te = tk + (i as f64 + offset) * h;
            if has_input {
                self.fill_u(te, &mut w.u);
            }
            // W of this sub-step: the constant G Q Gᵀ, or W(te) when the noise input varies.
            let wt = if self.model.w_varying().is_empty() {
                None
            } else {
                let mut wt = std::mem::replace(&mut w.wt, Dense::zeros(0, 0));
                self.fill_w(te, &mut wt);
                Some(wt)
            };
            let w_now: &Dense = wt.as_ref().unwrap_or(&self.w);
            // Φ_i, Qd_i of this sub-step (unmasked) into w.ws.phi / w.ws.qd, Γ_i into w.tmp2.
            let short = match (&self.sparse, self.method) {
                (Some(sparse), QdMethod::Exact) => {
                    sparse.fill(te, &mut w.vals);
                    let theta = sparse.norm1(&w.vals, &mut w.colsum) * h;
                    last_norm = theta;
                    match squarings(theta) {
                        Some(s) => {
                            short_step(
                                sparse,
                                &w.vals,
                                theta,
                                w_now,
                                ShortStep {
                                    h,
                                    s,
                                    want_psi: has_input,
                                },
                                &mut w.ws,
                            );
                            note_path(ExactPath::ShortStep { squarings: s }, w);
                            true
                        }
                        None => {
                            sparse.to_dense(&w.vals, &mut w.f);
                            false
                        }
                    }
                }
                _ => {
                    self.fill_f(te, &mut w.f);
                    last_norm = w.f.norm1() * h;
                    false
                }
            };
            let gamma = if short {
                self.input.as_ref().map(|inp| {
                    let mut gamma = Dense::matmul(&w.ws.psi, &inp.b);
                    self.structure.mask_gamma(&mut gamma, &inp.b);
                    gamma
                })
            } else {
                let p = piece(&w.f, w_now, h, self.method);
                if let Some(path) = p.path {
                    note_path(path, w);
                }
                w.ws.phi = p.phi;
                w.ws.qd = p.qd;
                self.input.as_ref().map(|inp| {
                    let mut gamma = gamma_dense(&w.f, &inp.b, h);
                    self.structure.mask_gamma(&mut gamma, &inp.b);
                    gamma
                })
            };
            if let Some(wt) = wt {
                w.wt = wt;
            }
            check_finite(k, "Φ", &w.ws.phi, last_norm, h)?;
            check_finite(k, "Qd", &w.ws.qd, last_norm, h)?;
            if let Some(gamma) = &gamma {
                if !gamma.is_finite() {
                    return Err(NumericalError::new(
                        format!("discretization step {k}"),
                        "the input matrix Γ is not finite",
                    ));
                }
                let mut phi_i = w.ws.phi.clone();
                self.structure.mask_phi(&mut phi_i);
                Self::chain_input(i == 0, &phi_i, gamma, &w.u, &mut w.g, &mut w.next);
            }
            if i == 0 {
                w.phi.data_mut().copy_from_slice(w.ws.phi.data());
                w.qd.data_mut().copy_from_slice(w.ws.qd.data());
            } else {
                Dense::matmul_into(&mut w.tmp, &w.ws.phi, &w.phi);
                std::mem::swap(&mut w.phi, &mut w.tmp);
                let mut next = Dense::sandwich(&w.ws.phi, &w.qd);
                next.axpy(1.0, &w.ws.qd);
                w.qd = next;
            }
        }
        check_finite(k, "Φ", &w.phi, last_norm * m as f64, dt)?;
        check_finite(k, "Qd", &w.qd, last_norm * m as f64, dt)?;
        self.structure.mask_phi(&mut w.phi);
        w.qd.symmetrize();
        self.structure.mask_qd(&mut w.qd);
        let note = if self.method == QdMethod::Exact {
            cholesky_semidefinite_into(&w.qd, &mut w.factor);
            None
        } else {
            let (factor, note) = factor_of(&w.qd, self.method, k)?;
            w.factor = factor;
            note
        };
        phi_out.copy_from_slice(w.phi.data());
        qd_out.copy_from_slice(w.qd.data());
        factor_out.copy_from_slice(w.factor.data());
        if !g_out.is_empty() {
            g_out.copy_from_slice(&w.g);
        }
        Ok(note)
    }
}
