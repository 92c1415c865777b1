//! The simulation kernel: one block of runs (lanes = runs, structure of arrays) through every
//! step of a [`DiscreteModel`](crate::discrete::DiscreteModel), into buffers the caller owns.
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
use crate::discrete::{Segment, StepRef};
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
    /// The same matrix dense, row-major over the (renamed) columns, when the dense kernel reads
    /// it ([`densify`](Self::densify); empty otherwise: a sparse step is not written twice).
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
                }
            }
            self.off.push(self.col.len());
        }
    }

    /// Starts an empty matrix of `ncols` columns, reusing the buffers; rows are added by
    /// [`put`](Self::put) and [`end_row`](Self::end_row).
    fn start(&mut self, ncols: usize) {
        self.off.clear();
        self.off.push(0);
        self.col.clear();
        self.val.clear();
        self.dense.clear();
        self.ncols = ncols;
    }

    /// Adds entry (row being built, `col`) when it is nonzero.
    #[inline]
    fn put(&mut self, col: usize, v: f64) {
        if v != 0.0 {
            self.col.push(col);
            self.val.push(v);
        }
    }

    fn end_row(&mut self) {
        self.off.push(self.col.len());
    }

    /// Fills [`dense`](Self::dense) from the entries.
    fn densify(&mut self) {
        let rows = self.off.len() - 1;
        self.dense.clear();
        self.dense.resize(rows * self.ncols, 0.0);
        for i in 0..rows {
            for e in self.off[i]..self.off[i + 1] {
                self.dense[i * self.ncols + self.col[e]] = self.val[e];
            }
        }
    }

    /// Whether `rows` rows of `self` with `other` go through the dense kernel (see
    /// [`affine`]): a choice made from the matrices alone.
    fn dense_with(&self, other: &SparseRows, rows: usize) -> bool {
        let terms = self.val.len() + other.val.len();
        rows >= DENSE_ROWS && 2 * terms >= rows * (self.ncols + other.ncols)
    }

    /// Densifies `a` and `b` when [`affine`] will read them dense.
    fn prepare_pair(a: &mut SparseRows, b: &mut SparseRows, rows: usize) {
        if a.dense_with(b, rows) {
            a.densify();
            b.densify();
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
        f.rows.densify();
        f
    }
}

/// Φ_k and L_k of one step in kernel form (Γ_k u_k is read as it is).
#[derive(Debug, Clone, Default)]
pub struct PackedStep {
    phi: SparseRows,
    factor: Factor,
}

impl PackedStep {
    /// Step `step` of an n-state model in kernel form.
    pub fn of(step: StepRef<'_>, n: usize) -> Self {
        let mut p = PackedStep::default();
        p.fill(step, n);
        p
    }

    /// Packs `step` into this step's buffers (their capacity is reused).
    fn fill(&mut self, step: StepRef<'_>, n: usize) {
        self.phi.fill_from(n, n, |i, j| step.phi[i * n + j], None);
        self.factor.fill_from(n, |i, j| step.factor[i * n + j]);
        SparseRows::prepare_pair(&mut self.phi, &mut self.factor.rows, n);
    }

    fn bytes(&self) -> usize {
        let rows = |r: &SparseRows| 8 * (r.off.len() + r.col.len() + r.val.len() + r.dense.len());
        rows(&self.phi) + rows(&self.factor.rows) + 8 * self.factor.map.len()
    }
}

/// Which epochs an ensemble records, as a rule (no per-step table, so a run of any length costs
/// the same): every `every`-th epoch, the last one, the checkpoints; measurement moments at the
/// recorded epochs that are measurement epochs (k ≡ 0 mod `meas_every`).
#[derive(Debug, Clone)]
pub(crate) struct Recording {
    /// The last epoch K.
    pub steps: usize,
    /// Moments every this many epochs (≥ 1).
    pub every: usize,
    /// The acceptance checkpoints (sorted, unique, ≤ K).
    pub checkpoints: Vec<usize>,
    /// Measurements every this many epochs (≥ 1), k = 0 included.
    pub meas_every: usize,
    /// Whether the model has a measurement model.
    pub has_h: bool,
}

impl Recording {
    /// Whether epoch k is recorded.
    pub(crate) fn is_epoch(&self, k: usize) -> bool {
        k.is_multiple_of(self.every)
            || k == self.steps
            || self.checkpoints.binary_search(&k).is_ok()
    }

    /// Whether epoch k carries recorded measurement moments.
    pub(crate) fn is_meas_epoch(&self, k: usize) -> bool {
        self.has_h && k.is_multiple_of(self.meas_every) && self.is_epoch(k)
    }

    /// The recorded epochs among `ks`, in order.
    pub(crate) fn epochs(&self, ks: std::ops::RangeInclusive<usize>) -> Vec<usize> {
        ks.filter(|&k| self.is_epoch(k)).collect()
    }

    /// The recorded measurement epochs among `ks`, in order.
    pub(crate) fn meas_epochs(&self, ks: std::ops::RangeInclusive<usize>) -> Vec<usize> {
        ks.filter(|&k| self.is_meas_epoch(k)).collect()
    }
}

