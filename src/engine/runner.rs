//! The ensemble runner: N seeded runs in reduction blocks, streamed through time in segments,
//! scheduled serially or on a local rayon pool, merged in block order into streaming statistics.
//!
//! Owns policy (`docs/architecture.md`): validation of the ensemble settings, the cut into
//! reduction blocks of [`REDUCTION_BLOCK_RUNS`] runs and into waves of blocks, the time segments,
//! a window of blocks on threads, the in-order merge, the [`Observer`] (progress, and the only
//! way to stop a run), what an interrupted ensemble keeps, and the replay of one run. It is the
//! only code of the engine that knows threads. The arithmetic lives in [`super::kernel`] (one
//! block through one segment) and [`super::stats`] (moments); this module never adds floats
//! across blocks except through [`super::fold`] (Chan's merge in block order).
//!
//! # Algorithm
//!
//! Block b holds runs 256·b … min(256·b + 255, N − 1). The blocks are cut into *waves* of at
//! most a memory budget's worth of block states (one wave unless N is very large), and time
//! into *segments* of steps k0 … k1 − 1 that a [`SegmentSource`] supplies (discretized,
//! packed) one at a time. For each wave, for each segment: the wave's blocks advance through the
//! segment on the pool, at most a *window* of them unmerged; the calling thread merges their
//! segment moments strictly in block order into the accumulators of the segment's recorded
//! epochs; meanwhile the next segment is fetched from the source on the pool. With one wave,
//! a segment's epoch moments are final when it is done and go to the [`EnsembleSink`] at once,
//! so memory is flat in the number of steps; with several waves every recorded epoch keeps an
//! accumulator until the last wave. After a wave's last segment each block's stacked
//! checkpoint states give the joint moments and the bounded sample, merged in block order.
//!
//! Every statistic is therefore the same left fold of block moments in block order, whatever
//! the thread count, window, segment length or wave size: bit-identical.
//!
//! # Interruption
//!
//! When the observer answers [`Flow::Stop`], the running segment is abandoned. The result is a
//! smaller valid ensemble: if a wave had completed, every completed wave (whole reduction blocks
//! over every step; the accumulators are restored to the end of the last complete wave);
//! otherwise the first wave's runs over the steps up to the end of the last completed segment
//! (`steps_completed`), with the checkpoints reached so far.
//!
//! # Correctness
//!
//! `tests/engine.rs`: identical bits at 1, 2 and 4 threads, several windows, segment lengths
//! and wave sizes, serial == parallel, replay == ensemble run, interrupted results are smaller
//! valid ensembles.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use super::fold::{BlockSegment, BlockTotals, EpochAccumulators, TotalsFold};
use super::kernel::{
    BlockFinal, BlockRequest, BlockState, EngineModel, KeptRun, KeptState, ModelPlan,
    NoiseDistribution, PackedSegment, PackedStep, Recording, Scratch, SegmentOut, SegmentRecording,
    advance_block, finish_block, start_block,
};
use super::simd::SimdPath;
use super::stats::{CheckpointSample, Moments, REDUCTION_BLOCK_RUNS, StackedMoments};
use crate::discrete::DiscreteModel;
use crate::error::{Error, InputError};
use crate::model::LinearModel;

/// Default bound on the checkpoint sample: the first min(N, 10 000) runs
/// (`docs/statistics.md`, the normality test).
pub const DEFAULT_SAMPLE_CAP: usize = 10_000;

/// Memory the unmerged segment outputs may take before the window shrinks.
const WINDOW_BYTES: usize = 128 << 20;

/// Memory the block states of one wave may take.
const WAVE_BYTES: usize = 96 << 20;

/// Memory one segment's per-step matrices (and their packed copy) may take.
const SEGMENT_BYTES: usize = 1 << 20;

/// Bounds of the automatic segment length.
const MIN_SEGMENT_STEPS: usize = 64;
const MAX_SEGMENT_STEPS: usize = 16_384;

/// How the blocks are scheduled. Never changes a result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Execution {
    /// On the calling thread.
    Serial,
    /// On a local rayon pool of `threads` threads (0 = all cores).
    Parallel {
        /// Pool size; 0 uses every core.
        threads: usize,
    },
}

impl Default for Execution {
    fn default() -> Self {
        Execution::Parallel { threads: 0 }
    }
}

impl Execution {
    /// A local rayon pool of [`threads`](Self::threads) threads named `{name}-{i}` (one thread
    /// for `Serial`).
    pub fn pool(&self, name: &'static str) -> Result<rayon::ThreadPool, Error> {
        rayon::ThreadPoolBuilder::new()
            .num_threads(self.threads())
            .thread_name(move |i| format!("{name}-{i}"))
            .build()
            .map_err(|e| Error::io("building the thread pool", std::io::Error::other(e)))
    }

    /// The number of threads this mode uses on this machine.
    pub fn threads(&self) -> usize {
        match *self {
            Execution::Serial => 1,
            Execution::Parallel { threads: 0 } => {
                std::thread::available_parallelism().map_or(1, |n| n.get())
            }
            Execution::Parallel { threads } => threads,
        }
    }
}

/// What [`EnsembleSettings::recorded_epochs`] returns: the recorded epochs, the recorded
/// measurement epochs, the sorted checkpoints.
pub type RecordedEpochs = (Vec<usize>, Vec<usize>, Vec<usize>);

