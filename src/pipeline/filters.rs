//! The design filters of a scenario (`docs/filters.md` §3, §5): the covariance analysis of each
//! `[[filter]]` against the truth model ([`analyze_filters`]), and a run's two verdicts per
//! filter — its error tests for the Holm family and its consistency ([`filter_verdicts`]).

use faer::Mat;

use super::streamed::FilterRun;
use super::{Design, row_major};
use crate::acceptance::{
    AcceptanceInput, CheckpointMoments, ERROR_PREFIX, ErrorSet, JointMoments, select_stack,
    split_checkpoint_sample,
};
use crate::engine::{CheckpointSample, StackedMoments};
use crate::error::{Error, InputError};
use crate::filter::FilterDesign;
use crate::filter::consistency::{ConsistencyReport, ConsistencySet, judge};
use crate::filter::ride::FilterAnalytic;
use crate::filter::{AnalysisSummary, FilterMoments, FilterWalk, WalkSink, analyze};
use crate::log::{LoggedFilter, RunLog};
use crate::scenario::Scenario;

/// One filter's analysis.
#[derive(Debug, Clone)]
pub struct FilterAnalysis {
    /// The filter's name.
    pub name: String,
    /// Its design states.
    pub states: Vec<String>,
    /// The moments at the steps asked, in step order.
    pub moments: Vec<FilterMoments>,
    /// The whole walk's summary (the largest actual / reported σ per design state).
    pub summary: AnalysisSummary,
}

/// Every filter of `s`, its moments kept at the steps `record` picks.
///
/// # Errors
/// A discretization failure or an innovation covariance that is not positive definite.
pub fn analyze_filters(
    s: &Scenario,
    record: &dyn Fn(usize) -> bool,
) -> Result<Vec<FilterAnalysis>, Error> {
    s.filters
        .iter()
        .map(|d| {
            let mut moments = Vec::new();
            let summary = analyze(
                &s.model,
                &s.grid,
                s.measurement_every,
                d,
                record,
                &mut |m| moments.push(m),
            )?;
            Ok(FilterAnalysis {
                name: d.name.clone(),
                states: d.state_names(),
                moments,
                summary,
            })
        })
        .collect()
}

/// The σ ratios of [`FilterVerdicts::max_sigma_ratio`] as JSON values: JSON cannot hold ∞, so
/// an infinite ratio (P̂_ii = 0 < P_e,ii) is the string `"inf"`.
pub fn sigma_ratios_json(ratios: &[f64]) -> Vec<serde_json::Value> {
    ratios
        .iter()
        .map(|&r| {
            if r.is_finite() {
                serde_json::json!(r)
            } else {
                serde_json::json!("inf")
            }
        })
        .collect()
}

/// What the acceptance tests and the consistency verdict look at for one filter of a run.
#[derive(Debug, Clone)]
pub struct FilterVerdicts {
    /// Its error tests (in the Holm family of the run).
    pub errors: ErrorSet,
    /// Its consistency verdict.
    pub consistency: ConsistencyReport,
    /// Per design state, the largest actual / reported σ (the analytic figure).
    pub max_sigma_ratio: Vec<f64>,
}

/// The filters' verdicts as `check --json` has them (`docs/cli.md`): per filter its name,
/// design states, consistency verdict, NEES and NIS tests and largest σ ratios.
pub fn filters_json(designs: &[FilterDesign], verdicts: &[FilterVerdicts]) -> serde_json::Value {
    serde_json::Value::Array(
        verdicts
            .iter()
            .zip(designs)
            .map(|(f, d)| {
                serde_json::json!({
                    "name": d.name,
                    "states": d.state_names(),
                    "verdict": f.consistency.verdict.as_str(),
                    "nees": f.consistency.nees,
                    "nis": f.consistency.nis,
                    "max_sigma_ratio": sigma_ratios_json(&f.max_sigma_ratio),
                })
            })
            .collect(),
    )
}

