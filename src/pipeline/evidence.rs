//! [`Evidence`]: what the acceptance tests need from an ensemble, from wherever it comes.
//!
//! Owns the three routes to the same value — straight from the engine
//! ([`Evidence::from_result`]), back from a log ([`Evidence::from_log`]) and from another
//! simulator's raw trajectories ([`Evidence::from_trajectories`]) — so `run`, `check LOG` and
//! `check --samples` test exactly the same things. It holds sample moments and states, never
//! analytic values, and decides nothing.

use std::collections::BTreeMap;

use crate::acceptance::{NormalitySample, split_checkpoint_sample};
use crate::engine::{EnsembleResult, MomentAccumulator, Moments, StackedMoments};
use crate::error::InputError;
use crate::log::RunLog;

/// A source of trajectory rows: called once with a visitor `visit(run, step, x)`.
pub type RowSource<'a> =
    dyn FnMut(&mut dyn FnMut(u64, usize, &[f64])) -> Result<(), InputError> + 'a;

/// What the acceptance tests need from an ensemble.
#[derive(Debug, Clone, PartialEq)]
pub struct Evidence {
    /// N, the runs the moments are over.
    pub runs: u64,
    /// Sample moments at each checkpoint.
    pub checkpoints: Vec<Moments>,
    /// Moments stacked over every checkpoint, in checkpoint order (at least two checkpoints).
    pub joint: Option<StackedMoments>,
    /// Per checkpoint: the raw states of the first runs (runs × n row-major).
    pub samples: Vec<NormalitySample>,
    /// Sample moments of y at the recorded measurement epochs.
    pub measurements: Vec<Moments>,
}

impl Evidence {
    /// Checks that the evidence fits a model of `n` states and `m` measurements on `steps`
    /// steps: every step ≤ K, every mean, covariance and sample of the right length, at least
    /// two runs. The acceptance input is built from it by indexing, so this comes first.
    ///
    /// # Errors
    /// The first misfit, named by its field (`evidence.checkpoints[2].mean`, …).
    pub fn validate(&self, n: usize, m: usize, steps: usize) -> Result<(), InputError> {
        crate::engine::runner::check_runs(self.runs)
            .map_err(|reason| InputError::at("evidence.runs", reason))?;
        let step = |key: String, k: usize| {
            if k > steps {
                Err(InputError::at(
                    key,
                    format!("step {k} is past the last step {steps}"),
                ))
            } else {
                Ok(())
            }
        };
        let len = |key: String, got: usize, want: usize| {
            if got != want {
                Err(InputError::at(
                    key,
                    format!("has {got} values, expected {want}"),
                ))
            } else {
                Ok(())
            }
        };
        for (list, what, dim) in [
            (&self.checkpoints, "checkpoints", n),
            (&self.measurements, "measurements", m),
        ] {
            for (i, c) in list.iter().enumerate() {
                step(format!("evidence.{what}[{i}].step"), c.step)?;
                len(format!("evidence.{what}[{i}].mean"), c.mean.len(), dim)?;
                len(format!("evidence.{what}[{i}].cov"), c.cov.len(), dim * dim)?;
            }
        }
        if let Some(j) = &self.joint {
            for (i, &k) in j.steps.iter().enumerate() {
                step(format!("evidence.joint.steps[{i}]"), k)?;
            }
            let d = j.steps.len() * n;
            len("evidence.joint.mean".into(), j.mean.len(), d)?;
            len("evidence.joint.cov".into(), j.cov.len(), d * d)?;
        }
        for (i, s) in self.samples.iter().enumerate() {
            step(format!("evidence.samples[{i}].step"), s.step)?;
            if n > 0 && !s.states.len().is_multiple_of(n) {
                return Err(InputError::at(
                    format!("evidence.samples[{i}].states"),
                    format!(
                        "has {} values, not a whole number of {n}-state rows",
                        s.states.len()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// From the engine's output.
    pub fn from_result(r: &EnsembleResult) -> Evidence {
        let n = r.epochs.first().map_or(0, Moments::dim);
        let checkpoints = r
            .checkpoint_steps
            .iter()
            .filter_map(|&k| r.epochs.iter().find(|e| e.step == k).cloned())
            .collect();
        Evidence::from_streamed(r, n, checkpoints, r.measurement_epochs.clone())
    }

    /// From a streamed run of an n-state model: its result (the joint stack, the sample) and the
    /// ensemble and measurement moments at the checkpoints its sink kept.
    pub fn from_streamed(
        r: &EnsembleResult,
        n: usize,
        checkpoints: Vec<Moments>,
        measurements: Vec<Moments>,
    ) -> Evidence {
        let joint = (r.joint.runs >= 2 && !r.joint.steps.is_empty()).then(|| r.joint.clone());
        let samples = if r.sample.runs > 0 && !r.checkpoint_steps.is_empty() && n > 0 {
            split_checkpoint_sample(&r.checkpoint_steps, n, &r.sample.states)
        } else {
            Vec::new()
        };
        Evidence {
            runs: r.runs_completed,
            checkpoints,
            joint,
            samples,
            measurements,
        }
    }

    /// From a finished log's `/checkpoints/...` topics.
    pub fn from_log(log: &RunLog) -> Evidence {
        let runs = log
            .checkpoints
            .first()
            .map_or(log.runs_completed, |c| c.runs);
        Evidence {
            runs,
            checkpoints: log.checkpoints.clone(),
            joint: log.joint.first().cloned(),
            samples: log
                .samples
                .iter()
                .map(|s| NormalitySample {
                    step: s.step as usize,
                    states: s.x.clone(),
                })
                .collect(),
            measurements: log.measurements.clone(),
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
        let mut marg: Vec<MomentAccumulator> = (0..c).map(|_| MomentAccumulator::new(n)).collect();
        let mut joint = MomentAccumulator::new(c * n);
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
                .map(|(&k, m)| m.moments_at(k))
                .collect(),
            joint: (c >= 2).then(|| StackedMoments {
                steps: checkpoints.to_vec(),
                runs: joint.count(),
                mean: joint.mean().to_vec(),
                cov: joint.covariance(),
            }),
            samples: checkpoints
                .iter()
                .zip(samples)
                .map(|(&step, states)| NormalitySample { step, states })
                .collect(),
            // Another simulator's states only: its measurements are not read.
            measurements: Vec::new(),
        })
    }
}