/// Settings of one ensemble run by [`run_ensemble`] or [`run_streamed`].
#[derive(Debug, Clone, PartialEq)]
pub struct EnsembleSettings {
    /// Number of runs N (≥ 2).
    pub runs: u64,
    /// Master seed.
    pub seed: u64,
    /// Moments are recorded at epochs 0, r, 2r, … and K (r ≥ 1), plus every checkpoint.
    pub record_every: usize,
    /// Acceptance checkpoint steps (each ≤ K; sorted and deduplicated by the runner).
    pub checkpoints: Vec<usize>,
    /// Measurements are simulated at epochs k ≡ 0 (mod this), k = 0 included, when the model
    /// has H (≥ 1).
    pub measurement_every: usize,
    /// Trajectories of runs 0 … keep_runs − 1 are returned (or streamed to the sink).
    pub keep_runs: usize,
    /// The kept runs' states are recorded every this many epochs, at the last one and at every
    /// measurement epoch (1 = every epoch; ≥ 1).
    pub keep_every: usize,
    /// Bound on the checkpoint sample (runs 0 … min(N, cap) − 1).
    pub sample_cap: usize,
    /// Where the blocks run.
    pub execution: Execution,
    /// Most blocks simulated but not yet merged within a segment (0 = automatic: 4 per thread,
    /// shrunk to bound memory). Scheduling only: never changes a result.
    pub window_blocks: usize,
    /// Steps per time segment (0 = automatic, from the memory a step takes). Never changes a
    /// result.
    pub segment_steps: usize,
    /// Reduction blocks per wave (0 = automatic: all of them unless their states exceed the
    /// memory budget). Never changes a result.
    pub wave_blocks: usize,
    /// Instruction-set copy of the kernel (None = the fastest this CPU has). Results are the
    /// same for every path; this exists for equivalence tests and benches.
    pub simd: Option<SimdPath>,
    /// Distribution of the process-noise draws (anything but the default simulates a
    /// deliberately wrong model).
    pub process_noise: NoiseDistribution,
    /// Only these reduction blocks of the ensemble of `runs` runs (a shard,
    /// `docs/distributed.md`); None = all of them. The runs keep their seeds and indices; the
    /// checkpoint sample is the range's first runs (at most `sample_cap`), the kept runs stay
    /// runs 0 … keep_runs − 1 of the whole ensemble (those inside the range).
    pub blocks: Option<std::ops::Range<usize>>,
}

impl EnsembleSettings {
    /// `runs` runs under `seed`, recording every step, no checkpoints, measurements every step,
    /// nothing kept, the default sample cap, all cores, automatic segments and waves.
    pub fn new(runs: u64, seed: u64) -> Self {
        EnsembleSettings {
            runs,
            seed,
            record_every: 1,
            checkpoints: Vec::new(),
            measurement_every: 1,
            keep_runs: 0,
            keep_every: 1,
            sample_cap: DEFAULT_SAMPLE_CAP,
            execution: Execution::default(),
            window_blocks: 0,
            segment_steps: 0,
            wave_blocks: 0,
            simd: None,
            process_noise: NoiseDistribution::Normal,
            blocks: None,
        }
    }

    /// The number of reduction blocks of the whole ensemble.
    pub fn n_blocks(&self) -> usize {
        (self.runs as usize).div_ceil(REDUCTION_BLOCK_RUNS)
    }

    /// The reduction blocks this ensemble runs (all of them unless a shard's).
    pub fn block_range(&self) -> std::ops::Range<usize> {
        self.blocks.clone().unwrap_or(0..self.n_blocks())
    }

    /// The runs of [`block_range`](Self::block_range).
    pub fn range_runs(&self) -> u64 {
        let r = self.block_range();
        let first = (r.start * REDUCTION_BLOCK_RUNS) as u64;
        ((r.end * REDUCTION_BLOCK_RUNS) as u64).min(self.runs) - first.min(self.runs)
    }

    fn validate(&self, steps: usize) -> Result<Vec<usize>, InputError> {
        check_runs(self.runs).map_err(|reason| InputError::at("ensemble.runs", reason))?;
        if self.record_every == 0 {
            return Err(InputError::at(
                "ensemble.record_every",
                "must be >= 1, got 0",
            ));
        }
        if self.measurement_every == 0 {
            return Err(InputError::at(
                "ensemble.measurement_every",
                "must be >= 1, got 0",
            ));
        }
        if self.keep_runs as u64 > self.runs {
            return Err(InputError::at(
                "ensemble.keep_runs",
                format!(
                    "cannot keep {} runs of an ensemble of {}",
                    self.keep_runs, self.runs
                ),
            ));
        }
        if let Execution::Parallel { threads } = self.execution {
            check_threads(threads).map_err(|r| InputError::at("ensemble.threads", r))?;
        }
        if let Some(r) = &self.blocks {
            let nb = self.n_blocks();
            if r.start >= r.end || r.end > nb {
                return Err(InputError::at(
                    "ensemble.blocks",
                    format!(
                        "{}..{} is not a non-empty range of the {nb} reduction blocks",
                        r.start, r.end
                    ),
                ));
            }
            check_runs(self.range_runs()).map_err(|reason| {
                InputError::at("ensemble.blocks", format!("its runs {reason}"))
            })?;
        }
        for (i, &c) in self.checkpoints.iter().enumerate() {
            if c > steps {
                return Err(InputError::at(
                    format!("ensemble.checkpoints[{i}]"),
                    format!("step {c} is past the last step {steps}"),
                ));
            }
        }
        let mut ck = self.checkpoints.clone();
        ck.sort_unstable();
        ck.dedup();
        Ok(ck)
    }

    /// The recorded epochs, the recorded measurement epochs and the sorted checkpoints of an
    /// ensemble of these settings over `steps` steps (a model with H when `has_h`): the epochs
    /// whose accumulators the fold fills.
    ///
    /// # Errors
    /// As [`run_streamed`]'s validation of the settings.
    pub fn recorded_epochs(&self, steps: usize, has_h: bool) -> Result<RecordedEpochs, InputError> {
        let checkpoints = self.validate(steps)?;
        let rec = self.recording(steps, checkpoints, has_h);
        Ok((
            rec.epochs(0..=steps),
            rec.meas_epochs(0..=steps),
            rec.checkpoints,
        ))
    }

    fn recording(&self, steps: usize, checkpoints: Vec<usize>, has_h: bool) -> Recording {
        Recording {
            steps,
            every: self.record_every,
            checkpoints,
            meas_every: self.measurement_every,
            has_h,
        }
    }
}

/// The one check of the run count (an ensemble needs two runs for a sample covariance): the
/// reason, for the caller to attach to its own key.
pub fn check_runs(runs: u64) -> Result<(), String> {
    if runs < 2 {
        Err(format!(
            "must be at least 2 (a sample covariance needs two runs), got {runs}"
        ))
    } else {
        Ok(())
    }
}

/// Most threads an ensemble may ask for.
pub const MAX_THREADS: usize = 4096;

/// The one check of a thread count (0 = every core): the reason, for the caller's key.
pub fn check_threads(threads: usize) -> Result<(), String> {
    if threads > MAX_THREADS {
        Err(format!(
            "{threads} threads is not a sensible thread count (at most {MAX_THREADS})"
        ))
    } else {
        Ok(())
    }
}

