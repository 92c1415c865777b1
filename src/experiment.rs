//! [`Experiment`]: the library's front door — one value that holds a prepared run and answers
//! "does the ensemble agree with the analytic side?".
//!
//! Owns the user-facing composition of the stages: a [`Scenario`] (from a file, a built-in, or a
//! model built in Rust) prepared by [`Prepared`] (exact discretization, analytic moments), its
//! acceptance [`Design`], the test configuration and the [`Execution`] settings. [`run`]
//! simulates and tests; [`simulate`] and [`check`] are the two halves, so an ensemble of one
//! experiment can be checked against another's analytic side (a must-fail variant against the
//! correct model). Errors are values, never panics: bad input is an
//! [`InputError`] naming its key.
//!
//! [`run`]: Experiment::run
//! [`simulate`]: Experiment::simulate
//! [`check`]: Experiment::check
//!
//! ```
//! let report = truthsim::Experiment::load("gauss_markov")?.with_runs(512)?.run()?;
//! assert!(report.accepted(), "{report}");
//! # Ok::<(), truthsim::Error>(())
//! ```

use crate::acceptance::{
    AcceptanceConfig, AcceptanceReport, try_evaluate_family, try_evaluate_with,
};
use crate::engine::runner::check_runs;
use crate::engine::{EnsembleResult, Execution, Observer};
use crate::error::{Error, InputError};
use crate::model::{LinearModel, TimeGrid};
use crate::pipeline::{Design, Evidence, FilterVerdicts, Prepared, check_alpha, filter_verdicts};
use crate::scenario::Scenario;

/// A prepared experiment: scenario, discretization and analytic side, acceptance design, test
/// configuration and execution settings.
#[derive(Debug, Clone)]
pub struct Experiment {
    prepared: Prepared,
    design: Design,
    tests: AcceptanceConfig,
    execution: Execution,
}

/// What [`Experiment::run_with`] produced: the ensemble and its verdict.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// The ensemble's moments, checkpoints, sample and kept runs.
    pub ensemble: EnsembleResult,
    /// The acceptance report over it (with the design filters' error tests in its family,
    /// as `truthsim run` has them).
    pub report: AcceptanceReport,
    /// Each design filter's verdicts, in scenario order (empty without `[[filter]]`).
    pub filters: Vec<FilterVerdicts>,
}

impl Experiment {
    /// Prepares `scenario`: exact discretization, analytic moments, the scenario's acceptance
    /// design and α, all cores.
    ///
    /// # Errors
    /// A numerical failure of the discretization.
    pub fn new(scenario: Scenario) -> Result<Experiment, Error> {
        let design = Design::of(&scenario);
        Ok(Experiment {
            prepared: Prepared::new(scenario)?,
            design,
            tests: AcceptanceConfig::default(),
            execution: Execution::default(),
        })
    }

    /// A built-in scenario by name, or a scenario file by path, prepared.
    ///
    /// # Errors
    /// A missing or invalid scenario ([`InputError`] naming file and key), or a numerical
    /// failure of the discretization.
    pub fn load(name_or_path: &str) -> Result<Experiment, Error> {
        Experiment::new(Scenario::load(name_or_path)?)
    }

    /// A model built in Rust, `runs` runs under `seed` on `grid` (see [`Scenario::from_model`]).
    ///
    /// # Errors
    /// Fewer than two runs, or a numerical failure of the discretization.
    pub fn from_model(
        name: &str,
        model: LinearModel,
        grid: TimeGrid,
        runs: u64,
        seed: u64,
    ) -> Result<Experiment, Error> {
        Experiment::new(Scenario::from_model(name, model, grid, runs, seed)?)
    }

    /// The same experiment with `runs` runs (the discretization does not depend on it).
    ///
    /// # Errors
    /// Fewer than two runs.
    pub fn with_runs(mut self, runs: u64) -> Result<Experiment, Error> {
        check_runs(runs).map_err(|reason| InputError::at("ensemble.runs", reason))?;
        let e = &mut self.prepared.scenario.ensemble;
        e.runs = runs;
        e.keep_runs = e.keep_runs.min(runs as usize);
        Ok(self)
    }

    /// The same experiment under another master seed.
    pub fn with_seed(mut self, seed: u64) -> Experiment {
        self.prepared.scenario.ensemble.seed = seed;
        self
    }

    /// The same experiment keeping the trajectories of runs 0 … keep − 1 (at most all runs).
    pub fn with_kept_runs(mut self, keep: usize) -> Experiment {
        let e = &mut self.prepared.scenario.ensemble;
        e.keep_runs = keep.min(e.runs as usize);
        self
    }

    /// The same experiment tested at family-wise α.
    ///
    /// # Errors
    /// α outside (0, 1).
    pub fn with_alpha(mut self, alpha: f64) -> Result<Experiment, Error> {
        self.prepared.scenario.acceptance.alpha =
            check_alpha(alpha).map_err(|reason| InputError::at("acceptance.alpha", reason))?;
        Ok(self)
    }

    /// The same experiment on other threads (never changes a result).
    pub fn with_execution(mut self, execution: Execution) -> Experiment {
        self.execution = execution;
        self
    }