/// The epochs one segment observes: epoch 0 in the first segment, then the epoch after each of
/// its steps; with the slot of each in the segment's outputs.
#[derive(Debug, Clone)]
pub(crate) struct SegmentRecording {
    /// The first epoch observed (0 for the first segment, else k0 + 1).
    first: usize,
    /// Per observed epoch: index among the segment's recorded epochs, or NO_SLOT.
    epoch_slot: Vec<u32>,
    /// Per observed epoch: index among the segment's recorded measurement epochs, or NO_SLOT.
    meas_slot: Vec<u32>,
    /// Per observed epoch: index of the checkpoint, or NO_SLOT.
    checkpoint_slot: Vec<u32>,
    /// The recorded epochs and measurement epochs of the segment, in order.
    pub epochs: Vec<usize>,
    pub meas_epochs: Vec<usize>,
}

/// Marker for "not recorded" in the slot tables.
const NO_SLOT: u32 = u32::MAX;

impl SegmentRecording {
    /// What the steps k0 … k1 − 1 observe under `rec`.
    pub(crate) fn new(rec: &Recording, k0: usize, k1: usize) -> Self {
        let first = if k0 == 0 { 0 } else { k0 + 1 };
        let span = first..=k1;
        let epochs = rec.epochs(span.clone());
        let meas_epochs = rec.meas_epochs(span.clone());
        let len = (k1 + 1).saturating_sub(first);
        let slots = |list: &[usize]| {
            let mut v = vec![NO_SLOT; len];
            for (i, &k) in list.iter().enumerate() {
                v[k - first] = i as u32;
            }
            v
        };
        let mut checkpoint_slot = vec![NO_SLOT; len];
        for (c, &k) in rec.checkpoints.iter().enumerate() {
            if span.contains(&k) {
                checkpoint_slot[k - first] = c as u32;
            }
        }
        SegmentRecording {
            first,
            epoch_slot: slots(&epochs),
            meas_slot: slots(&meas_epochs),
            checkpoint_slot,
            epochs,
            meas_epochs,
        }
    }
}

/// The measurement model in kernel form.
#[derive(Debug, Clone)]
pub(crate) struct MeasPlan {
    h: SparseRows,
    r: Factor,
    m: usize,
}

/// What the kernel simulates besides the steps: the initial state, the measurement map and the
/// corrections at measurement epochs. A truth model alone is [`EngineModel::of`]; the
/// augmented [x; e] of design filters (`docs/filters.md` §4) is built by `crate::filter`.
#[derive(Debug, Clone)]
pub struct EngineModel {
    /// States n.
    pub n: usize,
    /// μ0 (n).
    pub x0_mean: Vec<f64>,
    /// L0 (n × n) with L0 L0ᵀ = P0; each nonzero column draws one normal.
    pub p0_factor: Mat<f64>,
    /// H (m × n) and L_R (m × m, L_R L_Rᵀ = R; each nonzero column draws one normal), or None.
    pub measurement: Option<(Mat<f64>, Mat<f64>)>,
    /// Corrections at every measurement epoch, in order.
    pub corrections: Vec<Correction>,
    /// Diagonal blocks of the recorded vector whose moments are all that is asked for at the
    /// recorded epochs (the first row of each row's block; the epoch moments' entries across
    /// blocks are then 0), or None: every entry. The design filters': the truth, each e_f.
    pub moment_blocks: Option<Vec<usize>>,
    /// What is recorded at an epoch (moments, checkpoints, kept runs): r = M s of the state
    /// s (n × n), or s itself (None). The design filters' augmented state is [x; x̂] and its
    /// recorded form [x; e], e = T x − x̂.
    pub recorded: Option<Mat<f64>>,
}

impl EngineModel {
    /// The kernel form of a truth model: no corrections.
    pub fn of(model: &LinearModel) -> Self {
        EngineModel {
            n: model.n(),
            x0_mean: model.x0_mean().to_vec(),
            p0_factor: cholesky_semidefinite(model.p0()),
            measurement: match (model.h(), model.r()) {
                (Some(h), Some(r)) => Some((h.clone(), cholesky_semidefinite(r))),
                _ => None,
            },
            corrections: Vec::new(),
            moment_blocks: None,
            recorded: None,
        }
    }

    /// Measurement dimension m (0 without a measurement model).
    pub fn m(&self) -> usize {
        self.measurement.as_ref().map_or(0, |(h, _)| h.nrows())
    }
}

/// A linear correction of some states by some measurement rows at every measurement epoch k:
/// `x[rows] ← x[rows] − G_k y[from]`, with G_k (rows × from, row-major) from the segment
/// ([`PackedSegment::set_gains`]), applied per lane as an FMA chain over `from` ascending. A
/// design filter's update e ← e − K ν is one (`docs/filters.md` §4).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Correction {
    /// The corrected state rows.
    pub rows: std::ops::Range<usize>,
    /// The measurement rows they are corrected by.
    pub from: std::ops::Range<usize>,
}

impl Correction {
    /// Entries of its gain matrix.
    pub fn len(&self) -> usize {
        self.rows.len() * self.from.len()
    }