/// What an [`Observer`] wants next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Go on.
    Continue,
    /// Stop as soon as possible: the result holds the whole reduction blocks finished so far
    /// and is marked interrupted.
    Stop,
}

/// Hooks the runner calls on the calling thread; every method defaults to doing nothing and
/// going on. Returning [`Flow::Stop`] is the only way to stop a run (a Ctrl-C handler raises a
/// flag that its observer reads).
pub trait Observer {
    /// Before the first block, with the number of runs requested.
    fn on_start(&mut self, _runs_total: u64) -> Flow {
        Flow::Continue
    }
    /// After blocks were merged, and at least every [`POLL_INTERVAL`] while blocks run on a
    /// pool, with the runs merged so far.
    fn on_progress(&mut self, _runs_completed: u64, _runs_total: u64) -> Flow {
        Flow::Continue
    }
}

/// The no-op observer.
impl Observer for () {}

/// Longest time the runner waits for a block without asking the observer.
pub const POLL_INTERVAL: Duration = Duration::from_millis(50);

/// Everything an ensemble produced.
#[derive(Debug, Clone, PartialEq)]
pub struct EnsembleResult {
    /// Runs asked for.
    pub runs_requested: u64,
    /// Runs merged (a multiple of the block size unless the last block is included).
    pub runs_completed: u64,
    /// The last epoch the result covers: K, or less when a stopped first wave kept only the
    /// steps it had completed.
    pub steps_completed: usize,
    /// True when the observer stopped the ensemble early.
    pub interrupted: bool,
    /// The master seed.
    pub seed: u64,
    /// Moments at the recorded epochs 0, r, 2r, …, K and every checkpoint (sorted, unique);
    /// empty when no block finished. [`run_streamed`] hands them to its sink instead.
    pub epochs: Vec<Moments>,
    /// The acceptance checkpoints the result covers (sorted, unique).
    pub checkpoint_steps: Vec<usize>,
    /// Moments of [x(k_1); …; x(k_C)] over those checkpoints.
    pub joint: StackedMoments,
    /// States of the first min(N, cap) runs at those checkpoints.
    pub sample: CheckpointSample,
    /// Moments of y at the recorded epochs that are measurement epochs (empty without H).
    /// [`run_streamed`] hands them to its sink instead.
    pub measurement_epochs: Vec<Moments>,
    /// Runs 0 … keep − 1, in run order. [`run_streamed`] hands their states to its sink
    /// instead.
    pub kept: Vec<KeptRun>,
    /// The kernel copy that ran (does not change any bit).
    pub simd: SimdPath,
}

/// The simulated steps of an ensemble, supplied one segment at a time.
pub trait SegmentSource: Send {
    /// The number of steps K.
    fn n_steps(&self) -> usize;

    /// The memory one step takes in a segment (its matrices and packed copy; 0 for an LTI
    /// model), which sizes the automatic segments.
    fn step_bytes(&self) -> usize;

    /// How many waves the run takes (called once, before the first segment): a source may keep
    /// its segments for the later waves.
    fn waves(&mut self, _waves: usize) {}

    /// The steps k0 … k1 − 1 in kernel form, for wave `wave` (0-based; a source may compute
    /// them again for a later wave or keep them).
    ///
    /// # Errors
    /// A numerical failure of the discretization, or any error of the source's own side work.
    fn segment(&mut self, k0: usize, k1: usize, wave: usize) -> Result<Arc<PackedSegment>, Error>;

    /// A segment the runner is done with, for the source to reuse its buffers.
    fn recycle(&mut self, _seg: Arc<PackedSegment>) {}
}

/// Where a streamed ensemble's results go, in a fixed order: per segment and wave
/// [`segment_started`](Self::segment_started); per segment of the last wave (all of them with
/// one wave) [`segment_done`](Self::segment_done), then the epoch
/// moments, then the measurement moments, then the kept runs' states (run by run, in step
/// order). Every method defaults to doing nothing.
pub trait EnsembleSink {
    /// The runs of wave `wave` are about to go through steps k0 … k1 − 1 (the segment has been
    /// fetched from the source). Called once per segment and wave, before its
    /// [`segment_done`](Self::segment_done); a stopped run may not reach that.
    ///
    /// # Errors
    /// As [`segment_done`](Self::segment_done).
    fn segment_started(&mut self, _k0: usize, _k1: usize, _wave: usize) -> Result<(), Error> {
        Ok(())
    }
    /// The steps k0 … k1 − 1 are done for every run of wave `wave`.
    ///
    /// # Errors
    /// The sink's own (I/O) errors, which end the run.
    fn segment_done(&mut self, _k0: usize, _k1: usize, _wave: usize) -> Result<(), Error> {
        Ok(())
    }
    /// The ensemble moments at a recorded epoch, final.
    ///
    /// # Errors
    /// As [`segment_done`](Self::segment_done).
    fn epoch(&mut self, _moments: &Moments) -> Result<(), Error> {
        Ok(())
    }
    /// The measurement moments at a recorded measurement epoch, final.
    ///
    /// # Errors
    /// As [`segment_done`](Self::segment_done).
    fn measurement(&mut self, _moments: &Moments) -> Result<(), Error> {
        Ok(())
    }
    /// One block's moments over one segment, as they are merged: per segment, the blocks in
    /// block order, before [`segment_done`](Self::segment_done). What a shard log records.
    ///
    /// # Errors
    /// As [`segment_done`](Self::segment_done).
    fn block_segment(&mut self, _part: &BlockSegment<'_>) -> Result<(), Error> {
        Ok(())
    }
    /// One block's joint moments and sample after its last segment, in block order.
    ///
    /// # Errors
    /// As [`segment_done`](Self::segment_done).
    fn block_totals(&mut self, _totals: &BlockTotals<'_>) -> Result<(), Error> {
        Ok(())
    }
    /// Kept run `run` at epoch `step`: its state and, at measurement epochs, its measurement.
    ///
    /// # Errors
    /// As [`segment_done`](Self::segment_done).
    fn kept(
        &mut self,
        _run: u64,
        _step: usize,
        _x: &[f64],
        _y: Option<&[f64]>,
    ) -> Result<(), Error> {
        Ok(())
    }
}

