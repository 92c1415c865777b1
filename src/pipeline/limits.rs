//! Resource bounds checked before any work starts: a request whose memory could not fit is bad
//! input (exit 2, naming the key or flag, the size and the estimate), never a process killed
//! half-way. Owns the estimates and the bounds; `docs/scenario-format.md` lists them.

use crate::error::{Error, InputError};
use crate::scenario::Scenario;

/// Kept trajectories live in memory until the log is written: refuse, as bad input, a request
/// that could not fit instead of letting the process be killed for running out of memory.
pub const MAX_KEPT_BYTES: u64 = 1 << 30;

/// Refuses keeping more trajectory bytes than [`MAX_KEPT_BYTES`]; `from_flag` names
/// `--keep-runs` instead of the scenario key.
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

/// A time-varying model keeps matrices for every step (Φ_k, Qd_k and L_k, the kernel's packed
/// copy, the analytic P_k): refuse, as bad input, a run whose per-step storage would not fit in
/// this machine's memory even when idle (`MemTotal`, so that the verdict does not depend on the
/// load of the moment), instead of being killed half-way through the discretization. No check
/// where the memory size is unknown (no `/proc/meminfo`).
pub fn check_step_memory(s: &Scenario, from_flag: bool) -> Result<(), Error> {
    if !s.model.is_time_varying() {
        return Ok(());
    }
    let Some(available) = crate::platform::total_memory() else {
        return Ok(());
    };
    let n = s.model.n() as u64;
    // Four n × n faer matrices (columns padded to 8 entries), the packed rows, μ_k, headers.
    let per_step = (4 * n * n.div_ceil(8) * 8 + 3 * n * n + n) * 8 + 256;
    let bytes = per_step.saturating_mul(s.grid.steps() as u64);
    if bytes <= available {
        return Ok(());
    }
    let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
    let reason = format!(
        "a time-varying model keeps its {n}-state matrices for each of the {} steps: about {:.1} GiB, \
         more than the {:.1} GiB of memory of this machine; shorten the run or use a longer \
         time.dt_s",
        s.grid.steps(),
        gib(bytes),
        gib(available)
    );
    Err(if from_flag {
        InputError::at("--duration", reason)
    } else {
        InputError::at("time.duration_s", reason).in_file(&s.source.origin)
    }
    .into())
}
