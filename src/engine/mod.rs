//! The Monte Carlo engine: seeded streams → normals → one reduction block of runs through the
//! steps of a [`DiscreteModel`](crate::discrete::DiscreteModel) → block moments → the in-order
//! merge of every block on a thread pool.
//!
//! Owns randomness, the per-run recursion and the streaming statistics; nothing else in the
//! crate draws a random number or merges a float across runs. The data flows one way:
//!
//! ```text
//! seed      (seed, run, purpose) → xoshiro256++ state                    the seed contract
//! normal    raw integers → N(0,1), lanes = runs                          Box–Muller, exact kernels
//! kernel    one block of runs × the steps → block moments, kept runs     no threads, no I/O
//! stats     block moments, Chan's merge                                  the statistics contract
//! fold      block moments → ensemble statistics, in block order          runner and shard merge
//! runner    blocks on a rayon pool, reorder buffer, Observer, replay     the only code with threads
//! simd      the instruction-set copies and their token                   the only unsafe code
//! ```
//!
//! Two words are kept apart: a **reduction block** is a batch of [`REDUCTION_BLOCK_RUNS`] runs
//! whose statistics are reduced together (a constant of the statistics contract); a **building
//! block** is a piece of a model (a random walk, a Gauss–Markov state) and lives in
//! [`crate::blocks`].
//!
//! The contracts — bit-identical results for any thread count, window or instruction set, a
//! replayed run equal to its ensemble twin, an interrupted ensemble equal to a smaller one of
//! whole reduction blocks — are stated in `docs/reproducibility.md` and tested in
//! `tests/engine.rs`.

pub mod fold;
pub mod kernel;
pub mod normal;
pub mod runner;
pub mod seed;
mod simd;
pub mod stats;

pub use fold::{BlockSegment, BlockTotals, EpochAccumulators, TotalsFold};
pub use kernel::{Correction, EngineModel, KeptRun, NoiseDistribution, RidingSteps};
pub use runner::{
    Collect, DEFAULT_SAMPLE_CAP, EnsembleResult, EnsembleSettings, EnsembleSink, EpochVisitor,
    Execution, Flow, Observer, SegmentSource, replay_run, replay_streamed, replay_streamed_on,
    run_ensemble, run_streamed, run_streamed_on,
};
pub use simd::SimdPath;
pub use stats::{
    CheckpointSample, MomentAccumulator, Moments, REDUCTION_BLOCK_RUNS, StackedMoments,
};