    /// True when it corrects nothing.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What every block of an ensemble shares from the model (read-only).
#[derive(Debug, Clone)]
pub(crate) struct ModelPlan {
    pub n: usize,
    x0_mean: Vec<f64>,
    p0: Factor,
    pub meas: Option<MeasPlan>,
    /// Applied at every measurement epoch, in order, after y (see [`Correction`]).
    corrections: Vec<Correction>,
    /// [`EngineModel::moment_blocks`].
    moment_blocks: Option<Vec<usize>>,
    /// M of [`EngineModel::recorded`], and rows without terms (the noise side of the map).
    recorded: Option<(SparseRows, SparseRows)>,
    pub seed: u64,
    /// Process-noise draws turned uniform (a must-fail mutant), see [`NoiseDistribution`].
    uniform_process: bool,
    /// Measurements every this many epochs.
    meas_every: usize,
    /// Kept runs' states every this many epochs (and at the last one and every measurement
    /// epoch).
    keep_every: usize,
    /// The last epoch K.
    steps: usize,
}

impl ModelPlan {
    /// The plan of `model`'s initial state and measurements under `seed`.
    pub(crate) fn new(
        model: &EngineModel,
        seed: u64,
        distribution: NoiseDistribution,
        meas_every: usize,
        keep_every: usize,
        steps: usize,
    ) -> Self {
        let n = model.n;
        let meas = model.measurement.as_ref().map(|(h, r)| {
            assert_eq!(h.ncols(), n);
            let mut hs = SparseRows::default();
            hs.fill_from(h.nrows(), n, |i, j| h[(i, j)], None);
            hs.densify();
            MeasPlan {
                h: hs,
                r: Factor::of(r),
                m: h.nrows(),
            }
        });
        ModelPlan {
            n,
            x0_mean: model.x0_mean.clone(),
            p0: Factor::of(&model.p0_factor),
            meas,
            corrections: model.corrections.clone(),
            moment_blocks: model.moment_blocks.clone(),
            recorded: model.recorded.as_ref().map(|m| {
                assert_eq!((m.nrows(), m.ncols()), (n, n));
                let mut rows = SparseRows::default();
                rows.fill_from(n, n, |i, j| m[(i, j)], None);
                rows.densify();
                (rows, SparseRows::empty(n))
            }),
            seed,
            uniform_process: distribution == NoiseDistribution::Uniform,
            meas_every,
            keep_every: keep_every.max(1),
            steps,
        }
    }

    /// Measurement dimension m (0 without a measurement model).
    pub(crate) fn m(&self) -> usize {
        self.meas.as_ref().map_or(0, |p| p.m)
    }
}

/// Noise-free states riding along a segment's simulated ones, advanced only at their anchor
/// epochs ([`PackedSegment::refill_riding`]; `docs/filters.md` §4: the design filters'
/// estimates). Between two anchors j < k the riding state r moves by the composed map
/// r_k = Ψ_k r_j + c_k; it is coupled to the simulated states only through the measurement
/// rows and the corrections, which act at anchors.
#[derive(Debug, Clone, Copy)]
pub struct RidingSteps<'a> {
    /// The riding states, in independent blocks of these sizes (dim = their sum).
    pub blocks: &'a [usize],
    /// Per step i of the segment (epoch k0 + i → k0 + i + 1), each block's Ψ_{k0+i+1}
    /// (its size squared, row-major) in turn: the map from the last anchor ≤ k0 + i to epoch
    /// k0 + i + 1.
    pub jumps: &'a [f64],
    /// Per step: c_{k0+i+1} (dim), the inputs composed since that anchor; None: all zero.
    pub offsets: Option<&'a [f64]>,
    /// Per step: whether epoch k0 + i + 1 is an anchor (the riding state is stored there).
    /// Every epoch with a measurement must be one.
    pub anchors: &'a [bool],
}

/// The riding states of a packed segment (see [`RidingSteps`]).
#[derive(Debug, Clone, Default)]
struct Riding {
    /// Simulated states (the riding ones are n … n + dim − 1).
    n: usize,
    dim: usize,
    jumps: Vec<SparseRows>,
    offsets: Option<Vec<f64>>,
    anchors: Vec<bool>,
    none: SparseRows,
}

/// The steps k0 … k1 − 1 in kernel form: Φ_k and L_k packed, Γ_k u_k as it is.
#[derive(Debug, Clone)]
pub struct PackedSegment {
    k0: usize,
    k1: usize,
    n: usize,
    lti: Option<std::sync::Arc<PackedStep>>,
    steps: Vec<PackedStep>,
    /// Γ_k u_k of the simulated states (all n of them, or `riding.n`).
    input: Option<Vec<f64>>,
    /// States riding along (None: every state is simulated step by step).
    riding: Option<Riding>,
    /// The corrections' gains at the measurement epochs the segment observes: epoch and offset
    /// into `gains` (every correction's G_k, in order, row-major).
    gain_epochs: Vec<(usize, usize)>,
    gains: Vec<f64>,
}

