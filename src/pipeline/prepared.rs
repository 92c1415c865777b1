//! [`Prepared`]: a scenario made ready to simulate and to test.
//!
//! Owns which model is discretized how for one run — the exact discretization (the analytic
//! side and the tests use it) and the simulated one, which differs only when a `[mutation]`
//! deliberately breaks it — and the construction of both, per segment of steps, for a streamed
//! run ([`Prepared::discretizers`]). A short run (a test, the `analytic` command) can ask for
//! every step and every epoch in memory ([`Prepared::dm`], [`Prepared::analytic`]); those are
//! computed on first use and never by a streamed run. The mathematics is `discrete`'s and
//! `propagate`'s.

use std::sync::OnceLock;

use faer::Mat;

use crate::discrete::{
    DiscreteModel, DiscretizationReport, Discretizer, QdMethod, Segment, SegmentReport, Step,
    StepData,
};
use crate::engine::{EnsembleSettings, Execution};
use crate::error::{Error, InputError, NumericalError};
use crate::linalg::{Dense, psd_factor};
use crate::propagate::{Analytic, propagate};
use crate::scenario::{Mutation, Scenario};
use crate::shard::{ShardPlan, ShardSpec};
use crate::timing;

/// A scenario ready to simulate.
#[derive(Debug)]
pub struct Prepared {
    /// The scenario, overrides applied.
    pub scenario: Scenario,
    /// The exact discretization's report.
    report: DiscretizationReport,
    /// The simulated side's report when a mutation changes the discretization.
    sim_report: Option<DiscretizationReport>,
    dm: OnceLock<DiscreteModel>,
    dm_sim: OnceLock<DiscreteModel>,
    analytic: OnceLock<Analytic>,
    /// The shard this run is (None: the whole ensemble).
    shard: Option<ShardPlan>,
}

impl Clone for Prepared {
    fn clone(&self) -> Self {
        Prepared {
            scenario: self.scenario.clone(),
            report: self.report.clone(),
            sim_report: self.sim_report.clone(),
            dm: self.dm.clone(),
            dm_sim: self.dm_sim.clone(),
            analytic: self.analytic.clone(),
            shard: self.shard.clone(),
        }
    }
}

impl Prepared {
    /// Checks that the scenario discretizes (an LTI model's step is computed; a time-varying
    /// model's paths are decided) and builds the mutated simulated side's description if any.
    ///
    /// # Errors
    /// A numerical failure of an LTI model's step (a model that leaves double range).
    pub fn new(scenario: Scenario) -> Result<Prepared, Error> {
        if !scenario.model.w_varying().is_empty()
            && scenario
                .mutation
                .as_ref()
                .is_some_and(|m| m.changes_discretization())
        {
            return Err(InputError::at(
                "mutation",
                "a mutation of the discretization is built from a constant G Q Gᵀ; this model's \
                 noise input varies with time (an INS block), so it cannot be mutated this way",
            )
            .in_file(&scenario.source.origin)
            .into());
        }
        super::limits::check_design(&scenario, &super::Design::of(&scenario).checkpoints)?;
        let report =
            Discretizer::new(&scenario.model, &scenario.grid, QdMethod::Exact)?.report(None);
        let sim_report = match &scenario.mutation {
            Some(m) if m.changes_discretization() => {
                let method = m.qd_method.unwrap_or(QdMethod::Exact);
                let mut r = Discretizer::new(&scenario.model, &scenario.grid, method)?.report(None);
                r.description = format!("{} [mutated: {}]", r.description, m.description);
                Some(r)
            }
            _ => None,
        };
        timing::mark("prepared");
        Ok(Prepared {
            scenario,
            report,
            sim_report,
            dm: OnceLock::new(),
            dm_sim: OnceLock::new(),
            analytic: OnceLock::new(),
            shard: None,
        })
    }

    /// The number of states.
    pub fn n(&self) -> usize {
        self.scenario.model.n()
    }

    /// The exact discretization's report (paths, description).
    pub fn report(&self) -> &DiscretizationReport {
        &self.report
    }