/// The error tests and the consistency verdict of every filter of a run under `design` at
/// level `alpha` (`docs/filters.md` §5): the ensemble's error moments at the checkpoints, its
/// error stack over the joint steps and its early samples against the covariance analysis; its
/// NEES against P̂ and its NIS against S.
pub fn filter_verdicts(
    s: &Scenario,
    design: &Design,
    runs: u64,
    filters: &[FilterRun],
    alpha: f64,
) -> Vec<FilterVerdicts> {
    s.filters
        .iter()
        .zip(filters)
        .map(|(d, f)| {
            let md = d.m_d();
            let at = |k: usize| f.analytic.checkpoints.iter().find(|m| m.step == k);
            let checkpoints: Vec<CheckpointMoments> = f
                .errors
                .iter()
                .filter_map(|e| {
                    let a = at(e.step)?;
                    Some(CheckpointMoments {
                        step: e.step,
                        runs: runs as usize,
                        analytic_mean: a.error_mean.clone(),
                        analytic_cov: row_major(&a.error_cov),
                        sample_mean: e.mean.clone(),
                        sample_cov: e.cov.clone(),
                    })
                })
                .collect();
            let mut joint = Vec::new();
            let steps: Vec<usize> = design
                .joint
                .iter()
                .copied()
                .filter(|k| f.joint.steps.contains(k) && at(*k).is_some())
                .collect();
            if steps.len() >= 2
                && let Some((sample_mean, sample_cov)) =
                    select_stack(&f.joint.steps, md, &f.joint.mean, &f.joint.cov, &steps)
            {
                let dim = steps.len() * md;
                let mut mean = Vec::with_capacity(dim);
                let mut cov = vec![0.0; dim * dim];
                let mut complete = true;
                for (bi, &ki) in steps.iter().enumerate() {
                    let a = at(ki).expect("filtered");
                    mean.extend_from_slice(&a.error_mean);
                    for (bj, &kj) in steps.iter().enumerate() {
                        // Block (bi, bj) = Cov(e_ki, e_kj).
                        let block: Option<Mat<f64>> = if ki == kj {
                            Some(a.error_cov.clone())
                        } else if ki > kj {
                            f.analytic
                                .crossed
                                .iter()
                                .find(|c| c.to == ki && c.from == kj)
                                .map(|c| c.cov.clone())
                        } else {
                            f.analytic
                                .crossed
                                .iter()
                                .find(|c| c.to == kj && c.from == ki)
                                .map(|c| c.cov.transpose().to_owned())
                        };
                        let Some(b) = block else {
                            complete = false;
                            continue;
                        };
                        for i in 0..md {
                            for j in 0..md {
                                cov[(bi * md + i) * dim + bj * md + j] = b[(i, j)];
                            }
                        }
                    }
                }
                if complete {
                    // Exactly symmetric, as the states' stack is.
                    for i in 0..dim {
                        for j in 0..i {
                            let v = 0.5 * (cov[i * dim + j] + cov[j * dim + i]);
                            cov[i * dim + j] = v;
                            cov[j * dim + i] = v;
                        }
                    }
                    joint.push(JointMoments {
                        steps,
                        runs: runs as usize,
                        analytic_mean: mean,
                        analytic_cov: cov,
                        sample_mean,
                        sample_cov,
                    });
                }
            }
            let normality = if f.sample.runs > 0 && !f.joint.steps.is_empty() {
                split_checkpoint_sample(&f.joint.steps, md, &f.sample.states)
                    .into_iter()
                    .filter(|n| {
                        design.normality.contains(&n.step)
                            && n.states.len() >= 2 * md
                            && checkpoints.iter().any(|c| c.step == n.step)
                    })
                    .collect()
            } else {
                Vec::new()
            };
            let errors = ErrorSet {
                prefix: format!("{ERROR_PREFIX}{}_", d.name),
                input: AcceptanceInput {
                    states: d.states.clone(),
                    checkpoints,
                    joint,
                    normality,
                    ..AcceptanceInput::default()
                },
            };
            let nees: Vec<ConsistencySet> = f
                .errors
                .iter()
                .filter_map(|e| {
                    Some(ConsistencySet {
                        step: e.step,
                        runs,
                        sample_mean: e.mean.clone(),
                        sample_cov: e.cov.clone(),
                        reported: at(e.step)?.reported.clone(),
                    })
                })
                .collect();
            let nis: Vec<ConsistencySet> = f
                .innovations
                .iter()
                .filter_map(|nu| {
                    Some(ConsistencySet {
                        step: nu.step,
                        runs,
                        sample_mean: nu.mean.clone(),
                        sample_cov: nu.cov.clone(),
                        reported: at(nu.step)?.innovation.as_ref()?.reported.clone(),
                    })
                })
                .collect();
            FilterVerdicts {
                errors,
                consistency: judge(&d.name, &nees, &nis, alpha),
                max_sigma_ratio: f.analytic.max_sigma_ratio.clone(),
            }
        })
        .collect()
}

