//! A run written to its log file: what `truthsim run` does around [`Prepared::run_logged`].
//!
//! Owns the file side of a logged run, shared by the binary and the Python package so both
//! write the same log: the log is created with the run config and the scenario's attachments
//! ([`create_log`]), and finished ([`finish_log`]) as `complete`, or as `interrupted` when the
//! observer stopped the run — at the output path, or beside an existing file there as
//! `<stem>.interrupted.mcap` ([`interrupted_path`]): a partial log never replaces a log.

use std::path::{Path, PathBuf};

use super::{Design, LoggedRun, Prepared};
use crate::engine::{EnsembleResult, Execution, Observer};
use crate::error::Error;
use crate::log::{LogWriter, Status};

/// Creates the log of a run of `prepared` under `design` at `out` (written to a temporary
/// sibling until it is finished): the run config, `scenario.toml` and the files it references.
///
/// # Errors
/// The log's I/O errors.
pub fn create_log(prepared: &Prepared, design: &Design, out: &Path) -> Result<LogWriter, Error> {
    let s = &prepared.scenario;
    let config = prepared.run_config(&design.checkpoints, &design.joint);
    let mut log = LogWriter::create(out, &config)?;
    log.attach("scenario.toml", s.source.text.as_bytes())?;
    for (name, bytes) in &s.source.attachments {
        log.attach(name, bytes)?;
    }
    Ok(log)
}

/// Where the partial log of an interrupted run meant for `out` goes when a file is already
/// there: `<stem>.interrupted.mcap` beside it.
pub fn interrupted_path(out: &Path) -> PathBuf {
    let stem = out
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("truthsim");
    out.with_file_name(format!("{stem}.interrupted.mcap"))
}

/// Finishes the log of `result` that was meant for `out`: `complete`, or `interrupted` (with
/// the steps it covers) at `out` — or at [`interrupted_path`] when a file is already there.
/// Returns the path the log was written to.
///
/// # Errors
/// The log's I/O errors.
pub fn finish_log(
    mut log: LogWriter,
    out: &Path,
    result: &EnsembleResult,
) -> Result<PathBuf, Error> {
    if result.interrupted {
        // Never clobber an existing log with a partial one: write beside it.
        let target = if out.exists() {
            interrupted_path(out)
        } else {
            out.to_path_buf()
        };
        log.retarget(&target);
        log.set_steps_completed(result.steps_completed as u64);
        log.finish(Status::Interrupted, result.runs_completed)?;
        return Ok(target);
    }
    log.finish(Status::Complete, result.runs_completed)?;
    Ok(out.to_path_buf())
}

impl Prepared {
    /// The whole logged run of `truthsim run` (without its terminal output): [`create_log`],
    /// [`run_logged_collecting`](Self::run_logged_collecting) under the scenario's own design,
    /// [`finish_log`]. Returns the run and the path its log was written to; an interrupted run
    /// (`ensemble.interrupted`, no report) has its partial log written too.
    ///
    /// # Errors
    /// The run's errors and the log's I/O errors.
    pub fn run_to_log(
        &self,
        out: &Path,
        execution: Execution,
        observer: &mut dyn Observer,
        collect: bool,
    ) -> Result<(LoggedRun, PathBuf), Error> {
        let design = Design::of(&self.scenario);
        let mut log = create_log(self, &design, out)?;
        let run = self.run_logged_collecting(&mut log, &design, execution, observer, collect)?;
        let written = finish_log(log, out, &run.ensemble)?;
        Ok((run, written))
    }
}
