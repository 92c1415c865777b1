//! Distributed ensembles: shards of whole reduction blocks and their bit-identical merge
//! (`docs/distributed.md`).
//!
//! Owns the policy of splitting one ensemble across machines and joining it again:
//!
//! ```text
//! plan     which blocks shard I of K runs; --shard I/K | auto (Slurm, Kubernetes)
//! record   the shard log's exact-merge records: block moments as raw f64 bits
//! merge    shard logs → the ensemble's log, folded in block order (engine::fold)
//! ```
//!
//! A shard is an ordinary truthsim run of fewer blocks whose log also holds, block by block,
//! the moments the engine merged; the merge folds those in block order with the engine's own
//! fold, so its statistics — and therefore its tests and its log — are the single-machine run's,
//! bit for bit, at any K. Nothing here simulates, and nothing here schedules: Slurm or
//! Kubernetes run the shards, `examples/slurm/` shows how.

pub mod merge;
pub mod plan;
pub mod record;

pub use merge::{MergeOptions, MergeOutcome, merge};
pub use plan::{ShardArg, ShardPlan, ShardSpec, parse_shard_arg, shard_blocks, shard_from_env};
