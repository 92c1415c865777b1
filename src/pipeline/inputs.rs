//! The acceptance input of a run: its [`Evidence`] paired with the exact analytic side.
//!
//! Owns the pairing only — which analytic μ_k, P_k, stacked covariance, measurement moments and
//! Qd_k go beside which sample values — and leaves every formula to the module that owns it
//! (`propagate` for the stacked and measurement moments, `discrete` for the one-step
//! innovations, `acceptance` for the tests).

use super::{Design, Evidence, Prepared};
use crate::acceptance::{
    AcceptanceInput, CheckpointMoments, InnovationSample, JointMoments, NormalitySample,
    select_stack,
};
use crate::linalg::Dense;
use crate::propagate::{joint_moments, measurement_moments};

/// Row-major copy of a faer matrix.
pub fn row_major(a: &faer::Mat<f64>) -> Vec<f64> {
    let mut v = Vec::with_capacity(a.nrows() * a.ncols());
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            v.push(a[(i, j)]);
        }
    }
    v
}

impl Prepared {
    /// The acceptance input of `ev` under `design`: the analytic μ_k, P_k at the checkpoints,
    /// the stacked analytic moments of the joint steps, the normality samples, the measurement
    /// moments at checkpoints that are measurement epochs, and the one-step innovations
    /// wherever the sample holds two consecutive steps.
    pub fn acceptance_input(&self, ev: &Evidence, design: &Design) -> AcceptanceInput {
        let n = self.dm.n();
        let runs = ev.runs as usize;
        let checkpoints = ev
            .checkpoints
            .iter()
            .map(|c| CheckpointMoments {
                step: c.step,
                runs,
                analytic_mean: self.analytic.mean[c.step].clone(),
                analytic_cov: row_major(&self.analytic.cov[c.step]),
                sample_mean: c.mean.clone(),
                sample_cov: c.cov.clone(),
            })
            .collect();
        let mut joint = Vec::new();
        if let Some(stack) = &ev.joint {
            let steps: Vec<usize> = design
                .joint
                .iter()
                .copied()
                .filter(|k| stack.steps.contains(k))
                .collect();
            let sub = select_stack(&stack.steps, n, &stack.mean, &stack.cov, &steps);
            if let (true, Some((sample_mean, sample_cov))) = (steps.len() >= 2, sub) {
                let (analytic_mean, analytic_cov) = joint_moments(
                    &self.dm,
                    &steps,
                    |k| self.analytic.mean[k].as_slice(),
                    |k| self.analytic.cov[k].as_ref(),
                );
                joint.push(JointMoments {
                    steps,
                    runs,
                    analytic_mean,
                    analytic_cov,
                    sample_mean,
                    sample_cov,
                });
            }
        }
        let normality = ev
            .samples
            .iter()
            .filter(|s| design.normality.contains(&s.step) && s.states.len() >= 2 * n)
            .cloned()
            .collect::<Vec<NormalitySample>>();
        AcceptanceInput {
            states: self.scenario.model.states().to_vec(),
            measurements: self.measurement_input(ev),
            checkpoints,
            joint,
            normality,
            external: Vec::new(),
            innovations: self.innovations(ev),
        }
    }

    /// The one-step innovations of the sampled runs with the exact Φ_k and Γ_k u_k, at every
    /// step k where the sample holds both k and k+1 (the default checkpoints include the pairs
    /// 1, 2 and K − 1, K); the analytic side is Qd_k.
    fn innovations(&self, ev: &Evidence) -> Vec<InnovationSample> {
        let n = self.dm.n();
        let magnitude = |j: usize| -> Vec<f64> {
            (0..n)
                .map(|i| {
                    self.analytic.mean[j][i].abs() + self.analytic.cov[j][(i, i)].max(0.0).sqrt()
                })
                .collect()
        };
        let mut out = Vec::new();
        for s in &ev.samples {
            let k = s.step;
            if k >= self.dm.n_steps() || s.states.len() < 2 * n {
                continue;
            }
            let Some(next) = ev
                .samples
                .iter()
                .find(|t| t.step == k + 1 && t.states.len() == s.states.len())
            else {
                continue;
            };
            let mut qd = Dense::from_mat(self.dm.step(k).qd.as_ref());
            qd.symmetrize();
            out.push(InnovationSample {
                step: k,
                qd: qd.into_data(),
                w: self.dm.innovations(k, &s.states, &next.states),
                scale: self
                    .dm
                    .innovation_scale(k, &magnitude(k), &magnitude(k + 1)),
            });
        }
        out
    }

    /// The measurement moments at the checkpoints that are measurement epochs: sample moments
    /// of y from `ev` against H μ_k and H P_k Hᵀ + R of the (correct) model.
    fn measurement_input(&self, ev: &Evidence) -> Vec<CheckpointMoments> {
        let model = &self.scenario.model;
        let (Some(h), Some(r)) = (model.h(), model.r()) else {
            return Vec::new();
        };
        let m = h.nrows();
        ev.measurements
            .iter()
            .filter(|y| y.mean.len() == m && ev.checkpoints.iter().any(|c| c.step == y.step))
            .map(|y| {
                let k = y.step;
                let (analytic_mean, analytic_cov) = measurement_moments(
                    h.as_ref(),
                    r.as_ref(),
                    &self.analytic.mean[k],
                    self.analytic.cov[k].as_ref(),
                );
                CheckpointMoments {
                    step: k,
                    runs: ev.runs as usize,
                    analytic_mean,
                    analytic_cov,
                    sample_mean: y.mean.clone(),
                    sample_cov: y.cov.clone(),
                }
            })
            .collect()
    }
}
