//! The MCAP run log (`docs/log-format.md`): what a run writes, and how a log is read back.
//!
//! Owns the log contract — topic names, JSON schemas, metadata keys, attachments, log_time rules
//! and crash safety — behind two values: [`LogWriter`] (plain data in: slices of `f64`, strings,
//! bytes) and [`RunLog`] (plain data out). The format is documented for users in
//! `docs/log-format.md`; this module is its single implementation.
//!
//! It knows the shared data vocabulary ([`crate::moments`]) and nothing of the engine's or the
//! acceptance tests' types; it computes no statistics, picks no exit codes and prints nothing:
//! the caller hands it finished numbers and decides what to do with the errors.
//!
//! Layout:
//! - [`schema`]: topic names and the JSON schemas of every topic.
//! - [`metadata`]: the typed metadata records ([`RunConfig`], [`AcceptanceSummary`], the status).
//! - [`writer`]: [`LogWriter`], temp-file-and-rename writing with explicit `finish`.
//! - [`reader`]: [`RunLog::open`] and the `inspect` summary.

pub mod metadata;
pub mod reader;
pub mod schema;
pub mod writer;

pub use metadata::{AcceptanceSummary, FORMAT, RunConfig, Status};
pub use reader::{
    AttachmentData, FilterStatistic, LoggedFilter, LoggedRun, LoggedSample, RunLog, RunState,
    TopicInfo,
};
pub use writer::{LogOptions, LogWriter, MomentsAt, exit_removing_unfinished};

/// One acceptance-test result, as logged on `/acceptance/results` (`docs/log-format.md`).
///
/// `state` is the state index, or −1 for a joint test (all states, or several checkpoints);
/// `step` is the checkpoint's step (for a joint-in-time test the last of its checkpoints); the
/// message's log_time is `step · dt_ns`. `p_adjusted` is the Holm-adjusted p-value. Every number
/// must be finite: the writer refuses NaN and ±∞.
#[derive(Debug, Clone, PartialEq)]
pub struct AcceptanceRecord {
    /// Test name (`mean_z`, `cov_lrt_bartlett`, `y_var_chi2_sample_mean`, `w_normality_ad`, …;
    /// the list is `docs/statistics.md` §3).
    pub test: String,
    /// State index (measurement component for `y_…` tests, state component of the one-step
    /// innovation for `w_…` tests), or −1 for a joint test.
    pub state: i64,
    /// The checkpoint step k (the last one of a joint-in-time set; for `w_…` tests the k of the
    /// step k → k + 1).
    pub step: u64,
    /// Value of the test statistic (`f64::MAX` stands for +∞).
    pub statistic: f64,
    /// Degrees of freedom of the null law (0 for N(0, 1) statistics, the sample size for
    /// Anderson–Darling).
    pub dof: f64,
    /// Unadjusted p-value of this test alone.
    pub p_value: f64,
    /// Holm-adjusted p-value over the whole family, the one compared with the family-wise α.
    pub p_adjusted: f64,
    /// `true` when the test does not reject (p_adjusted > α).
    pub passed: bool,
}