impl PackedSegment {
    /// Sets the gains of the corrections at the measurement epochs the segment observes:
    /// `epochs[i]` has `gains[i · per_epoch ..][.. per_epoch]`.
    pub fn set_gains(&mut self, epochs: &[usize], gains: Vec<f64>) {
        let per = if epochs.is_empty() {
            0
        } else {
            gains.len() / epochs.len()
        };
        assert_eq!(per * epochs.len(), gains.len());
        self.gain_epochs = epochs
            .iter()
            .enumerate()
            .map(|(i, &k)| (k, i * per))
            .collect();
        self.gains = gains;
    }

    /// The gains at epoch k (empty when the segment has none).
    #[inline(always)]
    fn gains_at(&self, k: usize) -> &[f64] {
        match self.gain_epochs.binary_search_by_key(&k, |e| e.0) {
            Ok(i) => &self.gains[self.gain_epochs[i].1..],
            Err(_) => &[],
        }
    }

    /// `seg` in kernel form; an LTI segment reuses `lti` (the one step, packed once) when given.
    pub fn of(seg: &Segment, lti: Option<&std::sync::Arc<PackedStep>>) -> PackedSegment {
        PackedSegment::refill(None, seg, lti)
    }

    /// [`of`](Self::of), reusing the buffers of `old` (a segment that is done): a long run packs
    /// its segments into the same memory instead of allocating every step afresh.
    pub fn refill(
        old: Option<PackedSegment>,
        seg: &Segment,
        lti: Option<&std::sync::Arc<PackedStep>>,
    ) -> PackedSegment {
        let n = seg.n();
        let (mut spare, mut input, mut gains) = match old {
            Some(o) => (o.steps, o.input.unwrap_or_default(), o.gains),
            None => (Vec::new(), Vec::new(), Vec::new()),
        };
        gains.clear();
        if seg.is_constant() {
            let packed = match lti {
                Some(p) => p.clone(),
                None => std::sync::Arc::new(PackedStep::of(
                    seg.lti_step().expect("an LTI segment has its step"),
                    n,
                )),
            };
            return PackedSegment {
                k0: seg.k0(),
                k1: seg.k1(),
                n,
                lti: Some(packed),
                steps: Vec::new(),
                input: seg.inputs().map(|g| {
                    input.clear();
                    input.extend_from_slice(g);
                    input
                }),
                gain_epochs: Vec::new(),
                gains,
                riding: None,
            };
        }
        spare.truncate(seg.len());
        for (i, k) in (seg.k0()..seg.k1()).enumerate() {
            match spare.get_mut(i) {
                Some(p) => p.fill(seg.step(k), n),
                None => spare.push(PackedStep::of(seg.step(k), n)),
            }
        }
        PackedSegment {
            k0: seg.k0(),
            k1: seg.k1(),
            n,
            lti: None,
            steps: spare,
            input: seg.inputs().map(|g| {
                input.clear();
                input.extend_from_slice(g);
                input
            }),
            gain_epochs: Vec::new(),
            gains,
            riding: None,
        }
    }

    /// `seg` in kernel form with `riding` states after its own (`docs/filters.md` §4: the
    /// design filters' estimates x̂, coupled to the truth only through the measurement rows
    /// and the corrections). Reuses the buffers of `old`.
    pub fn refill_riding(
        old: Option<PackedSegment>,
        seg: &Segment,
        riding: &RidingSteps<'_>,
    ) -> PackedSegment {
        let n = seg.n();
        let len = seg.len();
        let d: usize = riding.blocks.iter().sum();
        let per: usize = riding.blocks.iter().map(|b| b * b).sum();
        assert_eq!(riding.jumps.len(), len * per, "one jump per step");
        assert_eq!(riding.anchors.len(), len, "one anchor flag per step");
        assert!(riding.offsets.is_none_or(|c| c.len() == len * d));
        let mut reuse = None;
        let old = old.map(|mut o| {
            reuse = o.riding.take();
            o
        });
        let mut packed = PackedSegment::refill(old, seg, None);
        let mut r = reuse.unwrap_or_default();
        r.n = n;
        r.dim = d;
        r.none = SparseRows::empty(d);
        r.jumps.resize_with(len, SparseRows::default);
        for (i, m) in r.jumps.iter_mut().enumerate() {
            // Block-diagonal over the riding states.
            let mut psi = &riding.jumps[i * per..(i + 1) * per];
            m.start(d);
            let mut at = 0;
            for &b in riding.blocks {
                for a in 0..b {
                    for c in 0..b {
                        m.put(at + c, psi[a * b + c]);
                    }
                    m.end_row();
                }
                psi = &psi[b * b..];
                at += b;
            }
            SparseRows::prepare_pair(m, &mut r.none, d);
        }
        r.offsets = riding.offsets.map(<[f64]>::to_vec);
        r.anchors.clear();
        r.anchors.extend_from_slice(riding.anchors);
        packed.n = n + d;
        packed.riding = Some(r);
        packed
    }

    /// The first step.
    pub fn k0(&self) -> usize {
        self.k0
    }
    /// One past the last step.
    pub fn k1(&self) -> usize {
        self.k1
    }
    /// Bytes the packed steps take.
    pub fn bytes(&self) -> usize {
        self.steps.iter().map(PackedStep::bytes).sum::<usize>()
            + 8 * self.input.as_ref().map_or(0, Vec::len)
            + 8 * self.gains.len()
    }

