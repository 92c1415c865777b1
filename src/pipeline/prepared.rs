//! [`Prepared`]: a scenario made ready to simulate and to test.
//!
//! Owns the two discretizations of one run — the exact one (the analytic side and the tests use
//! it) and the simulated one, which differs only when a `[mutation]` deliberately breaks it —
//! and the analytic moments. The mathematics is `discrete`'s and `propagate`'s; this module only
//! decides which model is discretized how.

use faer::Mat;

use crate::discrete::{DiscreteModel, QdMethod, Step};
use crate::engine::{EnsembleResult, EnsembleSettings, Execution, Observer, run_ensemble};
use crate::error::{Error, NumericalError};
use crate::linalg::psd_factor;
use crate::propagate::{Analytic, propagate};
use crate::scenario::{Mutation, Scenario};
use crate::timing;

/// A scenario ready to simulate: the exact discretization, the analytic moments, and the
/// discretization the simulator uses (the same unless a mutation breaks it).
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The scenario, overrides applied.
    pub scenario: Scenario,
    /// The exact discretization (the analytic side and the acceptance tests use it).
    pub dm: DiscreteModel,
    /// What the simulator uses when a `[mutation]` changes it; `None` = `dm`.
    pub dm_sim: Option<DiscreteModel>,
    /// μ_k, P_k at every epoch 0..=K.
    pub analytic: Analytic,
}

impl Prepared {
    /// Discretizes (exactly), propagates, and builds the mutated simulated side if any.
    ///
    /// # Errors
    /// A numerical failure of the discretization (a model that leaves double range).
    pub fn new(scenario: Scenario) -> Result<Prepared, Error> {
        let dm = DiscreteModel::new(&scenario.model, &scenario.grid, QdMethod::Exact)?;
        timing::mark("discretized");
        let analytic = propagate(&scenario.model, &scenario.grid, &dm);
        timing::mark("analytic side propagated");
        let dm_sim = match &scenario.mutation {
            Some(m) if m.changes_discretization() => Some(mutated(&scenario, &dm, m)?),
            _ => None,
        };
        Ok(Prepared {
            scenario,
            dm,
            dm_sim,
            analytic,
        })
    }

    /// The discretization the simulator runs.
    pub fn simulated(&self) -> &DiscreteModel {
        self.dm_sim.as_ref().unwrap_or(&self.dm)
    }

    /// What the simulator runs, in words: the discretization's description, with the
    /// `[mutation]` named even when it leaves the discretization alone (uniform noise).
    pub fn simulated_description(&self) -> String {
        let d = &self.simulated().report().description;
        match &self.scenario.mutation {
            Some(m) if self.dm_sim.is_none() && !m.is_identity() => {
                format!("{d} [mutated: {}]", m.description)
            }
            _ => d.clone(),
        }
    }

    /// The engine settings for this scenario: runs, seed, record cadence, `checkpoints`,
    /// measurement cadence, kept runs, the mutation's noise distribution.
    pub fn ensemble_settings(
        &self,
        checkpoints: &[usize],
        execution: Execution,
    ) -> EnsembleSettings {
        ensemble_settings(&self.scenario, checkpoints, execution)
    }

    /// Runs the ensemble of the simulated side.
    ///
    /// # Errors
    /// As [`run_ensemble`].
    pub fn simulate(
        &self,
        checkpoints: &[usize],
        execution: Execution,
        observer: &mut dyn Observer,
    ) -> Result<EnsembleResult, Error> {
        let cfg = self.ensemble_settings(checkpoints, execution);
        run_ensemble(self.simulated(), &self.scenario.model, &cfg, observer)
    }

    /// The epochs the moment topics carry: 0, r, 2r, … and K.
    pub fn recorded_steps(&self) -> Vec<usize> {
        recorded_steps(self.scenario.grid.steps(), self.scenario.record_every)
    }
}

/// The engine settings of scenario `s` (see [`Prepared::ensemble_settings`]).
pub fn ensemble_settings(
    s: &Scenario,
    checkpoints: &[usize],
    execution: Execution,
) -> EnsembleSettings {
    let mut cfg = EnsembleSettings::new(s.ensemble.runs, s.ensemble.seed);
    cfg.record_every = s.record_every;
    cfg.checkpoints = checkpoints.to_vec();
    cfg.measurement_every = s.measurement_every;
    cfg.keep_runs = s.ensemble.keep_runs;
    cfg.execution = execution;
    cfg.process_noise = s
        .mutation
        .as_ref()
        .map(|m| m.distribution)
        .unwrap_or_default();
    cfg
}

/// 0, r, 2r, … and K.
pub fn recorded_steps(steps: usize, record_every: usize) -> Vec<usize> {
    let r = record_every.max(1);
    let mut v: Vec<usize> = (0..=steps).step_by(r).collect();
    if v.last() != Some(&steps) {
        v.push(steps);
    }
    v
}

/// The simulated side's discretization under a `[mutation]` (the must-fail variants of
/// `docs/statistics.md`). The analytic side keeps the exact `dm`.
///
/// - `qd_method`: Qd from the audit approximations (first-order 4.111 or Taylor 4.119).
/// - `noise_per_sample`: the white-noise density applied as a per-sample σ, i.e. Qd = G Q Gᵀ
///   without the factor T (the "missing √dt" bug).
/// - `qd_diagonal`: Qd with its off-diagonal terms dropped (a missing cross-covariance).
/// - `qd_scale`: Qd multiplied by a factor.
fn mutated(
    scenario: &Scenario,
    exact: &DiscreteModel,
    m: &Mutation,
) -> Result<DiscreteModel, NumericalError> {
    let base = match m.qd_method {
        Some(method) if method != QdMethod::Exact => {
            DiscreteModel::new(&scenario.model, &scenario.grid, method)?
        }
        _ => exact.clone(),
    };
    let n_steps = base.n_steps();
    let count = if base.is_constant() { 1 } else { n_steps };
    let w = scenario.model.gqgt();
    let mut steps = Vec::with_capacity(count);
    for k in 0..count {
        let s = base.step(k);
        let mut qd = if m.noise_per_sample {
            w.clone()
        } else {
            s.qd.clone()
        };
        if m.qd_diagonal {
            let n = qd.nrows();
            qd = Mat::from_fn(n, n, |i, j| if i == j { qd[(i, j)] } else { 0.0 });
        }
        if m.qd_scale != 1.0 {
            qd = Mat::from_fn(qd.nrows(), qd.ncols(), |i, j| qd[(i, j)] * m.qd_scale);
        }
        let factor = psd_factor(qd.as_ref())?;
        steps.push(Step {
            phi: s.phi.clone(),
            qd,
            factor,
        });
    }
    let input = (0..n_steps)
        .map(|k| base.input(k).map(<[f64]>::to_vec))
        .collect::<Option<Vec<_>>>();
    let mut report = base.report().clone();
    report.description = format!("{} [mutated: {}]", report.description, m.description);
    Ok(DiscreteModel::from_parts(n_steps, steps, input, report))
}