/// The no-op sink.
impl EnsembleSink for () {}

/// A sink that keeps everything in memory: the epoch and measurement moments and the kept runs'
/// whole trajectories (what [`run_ensemble`] returns).
#[derive(Debug, Default)]
pub struct Collect {
    n: usize,
    steps: usize,
    epochs: Vec<Moments>,
    meas: Vec<Moments>,
    kept: BTreeMap<u64, KeptRun>,
}

impl Collect {
    /// A collector for an n-state model over `steps` steps.
    pub fn new(n: usize, steps: usize) -> Self {
        Collect {
            n,
            steps,
            ..Collect::default()
        }
    }

    /// Fills `r`'s epochs, measurement epochs and kept runs with what was collected (the kept
    /// runs of an interrupted result limited to its runs and its steps).
    pub fn into_result(self, mut r: EnsembleResult) -> EnsembleResult {
        let done = r.runs_completed > 0;
        r.epochs = if done { self.epochs } else { Vec::new() };
        r.measurement_epochs = if done { self.meas } else { Vec::new() };
        r.kept = self.kept.into_values().collect();
        if r.interrupted {
            r.kept.retain(|k| k.run < r.runs_completed);
            // A time prefix: the kept states end where the result does.
            let end = r.steps_completed;
            for k in &mut r.kept {
                k.x.truncate((end + 1) * self.n);
                k.y.retain(|(step, _)| *step <= end);
            }
        }
        r
    }
}

impl EnsembleSink for Collect {
    fn epoch(&mut self, m: &Moments) -> Result<(), Error> {
        self.epochs.push(m.clone());
        Ok(())
    }
    fn measurement(&mut self, m: &Moments) -> Result<(), Error> {
        self.meas.push(m.clone());
        Ok(())
    }
    fn kept(&mut self, run: u64, step: usize, x: &[f64], y: Option<&[f64]>) -> Result<(), Error> {
        let (n, steps) = (self.n, self.steps);
        let r = self.kept.entry(run).or_insert_with(|| KeptRun {
            run,
            x: vec![0.0; (steps + 1) * n],
            y: Vec::new(),
        });
        r.x[step * n..(step + 1) * n].copy_from_slice(x);
        if let Some(y) = y {
            r.y.push((step, y.to_vec()));
        }
        Ok(())
    }
}

/// The segments of a discrete model held in memory.
struct ModelSource<'a> {
    dm: &'a DiscreteModel,
    lti: Option<Arc<PackedStep>>,
    /// A packed segment the runner is done with, whose buffers the next one reuses.
    spare: Option<PackedSegment>,
}

impl<'a> ModelSource<'a> {
    fn new(dm: &'a DiscreteModel) -> Self {
        let lti = dm.is_constant().then(|| {
            let seg = dm.segment(0, 0);
            Arc::new(PackedStep::of(seg_step0(&seg), dm.n()))
        });
        ModelSource {
            dm,
            lti,
            spare: None,
        }
    }
}

/// Step 0's matrices of an LTI segment (valid for an empty one too).
fn seg_step0(seg: &crate::discrete::Segment) -> crate::discrete::StepRef<'_> {
    seg.lti_step().expect("an LTI segment")
}

impl SegmentSource for ModelSource<'_> {
    fn n_steps(&self) -> usize {
        self.dm.n_steps()
    }
    fn step_bytes(&self) -> usize {
        if self.dm.is_constant() {
            0
        } else {
            step_bytes_estimate(self.dm.n())
        }
    }
    fn segment(&mut self, k0: usize, k1: usize, _wave: usize) -> Result<Arc<PackedSegment>, Error> {
        Ok(Arc::new(PackedSegment::refill(
            self.spare.take(),
            &self.dm.segment(k0, k1),
            self.lti.as_ref(),
        )))
    }

    fn recycle(&mut self, seg: Arc<PackedSegment>) {
        if let Ok(seg) = Arc::try_unwrap(seg) {
            self.spare = Some(seg);
        }
    }
}

/// The memory of one time-varying step of an n-state model in a segment and its packed copy.
pub fn step_bytes_estimate(n: usize) -> usize {
    8 * (3 * n * n + 2 * (n * n + n * n + n + 1)) + 64
}

/// How the runs are cut in time and in blocks (scheduling only: never changes a result).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Sizes {
    segment_steps: usize,
    wave_blocks: usize,
    window: usize,
}

fn sizes(
    cfg: &EnsembleSettings,
    plan: &ModelPlan,
    rec: &Recording,
    step_bytes: usize,
    n_blocks: usize,
    threads: usize,
) -> Sizes {
    let window = if cfg.window_blocks > 0 {
        cfg.window_blocks
    } else {
        4 * threads
    }
    .max(1);
    let segment_steps = if cfg.segment_steps > 0 {
        cfg.segment_steps
    } else {
        // A segment's matrices within their budget, and the window's unmerged segment outputs
        // within theirs.
        let by_steps = SEGMENT_BYTES.checked_div(step_bytes).unwrap_or(usize::MAX);
        let per_output = WINDOW_BYTES / window;
        let epochs = per_output / SegmentOut::bytes_for(1, plan.n, plan.m()).max(1);
        let by_outputs = epochs
            .saturating_sub(rec.checkpoints.len() + 2)
            .saturating_mul(rec.every);
        by_steps
            .min(by_outputs)
            .clamp(MIN_SEGMENT_STEPS, MAX_SEGMENT_STEPS)
            .min(rec.steps.max(1))
    };
    let state = BlockState::bytes(plan, rec.checkpoints.len(), REDUCTION_BLOCK_RUNS).max(1);
    let wave_blocks = if cfg.wave_blocks > 0 {
        cfg.wave_blocks
    } else {
        (WAVE_BYTES / state).max(window)
    }
    .clamp(1, n_blocks.max(1));
    Sizes {
        segment_steps,
        wave_blocks,
        window,
    }
}

