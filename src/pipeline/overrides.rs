//! Command-line values that override a scenario, applied and validated in one place.
//!
//! Owns the low-level → high-level step of the run settings: the raw values a user typed
//! (`--runs`, `--seed`, `--duration`, `--keep-runs`, `--alpha`, `--threads`) become a validated
//! [`Scenario`] and [`Execution`], each refusal naming the flag. It must not run anything.

use crate::engine::Execution;
use crate::engine::runner::{check_runs, check_threads};
use crate::error::InputError;
use crate::scenario::Scenario;

/// Command-line values that override the scenario file (`None` keeps the file's value).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    /// `--runs`.
    pub runs: Option<u64>,
    /// `--seed`.
    pub seed: Option<u64>,
    /// `--duration` (seconds).
    pub duration_s: Option<f64>,
    /// `--keep-runs` (clamped to the run count).
    pub keep_runs: Option<usize>,
    /// `--alpha`.
    pub alpha: Option<f64>,
}

impl Overrides {
    /// The scenario with these overrides applied and re-validated; errors name the flag.
    pub fn apply(&self, scenario: &Scenario) -> Result<Scenario, InputError> {
        let mut s = match self.duration_s {
            // `with_duration` already names the flag and its value in the reason.
            Some(d) => scenario.with_duration(d)?,
            None => scenario.clone(),
        };
        if let Some(runs) = self.runs {
            check_runs(runs).map_err(|reason| InputError::at("--runs", reason))?;
            s.ensemble.runs = runs;
        }
        if let Some(seed) = self.seed {
            s.ensemble.seed = seed;
        }
        if let Some(keep) = self.keep_runs {
            s.ensemble.keep_runs = keep;
        }
        if s.ensemble.keep_runs as u64 > s.ensemble.runs {
            // Said when the flag asked for it; a smaller --runs just keeps what there is.
            if self.keep_runs.is_some() {
                s.notes.push(format!(
                    "--keep-runs {} is more than the {} runs: every run is kept",
                    s.ensemble.keep_runs, s.ensemble.runs
                ));
            }
            s.ensemble.keep_runs = s.ensemble.runs as usize;
        }
        if let Some(alpha) = self.alpha {
            s.acceptance.alpha = check_alpha(alpha).map_err(|r| InputError::at("--alpha", r))?;
        }
        Ok(s)
    }
}

/// The one check of a family-wise α: it must lie in (0, 1).
pub fn check_alpha(alpha: f64) -> Result<f64, String> {
    if alpha > 0.0 && alpha < 1.0 {
        Ok(alpha)
    } else {
        Err(format!("must be in (0, 1), got {alpha}"))
    }
}

/// `--threads`: `None` is every core; 0 and absurd counts are refused.
pub fn execution(threads: Option<usize>) -> Result<Execution, InputError> {
    match threads {
        Some(0) => Err(InputError::at("--threads", "must be >= 1, got 0")),
        Some(t) => {
            check_threads(t).map_err(|r| InputError::at("--threads", r))?;
            Ok(Execution::Parallel { threads: t })
        }
        None => Ok(Execution::default()),
    }
}
