//! The glue that `truthsim run`, `check` and `analytic` share, usable from a user's own tests.
//!
//! Owns the *effective* run: a [`Scenario`] with command-line overrides applied
//! ([`Overrides`]), its exact discretization and analytic moments, the simulated-side
//! discretization when a `[mutation]` deliberately breaks it ([`Prepared`]), and the mapping
//! from engine output to log records. It holds no mathematics of its own (that lives in
//! `discrete`, `propagate`, `ensemble`, `acceptance`) and no terminal code (that is `cli`).

use std::sync::atomic::AtomicBool;

use faer::Mat;

use crate::acceptance::AcceptanceReport;
use crate::discrete::{DiscreteModel, QdMethod, Step};
use crate::ensemble::{
    EnsembleConfig, EnsembleResult, Execution, Observer, ProcessNoise, run_ensemble,
};
use crate::error::{Error, InputError, NumericalError};
use crate::linalg::{Dense, psd_factor};
use crate::log::{AcceptanceRecord, AcceptanceSummary, LogWriter, MomentsAt, RunConfig};
use crate::propagate::{Analytic, propagate};
use crate::scenario::{Mutation, NoiseDistribution, Scenario};
use crate::timing;

/// Command-line values that override the scenario file (`None` keeps the file's value).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    pub runs: Option<u64>,
    pub seed: Option<u64>,
    pub duration_s: Option<f64>,
    pub keep_runs: Option<usize>,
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
            if runs < 2 {
                return Err(InputError::at(
                    "--runs",
                    format!("needs at least 2 runs (a covariance needs two), got {runs}"),
                ));
            }
            s.ensemble.runs = runs;
        }
        if let Some(seed) = self.seed {
            s.ensemble.seed = seed;
        }
        if let Some(keep) = self.keep_runs {
            s.ensemble.keep_runs = keep;
        }
        if s.ensemble.keep_runs as u64 > s.ensemble.runs {
            s.ensemble.keep_runs = s.ensemble.runs as usize;
        }
        if let Some(alpha) = self.alpha {
            if !(alpha > 0.0 && alpha < 1.0) {
                return Err(InputError::at(
                    "--alpha",
                    format!("must be in (0, 1), got {alpha}"),
                ));
            }
            s.acceptance.alpha = alpha;
        }
        Ok(s)
    }
}

/// A scenario ready to simulate: the exact discretization, the analytic moments, and the
/// discretization the simulator uses (the same unless a mutation breaks it).
#[derive(Debug, Clone)]
pub struct Prepared {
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

    /// The engine settings for this scenario: checkpoints, cadences, kept runs.
    pub fn ensemble_config(&self, checkpoints: &[usize], execution: Execution) -> EnsembleConfig {
        ensemble_config(&self.scenario, checkpoints, execution)
    }

    /// Runs the ensemble of the simulated side.
    pub fn simulate(
        &self,
        checkpoints: &[usize],
        execution: Execution,
        observer: &mut dyn Observer,
        stop: &AtomicBool,
    ) -> Result<EnsembleResult, Error> {
        let cfg = self.ensemble_config(checkpoints, execution);
        run_ensemble(self.simulated(), &self.scenario.model, &cfg, observer, stop)
    }