    /// The exact and (when a mutation changes it) the simulated discretizers.
    ///
    /// # Errors
    /// As [`Discretizer::new`].
    pub fn discretizers(&self) -> Result<(Discretizer<'_>, Option<Discretizer<'_>>), Error> {
        let s = &self.scenario;
        let exact = Discretizer::new(&s.model, &s.grid, QdMethod::Exact)?;
        let sim = match &s.mutation {
            Some(m) if m.changes_discretization() => {
                let method = m.qd_method.unwrap_or(QdMethod::Exact);
                (method != QdMethod::Exact)
                    .then(|| Discretizer::new(&s.model, &s.grid, method))
                    .transpose()?
            }
            _ => None,
        };
        Ok((exact, sim))
    }

    /// The simulated side's steps k0 … k1 − 1: `exact` (the exact segment), or the mutated one.
    ///
    /// # Errors
    /// A failure of the simulated discretization or of a mutated Qd's factor.
    pub(crate) fn simulated_segment(
        &self,
        exact: &Segment,
        sim: Option<&Discretizer<'_>>,
    ) -> Result<Option<(Segment, SegmentReport)>, Error> {
        let Some(m) = self
            .scenario
            .mutation
            .as_ref()
            .filter(|m| m.changes_discretization())
        else {
            return Ok(None);
        };
        let (base, done) = match sim {
            Some(d) => d.segment(exact.k0(), exact.k1())?,
            None => (exact.clone(), SegmentReport::default()),
        };
        let w = Dense::from_mat(self.scenario.model.gqgt().as_ref());
        let seg = base.map_steps(|step| mutate_step(step.phi, step.qd, &w, m))?;
        Ok(Some((seg, done)))
    }

    /// Every exact step in memory (computed on first use; a streamed run never asks).
    ///
    /// # Panics
    /// Never for a prepared scenario of an LTI model; a time-varying model whose later steps
    /// fail to discretize (leave double range) panics here — use a streamed run for errors.
    pub fn dm(&self) -> &DiscreteModel {
        self.dm.get_or_init(|| {
            let s = &self.scenario;
            DiscreteModel::new(&s.model, &s.grid, QdMethod::Exact)
                .unwrap_or_else(|e| panic!("the discretization failed: {e}"))
        })
    }

    /// The discretization the simulator runs, every step in memory (the exact one unless a
    /// mutation changes it).
    pub fn simulated(&self) -> &DiscreteModel {
        if self.sim_report.is_none() {
            return self.dm();
        }
        self.dm_sim.get_or_init(|| {
            let m = self.scenario.mutation.as_ref().expect("a mutation");
            mutated(&self.scenario, self.dm(), m)
                .unwrap_or_else(|e| panic!("the mutated discretization failed: {e}"))
        })
    }

    /// μ_k, P_k at every epoch 0..=K (computed on first use; a streamed run never asks).
    pub fn analytic(&self) -> &Analytic {
        self.analytic
            .get_or_init(|| propagate(&self.scenario.model, &self.scenario.grid, self.dm()))
    }

    /// What the simulator runs, in words: the discretization's description, with the
    /// `[mutation]` named even when it leaves the discretization alone (uniform noise).
    pub fn simulated_description(&self) -> String {
        match (&self.sim_report, &self.scenario.mutation) {
            (Some(r), _) => r.description.clone(),
            (None, Some(m)) if !m.is_identity() => {
                format!("{} [mutated: {}]", self.report.description, m.description)
            }
            _ => self.report.description.clone(),
        }
    }

    /// The engine settings for this scenario: runs, seed, record cadence, `checkpoints`,
    /// measurement cadence, kept runs, the mutation's noise distribution.
    pub fn ensemble_settings(
        &self,
        checkpoints: &[usize],
        execution: Execution,
    ) -> EnsembleSettings {
        let mut cfg = ensemble_settings(&self.scenario, checkpoints, execution);
        cfg.blocks = self.shard.as_ref().map(|s| s.blocks.clone());
        cfg
    }

