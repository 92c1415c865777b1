//! The simulation kernel: one block of runs (lanes = runs, structure of arrays) through every
//! step of a [`DiscreteModel`], into buffers the caller owns.
//!
//! Owns the per-run recursion and what a block hands back (block moments at recorded epochs,
//! checkpoint states, kept trajectories). It must not know about threads, scheduling, merging
//! across blocks or I/O (that is [`super::runner`]); the arithmetic of one lane never depends
//! on the other lanes, on the block it sits in or on the instruction set, which is what makes
//! a replayed run equal its ensemble twin bit for bit.
//!
//! # Algorithm
//!
//! Per run (Farrell 4.97 with sampled noise; `docs/models.md` §1 and §7):
//!
//! ```text
//! x_0     = μ0 + L0 z,                 z ~ N(0, I) from the InitialState stream, L0 L0ᵀ = P0
//! x_{k+1} = Φ_k x_k + L_k z_k + Γ_k u_k,  z_k from the ProcessNoise stream, L_k L_kᵀ = Qd_k
//! y_k     = H x_k + L_R v_k,             v_k from the MeasurementNoise stream, at k ≡ 0 mod M
//! ```
//!
//! A stream yields one normal per *nonzero column* of the factor it drives (the factor's zero
//! columns, where Qd, P0 or R is rank deficient, draw nothing), in column order, step after
//! step; the measurement stream advances at every measurement epoch whether or not y is needed
//! there. Each output row is a fused multiply-add chain over lane tiles held in registers,
//! `out_i = c_i; out_i = fma(a_ij, x_j, out_i)` for j ascending (Φ, then the factor); mostly
//! sparse matrices skip their exact zeros, mostly dense ones go through a register-blocked
//! kernel that includes them (fma(0, x, a) = a) — a choice made from the model alone, so every
//! lane, path and thread count performs the same operations.
//! Statistics of a block use `stats::block_moments` (two-pass, fixed lane order).
//!
//! # Correctness
//!
//! Tests in `tests/engine.rs`: replay equals the ensemble run for several blocks and lanes; all
//! instruction-set paths agree bit for bit; sample moments agree with the analytic P_k (χ²
//! bands) for scalar and multi-state, LTI and time-varying models; changing P0 leaves the
//! process-noise realization unchanged.

// Lane loops index several same-length arrays at once; an index is the clearest form.
#![allow(clippy::needless_range_loop)]

use std::sync::atomic::{AtomicBool, Ordering};

use faer::Mat;
use statrs::function::erf::erf;

use super::normal::{LANES, LaneNormals};
use super::seed::{Purpose, StreamId};
use super::simd::{SimdPath, multiversion};
use super::stats::{SUM_LANES, block_moments};
use crate::discrete::{DiscreteModel, Step};
use crate::linalg::cholesky_semidefinite;
use crate::model::LinearModel;

/// √3: the half-width of the unit-variance uniform distribution.
const SQRT_3: f64 = 1.732_050_807_568_877_2;

/// Distribution of the unit process-noise draws u in w_k = L_k u (the initial state and the
/// measurement noise are always Gaussian). Anything but the default simulates a deliberately
/// wrong model (a `[mutation]` of the scenario).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NoiseDistribution {
    /// u ~ N(0, I): the model.
    #[default]
    Normal,
    /// u_i = √3 erf(z_i/√2) with z the run's normals: uniform on [−√3, √3], unit variance, the
    /// same streams and the same number of draws as [`Normal`](Self::Normal). A must-fail
    /// mutant for the normality test (its covariance is exactly right).
    Uniform,
}

/// One kept run: its whole trajectory and its measurements.
#[derive(Debug, Clone, PartialEq)]
pub struct KeptRun {
    /// The run index i (its streams are those of run i).
    pub run: u64,
    /// x_0 … x_K, (K+1)·n values, epoch-major.
    pub x: Vec<f64>,
    /// (step, y_step) at every measurement epoch (empty without a measurement model).
    pub y: Vec<(usize, Vec<f64>)>,
}