/// The design filters' part of a logged run read back from its `/filter/<f>/checkpoints/…`
/// records, with the covariance analysis walked again from the scenario `s` under `design`:
/// what `check` re-runs the two verdicts on. A filter the log holds no checkpoint records of is
/// left out (with its name in the second list).
///
/// # Errors
/// A discretization failure of the analysis.
pub fn filter_runs_from_log(
    s: &Scenario,
    design: &Design,
    log: &RunLog,
) -> Result<(Vec<FilterRun>, Vec<String>), Error> {
    let mut runs = Vec::new();
    let mut missing = Vec::new();
    for d in &s.filters {
        let Some(lf) = log
            .filters
            .get(&d.name)
            .filter(|f| !f.checkpoints.is_empty())
        else {
            missing.push(d.name.clone());
            continue;
        };
        check_logged_dims(lf, d).map_err(|e| e.in_file(&log.path))?;
        let mut walk = FilterWalk::new(
            &s.model,
            &s.grid,
            s.measurement_every,
            d,
            true,
            &design.joint,
        )?;
        let mut sink = AtSteps {
            steps: &design.checkpoints,
            kept: Vec::new(),
        };
        walk.advance(s.grid.steps(), &mut sink)?;
        let joint = lf.joint.clone().unwrap_or(StackedMoments {
            steps: Vec::new(),
            runs: 0,
            mean: Vec::new(),
            cov: Vec::new(),
        });
        // [run][checkpoint][state] over the stack's steps, from one message per step.
        let md = d.m_d();
        let per_step: Vec<&(u64, u64, Vec<f64>)> = joint
            .steps
            .iter()
            .filter_map(|&k| lf.samples.iter().find(|(st, _, _)| *st as usize == k))
            .collect();
        let sample = if !per_step.is_empty() && per_step.len() == joint.steps.len() {
            let r = per_step.iter().map(|(_, r, _)| *r).min().unwrap_or(0) as usize;
            let states = (0..r)
                .flat_map(|run| {
                    per_step
                        .iter()
                        .flat_map(move |(_, _, x)| x[run * md..(run + 1) * md].iter().copied())
                })
                .collect();
            CheckpointSample { runs: r, states }
        } else {
            CheckpointSample {
                runs: 0,
                states: Vec::new(),
            }
        };
        runs.push(FilterRun {
            analytic: FilterAnalytic {
                checkpoints: sink.kept,
                crossed: walk.crossed().to_vec(),
                max_sigma_ratio: walk.summary().max_sigma_ratio,
            },
            errors: lf.checkpoints.clone(),
            innovations: lf.innovations.clone(),
            joint,
            sample,
        });
    }
    Ok((runs, missing))
}

/// A logged filter's records against its design's dimensions: m_d per error, the channels per
/// innovation, runs × m_d per sample message, (C·m_d)² for the stack — an input error naming the
/// topic otherwise (a log edited by hand, checked with `--allow-missing-crc`).
fn check_logged_dims(lf: &LoggedFilter, d: &FilterDesign) -> Result<(), InputError> {
    let (md, c) = (d.m_d(), d.channels.len());
    let topic = |what: &str| crate::log::schema::filter_topic(&d.name, what);
    let bad = |what: &str, step: usize, got: usize, want: usize| {
        InputError::at(
            topic(what),
            format!("at step {step} has {got} values, the filter's design needs {want}"),
        )
    };
    for (what, list, dim) in [
        ("checkpoints/moments", &lf.checkpoints, md),
        ("checkpoints/innovations", &lf.innovations, c),
    ] {
        for m in list {
            if m.mean.len() != dim || m.cov.len() != dim * dim {
                return Err(bad(what, m.step, m.mean.len(), dim));
            }
        }
    }
    for (step, runs, x) in &lf.samples {
        let want = (*runs as usize).saturating_mul(md);
        if x.len() != want {
            return Err(bad("checkpoints/samples", *step as usize, x.len(), want));
        }
    }
    if let Some(j) = &lf.joint {
        let dim = j.steps.len() * md;
        if j.mean.len() != dim || j.cov.len() != dim * dim {
            let last = j.steps.iter().copied().max().unwrap_or(0);
            return Err(bad("checkpoints/joint", last, j.mean.len(), dim));
        }
    }
    Ok(())
}

/// Keeps a walk's moments at the given (sorted) steps.
struct AtSteps<'a> {
    steps: &'a [usize],
    kept: Vec<FilterMoments>,
}

impl WalkSink for AtSteps<'_> {
    fn wants_moments(&self, k: usize) -> bool {
        self.steps.binary_search(&k).is_ok()
    }
    fn moments(&mut self, m: FilterMoments) {
        self.kept.push(m);
    }
}