    /// This run as shard `spec` of the ensemble (`docs/distributed.md`): only the shard's
    /// reduction blocks are simulated and its log carries the shard records of an exact merge.
    ///
    /// # Errors
    /// K = 0, I ≥ K or K above the ensemble's number of reduction blocks (`key` names the
    /// flag), or a shard of fewer than two runs.
    pub fn with_shard(mut self, spec: ShardSpec, key: &str) -> Result<Self, InputError> {
        let cfg = ensemble_settings(&self.scenario, &[], Execution::Serial);
        let plan = ShardPlan::new(spec, cfg.n_blocks(), key)?;
        let mut probe = cfg;
        probe.blocks = Some(plan.blocks.clone());
        if probe.range_runs() < 2 {
            return Err(InputError::at(
                key,
                format!(
                    "shard {}/{} would hold {} run (the last, short reduction block alone): a \
                     shard needs two runs; use fewer shards",
                    spec.index,
                    spec.count,
                    probe.range_runs()
                ),
            ));
        }
        self.shard = Some(plan);
        Ok(self)
    }

    /// The shard this run is, if it is one.
    pub fn shard(&self) -> Option<&ShardPlan> {
        self.shard.as_ref()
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

/// One step of the simulated side under a `[mutation]` (the must-fail variants of
/// `docs/statistics.md`), from the step's Φ and Qd (row-major) and W = G Q Gᵀ:
///
/// - `noise_per_sample`: the white-noise density applied as a per-sample σ, i.e. Qd = G Q Gᵀ
///   without the factor T (the "missing √dt" bug);
/// - `qd_diagonal`: Qd with its off-diagonal terms dropped (a missing cross-covariance);
/// - `qd_scale`: Qd multiplied by a factor;
///
/// with the eigen-route factor of the result. (`qd_method` picks the discretizer the step comes
/// from.)
fn mutate_step(
    phi: &[f64],
    qd: &[f64],
    w: &Dense,
    m: &Mutation,
) -> Result<StepData, NumericalError> {
    let n = w.rows();
    let mut q: Vec<f64> = if m.noise_per_sample {
        w.data().to_vec()
    } else {
        qd.to_vec()
    };
    if m.qd_diagonal {
        for i in 0..n {
            for j in 0..n {
                if i != j {
                    q[i * n + j] = 0.0;
                }
            }
        }
    }
    if m.qd_scale != 1.0 {
        for v in &mut q {
            *v *= m.qd_scale;
        }
    }
    let qm = Mat::from_fn(n, n, |i, j| q[i * n + j]);
    let factor = psd_factor(qm.as_ref())?;
    Ok(StepData {
        phi: phi.to_vec(),
        qd: q,
        factor: (0..n * n).map(|idx| factor[(idx / n, idx % n)]).collect(),
    })
}

/// The simulated side's discretization under a `[mutation]`, every step in memory (each step
/// by [`mutate_step`]). The analytic side keeps the exact `dm`.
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
    let n = base.n();
    let count = if base.is_constant() { 1 } else { n_steps };
    let w = Dense::from_mat(scenario.model.gqgt().as_ref());
    let row_major = |a: &Mat<f64>| {
        (0..n * n)
            .map(|idx| a[(idx / n, idx % n)])
            .collect::<Vec<_>>()
    };
    let to_mat = |v: &[f64]| Mat::from_fn(n, n, |i, j| v[i * n + j]);
    let mut steps = Vec::with_capacity(count);
    for k in 0..count {
        let s = base.step(k);
        let d = mutate_step(&row_major(&s.phi), &row_major(&s.qd), &w, m)?;
        steps.push(Step {
            phi: s.phi.clone(),
            qd: to_mat(&d.qd),
            factor: to_mat(&d.factor),
        });
    }
    let input = (0..n_steps)
        .map(|k| base.input(k).map(<[f64]>::to_vec))
        .collect::<Option<Vec<_>>>();
    let mut report = base.report().clone();
    report.description = format!("{} [mutated: {}]", report.description, m.description);
    Ok(DiscreteModel::from_parts(n_steps, steps, input, report))
}