    #[inline(always)]
    fn step(&self, k: usize) -> &PackedStep {
        match &self.lti {
            Some(p) => p,
            None => &self.steps[k - self.k0],
        }
    }

    #[inline(always)]
    fn input(&self, k: usize) -> Option<&[f64]> {
        let n = self.riding.as_ref().map_or(self.n, |r| r.n);
        self.input
            .as_ref()
            .map(|g| &g[(k - self.k0) * n..(k - self.k0 + 1) * n])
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

/// A kept run's state at one epoch: lane, step, x (n) and y (m) at measurement epochs.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct KeptState {
    pub lane: usize,
    pub step: usize,
    pub x: Vec<f64>,
    pub y: Option<Vec<f64>>,
}

/// What one block hands back for one segment: its moments at the segment's recorded epochs and
/// the kept runs' states.
#[derive(Debug, Clone, Default)]
pub(crate) struct SegmentOut {
    pub runs: usize,
    /// Recorded epochs × n means, and × n(n+1)/2 packed scatters.
    pub epoch_mean: Vec<f64>,
    pub epoch_m2: Vec<f64>,
    pub meas_mean: Vec<f64>,
    pub meas_m2: Vec<f64>,
    /// Kept lanes' states, lane-major then in step order.
    pub kept: Vec<KeptState>,
}

impl SegmentOut {
    fn sized(&mut self, runs: usize, rec: &SegmentRecording, n: usize, m: usize, stats: bool) {
        let zeroed = |v: &mut Vec<f64>, len: usize| {
            v.clear();
            v.resize(len, 0.0);
        };
        let (ne, nm) = if stats {
            (rec.epochs.len(), rec.meas_epochs.len())
        } else {
            (0, 0)
        };
        self.runs = runs;
        zeroed(&mut self.epoch_mean, ne * n);
        zeroed(&mut self.epoch_m2, ne * n * (n + 1) / 2);
        zeroed(&mut self.meas_mean, nm * m);
        zeroed(&mut self.meas_m2, nm * m * (m + 1) / 2);
        self.kept.clear();
    }