fn block_request(b: usize, cfg: &EnsembleSettings) -> BlockRequest {
    let first = (b * REDUCTION_BLOCK_RUNS) as u64;
    let runs = (cfg.runs - first).min(REDUCTION_BLOCK_RUNS as u64) as usize;
    let lanes_below = |limit: u64| limit.saturating_sub(first).min(runs as u64) as usize;
    // The sample is the first runs of the range (of the ensemble when it is all of it).
    let range_first = (cfg.block_range().start * REDUCTION_BLOCK_RUNS) as u64;
    BlockRequest {
        first_run: first,
        runs,
        keep: lanes_below(cfg.keep_runs as u64),
        sample: lanes_below(range_first.saturating_add(cfg.sample_cap as u64)),
        stats: true,
    }
}

/// The merged state of a run.
#[derive(Debug, Clone)]
struct Merged {
    /// Every recorded epoch (several waves only): ensemble, measurements.
    all: Option<(EpochAccumulators, EpochAccumulators)>,
    totals: TotalsFold,
}

/// What an interrupted ensemble keeps (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kept {
    /// Every run over every step.
    All,
    /// The completed waves, over every step.
    Waves,
    /// The first `blocks` blocks over every step (a stop in the only segment of a one-wave run).
    Blocks(usize),
    /// The first wave's runs over the steps up to `steps`.
    Steps(usize),
}

/// Everything one wave-segment pass needs.
struct Pass<'a> {
    path: SimdPath,
    plan: &'a ModelPlan,
    cfg: &'a EnsembleSettings,
    seg: &'a PackedSegment,
    srec: &'a SegmentRecording,
    /// The wave's blocks, in order.
    blocks: &'a [usize],
    window: usize,
    checkpoints: usize,
    stop: &'a AtomicBool,
}

/// Buffers recycled between the blocks of a pass.
#[derive(Default)]
struct Recycle {
    scratch: Vec<Scratch>,
    outs: Vec<SegmentOut>,
}

/// One block through one segment (started first if it is at epoch 0). Returns its state, its
/// output and whether it finished the segment.
fn run_block(
    p: &Pass<'_>,
    b: usize,
    st: Option<BlockState>,
    recycle: &std::sync::Mutex<Recycle>,
) -> (BlockState, SegmentOut, bool) {
    let mut st =
        st.unwrap_or_else(|| start_block(p.path, p.plan, block_request(b, p.cfg), p.checkpoints));
    let (mut sc, mut out) = {
        let mut r = recycle
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        (
            r.scratch.pop().unwrap_or_default(),
            r.outs.pop().unwrap_or_default(),
        )
    };
    let ok = !p.stop.load(Ordering::Relaxed)
        && advance_block(
            p.path,
            p.plan,
            p.seg,
            p.srec,
            &mut st,
            &mut sc,
            &mut out,
            Some(p.stop),
        );
    recycle
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .scratch
        .push(sc);
    (st, out, ok)
}

/// Advances the blocks of a wave through one segment, merging their outputs in block order with
/// `merge`; fetches the next segment from `source` meanwhile. Returns how many blocks (a prefix)
/// were merged — all of them unless a stop came first — and the next segment.
#[allow(clippy::too_many_arguments)]
fn pass(
    p: &Pass<'_>,
    pool: Option<&rayon::ThreadPool>,
    states: &mut [Option<BlockState>],
    merge: &mut dyn FnMut(usize, &SegmentOut),
    progress: &mut dyn FnMut(usize),
    source: &mut dyn SegmentSource,
    fetch: Option<(usize, usize, usize)>,
) -> Result<(usize, Option<Arc<PackedSegment>>), Error> {
    let recycle = std::sync::Mutex::new(Recycle::default());
    let nb = p.blocks.len();
    let Some(pool) = pool else {
        let mut merged = 0;
        for (i, &b) in p.blocks.iter().enumerate() {
            let (st, out, ok) = run_block(p, b, states[i].take(), &recycle);
            states[i] = Some(st);
            if !ok {
                break;
            }
            merge(b, &out);
            recycle
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .outs
                .push(out);
            merged += 1;
            progress(merged);
        }
        let next = match fetch {
            Some((k0, k1, w)) if merged == nb => Some(source.segment(k0, k1, w)?),
            _ => None,
        };
        return Ok((merged, next));
    };
    let fetched: std::sync::Mutex<Option<Result<Arc<PackedSegment>, Error>>> =
        std::sync::Mutex::new(None);
    let (tx, rx) = std::sync::mpsc::channel::<(usize, BlockState, SegmentOut, bool)>();
    let mut merged = 0;
    let mut taken: Vec<Option<BlockState>> = states.iter_mut().map(Option::take).collect();
    pool.in_place_scope_fifo(|scope| {
        if let Some((k0, k1, w)) = fetch {
            let fetched = &fetched;
            scope.spawn_fifo(move |_| {
                let r = source.segment(k0, k1, w);
                *fetched.lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
            });
        }
        let recycle = &recycle;
        let spawn = |i: usize, st: Option<BlockState>| {
            let tx = tx.clone();
            let b = p.blocks[i];
            scope.spawn_fifo(move |_| {
                let (st, out, ok) = run_block(p, b, st, recycle);
                // The receiver lives until the scope ends.
                let _ = tx.send((i, st, out, ok));
            });
        };
        let mut next_spawn = 0;
        while next_spawn < nb.min(p.window) {
            spawn(next_spawn, taken[next_spawn].take());
            next_spawn += 1;
        }
        // Merge strictly in block order, whatever order the blocks finish in; keep at most
        // `window` blocks simulated but unmerged (bounded memory).
        let mut pending: BTreeMap<usize, (SegmentOut, bool)> = BTreeMap::new();
        let mut stopped = false;
        while merged < nb && !stopped {
            let (i, st, out, ok) = match rx.recv_timeout(POLL_INTERVAL) {
                Ok(done) => done,
                Err(_) => {
                    progress(merged);
                    continue;
                }
            };
            taken[i] = Some(st);
            pending.insert(i, (out, ok));
            while let Some((out, ok)) = pending.remove(&merged) {
                if !ok {
                    stopped = true;
                    break;
                }
                merge(p.blocks[merged], &out);
                recycle
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .outs
                    .push(out);
                merged += 1;
                progress(merged);
                if next_spawn < nb && !p.stop.load(Ordering::Relaxed) {
                    spawn(next_spawn, taken[next_spawn].take());
                    next_spawn += 1;
                }
            }
            // Stopped with nothing in flight: every block spawned before the stop finished and
            // was merged, and no more will be spawned — nothing is left to wait for.
            if merged == next_spawn && merged < nb {
                stopped = true;
            }
        }
    });
    // Every task has ended with the scope: take back the states still in the channel.
    for (i, st, _, _) in rx.try_iter() {
        taken[i] = Some(st);
    }
    for (slot, st) in states.iter_mut().zip(taken) {
        *slot = st;
    }
    let next = fetched
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .transpose()?;
    Ok((merged, if merged == nb { next } else { None }))
}