    /// What `truthsim run` does between creating the log and finishing it:
    ///
    /// 1. runs the ensemble while a second thread writes the analytic side into `log` (the
    ///    analytic moments are known before the first run starts, so their encoding and
    ///    compression overlap the simulation instead of adding to it);
    /// 2. writes the ensemble's records while the main thread evaluates the acceptance tests
    ///    at `alpha` on the design `checkpoints` / `joint_steps` / `normality_steps` (both only
    ///    read the finished ensemble);
    /// 3. writes the acceptance records.
    ///
    /// The log's bytes are those of doing the three one after the other (nothing else writes to
    /// `log` meanwhile). An error is returned, the earliest step's first. An interrupted
    /// ensemble gets no acceptance tests (`None`): its records are written and the caller
    /// finishes the log as partial.
    #[allow(clippy::too_many_arguments)]
    pub fn run_logged(
        &self,
        log: &mut LogWriter,
        checkpoints: &[usize],
        joint_steps: &[usize],
        normality_steps: &[usize],
        execution: Execution,
        observer: &mut dyn Observer,
        stop: &AtomicBool,
    ) -> Result<(EnsembleResult, Option<AcceptanceReport>), Error> {
        let (written, result) = alongside(
            || {
                let written = self.write_analytic(log);
                timing::mark("analytic moments logged");
                written
            },
            || {
                let result = self.simulate(checkpoints, execution, observer, stop);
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
                    let ev = Evidence::from_result(&result, self.dm.n());
                    let input = self.acceptance_input(&ev, joint_steps, normality_steps);
                    let report =
                        crate::acceptance::evaluate(&input, self.scenario.acceptance.alpha);
                    timing::mark("acceptance evaluated");
                    report
                })
            },
        );
        written?;
        if let Some(report) = &report {
            write_acceptance(log, report)?;
        }
        timing::mark("acceptance logged");
        Ok((result, report))
    }

    /// The epochs the moment topics carry: 0, r, 2r, … and K.
    pub fn recorded_steps(&self) -> Vec<usize> {
        recorded_steps(self.scenario.grid.steps(), self.scenario.record_every)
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

/// The engine settings of a scenario: runs, seed, record cadence, checkpoints, measurement
/// cadence, kept runs.
pub fn ensemble_config(
    s: &Scenario,
    checkpoints: &[usize],
    execution: Execution,
) -> EnsembleConfig {
    let mut cfg = EnsembleConfig::new(s.ensemble.runs, s.ensemble.seed);
    cfg.record_every = s.record_every;
    cfg.checkpoints = checkpoints.to_vec();
    cfg.measurement_every = s.measurement_every;
    cfg.keep_runs = s.ensemble.keep_runs;
    cfg.execution = execution;
    cfg.process_noise = match s.mutation.as_ref().map(|m| m.distribution) {
        Some(NoiseDistribution::Uniform) => ProcessNoise::Uniform,
        Some(NoiseDistribution::Normal) | None => ProcessNoise::Gaussian,
    };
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

/// Row-major copy of a faer matrix.
pub fn row_major(a: &Mat<f64>) -> Vec<f64> {
    let mut v = Vec::with_capacity(a.nrows() * a.ncols());
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            v.push(a[(i, j)]);
        }
    }
    v
}

/// The simulated side's discretization under a `[mutation]` (SPEC: must-fail variants). The
/// analytic side keeps the exact `dm`.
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

/// A source of trajectory rows: called once with a visitor `visit(run, step, x)`.
pub type RowSource<'a> =
    dyn FnMut(&mut dyn FnMut(u64, usize, &[f64])) -> Result<(), InputError> + 'a;

/// What the acceptance tests need from an ensemble, whether it comes straight from the engine
/// ([`Evidence::from_result`]) or back from a log (`check`).
#[derive(Debug, Clone, PartialEq)]
pub struct Evidence {
    /// N, the runs the moments are over.
    pub runs: u64,
    /// Per checkpoint: (step, sample mean (n), unbiased sample covariance (n·n)).
    pub checkpoints: Vec<(usize, Vec<f64>, Vec<f64>)>,
    /// Stacked moments over every checkpoint, in checkpoint order: mean (C·n), cov (C·n)².
    pub joint: Option<(Vec<usize>, Vec<f64>, Vec<f64>)>,
    /// Per checkpoint: (step, raw states of the first runs, runs × n row-major).
    pub samples: Vec<(usize, Vec<f64>)>,
    /// Per recorded measurement epoch: (step, sample mean of y (m), covariance (m·m)).
    pub measurements: Vec<(usize, Vec<f64>, Vec<f64>)>,
}