    /// The same experiment with another acceptance design.
    ///
    /// # Errors
    /// A step past the last step K, a joint or normality step that is not a checkpoint.
    pub fn with_design(mut self, design: Design) -> Result<Experiment, Error> {
        crate::pipeline::check_design(&self.prepared.scenario, &design.checkpoints)?;
        let steps = self.prepared.scenario.grid.steps();
        let check = |key: &str, list: &[usize], within: Option<&[usize]>| {
            for (i, &k) in list.iter().enumerate() {
                if k > steps {
                    return Err(InputError::at(
                        format!("{key}[{i}]"),
                        format!("step {k} is past the last step {steps}"),
                    ));
                }
                if within.is_some_and(|c| !c.contains(&k)) {
                    return Err(InputError::at(
                        format!("{key}[{i}]"),
                        format!("step {k} is not one of the checkpoints"),
                    ));
                }
            }
            Ok(())
        };
        check("design.checkpoints", &design.checkpoints, None)?;
        check("design.joint", &design.joint, Some(&design.checkpoints))?;
        check(
            "design.normality",
            &design.normality,
            Some(&design.checkpoints),
        )?;
        self.design = design;
        Ok(self)
    }

    /// The same experiment with another configuration of the tests (which tests, tolerances).
    pub fn with_tests(mut self, tests: AcceptanceConfig) -> Experiment {
        self.tests = tests;
        self
    }

    /// The scenario, with everything set on this experiment applied.
    pub fn scenario(&self) -> &Scenario {
        &self.prepared.scenario
    }

    /// The discretization and the analytic side.
    pub fn prepared(&self) -> &Prepared {
        &self.prepared
    }

    /// The acceptance design.
    pub fn design(&self) -> &Design {
        &self.design
    }

    /// The execution settings.
    pub fn execution(&self) -> Execution {
        self.execution
    }

    /// Simulates the ensemble and tests it: the verdict of `truthsim run`, without the log.
    ///
    /// # Errors
    /// As [`run_with`](Self::run_with).
    pub fn run(&self) -> Result<AcceptanceReport, Error> {
        Ok(self.run_with(&mut ())?.report)
    }

    /// [`run`](Self::run) with an observer that hears of the progress and may stop the run.
    ///
    /// # Errors
    /// [`Error::Interrupted`] when the observer stopped it (use [`simulate`](Self::simulate)
    /// to keep a partial ensemble), invalid settings, a thread pool that cannot be built, a
    /// numerical failure of the discretization.
    pub fn run_with(&self, observer: &mut dyn Observer) -> Result<RunOutcome, Error> {
        crate::pipeline::check_kept_memory(&self.prepared.scenario, false)?;
        let (ensemble, side, runs) =
            self.prepared
                .simulate_with_filters(&self.design, self.execution, observer)?;
        if ensemble.interrupted {
            return Err(Error::Interrupted);
        }
        let s = &self.prepared.scenario;
        let evidence = Evidence::from_result(&ensemble);
        evidence.validate(s.model.n(), s.model.m(), s.grid.steps())?;
        let input = self
            .prepared
            .acceptance_input_with(&evidence, &self.design, &side);
        let alpha = s.acceptance.alpha;
        let filters = filter_verdicts(s, &self.design, evidence.runs, &runs, alpha);
        let errors: Vec<_> = filters.iter().map(|f| f.errors.clone()).collect();
        let report = try_evaluate_family(&input, &errors, alpha, &self.tests)?;
        Ok(RunOutcome {
            ensemble,
            report,
            filters,
        })
    }

    /// Simulates the ensemble at the design's checkpoints (streamed through time; the recorded
    /// moments and kept runs are collected). A stopped run returns the smaller ensemble it
    /// completed, marked `interrupted`.
    ///
    /// # Errors
    /// Invalid settings, a thread pool that cannot be built, a numerical failure of the
    /// discretization.
    pub fn simulate(&self, observer: &mut dyn Observer) -> Result<EnsembleResult, Error> {
        crate::pipeline::check_kept_memory(&self.prepared.scenario, false)?;
        Ok(self
            .prepared
            .simulate(&self.design, self.execution, observer)?
            .0)
    }

    /// Tests `evidence` (of this experiment's ensemble, of another experiment's, read back from
    /// a log or from another simulator's runs) against this experiment's analytic side at its α.
    ///
    /// # Errors
    /// Evidence that does not fit the model (shapes, steps past K, too few runs), named by key;
    /// a numerical failure of the discretization.
    pub fn check(&self, evidence: &Evidence) -> Result<AcceptanceReport, Error> {
        let side = self.prepared.analytic_side(&self.design)?;
        self.check_against(evidence, &side)
    }

    fn check_against(
        &self,
        evidence: &Evidence,
        side: &crate::propagate::AnalyticSide,
    ) -> Result<AcceptanceReport, Error> {
        let s = &self.prepared.scenario;
        evidence.validate(s.model.n(), s.model.m(), s.grid.steps())?;
        let input = self
            .prepared
            .acceptance_input_with(evidence, &self.design, side);
        Ok(try_evaluate_with(&input, s.acceptance.alpha, &self.tests)?)
    }
}
