//! The logged run: what `truthsim run` does between creating the log and finishing it.
//!
//! Owns the overlap of the phases that only read finished data — the analytic records written
//! while the ensemble runs, the ensemble records written while the acceptance tests run — and
//! the rule that the log's bytes are those of doing them one after the other. The phases
//! themselves are `engine`'s, `acceptance`'s and `record`'s.

use super::{Design, Evidence, Prepared, write_acceptance, write_ensemble};
use crate::acceptance::AcceptanceReport;
use crate::engine::{EnsembleResult, Execution, Observer};
use crate::error::Error;
use crate::log::LogWriter;
use crate::timing;

impl Prepared {
    /// What `truthsim run` does between creating the log and finishing it:
    ///
    /// 1. runs the ensemble while a second thread writes the analytic side into `log` (the
    ///    analytic moments are known before the first run starts, so their encoding and
    ///    compression overlap the simulation instead of adding to it);
    /// 2. writes the ensemble's records while the main thread evaluates the acceptance tests
    ///    at the scenario's α on `design` (both only read the finished ensemble);
    /// 3. writes the acceptance records.
    ///
    /// The log's bytes are those of doing the three one after the other (nothing else writes to
    /// `log` meanwhile). An error is returned, the earliest step's first. An interrupted
    /// ensemble gets no acceptance tests (`None`): its records are written and the caller
    /// finishes the log as partial.
    ///
    /// # Errors
    /// The ensemble's errors and the log's I/O errors.
    pub fn run_logged(
        &self,
        log: &mut LogWriter,
        design: &Design,
        execution: Execution,
        observer: &mut dyn Observer,
    ) -> Result<(EnsembleResult, Option<AcceptanceReport>), Error> {
        let (written, result) = alongside(
            || {
                let written = self.write_analytic(log);
                timing::mark("analytic moments logged");
                written
            },
            || {
                let result = self.simulate(&design.checkpoints, execution, observer);
                timing::mark("ensemble simulated");
                result
            },
        );
        written?;
        let result = result?;

        // The log's JSON is encoded on as many threads as the engine was given.
        let pool = execution.pool("truthsim-log")?;
        let (written, report) = alongside(
            || {
                let written =
                    pool.install(|| write_ensemble(log, &result, self.scenario.record_every));
                timing::mark("ensemble records logged");
                written
            },
            || {
                (!result.interrupted).then(|| {
                    let ev = Evidence::from_result(&result);
                    let input = self.acceptance_input(&ev, design);
                    let report = crate::acceptance::try_evaluate_with(
                        &input,
                        self.scenario.acceptance.alpha,
                        &crate::acceptance::AcceptanceConfig::default(),
                    );
                    timing::mark("acceptance evaluated");
                    report
                })
            },
        );
        written?;
        let report = report.transpose()?;
        if let Some(report) = &report {
            write_acceptance(log, report)?;
        }
        timing::mark("acceptance logged");
        Ok((result, report))
    }
}

/// Runs `side` on a second thread (`truthsim-log`) while `main` runs on this one, and returns
/// both results; when no thread can be had, `side` runs after `main`. A panic of either is
/// passed on.
fn alongside<A: Send, B>(side: impl FnOnce() -> A + Send, main: impl FnOnce() -> B) -> (A, B) {
    // The closure stays here if the thread cannot be spawned, so it can still run.
    let side = std::sync::Mutex::new(Some(side));
    let take = || {
        side.lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take()
    };
    let (a, b) = std::thread::scope(|scope| {
        let handle = std::thread::Builder::new()
            .name("truthsim-log".into())
            .spawn_scoped(scope, || take().map(|f| f()));
        let b = main();
        let a = handle.ok().and_then(|h| {
            h.join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
        });
        (a, b)
    });
    let a = a.unwrap_or_else(|| take().expect("the side work has not run")());
    (a, b)
}