impl Evidence {
    /// From the engine's output.
    pub fn from_result(r: &EnsembleResult, n: usize) -> Evidence {
        let checkpoints = r
            .checkpoint_steps
            .iter()
            .filter_map(|&k| {
                r.epochs
                    .iter()
                    .find(|e| e.step == k)
                    .map(|e| (k, e.mean.clone(), e.cov.clone()))
            })
            .collect();
        let c = r.checkpoint_steps.len();
        let joint = (r.joint.count >= 2 && !r.joint.steps.is_empty()).then(|| {
            (
                r.joint.steps.clone(),
                r.joint.mean.clone(),
                r.joint.cov.clone(),
            )
        });
        let samples = if r.sample.runs > 0 && c > 0 && n > 0 {
            crate::acceptance::split_checkpoint_sample(&r.checkpoint_steps, n, &r.sample.states)
                .into_iter()
                .map(|s| (s.step, s.states))
                .collect()
        } else {
            Vec::new()
        };
        Evidence {
            runs: r.runs_completed,
            checkpoints,
            joint,
            samples,
            measurements: r
                .measurement_epochs
                .iter()
                .map(|e| (e.step, e.mean.clone(), e.cov.clone()))
                .collect(),
        }
    }
}

/// The steps of the acceptance design for a scenario: (checkpoints, joint subset, normality
/// steps). Scenario values win; otherwise the acceptance module's defaults.
pub fn acceptance_design(s: &Scenario) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let steps = s.grid.steps();
    let mut checkpoints = s
        .acceptance
        .checkpoints
        .clone()
        .unwrap_or_else(|| crate::acceptance::default_checkpoints(steps));
    let joint = s
        .acceptance
        .joint
        .clone()
        .unwrap_or_else(|| crate::acceptance::default_joint_steps(&checkpoints));
    let normality = s.acceptance.normality.clone().unwrap_or_else(|| {
        checkpoints
            .iter()
            .copied()
            .filter(|&k| (1..=2).contains(&k))
            .collect()
    });
    // Joint and normality epochs must be checkpoints (the engine records only those).
    checkpoints.extend(joint.iter().copied());
    checkpoints.extend(normality.iter().copied());
    checkpoints.retain(|&k| k <= steps);
    checkpoints.sort_unstable();
    checkpoints.dedup();
    (checkpoints, joint, normality)
}

impl Prepared {
    /// Fills the acceptance input: analytic μ_k, P_k at the checkpoints, the stacked analytic
    /// covariance of the joint subset (diagonal blocks P_{k_i}, off-diagonal Φ(k_j, k_i) P_{k_i}),
    /// the normality samples.
    pub fn acceptance_input(
        &self,
        ev: &Evidence,
        joint_steps: &[usize],
        normality_steps: &[usize],
    ) -> crate::acceptance::AcceptanceInput {
        use crate::acceptance::{
            AcceptanceInput, CheckpointMoments, JointMoments, NormalitySample,
        };
        let n = self.dm.n();
        let runs = ev.runs as usize;
        let checkpoints = ev
            .checkpoints
            .iter()
            .map(|(k, mean, cov)| CheckpointMoments {
                step: *k,
                runs,
                analytic_mean: self.analytic.mean[*k].clone(),
                analytic_cov: row_major(&self.analytic.cov[*k]),
                sample_mean: mean.clone(),
                sample_cov: cov.clone(),
            })
            .collect();
        let mut joint = Vec::new();
        if let Some((all_steps, mean, cov)) = &ev.joint {
            let steps: Vec<usize> = joint_steps
                .iter()
                .copied()
                .filter(|k| all_steps.contains(k))
                .collect();
            let sub = crate::acceptance::select_stack(all_steps, n, mean, cov, &steps);
            if let (true, Some((s_mean, s_cov))) = (steps.len() >= 2, sub) {
                let d = steps.len() * n;
                let mut a_mean = vec![0.0; d];
                let mut a_cov = Dense::zeros(d, d);
                // Every block Φ(k_b, k_a) P_{k_a}, a ≤ b, from one walk over the steps.
                let cross = crate::propagate::joint_cross_covariances(&self.dm, &steps, |k| {
                    self.analytic.cov[k].as_ref()
                });
                for (bi, &ki) in steps.iter().enumerate() {
                    a_mean[bi * n..(bi + 1) * n].copy_from_slice(&self.analytic.mean[ki]);
                    for (bj, &kj) in steps.iter().enumerate() {
                        // Cov(x_ki, x_kj): Φ(ki, kj) P_kj when ki ≥ kj, else its transpose.
                        let (block, transposed) = if ki >= kj {
                            (cross.get(kj, ki), false)
                        } else {
                            (cross.get(ki, kj), true)
                        };
                        for i in 0..n {
                            for j in 0..n {
                                a_cov[(bi * n + i, bj * n + j)] = if transposed {
                                    block[(j, i)]
                                } else {
                                    block[(i, j)]
                                };
                            }
                        }
                    }
                }
                // Exact symmetry of the analytic stack (the blocks come from two products).
                a_cov.symmetrize();
                joint.push(JointMoments {
                    steps,
                    runs,
                    analytic_mean: a_mean,
                    analytic_cov: a_cov.into_data(),
                    sample_mean: s_mean,
                    sample_cov: s_cov,
                });
            }
        }
        let normality = ev
            .samples
            .iter()
            .filter(|(k, x)| normality_steps.contains(k) && x.len() >= 2 * n)
            .map(|(k, x)| NormalitySample {
                step: *k,
                states: x.clone(),
            })
            .collect();
        AcceptanceInput {
            states: self.scenario.model.states().to_vec(),
            measurements: self.measurement_moments(ev),
            checkpoints,
            joint,
            normality,
            external: Vec::new(),
            innovations: self.innovations(ev),
        }
    }

