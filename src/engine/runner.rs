//! The ensemble runner: N seeded runs in reduction blocks, scheduled serially or on a local
//! rayon pool, merged in block order into streaming statistics.
//!
//! Owns policy (`docs/architecture.md`): validation of the ensemble settings, the cut into
//! reduction blocks of [`REDUCTION_BLOCK_RUNS`] runs, a window of blocks on threads, the
//! in-order merge, the [`Observer`] (progress, and the only way to stop a run) and the replay of
//! one run. It is the only code of the engine that knows threads. The arithmetic lives in
//! [`super::kernel`] (one block) and [`super::stats`] (moments); this module never adds floats
//! across blocks except through [`MomentAccumulator::merge_parts`] in block order.
//!
//! # Algorithm
//!
//! Block b holds runs 256·b … min(256·b + 255, N − 1). Blocks are spawned in order on a local
//! rayon pool, at most a *window* of them simulated but not yet merged; the calling thread
//! receives finished blocks in whatever order they finish, holds them in a reorder buffer and
//! merges strictly in block order, spawning the next block each time one is merged (no wave
//! barrier; memory bounded by the window). The window only trades memory for idle time: every
//! statistic is the same left fold of block moments in block order whatever the thread count
//! or window, hence bit-identical. When the observer answers [`Flow::Stop`], unfinished blocks
//! are dropped and only the longest finished prefix of blocks is merged, so an interrupted
//! result is exactly the result of a smaller ensemble of whole blocks.
//!
//! # Correctness
//!
//! `tests/engine.rs`: identical bits at 1, 2 and 4 threads and several windows, serial ==
//! parallel, replay == ensemble run, interrupted results are whole-block prefixes.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use rayon::prelude::*;

use super::kernel::{
    BlockOut, BlockRequest, KeptRun, NO_SLOT, NoiseDistribution, PackedStep, Recording, SimPlan,
    simulate_block,
};
use super::simd::SimdPath;
use super::stats::{
    CheckpointSample, MomentAccumulator, Moments, REDUCTION_BLOCK_RUNS, StackedMoments,
};
use crate::discrete::DiscreteModel;
use crate::error::{Error, InputError};
use crate::model::LinearModel;

/// Default bound on the checkpoint sample: the first min(N, 10 000) runs
/// (`docs/statistics.md`, the normality test).
pub const DEFAULT_SAMPLE_CAP: usize = 10_000;

/// Memory the runner lets the unmerged block results take before it shrinks the window.
const WAVE_MEMORY_BYTES: usize = 256 << 20;

/// How the blocks are scheduled. Never changes a result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Execution {
    /// On the calling thread.
    Serial,
    /// On a local rayon pool of `threads` threads (0 = all cores).
    Parallel { threads: usize },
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

/// Settings of one ensemble run by [`run_ensemble`].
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
    /// Trajectories of runs 0 … keep_runs − 1 are returned.
    pub keep_runs: usize,
    /// Bound on the checkpoint sample (runs 0 … min(N, cap) − 1).
    pub sample_cap: usize,
    /// Where the blocks run.
    pub execution: Execution,
    /// Most blocks simulated but not yet merged (0 = automatic: 2 per thread, shrunk to bound
    /// memory; 2 per thread: with no barrier between blocks that keeps every thread busy).
    /// Scheduling only: never changes a result.
    pub window_blocks: usize,
    /// Instruction-set copy of the kernel (None = the fastest this CPU has). Results are the
    /// same for every path; this exists for equivalence tests and benches.
    pub simd: Option<SimdPath>,
    /// Distribution of the process-noise draws (anything but the default simulates a
    /// deliberately wrong model).
    pub process_noise: NoiseDistribution,
}