    /// Bytes of a segment output with `epochs` recorded epochs (the runner sizes its window
    /// with it).
    pub(crate) fn bytes_for(epochs: usize, n: usize, m: usize) -> usize {
        8 * epochs * (n + n * (n + 1) / 2 + m + m * (m + 1) / 2)
    }
}

/// What a finished block hands back: the moments of its stacked checkpoint states and the
/// sampled lanes' states at the checkpoints.
#[derive(Debug, Clone, Default)]
pub(crate) struct BlockFinal {
    pub runs: usize,
    pub joint_mean: Vec<f64>,
    pub joint_m2: Vec<f64>,
    /// `[lane][checkpoint][state]` for lanes 0..sample.
    pub sample: Vec<f64>,
}

/// The state a block carries from one segment to the next: its runs' states, its generators
/// and the states at the checkpoints passed so far.
#[derive(Debug, Clone)]
pub(crate) struct BlockState {
    req: BlockRequest,
    stride: usize,
    mask: Vec<f64>,
    /// The epoch `x` is at.
    k: usize,
    x: Vec<f64>,
    /// Checkpoint c's states in rows c·n … (c + 1)·n − 1 (empty without statistics).
    ck: Vec<f64>,
    proc: LaneNormals,
    meas: Option<LaneNormals>,
    /// Whether epoch 0 has been observed.
    started: bool,
}

impl BlockState {
    /// Bytes the state holds (the runner sizes its waves with it).
    pub(crate) fn bytes(plan: &ModelPlan, checkpoints: usize, runs: usize) -> usize {
        let stride = runs.div_ceil(BLOCK_QUANTUM) * BLOCK_QUANTUM;
        let streams = if plan.meas.is_some() { 2 } else { 1 };
        8 * stride * (1 + plan.n + checkpoints * plan.n + streams * 5)
    }
}

/// Buffers a block needs only while it advances (one set per task).
#[derive(Debug, Clone, Default)]
pub(crate) struct Scratch {
    xn: Vec<f64>,
    /// The recorded form of the state (when the model has one).
    rec: Vec<f64>,
    /// The riding rows advanced to an epoch, and the whole state seen at a recorded epoch
    /// between their anchors.
    jump: Vec<f64>,
    view: Vec<f64>,
    dev: Vec<f64>,
    y: Vec<f64>,
    v: Vec<f64>,
    z: Vec<f64>,
    offsets: Vec<usize>,
}

/// Steps served per generator request for n states (each step draws at most n normals).
fn batch_steps(n: usize) -> usize {
    (BATCH_NORMALS / n.max(1)).clamp(1, BATCH_STEPS)
}

/// The block's draws and state at epoch 0: x_0 = μ0 + L0 z from the InitialState stream.
#[inline(always)]
fn start_block_generic(
    path: SimdPath,
    plan: &ModelPlan,
    req: BlockRequest,
    checkpoints: usize,
) -> BlockState {
    let n = plan.n;
    let runs = req.runs;
    assert!(runs >= 1 && req.keep <= runs && req.sample <= runs);
    let streams = |purpose| {
        LaneNormals::new(
            plan.seed,
            req.first_run,
            runs,
            BLOCK_QUANTUM,
            StreamId::of(purpose),
        )
    };
    let mut init = streams(Purpose::InitialState);
    let stride = init.stride();
    let mut x = vec![0.0; n * stride];
    let mut z = vec![0.0; plan.p0.dim.max(1) * stride];
    init.fill_inline(path, plan.p0.dim, &mut z);
    let empty = SparseRows::empty(n);
    affine(
        &mut x,
        n,
        stride,
        &plan.p0.rows,
        &z,
        &empty,
        &z,
        Some(&plan.x0_mean),
    );
    BlockState {
        req,
        stride,
        mask: (0..stride)
            .map(|l| if l < runs { 1.0 } else { 0.0 })
            .collect(),
        k: 0,
        x,
        ck: vec![
            0.0;
            if req.stats {
                checkpoints * n * stride
            } else {
                0
            }
        ],
        proc: streams(Purpose::ProcessNoise),
        meas: plan
            .meas
            .as_ref()
            .map(|_| streams(Purpose::MeasurementNoise)),
        started: false,
    }
}

/// Records epoch k of the block's current state into `out` (slots of `rec`). At a measurement
/// epoch y is computed first (on the state before any correction), then the corrections with
/// `seg`'s gains, then the (corrected) state is recorded.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn observe(
    path: SimdPath,
    plan: &ModelPlan,
    seg: &PackedSegment,
    rec: &SegmentRecording,
    st: &mut BlockState,
    sc: &mut Scratch,
    out: &mut SegmentOut,
    k: usize,
    view: bool,
) {
    let (n, m, stride, runs) = (plan.n, plan.m(), st.stride, st.req.runs);
    let (np, mp) = (n * (n + 1) / 2, m * (m + 1) / 2);
    let i = k - rec.first;
    let keep = st.req.keep;
    let meas_epoch = plan.meas.is_some() && k.is_multiple_of(plan.meas_every);
    assert!(
        !(view && meas_epoch),
        "epoch {k} has a measurement but is not an anchor of the riding states"
    );
    // y at a measurement epoch, when anything needs it.
    let mut y_slot = None;
    let mut have_y = false;
    if let (Some(mp_plan), Some(mr)) = (plan.meas.as_ref(), st.meas.as_mut())
        && meas_epoch
    {
        let slot = if st.req.stats {
            rec.meas_slot[i]
        } else {
            NO_SLOT
        };
        if keep > 0 || slot != NO_SLOT || !plan.corrections.is_empty() {
            mr.fill_inline(path, mp_plan.r.dim, &mut sc.v);
            affine(
                &mut sc.y,
                m,
                stride,
                &mp_plan.h,
                &st.x,
                &mp_plan.r.rows,
                &sc.v,
                None,
            );
            have_y = true;
            y_slot = (slot != NO_SLOT).then_some(slot as usize);
        } else {
            mr.skip_inline(path, mp_plan.r.dim);
        }
    }
    if have_y && !plan.corrections.is_empty() {
        let gains = seg.gains_at(k);
        let mut off = 0;
        for c in &plan.corrections {
            let w = c.from.len();
            for (a, r) in c.rows.clone().enumerate() {
                let row = &mut st.x[r * stride..(r + 1) * stride];
                for (b, j) in c.from.clone().enumerate() {
                    let g = -gains[off + a * w + b];
                    let src = &sc.y[j * stride..(j + 1) * stride];
                    for l in 0..stride {
                        row[l] = g.mul_add(src[l], row[l]);
                    }
                }
            }
            off += c.len();
        }
        // The other buffer holds the riding rows too (`advance_block_generic`).
        if let Some(r) = &seg.riding {
            let ns = r.n * stride;
            sc.xn[ns..].copy_from_slice(&st.x[ns..]);
        }
    }
    // The state as of epoch k: the riding rows seen from their last anchor (`view`).
    let state: &[f64] = if view { &sc.view } else { &st.x };
    let x: &[f64] = match &plan.recorded {
        Some((m, none)) if records_state(plan, rec, st, k) => {
            sc.rec.resize(n * stride, 0.0);
            affine(&mut sc.rec, n, stride, m, state, none, &[], None);
            &sc.rec
        }
        _ => state,
    };
    if st.req.stats {
        let s = rec.epoch_slot[i];
        if s != NO_SLOT {
            let s = s as usize;
            block_moments(
                x,
                n,
                stride,
                &st.mask,
                runs,
                &mut out.epoch_mean[s * n..(s + 1) * n],
                &mut out.epoch_m2[s * np..(s + 1) * np],
                &mut sc.dev,
                path,
                plan.moment_blocks.as_deref(),
            );
        }
        let c = rec.checkpoint_slot[i];
        if c != NO_SLOT {
            let c = c as usize;
            st.ck[c * n * stride..(c + 1) * n * stride].copy_from_slice(x);
        }
    }
    let first_kept = out.kept.len();
    if kept_epoch(plan, k) {
        for l in 0..keep {
            out.kept.push(KeptState {
                lane: l,
                step: k,
                x: (0..n).map(|r| x[r * stride + l]).collect(),
                y: None,
            });
        }
    }
    if have_y {
        if let Some(s) = y_slot {
            block_moments(
                &sc.y,
                m,
                stride,
                &st.mask,
                runs,
                &mut out.meas_mean[s * m..(s + 1) * m],
                &mut out.meas_m2[s * mp..(s + 1) * mp],
                &mut sc.dev,
                path,
                None,
            );
        }
        for (l, ks) in out.kept[first_kept..].iter_mut().enumerate() {
            ks.y = Some((0..m).map(|r| sc.y[r * stride + l]).collect());
        }
    }
}