    /// The one-step innovations w = x_{k+1} − Φ_k x_k − Γ_k u_k of the sampled runs, with the
    /// exact Φ_k and Γ_k u_k, at every step k where the sample holds both k and k+1 (the
    /// default checkpoints include the pairs 1, 2 and K − 1, K); the analytic side is Qd_k.
    fn innovations(&self, ev: &Evidence) -> Vec<crate::acceptance::InnovationSample> {
        let n = self.dm.n();
        let mut out = Vec::new();
        for (k, xk) in &ev.samples {
            let k = *k;
            if k >= self.dm.n_steps() || xk.len() < 2 * n {
                continue;
            }
            let Some((_, next)) = ev
                .samples
                .iter()
                .find(|(j, x)| *j == k + 1 && x.len() == xk.len())
            else {
                continue;
            };
            let step = self.dm.step(k);
            let phi = Dense::from_mat(step.phi.as_ref());
            let phi = phi.data();
            let input = self.dm.input(k);
            let mut w = Vec::with_capacity(xk.len());
            for (a, b) in xk.chunks_exact(n).zip(next.chunks_exact(n)) {
                for i in 0..n {
                    let row = &phi[i * n..(i + 1) * n];
                    let predicted: f64 = row.iter().zip(a).map(|(p, x)| p * x).sum();
                    w.push(b[i] - predicted - input.map_or(0.0, |g| g[i]));
                }
            }
            let mut qd = Dense::from_mat(step.qd.as_ref());
            qd.symmetrize();
            let magnitude = |j: usize, i: usize| {
                self.analytic.mean[j][i].abs() + self.analytic.cov[j][(i, i)].max(0.0).sqrt()
            };
            // w_i is the difference of x_{k+1,i} and Σ_j Φ_ij x_{k,j}: rounding of x (or of its
            // text) scales with |x_{k+1,i}| + Σ_j |Φ_ij x_{k,j}|, taken with |μ| + σ for |x|.
            let scale = (0..n)
                .map(|i| {
                    let row = &phi[i * n..(i + 1) * n];
                    let predicted: f64 = (0..n).map(|j| row[j].abs() * magnitude(k, j)).sum();
                    magnitude(k + 1, i) + predicted
                })
                .collect();
            out.push(crate::acceptance::InnovationSample {
                step: k,
                qd: qd.into_data(),
                w,
                scale,
            });
        }
        out
    }

    /// The measurement moments at the checkpoints that are measurement epochs: sample moments
    /// of y from `ev` against H μ_k and H P_k Hᵀ + R of the (correct) model.
    fn measurement_moments(&self, ev: &Evidence) -> Vec<crate::acceptance::CheckpointMoments> {
        let model = &self.scenario.model;
        let (Some(h), Some(r)) = (model.h(), model.r()) else {
            return Vec::new();
        };
        let (m, n) = (h.nrows(), h.ncols());
        let (hd, rd) = (Dense::from_mat(h.as_ref()), Dense::from_mat(r.as_ref()));
        ev.measurements
            .iter()
            .filter(|(k, mean, _)| mean.len() == m && ev.checkpoints.iter().any(|(c, _, _)| c == k))
            .map(|(k, mean, cov)| {
                let (mu, p) = (&self.analytic.mean[*k], &self.analytic.cov[*k]);
                let analytic_mean: Vec<f64> = (0..m)
                    .map(|i| (0..n).map(|j| h[(i, j)] * mu[j]).sum())
                    .collect();
                // H P Hᵀ + R, exactly symmetric.
                let mut y_cov = Dense::sandwich(&hd, &Dense::from_mat(p.as_ref()));
                y_cov.axpy(1.0, &rd);
                y_cov.symmetrize();
                let analytic_cov = y_cov.into_data();
                crate::acceptance::CheckpointMoments {
                    step: *k,
                    runs: ev.runs as usize,
                    analytic_mean,
                    analytic_cov,
                    sample_mean: mean.clone(),
                    sample_cov: cov.clone(),
                }
            })
            .collect()
    }
}