impl EnsembleSettings {
    /// `runs` runs under `seed`, recording every step, no checkpoints, measurements every step,
    /// nothing kept, the default sample cap, all cores.
    pub fn new(runs: u64, seed: u64) -> Self {
        EnsembleSettings {
            runs,
            seed,
            record_every: 1,
            checkpoints: Vec::new(),
            measurement_every: 1,
            keep_runs: 0,
            sample_cap: DEFAULT_SAMPLE_CAP,
            execution: Execution::default(),
            window_blocks: 0,
            simd: None,
            process_noise: NoiseDistribution::Normal,
        }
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

    fn recording(&self, steps: usize, checkpoints: Vec<usize>, has_h: bool) -> Recording {
        let mut epochs: Vec<usize> = (0..=steps).step_by(self.record_every).collect();
        epochs.push(steps);
        epochs.extend_from_slice(&checkpoints);
        epochs.sort_unstable();
        epochs.dedup();
        let meas_epochs: Vec<usize> = if has_h {
            epochs
                .iter()
                .copied()
                .filter(|k| k % self.measurement_every == 0)
                .collect()
        } else {
            Vec::new()
        };
        let slots = |list: &[usize]| {
            let mut v = vec![NO_SLOT; steps + 1];
            for (i, &k) in list.iter().enumerate() {
                v[k] = i as u32;
            }
            v
        };
        Recording {
            epoch_slot: slots(&epochs),
            checkpoint_slot: slots(&checkpoints),
            meas_slot: slots(&meas_epochs),
            epochs,
            checkpoints,
            meas_epochs,
            meas_every: self.measurement_every,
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
    /// True when the observer stopped the ensemble early.
    pub interrupted: bool,
    /// The master seed.
    pub seed: u64,
    /// Moments at the recorded epochs 0, r, 2r, …, K and every checkpoint (sorted, unique);
    /// empty when no block finished.
    pub epochs: Vec<Moments>,
    /// The acceptance checkpoints (sorted, unique).
    pub checkpoint_steps: Vec<usize>,
    /// Moments of [x(k_1); …; x(k_C)] over the checkpoints.
    pub joint: StackedMoments,
    /// States of the first min(N, cap) runs at the checkpoints.
    pub sample: CheckpointSample,
    /// Moments of y at the recorded epochs that are measurement epochs (empty without H).
    pub measurement_epochs: Vec<Moments>,
    /// Runs 0 … keep − 1, in run order.
    pub kept: Vec<KeptRun>,
    /// The kernel copy that ran (does not change any bit).
    pub simd: SimdPath,
}

/// In-order accumulation of block results.
struct Merger {
    n: usize,
    m: usize,
    epochs: Vec<MomentAccumulator>,
    meas: Vec<MomentAccumulator>,
    joint: MomentAccumulator,
    sample: Vec<f64>,
    sample_runs: usize,
    kept: Vec<KeptRun>,
    runs: u64,
}

impl Merger {
    fn new(plan: &SimPlan) -> Self {
        let (n, m) = (plan.n, plan.m());
        Merger {
            n,
            m,
            epochs: (0..plan.rec.epochs.len())
                .map(|_| MomentAccumulator::new(n))
                .collect(),
            meas: (0..plan.rec.meas_epochs.len())
                .map(|_| MomentAccumulator::new(m))
                .collect(),
            joint: MomentAccumulator::new(plan.rec.checkpoints.len() * n),
            sample: Vec::new(),
            sample_runs: 0,
            kept: Vec::new(),
            runs: 0,
        }
    }

    /// Merges block `b` (its kept runs and sample move out; its buffers can be reused).
    fn merge(&mut self, b: &mut BlockOut, sample_lanes: usize) {
        let c = b.runs as u64;
        let (n, m) = (self.n, self.m);
        let (np, mp) = (n * (n + 1) / 2, m * (m + 1) / 2);
        for (e, acc) in self.epochs.iter_mut().enumerate() {
            acc.merge_parts(
                c,
                &b.epoch_mean[e * n..(e + 1) * n],
                &b.epoch_m2[e * np..(e + 1) * np],
            );
        }
        for (e, acc) in self.meas.iter_mut().enumerate() {
            acc.merge_parts(
                c,
                &b.meas_mean[e * m..(e + 1) * m],
                &b.meas_m2[e * mp..(e + 1) * mp],
            );
        }
        if self.joint.dim() > 0 {
            self.joint.merge_parts(c, &b.joint_mean, &b.joint_m2);
        }
        self.sample.extend_from_slice(&b.sample);
        self.sample_runs += sample_lanes;
        self.kept.append(&mut b.kept);
        self.runs += c;
    }
}

fn block_request(b: usize, cfg: &EnsembleSettings) -> BlockRequest {
    let first = (b * REDUCTION_BLOCK_RUNS) as u64;
    let runs = (cfg.runs - first).min(REDUCTION_BLOCK_RUNS as u64) as usize;
    let lanes_below = |limit: u64| limit.saturating_sub(first).min(runs as u64) as usize;
    BlockRequest {
        first_run: first,
        runs,
        keep: lanes_below(cfg.keep_runs as u64),
        sample: lanes_below(cfg.sample_cap as u64),
        stats: true,
    }
}

/// The packed steps of a time-varying model, in step order (empty for an LTI model), on `pool`
/// when there is one: each step is packed on its own, so the result does not depend on it.
fn pack_steps(dm: &DiscreteModel, pool: Option<&rayon::ThreadPool>) -> Vec<PackedStep> {
    if dm.is_constant() {
        return Vec::new();
    }
    let pack = |k: usize| PackedStep::of(dm.step(k));
    match pool {
        Some(pool) => pool.install(|| (0..dm.n_steps()).into_par_iter().map(pack).collect()),
        None => (0..dm.n_steps()).map(pack).collect(),
    }
}

/// Runs the ensemble of `cfg` on the discrete model `dm` (the model that is *simulated*: pass a
/// mutated one to simulate something other than the analytic side), with x(0) ~ N(μ0, P0) and
/// the measurement model (H, R) of `model`.
///
/// The `observer` hears of the progress on the calling thread and may stop the run: the result
/// then holds the finished whole-block prefix and `interrupted` is true. With
/// [`Execution::Serial`] the observer is asked between blocks; on a pool at least every
/// [`POLL_INTERVAL`], and a running block notices a stop within 256 of its steps.
///
/// # Errors
/// Invalid settings ([`InputError`] naming the `ensemble.*` key), or a thread pool that cannot
/// be built.
pub fn run_ensemble(
    dm: &DiscreteModel,
    model: &LinearModel,
    cfg: &EnsembleSettings,
    observer: &mut dyn Observer,
) -> Result<EnsembleResult, Error> {
    let checkpoints = cfg.validate(dm.n_steps())?;
    let rec = cfg.recording(dm.n_steps(), checkpoints, model.h().is_some());
    let threads = cfg.execution.threads();
    let pool = match cfg.execution {
        Execution::Serial => None,
        Execution::Parallel { .. } => Some(cfg.execution.pool("truthsim")?),
    };
    let varying = pack_steps(dm, pool.as_ref());
    let plan = SimPlan::new(dm, model, rec, cfg.seed, cfg.process_noise, varying);
    crate::timing::mark("engine: steps packed");
    let path = cfg.simd.unwrap_or_else(SimdPath::detect);
    let n_blocks = (cfg.runs as usize).div_ceil(REDUCTION_BLOCK_RUNS);
    let mut merger = Merger::new(&plan);
    // Raised once the observer said stop; running blocks poll it.
    let stop = AtomicBool::new(false);
    let mut interrupted = false;
    let ask = |flow: Flow| {
        if flow == Flow::Stop {
            stop.store(true, Ordering::Relaxed);
        }
    };
    ask(observer.on_start(cfg.runs));

    // Block results are recycled (their buffers reused by later blocks), so a long ensemble
    // does not churn the allocator: memory stays flat in N.
    let mut recycled: Option<BlockOut> = None;
    match &pool {
        None => {
            for b in 0..n_blocks {
                if stop.load(Ordering::Relaxed) {
                    interrupted = true;
                    break;
                }
                let req = block_request(b, cfg);
                match simulate_block(path, &plan, req, Some(&stop), recycled.take()) {
                    Some(mut out) => {
                        merger.merge(&mut out, req.sample);
                        recycled = Some(out);
                    }
                    None => {
                        interrupted = true;
                        break;
                    }
                }
                ask(observer.on_progress(merger.runs, cfg.runs));
            }
        }
        Some(pool) => {
            let window = if cfg.window_blocks > 0 {
                cfg.window_blocks
            } else {
                let per_block = BlockOut::stats_bytes(&plan).max(1);
                (4 * threads)
                    .min(WAVE_MEMORY_BYTES / per_block)
                    .max(threads)
            };
            let plan = &plan;
            let stop = &stop;
            let pool_of_outs: std::sync::Mutex<Vec<BlockOut>> = std::sync::Mutex::new(Vec::new());
            let pool_of_outs = &pool_of_outs;
            let (tx, rx) = std::sync::mpsc::channel::<(usize, Option<BlockOut>)>();
            pool.in_place_scope_fifo(|scope| {
                let spawn = |b: usize| {
                    let tx = tx.clone();
                    scope.spawn_fifo(move |_| {
                        let out = if stop.load(Ordering::Relaxed) {
                            None
                        } else {
                            let reuse = pool_of_outs.lock().ok().and_then(|mut v| v.pop());
                            simulate_block(path, plan, block_request(b, cfg), Some(stop), reuse)
                        };
                        // The receiver is gone only after an interruption: nothing to do.
                        let _ = tx.send((b, out));
                    });
                };
                let mut next_spawn = 0;
                while next_spawn < n_blocks.min(window) {
                    spawn(next_spawn);
                    next_spawn += 1;
                }
                // Merge strictly in block order, whatever order the blocks finish in; keep at
                // most `window` blocks simulated-but-unmerged (bounded memory).
                let mut pending: BTreeMap<usize, Option<BlockOut>> = BTreeMap::new();
                let mut next_merge = 0;
                while next_merge < n_blocks && !interrupted {
                    let (b, out) = match rx.recv_timeout(POLL_INTERVAL) {
                        Ok(done) => done,
                        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                            ask(observer.on_progress(merger.runs, cfg.runs));
                            continue;
                        }
                        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                            unreachable!("the runner holds a sender until the scope ends")
                        }
                    };
                    pending.insert(b, out);
                    while let Some(out) = pending.remove(&next_merge) {
                        match out {
                            Some(mut out) => {
                                merger.merge(&mut out, block_request(next_merge, cfg).sample);
                                if let Ok(mut v) = pool_of_outs.lock() {
                                    v.push(out);
                                }
                                next_merge += 1;
                                ask(observer.on_progress(merger.runs, cfg.runs));
                                if next_spawn < n_blocks {
                                    spawn(next_spawn);
                                    next_spawn += 1;
                                }
                            }
                            None => {
                                interrupted = true;
                                break;
                            }
                        }
                    }
                }
            });
        }
    }

    crate::timing::mark("engine: blocks merged");
    let n = plan.n;
    let done = merger.runs > 0;
    // Covariances and σ of every recorded epoch, each epoch on its own (so the pool cannot
    // change a bit); on W2's 10 001 epochs this was a serial 3–5 ms after the last block.
    let to_epochs = |steps: &[usize], acc: &[MomentAccumulator]| -> Vec<Moments> {
        if !done {
            return Vec::new();
        }
        match &pool {
            Some(pool) => pool.install(|| {
                steps
                    .par_iter()
                    .zip(acc.par_iter())
                    .with_min_len(256)
                    .map(|(&k, a)| a.moments_at(k))
                    .collect()
            }),
            None => steps
                .iter()
                .zip(acc)
                .map(|(&k, a)| a.moments_at(k))
                .collect(),
        }
    };
    let epochs = to_epochs(&plan.rec.epochs, &merger.epochs);
    let measurement_epochs = to_epochs(&plan.rec.meas_epochs, &merger.meas);
    let cn = plan.rec.checkpoints.len() * n;
    let joint = StackedMoments {
        steps: plan.rec.checkpoints.clone(),
        runs: merger.joint.count(),
        mean: if done {
            merger.joint.mean().to_vec()
        } else {
            Vec::new()
        },
        cov: if done && cn > 0 {
            merger.joint.covariance()
        } else {
            Vec::new()
        },
    };
    Ok(EnsembleResult {
        runs_requested: cfg.runs,
        runs_completed: merger.runs,
        interrupted,
        seed: cfg.seed,
        epochs,
        checkpoint_steps: plan.rec.checkpoints.clone(),
        joint,
        sample: CheckpointSample {
            runs: merger.sample_runs,
            states: merger.sample,
        },
        measurement_epochs,
        kept: merger.kept,
        simd: path,
    })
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
    if cfg.measurement_every == 0 {
        return Err(InputError::at("ensemble.measurement_every", "must be >= 1, got 0").into());
    }
    let rec = cfg.recording(dm.n_steps(), Vec::new(), model.h().is_some());
    let plan = SimPlan::new(
        dm,
        model,
        rec,
        cfg.seed,
        cfg.process_noise,
        pack_steps(dm, None),
    );
    let req = BlockRequest {
        first_run: run,
        runs: 1,
        keep: 1,
        sample: 0,
        stats: false,
    };
    let out = simulate_block(
        cfg.simd.unwrap_or_else(SimdPath::detect),
        &plan,
        req,
        None,
        None,
    )
    .expect("a block without a stop flag always finishes");
    Ok(out.kept.into_iter().next().expect("one kept run"))
}