/// Whether the kept runs' states are recorded at epoch k.
#[inline(always)]
fn kept_epoch(plan: &ModelPlan, k: usize) -> bool {
    k.is_multiple_of(plan.keep_every)
        || k == plan.steps
        || (plan.meas.is_some() && k.is_multiple_of(plan.meas_every))
}

/// Whether `observe` records the block's state at epoch k (moments, checkpoints, kept runs).
#[inline(always)]
fn records_state(plan: &ModelPlan, rec: &SegmentRecording, st: &BlockState, k: usize) -> bool {
    let i = k - rec.first;
    (st.req.stats && (rec.epoch_slot[i] != NO_SLOT || rec.checkpoint_slot[i] != NO_SLOT))
        || (st.req.keep > 0 && kept_epoch(plan, k))
}

/// Advances the block through the steps of `seg` (from its epoch to `seg.k1()`), recording into
/// `out`; false when `stop` was raised first (the state is then unusable).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn advance_block_generic(
    path: SimdPath,
    plan: &ModelPlan,
    seg: &PackedSegment,
    rec: &SegmentRecording,
    st: &mut BlockState,
    sc: &mut Scratch,
    out: &mut SegmentOut,
    stop: Option<&AtomicBool>,
) -> bool {
    let n = plan.n;
    let m = plan.m();
    let stride = st.stride;
    let n_ck = if st.req.stats {
        st.ck.len() / (n * stride).max(1)
    } else {
        0
    };
    let dev_rows = if st.req.stats {
        n.max(m).max(n_ck * n)
    } else {
        0
    };
    let batch = batch_steps(n);
    // Exact lengths: `xn` is swapped with the state, and the last block may be narrower.
    let fit = |v: &mut Vec<f64>, len: usize| v.resize(len, 0.0);
    fit(&mut sc.xn, n * stride);
    fit(&mut sc.dev, dev_rows * stride);
    fit(&mut sc.y, m * stride);
    fit(&mut sc.v, m * stride);
    fit(&mut sc.z, batch * n.max(1) * stride);
    sc.offsets.resize(batch, 0);
    out.sized(st.req.runs, rec, n, m, st.req.stats);
    if let Some(r) = &seg.riding {
        // The riding rows move only at anchors: both buffers hold them.
        let ns = r.n * stride;
        sc.xn[ns..].copy_from_slice(&st.x[ns..]);
    }
    if !st.started {
        debug_assert_eq!((st.k, rec.first), (0, 0));
        observe(path, plan, seg, rec, st, sc, out, 0, false);
        st.started = true;
    }
    assert_eq!(
        st.k, seg.k0,
        "the block is at epoch {} but the segment starts at {}",
        st.k, seg.k0
    );
    let k_end = seg.k1;
    let mut k = st.k;
    let mut next_poll = k;
    while k < k_end {
        if k >= next_poll {
            if let Some(flag) = stop
                && flag.load(Ordering::Relaxed)
            {
                return false;
            }
            next_poll = k + STOP_POLL_STEPS;
        }
        let count = batch.min(k_end - k);
        let mut total = 0;
        for s in 0..count {
            sc.offsets[s] = total;
            total += seg.step(k + s).factor.dim;
        }
        st.proc.fill_inline(path, total, &mut sc.z);
        if plan.uniform_process {
            // Probability integral transform of each normal: exactly uniform, unit variance.
            for v in &mut sc.z[..total * stride] {
                *v = SQRT_3 * erf(*v * std::f64::consts::FRAC_1_SQRT_2);
            }
        }
        for s in 0..count {
            let step = seg.step(k);
            let zs = &sc.z[sc.offsets[s] * stride..];
            let mut view = false;
            match &seg.riding {
                None => {
                    affine(
                        &mut sc.xn,
                        n,
                        stride,
                        &step.phi,
                        &st.x,
                        &step.factor.rows,
                        zs,
                        seg.input(k),
                    );
                    std::mem::swap(&mut st.x, &mut sc.xn);
                }
                Some(r) => {
                    // The simulated rows step by step; the riding ones at their anchors, or
                    // seen from the last anchor where the epoch is recorded in between.
                    let ns = r.n * stride;
                    affine(
                        &mut sc.xn[..ns],
                        r.n,
                        stride,
                        &step.phi,
                        &st.x[..ns],
                        &step.factor.rows,
                        zs,
                        seg.input(k),
                    );
                    // Both buffers hold the riding rows (as of their anchor).
                    std::mem::swap(&mut st.x, &mut sc.xn);
                    let i = k - seg.k0;
                    let anchor = r.anchors[i];
                    if anchor || records_state(plan, rec, st, k + 1) {
                        sc.jump.resize(r.dim * stride, 0.0);
                        affine(
                            &mut sc.jump,
                            r.dim,
                            stride,
                            &r.jumps[i],
                            &st.x[ns..],
                            &r.none,
                            &[],
                            r.offsets.as_ref().map(|c| &c[i * r.dim..(i + 1) * r.dim]),
                        );
                        if anchor {
                            st.x[ns..].copy_from_slice(&sc.jump);
                            sc.xn[ns..].copy_from_slice(&sc.jump);
                        } else {
                            sc.view.resize(n * stride, 0.0);
                            sc.view[..ns].copy_from_slice(&st.x[..ns]);
                            sc.view[ns..].copy_from_slice(&sc.jump);
                            view = true;
                        }
                    }
                }
            }
            k += 1;
            st.k = k;
            observe(path, plan, seg, rec, st, sc, out, k, view);
        }
    }
    true
}

