//! Phase timings of one process, for performance work: with `TRUTHSIM_TIMING=1` in the
//! environment, each [`mark`] prints to stderr the wall-clock time since [`start`], the process's
//! CPU time (all threads) and its resident memory. Off by default, and always off in a library
//! user that never calls [`start`]; a mark then costs one atomic load.
//!
//! CPU time well below twice the wall time on two cores between two marks says the phase is
//! serial; CPU time growing faster than the work says the threads wait or fault in memory
//! (`docs/performance.md` reads a W2 run this way).

use std::sync::OnceLock;
use std::time::Instant;

static CLOCK: OnceLock<Option<Instant>> = OnceLock::new();

/// `TRUTHSIM_TEST_PAUSE_AT=<label>`: the mark of that label sleeps 60 s without looking at any
/// stop flag — a phase that runs long, for the tests that Ctrl-C ends every phase
/// (`tests/hostile.rs`). Read by [`start`]; unset in normal use.
static PAUSE_AT: OnceLock<Option<String>> = OnceLock::new();

/// Starts the clock when `TRUTHSIM_TIMING` is set (and not `0`); call once, first thing.
pub fn start() {
    CLOCK.get_or_init(|| {
        std::env::var_os("TRUTHSIM_TIMING")
            .filter(|v| v != "0")
            .map(|_| Instant::now())
    });
    PAUSE_AT.get_or_init(|| std::env::var("TRUTHSIM_TEST_PAUSE_AT").ok());
}

/// Prints one line for the point `label` was reached, when timing is on.
pub fn mark(label: &str) {
    if let Some(Some(at)) = PAUSE_AT.get()
        && at == label
    {
        eprintln!("timing: pausing at {label:?} (TRUTHSIM_TEST_PAUSE_AT)");
        std::thread::sleep(std::time::Duration::from_secs(60));
    }
    let Some(Some(t0)) = CLOCK.get() else {
        return;
    };
    let wall = t0.elapsed().as_secs_f64() * 1e3;
    let cpu =
        crate::platform::process_cpu_ms().map_or_else(|| "?".to_string(), |c| format!("{c:.1}"));
    let rss =
        crate::platform::resident_mib().map_or_else(|| "?".to_string(), |r| format!("{r:.1}"));
    eprintln!("timing: {wall:>8.1} ms wall {cpu:>8} ms cpu {rss:>7} MiB rss  {label}");
}
