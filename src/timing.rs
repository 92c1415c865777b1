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

/// Starts the clock when `TRUTHSIM_TIMING` is set (and not `0`); call once, first thing.
pub fn start() {
    CLOCK.get_or_init(|| {
        std::env::var_os("TRUTHSIM_TIMING")
            .filter(|v| v != "0")
            .map(|_| Instant::now())
    });
}

/// Prints one line for the point `label` was reached, when timing is on.
pub fn mark(label: &str) {
    let Some(Some(t0)) = CLOCK.get() else {
        return;
    };
    let wall = t0.elapsed().as_secs_f64() * 1e3;
    let cpu = cpu_ms().map_or_else(|| "?".to_string(), |c| format!("{c:.1}"));
    let rss = rss_mib().map_or_else(|| "?".to_string(), |r| format!("{r:.1}"));
    eprintln!("timing: {wall:>8.1} ms wall {cpu:>8} ms cpu {rss:>7} MiB rss  {label}");
}

#[cfg(unix)]
fn cpu_ms() -> Option<f64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) } == 0;
    ok.then_some(ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6)
}

#[cfg(not(unix))]
fn cpu_ms() -> Option<f64> {
    None
}

/// Resident set size from `/proc/self/statm` (Linux; None elsewhere).
fn rss_mib() -> Option<f64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: f64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    #[cfg(unix)]
    // SAFETY: sysconf only reads a system constant.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as f64;
    #[cfg(not(unix))]
    let page = 4096.0;
    Some(pages * page / (1u64 << 20) as f64)
}
