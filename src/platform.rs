//! The few operating-system calls truthsim makes beyond `std`: the only `unsafe` code outside the
//! engine's instruction-set module.
//!
//! Owns process CPU time and resident memory (for `timing`), the machine's memory size (for the
//! resource bounds) and early write-back of a file range (for the log writer). Each call degrades
//! to "unknown" or to doing nothing where the platform lacks it; none changes a result.

use std::fs::File;

/// CPU time of the whole process (all threads) in milliseconds; None where unknown.
#[cfg(unix)]
pub fn process_cpu_ms() -> Option<f64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) } == 0;
    ok.then_some(ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6)
}

/// CPU time of the whole process; None where unknown.
#[cfg(not(unix))]
pub fn process_cpu_ms() -> Option<f64> {
    None
}

/// Resident set size in MiB from `/proc/self/statm` (Linux; None elsewhere).
pub fn resident_mib() -> Option<f64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: f64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    #[cfg(unix)]
    // SAFETY: sysconf only reads a system constant.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as f64;
    #[cfg(not(unix))]
    let page = 4096.0;
    Some(pages * page / (1u64 << 20) as f64)
}

/// `MemTotal` of `/proc/meminfo` in bytes: the machine's memory even when idle (None where
/// unknown).
pub fn total_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Starts writing `len` bytes of `file` from `offset` out to the device without waiting
/// (Linux `sync_file_range`), so a later fsync waits for the tail only; does nothing elsewhere.
pub fn start_writeback(file: &File, offset: u64, len: u64) {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        // SAFETY: sync_file_range only reads its integer arguments; the descriptor is open for
        // as long as `file` is borrowed.
        unsafe {
            libc::sync_file_range(
                file.as_raw_fd(),
                offset as libc::off64_t,
                len as libc::off64_t,
                libc::SYNC_FILE_RANGE_WRITE,
            );
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (file, offset, len);
}