/// A matrix as sparse rows: row i holds entries `e` in `off[i]..off[i+1]`, column `col[e]`
/// (compacted to nonzero columns for a noise factor), value `val[e]`.
#[derive(Debug, Clone, Default)]
pub(crate) struct SparseRows {
    off: Vec<usize>,
    col: Vec<usize>,
    val: Vec<f64>,
    /// The same matrix dense, row-major over the (renamed) columns.
    dense: Vec<f64>,
    ncols: usize,
}

impl SparseRows {
    /// Rows of `m` (rows × cols given by `get`), keeping nonzero entries; `col_map[j]` renames
    /// column j (None: column dropped, it must be all zero).
    fn fill_from(
        &mut self,
        rows: usize,
        cols: usize,
        get: impl Fn(usize, usize) -> f64,
        col_map: Option<&[Option<usize>]>,
    ) {
        self.off.clear();
        self.col.clear();
        self.val.clear();
        self.off.push(0);
        let ncols = col_map.map_or(cols, |map| map.iter().flatten().count());
        self.ncols = ncols;
        self.dense.clear();
        self.dense.resize(rows * ncols, 0.0);

        for i in 0..rows {
            for j in 0..cols {
                let v = get(i, j);
                if v != 0.0 {
                    let c = match col_map {
                        Some(map) => map[j].expect("nonzero entry in a dropped column"),
                        None => j,
                    };
                    self.col.push(c);
                    self.val.push(v);
                    self.dense[i * ncols + c] = v;
                }
            }
            self.off.push(self.col.len());
        }
    }

    fn empty(rows: usize) -> Self {
        SparseRows {
            off: vec![0; rows + 1],
            col: Vec::new(),
            val: Vec::new(),
            dense: Vec::new(),
            ncols: 0,
        }
    }
}

/// A noise factor with its zero columns dropped: `rows` over `dim` compacted columns.
#[derive(Debug, Clone, Default)]
pub(crate) struct Factor {
    rows: SparseRows,
    /// Number of nonzero columns = normals drawn per use.
    dim: usize,
    map: Vec<Option<usize>>,
}

impl Factor {
    fn fill_from(&mut self, n: usize, get: impl Fn(usize, usize) -> f64) {
        self.map.clear();
        let mut dim = 0;
        for j in 0..n {
            if (0..n).any(|i| get(i, j) != 0.0) {
                self.map.push(Some(dim));
                dim += 1;
            } else {
                self.map.push(None);
            }
        }
        self.dim = dim;
        let map = std::mem::take(&mut self.map);
        self.rows.fill_from(n, n, &get, Some(&map));
        self.map = map;
    }

    fn of(a: &Mat<f64>) -> Self {
        let mut f = Factor::default();
        f.fill_from(a.nrows(), |i, j| a[(i, j)]);
        f
    }
}

/// Φ_k and L_k of one step in kernel form (Γ_k u_k is read from the model as it is).
#[derive(Debug, Clone, Default)]
pub(crate) struct PackedStep {
    phi: SparseRows,
    factor: Factor,
}

impl PackedStep {
    /// Step `step` in kernel form.
    pub(crate) fn of(step: &Step) -> Self {
        let mut p = PackedStep::default();
        p.fill_from(step);
        p
    }

    fn fill_from(&mut self, step: &Step) {
        let n = step.phi.nrows();
        self.phi.fill_from(n, n, |i, j| step.phi[(i, j)], None);
        self.factor.fill_from(n, |i, j| step.factor[(i, j)]);
    }
}

/// Marker for "not recorded" in the slot tables.
pub(crate) const NO_SLOT: u32 = u32::MAX;

/// What to record at which epoch, for a whole ensemble.
#[derive(Debug, Clone)]
pub(crate) struct Recording {
    /// Per epoch 0..=K: index into the recorded epochs, or NO_SLOT.
    pub epoch_slot: Vec<u32>,
    /// Per epoch: index of the checkpoint, or NO_SLOT.
    pub checkpoint_slot: Vec<u32>,
    /// Per epoch: index into the recorded measurement epochs, or NO_SLOT.
    pub meas_slot: Vec<u32>,
    pub epochs: Vec<usize>,
    pub checkpoints: Vec<usize>,
    pub meas_epochs: Vec<usize>,
    pub meas_every: usize,
}