/// The block's joint moments over its first `reached` checkpoints and its sampled lanes.
#[inline(always)]
fn finish_block_generic(
    path: SimdPath,
    plan: &ModelPlan,
    st: &BlockState,
    reached: usize,
    out: &mut BlockFinal,
) {
    let n = plan.n;
    let stride = st.stride;
    let cn = reached * n;
    out.runs = st.req.runs;
    out.joint_mean.clear();
    out.joint_m2.clear();
    out.sample.clear();
    if !st.req.stats || cn == 0 {
        return;
    }
    out.joint_mean.resize(cn, 0.0);
    out.joint_m2.resize(cn * (cn + 1) / 2, 0.0);
    let mut dev = vec![0.0; cn * stride];
    block_moments(
        &st.ck[..cn * stride],
        cn,
        stride,
        &st.mask,
        st.req.runs,
        &mut out.joint_mean,
        &mut out.joint_m2,
        &mut dev,
        path,
        None,
    );
    out.sample.reserve(st.req.sample * cn);
    for l in 0..st.req.sample {
        for r in 0..cn {
            out.sample.push(st.ck[r * stride + l]);
        }
    }
}

multiversion!(
    /// [`start_block_generic`] compiled for `path`.
    fn start_block_on(path_again: SimdPath, plan: &ModelPlan, req: BlockRequest, checkpoints: usize) -> BlockState => start_block_generic
);
multiversion!(
    /// [`advance_block_generic`] compiled for `path`.
    fn advance_block_on(path_again: SimdPath, plan: &ModelPlan, seg: &PackedSegment, rec: &SegmentRecording, st: &mut BlockState, sc: &mut Scratch, out: &mut SegmentOut, stop: Option<&AtomicBool>) -> bool => advance_block_generic
);
multiversion!(
    /// [`finish_block_generic`] compiled for `path`.
    fn finish_block_on(path_again: SimdPath, plan: &ModelPlan, st: &BlockState, reached: usize, out: &mut BlockFinal) => finish_block_generic
);

/// A block at epoch 0 (its initial states drawn; nothing observed yet).
pub(crate) fn start_block(
    path: SimdPath,
    plan: &ModelPlan,
    req: BlockRequest,
    checkpoints: usize,
) -> BlockState {
    start_block_on(path, path, plan, req, checkpoints)
}

/// Advances `st` through `seg`, observing into `out`; false when `stop` was raised first.
#[allow(clippy::too_many_arguments)]
pub(crate) fn advance_block(
    path: SimdPath,
    plan: &ModelPlan,
    seg: &PackedSegment,
    rec: &SegmentRecording,
    st: &mut BlockState,
    sc: &mut Scratch,
    out: &mut SegmentOut,
    stop: Option<&AtomicBool>,
) -> bool {
    advance_block_on(path, path, plan, seg, rec, st, sc, out, stop)
}

/// The joint moments and sample of a block that passed its first `reached` checkpoints.
pub(crate) fn finish_block(
    path: SimdPath,
    plan: &ModelPlan,
    st: &BlockState,
    reached: usize,
    out: &mut BlockFinal,
) {
    finish_block_on(path, path, plan, st, reached, out)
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
    if a.dense_with(b, rows) {
        debug_assert!(a.dense.len() == rows * a.ncols && b.dense.len() == rows * b.ncols);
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
    SparseRows::prepare_pair(&mut a, &mut b, n);
    affine(out, n, stride, &a, x, &b, z, None);
}

multiversion!(
    /// out = Φ x + L z over `stride` lanes (row-major n × n matrices, n × stride lane rows) with
    /// the kernel's arithmetic: exposed for the kernel-vs-faer benchmark only.
    #[doc(hidden)]
    pub fn dense_affine_for_bench(n: usize, stride: usize, phi: &[f64], x: &[f64], l: &[f64], z: &[f64], out: &mut [f64]) => dense_affine_generic
);
