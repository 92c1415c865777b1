//! The one integration-test binary; each module holds one area and says so in its charter.
mod acceptance;
mod acceptance_scenarios;
mod calibration;
mod cli;
mod discretization;
mod engine;
mod filter_runs;
mod filters;
mod hostile;
mod ins;
mod ins_block;
mod log;
mod must_fail;
mod propagation;
mod scenarios;
mod shard;