/// The measurement model in kernel form.
#[derive(Debug, Clone)]
pub(crate) struct MeasPlan {
    h: SparseRows,
    r: Factor,
    m: usize,
}

/// Everything a block needs, built once per ensemble (read-only, shared by all threads).
#[derive(Debug)]
pub(crate) struct SimPlan<'a> {
    dm: &'a DiscreteModel,
    pub n: usize,
    pub steps: usize,
    lti: Option<PackedStep>,
    /// Time-varying models: every step packed once, shared by all blocks (empty when LTI).
    varying: Vec<PackedStep>,
    x0_mean: Vec<f64>,
    p0: Factor,
    pub meas: Option<MeasPlan>,
    pub rec: Recording,
    pub seed: u64,
    /// Process-noise draws turned uniform (a must-fail mutant), see [`NoiseDistribution`].
    uniform_process: bool,
}

impl<'a> SimPlan<'a> {
    /// The plan of an ensemble. A time-varying model's steps come packed in `varying` (one
    /// [`PackedStep::of`] per step, in step order; the runner packs them on its pool); an LTI
    /// model's single step is packed here and `varying` must be empty.
    pub(crate) fn new(
        dm: &'a DiscreteModel,
        model: &LinearModel,
        rec: Recording,
        seed: u64,
        distribution: NoiseDistribution,
        varying: Vec<PackedStep>,
    ) -> Self {
        let n = dm.n();
        assert_eq!(
            n,
            model.n(),
            "discrete model and linear model have different state counts"
        );
        let lti = dm.is_constant().then(|| PackedStep::of(dm.step(0)));
        assert_eq!(
            varying.len(),
            if lti.is_some() { 0 } else { dm.n_steps() },
            "a time-varying plan needs every step packed, an LTI plan none"
        );
        let meas = match (model.h(), model.r()) {
            (Some(h), Some(r)) => {
                assert_eq!(h.ncols(), n);
                let mut hs = SparseRows::default();
                hs.fill_from(h.nrows(), n, |i, j| h[(i, j)], None);
                Some(MeasPlan {
                    h: hs,
                    r: Factor::of(&cholesky_semidefinite(r)),
                    m: h.nrows(),
                })
            }
            _ => None,
        };
        SimPlan {
            dm,
            n,
            steps: dm.n_steps(),
            lti,
            varying,
            x0_mean: model.x0_mean().to_vec(),
            p0: Factor::of(&cholesky_semidefinite(model.p0())),
            meas,
            rec,
            seed,
            uniform_process: distribution == NoiseDistribution::Uniform,
        }
    }

    /// Measurement dimension m (0 without a measurement model).
    pub(crate) fn m(&self) -> usize {
        self.meas.as_ref().map_or(0, |p| p.m)
    }
}

/// Which runs a block simulates and what it must hand back.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BlockRequest {
    pub first_run: u64,
    pub runs: usize,
    /// Lanes 0..keep are kept runs.
    pub keep: usize,
    /// Lanes 0..sample go into the checkpoint sample.
    pub sample: usize,
    /// Compute block statistics (false for a replay).
    pub stats: bool,
}

/// What one block hands back.
#[derive(Debug, Clone)]
pub(crate) struct BlockOut {
    pub runs: usize,
    /// Recorded epochs × n means, and × n(n+1)/2 packed scatters.
    pub epoch_mean: Vec<f64>,
    pub epoch_m2: Vec<f64>,
    pub meas_mean: Vec<f64>,
    pub meas_m2: Vec<f64>,
    pub joint_mean: Vec<f64>,
    pub joint_m2: Vec<f64>,
    /// `[lane][checkpoint][state]` for lanes 0..sample.
    pub sample: Vec<f64>,
    pub kept: Vec<KeptRun>,
}