impl Evidence {
    /// From a finished log's `/checkpoints/...` topics.
    pub fn from_log(log: &crate::log::RunLog) -> Evidence {
        let runs = log
            .checkpoints
            .first()
            .map_or(log.runs_completed, |c| c.runs);
        Evidence {
            runs,
            checkpoints: log
                .checkpoints
                .iter()
                .map(|c| (c.step as usize, c.mean.clone(), c.cov.clone()))
                .collect(),
            joint: log.joint.first().map(|j| {
                (
                    j.steps.iter().map(|&k| k as usize).collect(),
                    j.mean.clone(),
                    j.cov.clone(),
                )
            }),
            samples: log
                .samples
                .iter()
                .map(|s| (s.step as usize, s.x.clone()))
                .collect(),
            measurements: log
                .measurements
                .iter()
                .map(|y| (y.step as usize, y.mean.clone(), y.cov.clone()))
                .collect(),
        }
    }

    /// From raw trajectories of another simulator: `rows(visit)` calls `visit(run, step, x)`
    /// for every state it has. Only the checkpoint epochs are kept; runs that miss a checkpoint
    /// are an input error (the runs of an ensemble must share the grid).
    pub fn from_trajectories(
        n: usize,
        checkpoints: &[usize],
        sample_cap: usize,
        rows: &mut RowSource<'_>,
    ) -> Result<Evidence, InputError> {
        use std::collections::BTreeMap;
        let c = checkpoints.len();
        let mut per_run: BTreeMap<u64, Vec<Option<Vec<f64>>>> = BTreeMap::new();
        rows(&mut |run, step, x| {
            if let Ok(ci) = checkpoints.binary_search(&step) {
                per_run.entry(run).or_insert_with(|| vec![None; c])[ci] = Some(x.to_vec());
            }
        })?;
        if per_run.len() < 2 {
            return Err(InputError::at(
                "",
                format!(
                    "needs at least 2 runs at the checkpoints, found {}",
                    per_run.len()
                ),
            ));
        }
        let mut marg: Vec<crate::stats::Moments> =
            (0..c).map(|_| crate::stats::Moments::new(n)).collect();
        let mut joint = crate::stats::Moments::new(c * n);
        let mut samples: Vec<Vec<f64>> = vec![Vec::new(); c];
        let mut stacked = vec![0.0; c * n];
        for (i, (run, states)) in per_run.iter().enumerate() {
            for (ci, x) in states.iter().enumerate() {
                let x = x.as_ref().ok_or_else(|| {
                    InputError::at(
                        "",
                        format!(
                            "run {run} has no state at checkpoint step {}",
                            checkpoints[ci]
                        ),
                    )
                })?;
                marg[ci].push(x);
                stacked[ci * n..(ci + 1) * n].copy_from_slice(x);
                if i < sample_cap {
                    samples[ci].extend_from_slice(x);
                }
            }
            joint.push(&stacked);
        }
        Ok(Evidence {
            runs: per_run.len() as u64,
            checkpoints: checkpoints
                .iter()
                .zip(&marg)
                .map(|(&k, m)| (k, m.mean().to_vec(), m.covariance()))
                .collect(),
            joint: (c >= 2).then(|| {
                (
                    checkpoints.to_vec(),
                    joint.mean().to_vec(),
                    joint.covariance(),
                )
            }),
            samples: checkpoints.iter().copied().zip(samples).collect(),
            // Another simulator's states only: its measurements are not read.
            measurements: Vec::new(),
        })
    }
}