/// The joint moments and samples of the first `blocks` blocks of a wave over their first
/// `reached` checkpoints, merged in block order (and handed to the sink, block by block).
#[allow(clippy::too_many_arguments)]
fn finish_blocks(
    path: SimdPath,
    plan: &ModelPlan,
    merged: &mut Merged,
    blocks: &[usize],
    states: &[Option<BlockState>],
    reached: usize,
    cfg: &EnsembleSettings,
    sink: &mut dyn EnsembleSink,
) -> Result<(), Error> {
    let mut fin = BlockFinal::default();
    for (&b, st) in blocks.iter().zip(states) {
        let Some(st) = st else {
            continue;
        };
        finish_block(path, plan, st, reached, &mut fin);
        let totals = BlockTotals {
            block: b,
            runs: fin.runs as u64,
            checkpoints: reached,
            joint_mean: &fin.joint_mean,
            joint_m2: &fin.joint_m2,
            sample_runs: block_request(b, cfg).sample,
            sample: &fin.sample,
        };
        merged.totals.add(&totals);
        sink.block_totals(&totals)?;
    }
    Ok(())
}

/// Runs the ensemble of `cfg` on the simulated steps of `source`, with x(0) ~ N(μ0, P0) and the
/// measurement model (H, R) of `model`, streaming the finished moments and kept states to
/// `sink` (see [`EnsembleSink`] for the order). The returned result carries the checkpoints,
/// the joint stack, the sample and the counts; its `epochs`, `measurement_epochs` and `kept`
/// are empty (they went to the sink).
///
/// The `observer` hears of the progress on the calling thread, in run equivalents of the work
/// done, and may stop the run (see the module doc for what an interrupted ensemble keeps). With
/// [`Execution::Serial`] it is asked between blocks; on a pool at least every
/// [`POLL_INTERVAL`], and a running block notices a stop within 256 of its steps.
///
/// # Errors
/// Invalid settings ([`InputError`] naming the `ensemble.*` key), a thread pool that cannot be
/// built, the source's and the sink's errors.
pub fn run_streamed(
    model: &LinearModel,
    source: &mut dyn SegmentSource,
    cfg: &EnsembleSettings,
    sink: &mut dyn EnsembleSink,
    observer: &mut dyn Observer,
) -> Result<EnsembleResult, Error> {
    run_streamed_on(&EngineModel::of(model), source, cfg, sink, observer)
}