impl BlockOut {
    /// A zeroed result of the given sizes, reusing `reuse`'s buffers when given.
    fn sized(
        reuse: Option<BlockOut>,
        runs: usize,
        epoch_mean: usize,
        epoch_m2: usize,
        meas_mean: usize,
        meas_m2: usize,
    ) -> BlockOut {
        let zeroed = |mut v: Vec<f64>, len: usize| {
            v.clear();
            v.resize(len, 0.0);
            v
        };
        let b = reuse.unwrap_or(BlockOut {
            runs,
            epoch_mean: Vec::new(),
            epoch_m2: Vec::new(),
            meas_mean: Vec::new(),
            meas_m2: Vec::new(),
            joint_mean: Vec::new(),
            joint_m2: Vec::new(),
            sample: Vec::new(),
            kept: Vec::new(),
        });
        BlockOut {
            runs,
            epoch_mean: zeroed(b.epoch_mean, epoch_mean),
            epoch_m2: zeroed(b.epoch_m2, epoch_m2),
            meas_mean: zeroed(b.meas_mean, meas_mean),
            meas_m2: zeroed(b.meas_m2, meas_m2),
            joint_mean: zeroed(b.joint_mean, 0),
            joint_m2: zeroed(b.joint_m2, 0),
            sample: zeroed(b.sample, 0),
            kept: Vec::new(),
        }
    }

    /// Bytes a block's statistics take (the runner sizes its window with it).
    pub(crate) fn stats_bytes(plan: &SimPlan) -> usize {
        let (n, m) = (plan.n, plan.m());
        let cn = plan.rec.checkpoints.len() * n;
        8 * (plan.rec.epochs.len() * (n + n * (n + 1) / 2)
            + plan.rec.meas_epochs.len() * (m + m * (m + 1) / 2)
            + cn
            + cn * (cn + 1) / 2)
    }
}