/// How the note of [`scenario_for_log`] begins when it drops the measurement tests.
pub const MEASUREMENTS_SKIPPED: &str = "measurement tests skipped";

/// A scenario made to match a log's effective run: the same duration (steps·dt) as the log.
/// Errors when the states or the time step differ (the log cannot be checked against it).
pub fn scenario_for_log(
    scenario: &Scenario,
    log: &crate::log::RunLog,
    what: &str,
) -> Result<Scenario, InputError> {
    let cfg = &log.config;
    let names = scenario.model.state_names();
    if names != cfg.states {
        return Err(InputError::at(
            what,
            format!(
                "the scenario's states {:?} differ from the log's {:?}",
                names, cfg.states
            ),
        ));
    }
    if scenario.grid.dt_ns() != cfg.dt_ns {
        return Err(InputError::at(
            what,
            format!(
                "the scenario's dt_s = {} differs from the log's {}",
                scenario.grid.dt_s(),
                cfg.dt_s
            ),
        ));
    }
    let mut s = if scenario.grid.steps() as u64 != cfg.steps {
        scenario.with_duration(cfg.steps as f64 * cfg.dt_s)?
    } else {
        scenario.clone()
    };
    s.ensemble.runs = cfg.runs;
    s.ensemble.seed = cfg.seed;
    // The measurement tests compare the log's y moments with this scenario's H and R: only
    // meaningful for the same measurement vector. Otherwise the states are still checked.
    let y_names = s.model.measurement_names();
    if y_names != cfg.measurements.as_slice()
        && !(y_names.is_empty() && cfg.measurements.is_empty())
    {
        let note = format!(
            "{MEASUREMENTS_SKIPPED}: the scenario's measurements {:?} differ from the log's {:?}",
            y_names, cfg.measurements
        );
        s.model = s
            .model
            .with_parts(|p| {
                p.h = None;
                p.r = None;
                p.measurement_names.clear();
            })
            .map_err(|e| InputError::at(what, e.reason))?;
        s.notes.push(note);
    }
    Ok(s)
}

impl Prepared {
    /// Writes the analytic moments at the recorded epochs (`/analytic/moments`).
    pub fn write_analytic(&self, log: &mut LogWriter) -> Result<(), Error> {
        let mut cov = Vec::new();
        for k in self.recorded_steps() {
            let p = &self.analytic.cov[k];
            cov.clear();
            cov.extend((0..p.nrows()).flat_map(|i| (0..p.ncols()).map(move |j| p[(i, j)])));
            log.write_analytic(k as u64, &self.analytic.mean[k], &cov)?;
        }
        Ok(())
    }
}

impl Prepared {
    /// The effective run configuration recorded in the log (`truthsim.run_config`).
    pub fn run_config(&self, checkpoints: &[usize], joint: &[usize]) -> RunConfig {
        let p = self;
        let s = &p.scenario;
        let m = &s.model;
        let mut extra = std::collections::BTreeMap::new();
        extra.insert("scenario_origin".to_string(), s.source.origin.clone());
        if let Some(mu) = &s.mutation {
            extra.insert("mutation".to_string(), mu.description.clone());
        }
        extra.insert(
            "joint_test_steps".to_string(),
            serde_json::to_string(joint).unwrap_or_default(),
        );
        extra.insert(
            "alpha".to_string(),
            serde_json::to_string(&s.acceptance.alpha).unwrap_or_default(),
        );
        RunConfig {
            scenario: s.name.clone(),
            seed: s.ensemble.seed,
            runs: s.ensemble.runs,
            dt_s: s.grid.dt_s(),
            dt_ns: s.grid.dt_ns(),
            steps: s.grid.steps() as u64,
            states: m.state_names(),
            units: m.states().iter().map(|st| st.unit.clone()).collect(),
            measurements: m.measurement_names().to_vec(),
            measurement_every: if m.h().is_some() {
                s.measurement_every as u64
            } else {
                0
            },
            qd_method: p.simulated_description(),
            rng: crate::seed::RNG_DESCRIPTION.to_string(),
            record_every: s.record_every as u64,
            checkpoints: checkpoints.iter().map(|&k| k as u64).collect(),
            // The log carries the moments stacked over every checkpoint; the joint-in-time test
            // uses the subset `joint_test_steps` of them.
            // (none when there are fewer than two checkpoints: a run of one step).
            joint_checkpoints: if checkpoints.len() >= 2 {
                vec![checkpoints.iter().map(|&k| k as u64).collect()]
            } else {
                Vec::new()
            },
            keep_runs: s.ensemble.keep_runs as u64,
            sample_runs: (s.ensemble.runs as usize).min(crate::ensemble::DEFAULT_SAMPLE_CAP) as u64,
            extra,
            ..RunConfig::default()
        }
    }
}