/// [`run_streamed`] of a model in kernel form (an augmented one: `crate::filter`); the
/// source's segments are over its `n` states.
///
/// # Errors
/// As [`run_streamed`].
pub fn run_streamed_on(
    model: &EngineModel,
    source: &mut dyn SegmentSource,
    cfg: &EnsembleSettings,
    sink: &mut dyn EnsembleSink,
    observer: &mut dyn Observer,
) -> Result<EnsembleResult, Error> {
    let steps = source.n_steps();
    let checkpoints = cfg.validate(steps)?;
    let rec = cfg.recording(steps, checkpoints, model.measurement.is_some());
    let plan = ModelPlan::new(
        model,
        cfg.seed,
        cfg.process_noise,
        cfg.measurement_every,
        cfg.keep_every,
        steps,
    );
    let threads = cfg.execution.threads();
    let pool = match cfg.execution {
        Execution::Serial => None,
        Execution::Parallel { .. } => Some(cfg.execution.pool("truthsim")?),
    };
    let path = cfg.simd.unwrap_or_else(SimdPath::detect);
    let range = cfg.block_range();
    let n_blocks = range.len();
    let runs_total = cfg.range_runs();
    let sz = sizes(cfg, &plan, &rec, source.step_bytes(), n_blocks, threads);
    let n_waves = n_blocks.div_ceil(sz.wave_blocks);
    let segments: Vec<(usize, usize)> = (0..steps.div_ceil(sz.segment_steps).max(1))
        .map(|s| {
            (
                s * sz.segment_steps,
                ((s + 1) * sz.segment_steps).min(steps),
            )
        })
        .collect();
    let (n, m) = (plan.n, plan.m());
    let mut merged = Merged {
        all: (n_waves > 1).then(|| {
            (
                EpochAccumulators::new(rec.epochs(0..=steps), n),
                EpochAccumulators::new(rec.meas_epochs(0..=steps), m),
            )
        }),
        totals: TotalsFold::new(n, rec.checkpoints.len(), cfg.sample_cap),
    };
    // Raised once the observer said stop; running blocks poll it.
    let stop = AtomicBool::new(false);
    let ask = |flow: Flow| {
        if flow == Flow::Stop {
            stop.store(true, Ordering::Relaxed);
        }
    };
    ask(observer.on_start(runs_total));
    crate::timing::mark("engine: planned");
    // Progress in run equivalents: each (wave, segment) unit is worth N runs over all units, and
    // the runs merged in the running unit count in proportion (with one wave and one segment:
    // the runs merged so far).
    let units = (n_waves * segments.len()).max(1) as u128;
    let equivalent = |wave: usize, seg: usize, merged_blocks: &[usize]| -> u64 {
        let merged_runs: u128 = merged_blocks
            .iter()
            .map(|&b| block_request(b, cfg).runs as u128)
            .sum();
        let done = (wave * segments.len() + seg) as u128 * runs_total as u128
            + merged_runs * n_waves as u128;
        (done / units) as u64
    };
    let mut kept_what = Kept::All;
    let mut snapshot: Option<Merged> = None;
    source.waves(n_waves);
    let mut fetched = if stop.load(Ordering::Relaxed) {
        None
    } else {
        let (k0, k1) = segments[0];
        Some(match &pool {
            // On the pool, so a source that works in parallel uses the run's threads.
            Some(pool) => pool.install(|| source.segment(k0, k1, 0))?,
            None => source.segment(k0, k1, 0)?,
        })
    };
    'waves: for wave in 0..n_waves {
        if stop.load(Ordering::Relaxed) {
            kept_what = if wave == 0 {
                Kept::Steps(0)
            } else {
                Kept::Waves
            };
            break;
        }
        let blocks: Vec<usize> = (range.start + wave * sz.wave_blocks
            ..(range.start + (wave + 1) * sz.wave_blocks).min(range.end))
            .collect();
        if n_waves > 1 {
            snapshot = Some(merged.clone());
        }
        let mut states: Vec<Option<BlockState>> = blocks.iter().map(|_| None).collect();
        let mut reached = 0;
        for (si, &(k0, k1)) in segments.iter().enumerate() {
            let seg = match fetched.take() {
                Some(s) => s,
                None => match &pool {
                    Some(pool) => pool.install(|| source.segment(k0, k1, wave))?,
                    None => source.segment(k0, k1, wave)?,
                },
            };
            sink.segment_started(k0, k1, wave)?;
            let fetch = match segments.get(si + 1) {
                Some(&(a, b)) => Some((a, b, wave)),
                None if wave + 1 < n_waves => Some((segments[0].0, segments[0].1, wave + 1)),
                None => None,
            };
            let srec = SegmentRecording::new(&rec, k0, k1);
            let mut seg_acc = (
                EpochAccumulators::new(srec.epochs.clone(), n),
                EpochAccumulators::new(srec.meas_epochs.clone(), m),
            );
            let mut kept: Vec<(u64, KeptState)> = Vec::new();
            let epoch_offset = merged.all.as_ref().map(|(a, _)| {
                a.epochs()
                    .partition_point(|&k| k < srec.epochs.first().copied().unwrap_or(usize::MAX))
            });
            let meas_offset = merged.all.as_ref().map(|(_, a)| {
                a.epochs().partition_point(|&k| {
                    k < srec.meas_epochs.first().copied().unwrap_or(usize::MAX)
                })
            });
            let p = Pass {
                path,
                plan: &plan,
                cfg,
                seg: &seg,
                srec: &srec,
                blocks: &blocks,
                window: sz.window,
                checkpoints: rec.checkpoints.len(),
                stop: &stop,
            };
            let mut sink_error: Option<Error> = None;
            let mut merge = |b: usize, out: &SegmentOut| {
                let runs = out.runs as u64;
                match &mut merged.all {
                    Some((all, meas)) => {
                        all.merge(
                            epoch_offset.unwrap_or(0),
                            runs,
                            &out.epoch_mean,
                            &out.epoch_m2,
                        );
                        meas.merge(meas_offset.unwrap_or(0), runs, &out.meas_mean, &out.meas_m2);
                    }
                    None => {
                        seg_acc.0.merge(0, runs, &out.epoch_mean, &out.epoch_m2);
                        seg_acc.1.merge(0, runs, &out.meas_mean, &out.meas_m2);
                    }
                }
                if sink_error.is_none() {
                    let part = BlockSegment {
                        block: b,
                        runs,
                        epochs: &srec.epochs,
                        mean: &out.epoch_mean,
                        m2: &out.epoch_m2,
                        meas_epochs: &srec.meas_epochs,
                        meas_mean: &out.meas_mean,
                        meas_m2: &out.meas_m2,
                    };
                    if let Err(e) = sink.block_segment(&part) {
                        // Ends the run once the pass is back.
                        sink_error = Some(e);
                        stop.store(true, Ordering::Relaxed);
                    }
                }
                let first = (b * REDUCTION_BLOCK_RUNS) as u64;
                kept.extend(
                    out.kept
                        .iter()
                        .map(|ks| (first + ks.lane as u64, ks.clone())),
                );
            };
            let mut progress = |done: usize| {
                ask(observer.on_progress(equivalent(wave, si, &blocks[..done]), runs_total))
            };
            let (done, next) = pass(
                &p,
                pool.as_ref(),
                &mut states,
                &mut merge,
                &mut progress,
                source,
                fetch,
            )?;
            if let Some(e) = sink_error {
                return Err(e);
            }
            fetched = next;
            source.recycle(seg);
            if done < blocks.len() {
                // Stopped inside the segment.
                kept_what = match (n_waves, segments.len()) {
                    (1, 1) => Kept::Blocks(done),
                    _ if wave > 0 => Kept::Waves,
                    _ => Kept::Steps(if si == 0 { 0 } else { segments[si - 1].1 }),
                };
                if let Kept::Blocks(j) = kept_what {
                    // The merged prefix of blocks is complete: its moments are final.
                    sink.segment_done(k0, k1, wave)?;
                    seg_acc.0.emit(steps, &mut |mo| sink.epoch(mo))?;
                    seg_acc.1.emit(steps, &mut |mo| sink.measurement(mo))?;
                    emit_kept(sink, &mut kept)?;
                    finish_blocks(
                        path,
                        &plan,
                        &mut merged,
                        &blocks[..j],
                        &states[..j],
                        rec.checkpoints.len(),
                        cfg,
                        sink,
                    )?;
                } else if let Kept::Steps(through) = kept_what
                    && si > 0
                {
                    // The first wave's runs over the completed segments (none before the first).
                    let reached_now = rec.checkpoints.partition_point(|&k| k <= through);
                    finish_blocks(
                        path,
                        &plan,
                        &mut merged,
                        &blocks,
                        &states,
                        reached_now,
                        cfg,
                        sink,
                    )?;
                }
                break 'waves;
            }
            reached = rec.checkpoints.partition_point(|&k| k <= k1);
            sink.segment_done(k0, k1, wave)?;
            if merged.all.is_none() {
                seg_acc.0.emit(steps, &mut |mo| sink.epoch(mo))?;
                seg_acc.1.emit(steps, &mut |mo| sink.measurement(mo))?;
            }
            emit_kept(sink, &mut kept)?;
            if stop.load(Ordering::Relaxed) && si + 1 < segments.len() {
                kept_what = if wave > 0 {
                    Kept::Waves
                } else {
                    Kept::Steps(k1)
                };
                if wave == 0 {
                    finish_blocks(
                        path,
                        &plan,
                        &mut merged,
                        &blocks,
                        &states,
                        reached,
                        cfg,
                        sink,
                    )?;
                }
                break 'waves;
            }
        }
        finish_blocks(
            path,
            &plan,
            &mut merged,
            &blocks,
            &states,
            reached,
            cfg,
            sink,
        )?;
        snapshot = None;
        if stop.load(Ordering::Relaxed) && wave + 1 < n_waves {
            kept_what = Kept::Waves;
            break;
        }
    }

    // What an interrupted ensemble keeps.
    if kept_what == Kept::Waves
        && let Some(before) = snapshot.take()
    {
        merged = before;
    }
    let steps_completed = match kept_what {
        Kept::Steps(through) => through,
        _ => steps,
    };
    let runs_completed = merged.totals.runs();
    if let Some((all, meas)) = &merged.all
        && runs_completed > 0
    {
        all.emit(steps_completed, &mut |mo| sink.epoch(mo))?;
        meas.emit(steps_completed, &mut |mo| sink.measurement(mo))?;
    }
    crate::timing::mark("engine: blocks merged");
    let mut checkpoint_steps = rec.checkpoints.clone();
    checkpoint_steps.retain(|&k| k <= steps_completed);
    let (joint, sample) = merged.totals.finish(&checkpoint_steps);
    Ok(EnsembleResult {
        runs_requested: runs_total,
        runs_completed,
        steps_completed,
        interrupted: kept_what != Kept::All,
        seed: cfg.seed,
        epochs: Vec::new(),
        checkpoint_steps,
        joint,
        sample,
        measurement_epochs: Vec::new(),
        kept: Vec::new(),
        simd: path,
    })
}