/// `out_i = c_i + Σ_j a_ij xa_j + Σ_j b_ij xb_j` for every lane, rows × stride, in the fixed
/// order documented in the module header.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn affine(
    out: &mut [f64],
    rows: usize,
    stride: usize,
    a: &SparseRows,
    xa: &[f64],
    b: &SparseRows,
    xb: &[f64],
    offset: Option<&[f64]>,
) {
    // Mostly dense matrices go through the register-blocked kernel (same values, see there).
    let terms = a.val.len() + b.val.len();
    if rows >= DENSE_ROWS && 2 * terms >= rows * (a.ncols + b.ncols) {
        affine_dense(out, rows, stride, a, xa, b, xb, offset);
        return;
    }
    // Tiles outermost: the working set of one tile (all source rows × W lanes) stays in L1
    // even for n = 30, and a row's W-lane accumulator stays in registers (W = 64: eight
    // independent FMA chains on AVX-512). Tiling never changes a lane's operation order.
    let mut t = 0;
    while t + 2 * SUM_LANES <= stride {
        affine_tile::<{ 2 * SUM_LANES }>(out, rows, stride, t, a, xa, b, xb, offset);
        t += 2 * SUM_LANES;
    }
    if t < stride {
        affine_tile::<SUM_LANES>(out, rows, stride, t, a, xa, b, xb, offset);
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn affine_tile<const W: usize>(
    out: &mut [f64],
    rows: usize,
    stride: usize,
    t: usize,
    a: &SparseRows,
    xa: &[f64],
    b: &SparseRows,
    xb: &[f64],
    offset: Option<&[f64]>,
) {
    for i in 0..rows {
        let c0 = offset.map_or(0.0, |v| v[i]);
        let mut acc = [c0; W];
        for e in a.off[i]..a.off[i + 1] {
            let c = a.val[e];
            let src = &xa[a.col[e] * stride + t..][..W];
            for l in 0..W {
                acc[l] = c.mul_add(src[l], acc[l]);
            }
        }
        for e in b.off[i]..b.off[i + 1] {
            let c = b.val[e];
            let src = &xb[b.col[e] * stride + t..][..W];
            for l in 0..W {
                acc[l] = c.mul_add(src[l], acc[l]);
            }
        }
        out[i * stride + t..][..W].copy_from_slice(&acc);
    }
}

/// Output rows the dense kernel computes together.
const DENSE_ROWS: usize = 4;
/// Lanes per dense tile: 4 rows × 16 lanes = 8 vector accumulators on AVX-512.
const DENSE_LANES: usize = 16;

/// One source matrix of the dense kernel: rows `i..i+4`, all columns, into `acc`.
#[inline(always)]
fn dense_terms(
    acc: &mut [[f64; DENSE_LANES]; DENSE_ROWS],
    m: &SparseRows,
    x: &[f64],
    i: usize,
    stride: usize,
    t: usize,
) {
    let nc = m.ncols;
    for j in 0..nc {
        let src: &[f64; DENSE_LANES] = x[j * stride + t..][..DENSE_LANES].try_into().unwrap();
        for r in 0..DENSE_ROWS {
            let c = m.dense[(i + r) * nc + j];
            for l in 0..DENSE_LANES {
                acc[r][l] = c.mul_add(src[l], acc[r][l]);
            }
        }
    }
}

/// The register-blocked form of [`affine`] for mostly dense matrices: 4 output rows × 16 lanes
/// at a time, every term including exact zeros, in the sparse kernel's order (c_i, then a_ij
/// for j ascending, then b_ij). It gives the sparse kernel's values — fma(0, x, acc) = acc for
/// finite x, only the sign of a zero can differ — and which kernel runs depends on the model
/// alone, so every path and thread count still gives the same bits.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn affine_dense(
    out: &mut [f64],
    rows: usize,
    stride: usize,
    a: &SparseRows,
    xa: &[f64],
    b: &SparseRows,
    xb: &[f64],
    offset: Option<&[f64]>,
) {
    for t in (0..stride).step_by(DENSE_LANES) {
        let mut i = 0;
        while i + DENSE_ROWS <= rows {
            let mut acc = [[0.0; DENSE_LANES]; DENSE_ROWS];
            for (r, row) in acc.iter_mut().enumerate() {
                *row = [offset.map_or(0.0, |v| v[i + r]); DENSE_LANES];
            }
            dense_terms(&mut acc, a, xa, i, stride, t);
            dense_terms(&mut acc, b, xb, i, stride, t);
            for (r, row) in acc.iter().enumerate() {
                out[(i + r) * stride + t..][..DENSE_LANES].copy_from_slice(row);
            }
            i += DENSE_ROWS;
        }
        for i in i..rows {
            let mut acc = [offset.map_or(0.0, |v| v[i]); DENSE_LANES];
            for (m, x) in [(a, xa), (b, xb)] {
                for j in 0..m.ncols {
                    let c = m.dense[i * m.ncols + j];
                    let src = &x[j * stride + t..][..DENSE_LANES];
                    for l in 0..DENSE_LANES {
                        acc[l] = c.mul_add(src[l], acc[l]);
                    }
                }
            }
            out[i * stride + t..][..DENSE_LANES].copy_from_slice(&acc);
        }
    }
}

/// Lane quantum of a block: rows are padded to a multiple of this many lanes.
pub(crate) const BLOCK_QUANTUM: usize = SUM_LANES;
const _: () = assert!(BLOCK_QUANTUM.is_multiple_of(LANES));

/// Steps between two looks at the stop flag inside a block.
const STOP_POLL_STEPS: usize = 256;

/// Most process-noise normals per lane drawn in one request: the generator serves several
/// steps at once (same stream, same sequence — only fewer, longer requests).
const BATCH_NORMALS: usize = 64;
/// Most steps served by one request.
const BATCH_STEPS: usize = 16;

/// The buffers of one block and what it has recorded so far.
struct Work<'p, 'a> {
    plan: &'p SimPlan<'a>,
    req: BlockRequest,
    path: SimdPath,
    stride: usize,
    mask: Vec<f64>,
    x: Vec<f64>,
    dev: Vec<f64>,
    y: Vec<f64>,
    v: Vec<f64>,
    ck: Vec<f64>,
    meas_rng: Option<LaneNormals>,
    out: BlockOut,
}

impl Work<'_, '_> {
    /// Records epoch k of the current state `x`.
    #[inline(always)]
    fn observe(&mut self, k: usize) {
        let plan = self.plan;
        let rec = &plan.rec;
        let (n, m, stride, runs) = (plan.n, plan.m(), self.stride, self.req.runs);
        let (np, mp) = (n * (n + 1) / 2, m * (m + 1) / 2);
        if self.req.stats {
            let s = rec.epoch_slot[k];
            if s != NO_SLOT {
                let s = s as usize;
                block_moments(
                    &self.x,
                    n,
                    stride,
                    &self.mask,
                    runs,
                    &mut self.out.epoch_mean[s * n..(s + 1) * n],
                    &mut self.out.epoch_m2[s * np..(s + 1) * np],
                    &mut self.dev,
                    self.path,
                );
            }
            let c = rec.checkpoint_slot[k];
            if c != NO_SLOT {
                let c = c as usize;
                self.ck[c * n * stride..(c + 1) * n * stride].copy_from_slice(&self.x);
            }
        }
        for (l, kr) in self.out.kept.iter_mut().enumerate() {
            for i in 0..n {
                kr.x[k * n + i] = self.x[i * stride + l];
            }
        }
        if let (Some(mp_plan), Some(mr)) = (plan.meas.as_ref(), self.meas_rng.as_mut())
            && k.is_multiple_of(rec.meas_every)
        {
            let slot = if self.req.stats {
                rec.meas_slot[k]
            } else {
                NO_SLOT
            };
            if self.req.keep > 0 || slot != NO_SLOT {
                mr.fill_inline(self.path, mp_plan.r.dim, &mut self.v);
                affine(
                    &mut self.y,
                    m,
                    stride,
                    &mp_plan.h,
                    &self.x,
                    &mp_plan.r.rows,
                    &self.v,
                    None,
                );
                if slot != NO_SLOT {
                    let s = slot as usize;
                    block_moments(
                        &self.y,
                        m,
                        stride,
                        &self.mask,
                        runs,
                        &mut self.out.meas_mean[s * m..(s + 1) * m],
                        &mut self.out.meas_m2[s * mp..(s + 1) * mp],
                        &mut self.dev,
                        self.path,
                    );
                }
                for (l, kr) in self.out.kept.iter_mut().enumerate() {
                    kr.y.push((k, (0..m).map(|i| self.y[i * stride + l]).collect()));
                }
            } else {
                mr.skip_inline(self.path, mp_plan.r.dim);
            }
        }
    }
}

#[inline(always)]
fn simulate_block_generic(
    path: SimdPath,
    plan: &SimPlan,
    req: BlockRequest,
    stop: Option<&AtomicBool>,
    reuse: Option<BlockOut>,
) -> Option<BlockOut> {
    let n = plan.n;
    let np = n * (n + 1) / 2;
    let m = plan.m();
    let mp = m * (m + 1) / 2;
    let rec = &plan.rec;
    let n_ck = rec.checkpoints.len();
    let runs = req.runs;
    assert!(runs >= 1 && req.keep <= runs && req.sample <= runs);
    let seed = plan.seed;
    let streams = |purpose| {
        LaneNormals::new(
            seed,
            req.first_run,
            runs,
            BLOCK_QUANTUM,
            StreamId::of(purpose),
        )
    };
    let mut init = streams(Purpose::InitialState);
    let stride = init.stride();
    let mut proc = streams(Purpose::ProcessNoise);
    let n_ep = if req.stats { rec.epochs.len() } else { 0 };
    let n_mep = if req.stats { rec.meas_epochs.len() } else { 0 };
    let dev_rows = if req.stats { n.max(m).max(n_ck * n) } else { 0 };
    let mut w = Work {
        plan,
        req,
        path,
        stride,
        mask: (0..stride)
            .map(|l| if l < runs { 1.0 } else { 0.0 })
            .collect(),
        x: vec![0.0; n * stride],
        dev: vec![0.0; dev_rows * stride],
        y: vec![0.0; m * stride],
        v: vec![0.0; m * stride],
        ck: vec![0.0; if req.stats { n_ck * n * stride } else { 0 }],
        meas_rng: plan
            .meas
            .as_ref()
            .map(|_| streams(Purpose::MeasurementNoise)),
        out: BlockOut::sized(reuse, runs, n_ep * n, n_ep * np, n_mep * m, n_mep * mp),
    };
    w.out.kept = (0..req.keep)
        .map(|l| KeptRun {
            run: req.first_run + l as u64,
            x: vec![0.0; (plan.steps + 1) * n],
            y: Vec::new(),
        })
        .collect();
    let mut xn = vec![0.0; n * stride];
    // Steps served per generator request; each step draws at most n normals.
    let batch = (BATCH_NORMALS / n.max(1)).clamp(1, BATCH_STEPS);
    let mut z = vec![0.0; batch * n.max(1) * stride];

    // x_0 = μ0 + L0 z.
    init.fill_inline(path, plan.p0.dim, &mut z);
    let empty = SparseRows::empty(n);
    affine(
        &mut w.x,
        n,
        stride,
        &plan.p0.rows,
        &z,
        &empty,
        &z,
        Some(&plan.x0_mean),
    );
    w.observe(0);

    let mut offsets = vec![0usize; batch];
    let k_end = plan.steps;
    let mut k = 0usize;
    let mut next_poll = 0usize;
    while k < k_end {
        if k >= next_poll {
            if let Some(flag) = stop
                && flag.load(Ordering::Relaxed)
            {
                return None;
            }
            next_poll = k + STOP_POLL_STEPS;
        }
        let count = batch.min(k_end - k);
        let mut total = 0;
        for s in 0..count {
            let dim = match &plan.lti {
                Some(p) => p.factor.dim,
                None => plan.varying[k + s].factor.dim,
            };
            offsets[s] = total;
            total += dim;
        }
        proc.fill_inline(path, total, &mut z);
        if plan.uniform_process {
            // Probability integral transform of each normal: exactly uniform, unit variance.
            for v in &mut z[..total * stride] {
                *v = SQRT_3 * erf(*v * std::f64::consts::FRAC_1_SQRT_2);
            }
        }
        for s in 0..count {
            let step = match &plan.lti {
                Some(p) => p,
                None => &plan.varying[k],
            };
            let zs = &z[offsets[s] * stride..];
            affine(
                &mut xn,
                n,
                stride,
                &step.phi,
                &w.x,
                &step.factor.rows,
                zs,
                plan.dm.input(k),
            );
            std::mem::swap(&mut w.x, &mut xn);
            k += 1;
            w.observe(k);
        }
    }

    let mut out = w.out;
    if req.stats && n_ck > 0 {
        let cn = n_ck * n;
        out.joint_mean.resize(cn, 0.0);
        out.joint_m2.resize(cn * (cn + 1) / 2, 0.0);
        block_moments(
            &w.ck,
            cn,
            stride,
            &w.mask,
            runs,
            &mut out.joint_mean,
            &mut out.joint_m2,
            &mut w.dev,
            path,
        );
        out.sample.reserve(req.sample * cn);
        for l in 0..req.sample {
            for r in 0..cn {
                out.sample.push(w.ck[r * stride + l]);
            }
        }
    }
    Some(out)
}

multiversion!(
    /// The multiversioned kernel; the second path argument is threaded to the reductions.


    pub(crate) fn simulate_block_on(path_again: SimdPath, plan: &SimPlan, req: BlockRequest, stop: Option<&AtomicBool>, reuse: Option<BlockOut>) -> Option<BlockOut> => simulate_block_generic
);

/// Simulates one block of runs with the kernel compiled for `path`; None when `stop` was
/// raised before the block finished (its partial results are discarded).
///
/// `reuse` is an earlier block's result whose buffers are recycled (its contents are ignored).
pub(crate) fn simulate_block(
    path: SimdPath,
    plan: &SimPlan,
    req: BlockRequest,
    stop: Option<&AtomicBool>,
    reuse: Option<BlockOut>,
) -> Option<BlockOut> {
    simulate_block_on(path, path, plan, req, stop, reuse)
}

#[inline(always)]
fn dense_affine_generic(
    n: usize,
    stride: usize,
    phi: &[f64],
    x: &[f64],
    l: &[f64],
    z: &[f64],
    out: &mut [f64],
) {
    let mut a = SparseRows::default();
    a.fill_from(n, n, |i, j| phi[i * n + j], None);
    let mut b = SparseRows::default();
    b.fill_from(n, n, |i, j| l[i * n + j], None);
    affine(out, n, stride, &a, x, &b, z, None);
}

multiversion!(
    /// out = Φ x + L z over `stride` lanes (row-major n × n matrices, n × stride lane rows) with
    /// the kernel's arithmetic: exposed for the kernel-vs-faer benchmark only.
    #[doc(hidden)]
    pub fn dense_affine_for_bench(n: usize, stride: usize, phi: &[f64], x: &[f64], l: &[f64], z: &[f64], out: &mut [f64]) => dense_affine_generic
);