/// Writes the engine's output to the log: ensemble and measurement moments, checkpoints, the
/// joint stack, the bounded sample, and the kept runs at the record cadence (plus every
/// measurement epoch).
pub fn write_ensemble(
    log: &mut LogWriter,
    r: &EnsembleResult,
    record_every: usize,
) -> Result<(), Error> {
    let record_every = record_every.max(1);
    let last = r.epochs.last().map_or(0, |e| e.step);
    let epochs: Vec<MomentsAt<'_>> = r
        .epochs
        .iter()
        .map(|e| MomentsAt {
            step: e.step as u64,
            runs: e.count,
            mean: &e.mean,
            cov: &e.cov,
        })
        .collect();
    log.write_ensemble_all(&epochs)?;
    for e in &r.measurement_epochs {
        log.write_measurement_moments(e.step as u64, e.count, &e.mean, &e.cov)?;
    }
    let ev_n = r.epochs.first().map_or(0, |e| e.mean.len());
    for &k in &r.checkpoint_steps {
        if let Some(e) = r.epochs.iter().find(|e| e.step == k) {
            log.write_checkpoint(k as u64, e.count, &e.mean, &e.cov)?;
        }
    }
    if r.joint.count >= 2 && r.joint.steps.len() >= 2 {
        let steps: Vec<u64> = r.joint.steps.iter().map(|&k| k as u64).collect();
        log.write_joint(&steps, r.joint.count, &r.joint.mean, &r.joint.cov)?;
    }
    if ev_n > 0 {
        let ev = Evidence::from_result(r, ev_n);
        for (k, x) in &ev.samples {
            if !x.is_empty() {
                log.write_samples(*k as u64, 0, x)?;
            }
        }
    }
    for kept in &r.kept {
        let n = ev_n.max(1);
        let mut y_iter = kept.y.iter().peekable();
        for (k, x) in kept.x.chunks(n).enumerate() {
            let y = match y_iter.peek() {
                Some((ks, y)) if *ks == k => {
                    let y = y.as_slice();
                    y_iter.next();
                    Some(y)
                }
                _ => None,
            };
            // Kept runs follow the moment topics' cadence, plus every measurement epoch.
            if k % record_every == 0 || k == last || y.is_some() {
                log.write_run_state(kept.run, k as u64, x, y)?;
            }
        }
    }
    Ok(())
}

/// The acceptance results as log records.
pub fn records(report: &AcceptanceReport) -> Vec<AcceptanceRecord> {
    report
        .tests
        .iter()
        .map(|t| AcceptanceRecord {
            test: t.test.clone(),
            state: t.state,
            step: t.step as u64,
            statistic: t.statistic,
            dof: t.dof,
            p_value: t.p_value,
            p_adjusted: t.p_adjusted,
            passed: t.passed,
        })
        .collect()
}

/// Writes `/acceptance/results` and `truthsim.acceptance`.
pub fn write_acceptance(log: &mut LogWriter, report: &AcceptanceReport) -> Result<(), Error> {
    let recs = records(report);
    let mut extra = std::collections::BTreeMap::new();
    extra.insert("multiple_testing".to_string(), "holm".to_string());
    extra.insert(
        "structural_failures".to_string(),
        report.structural_failures().count().to_string(),
    );
    let summary = AcceptanceSummary {
        verdict: report.verdict.as_str().to_string(),
        alpha: report.alpha,
        tests: recs.len() as u64,
        rejected: recs.iter().filter(|r| !r.passed).count() as u64,
        extra,
    };
    log.write_acceptance(&recs, &summary)?;
    Ok(())
}
