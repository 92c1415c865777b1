//! Resource bounds checked before any work starts: a request whose memory could not fit is bad
//! input (exit 2, naming the key or flag, the size and the estimate), never a process killed
//! half-way. Owns the estimates and the bounds; `docs/scenario-format.md` lists them.

use crate::error::{Error, InputError};
use crate::scenario::Scenario;

/// Most runs a log can keep: each kept run is one log channel, and an MCAP file has at most
/// 65 535 (the rest are the fixed topics, with room for the filters' and later ones).
pub const MAX_KEPT_RUNS: usize = 60_000;

/// Refuses keeping more runs than a log has channels for ([`MAX_KEPT_RUNS`]); `from_flag`
/// names `--keep-runs` instead of the scenario key. (A logged run streams the kept runs'
/// states to the log: their number, not their length, is what is bounded.)
pub fn check_kept_runs(s: &Scenario, from_flag: bool) -> Result<(), Error> {
    let keep = s.ensemble.keep_runs;
    if keep <= MAX_KEPT_RUNS {
        return Ok(());
    }
    let reason = format!(
        "keeping {keep} runs needs {keep} log channels (one per run); a log holds at most \
         {MAX_KEPT_RUNS} kept runs"
    );
    Err(if from_flag {
        InputError::at("--keep-runs", reason)
    } else {
        InputError::at("ensemble.keep_runs", reason).in_file(&s.source.origin)
    }
    .into())
}

/// Kept trajectories collected in memory (the library's [`Experiment`](crate::Experiment)
/// returns them whole): refuse, as bad input, a request that could not fit instead of letting
/// the process be killed for running out of memory.
pub const MAX_KEPT_BYTES: u64 = 1 << 30;

/// Refuses collecting more trajectory bytes in memory than [`MAX_KEPT_BYTES`]; `from_flag`
/// names `--keep-runs` instead of the scenario key.
pub fn check_kept_memory(s: &Scenario, from_flag: bool) -> Result<(), Error> {
    let keep = s.ensemble.keep_runs as u64;
    let per_epoch = (s.model.n() + s.model.m()) as u64 * 8;
    let bytes = keep
        .saturating_mul(s.grid.steps() as u64 + 1)
        .saturating_mul(per_epoch);
    if bytes <= MAX_KEPT_BYTES {
        return Ok(());
    }
    let reason = format!(
        "keeping {keep} runs of {} epochs takes {:.1} GiB of memory (at most {} GiB); keep \
         fewer runs or shorten the run",
        s.grid.steps() + 1,
        bytes as f64 / (1u64 << 30) as f64,
        MAX_KEPT_BYTES >> 30
    );
    Err(if from_flag {
        InputError::at("--keep-runs", reason)
    } else {
        InputError::at("ensemble.keep_runs", reason).in_file(&s.source.origin)
    }
    .into())
}

/// Most acceptance checkpoints (`acceptance.checkpoints`, with the joint and normality epochs).
pub const MAX_CHECKPOINTS: usize = 1000;

/// Largest stacked state over the checkpoints, C·n: every reduction block carries its runs'
/// states at every checkpoint and their (C·n)² scatter, and the joint tests factor (C·n)×(C·n)
/// matrices.
pub const MAX_STACK_DIM: usize = 2000;

/// The one check of a checkpoint count `c` for an n-state model (the joint stack grows with the
/// square of C·n): at most [`MAX_CHECKPOINTS`] checkpoints and C·n ≤ [`MAX_STACK_DIM`]; the
/// reason, for the caller to attach to its key.
pub fn check_checkpoint_count(c: usize, n: usize) -> Result<(), String> {
    let d = c.saturating_mul(n);
    if c > MAX_CHECKPOINTS {
        Err(format!(
            "{c} checkpoints is more than the supported {MAX_CHECKPOINTS}"
        ))
    } else if d > MAX_STACK_DIM {
        Err(format!(
            "{c} checkpoints × {n} states stack into a {d}-dimensional state, whose covariance \
             alone takes {:.0} MB (a copy per reduction block in flight, and O(d³) joint tests); \
             at most {MAX_STACK_DIM} (C · n): use fewer checkpoints",
            (d as f64).powi(2) * 8.0 / 1e6
        ))
    } else {
        Ok(())
    }
}

/// Refuses a design whose checkpoints would take gigabytes ([`check_checkpoint_count`]).
pub fn check_design(s: &Scenario, checkpoints: &[usize]) -> Result<(), Error> {
    check_checkpoint_count(checkpoints.len(), s.model.n()).map_err(|reason| {
        InputError::at("acceptance.checkpoints", reason)
            .in_file(&s.source.origin)
            .into()
    })
}