/// The kept runs' states of a segment, run by run in step order.
fn emit_kept(sink: &mut dyn EnsembleSink, kept: &mut [(u64, KeptState)]) -> Result<(), Error> {
    kept.sort_by_key(|(run, ks)| (*run, ks.step));
    for (run, ks) in kept.iter() {
        sink.kept(*run, ks.step, &ks.x, ks.y.as_deref())?;
    }
    Ok(())
}

/// Runs the ensemble of `cfg` on the discrete model `dm` held in memory (the model that is
/// *simulated*: pass a mutated one to simulate something other than the analytic side), with
/// x(0) ~ N(μ0, P0) and the measurement model (H, R) of `model`, and returns everything,
/// epochs and kept trajectories included. [`run_streamed`] with a collecting sink.
///
/// # Errors
/// As [`run_streamed`].
pub fn run_ensemble(
    dm: &DiscreteModel,
    model: &LinearModel,
    cfg: &EnsembleSettings,
    observer: &mut dyn Observer,
) -> Result<EnsembleResult, Error> {
    assert_eq!(
        dm.n(),
        model.n(),
        "discrete model and linear model have different state counts"
    );
    let mut source = ModelSource::new(dm);
    let mut sink = Collect::new(dm.n(), dm.n_steps());
    let r = run_streamed(model, &mut source, cfg, &mut sink, observer)?;
    Ok(sink.into_result(r))
}

/// Replays run `run` alone with the ensemble's kernel: the same trajectory and measurements,
/// bit for bit, as run `run` inside [`run_ensemble`] with the same `dm`, `model`, seed and
/// measurement cadence (the other settings of `cfg` do not matter).
///
/// # Errors
/// A measurement cadence of 0.
pub fn replay_run(
    dm: &DiscreteModel,
    model: &LinearModel,
    cfg: &EnsembleSettings,
    run: u64,
) -> Result<KeptRun, Error> {
    let mut sink = Collect::new(dm.n(), dm.n_steps());
    replay_streamed(
        model,
        &mut ModelSource::new(dm),
        cfg,
        run,
        &mut |k, x, y| sink.kept(run, k, x, y),
    )?;
    Ok(sink
        .kept
        .into_values()
        .next()
        .expect("the replayed run is kept"))
}

/// The callback of a replay: `visit(k, x_k, y_k)`, y only at measurement epochs.
pub type EpochVisitor<'a> = dyn FnMut(usize, &[f64], Option<&[f64]>) -> Result<(), Error> + 'a;

/// [`replay_run`] on the steps of `source`, one segment at a time: `visit(k, x_k, y_k)` at every
/// epoch, with y at the measurement epochs.
///
/// # Errors
/// A measurement cadence of 0, the source's and `visit`'s errors.
pub fn replay_streamed(
    model: &LinearModel,
    source: &mut dyn SegmentSource,
    cfg: &EnsembleSettings,
    run: u64,
    visit: &mut EpochVisitor<'_>,
) -> Result<(), Error> {
    replay_streamed_on(&EngineModel::of(model), source, cfg, run, visit)
}

/// [`replay_streamed`] of a model in kernel form.
///
/// # Errors
/// As [`replay_streamed`].
pub fn replay_streamed_on(
    model: &EngineModel,
    source: &mut dyn SegmentSource,
    cfg: &EnsembleSettings,
    run: u64,
    visit: &mut EpochVisitor<'_>,
) -> Result<(), Error> {
    if cfg.measurement_every == 0 {
        return Err(InputError::at("ensemble.measurement_every", "must be >= 1, got 0").into());
    }
    let steps = source.n_steps();
    let plan = ModelPlan::new(
        model,
        cfg.seed,
        cfg.process_noise,
        cfg.measurement_every,
        cfg.keep_every,
        steps,
    );
    let rec = cfg.recording(steps, Vec::new(), model.measurement.is_some());
    let req = BlockRequest {
        first_run: run,
        runs: 1,
        keep: 1,
        sample: 0,
        stats: false,
    };
    let path = cfg.simd.unwrap_or_else(SimdPath::detect);
    let len = sizes(cfg, &plan, &rec, source.step_bytes(), 1, 1).segment_steps;
    source.waves(1);
    let mut st = start_block(path, &plan, req, 0);
    let (mut sc, mut out) = (Scratch::default(), SegmentOut::default());
    let mut k0 = 0;
    loop {
        let k1 = (k0 + len).min(steps);
        let seg = source.segment(k0, k1, 0)?;
        let srec = SegmentRecording::new(&rec, k0, k1);
        advance_block(path, &plan, &seg, &srec, &mut st, &mut sc, &mut out, None);
        for ks in &out.kept {
            visit(ks.step, &ks.x, ks.y.as_deref())?;
        }
        if k1 == steps {
            return Ok(());
        }
        k0 = k1;
    }
}
