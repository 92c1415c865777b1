//! The acceptance input of a run: its [`Evidence`] paired with the exact analytic side.
//!
//! Owns the pairing only — which analytic μ_k, P_k, stacked covariance, measurement moments and
//! Qd_k go beside which sample values — and leaves every formula to the module that owns it
//! (`propagate` for the stacked and measurement moments, the one-step innovations below are
//! Φ_k and Γ_k u_k applied to samples, `acceptance` for the tests). The analytic values come
//! from an [`AnalyticSide`], gathered in one pass over the steps.

use faer::MatRef;

use super::{Design, Evidence, Prepared};
use crate::acceptance::{
    AcceptanceInput, CheckpointMoments, InnovationSample, JointMoments, NormalitySample,
    select_stack,
};
use crate::error::Error;
use crate::propagate::{AnalyticSide, measurement_moments};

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
    /// The acceptance input of `ev` under `design`, with its analytic side computed in one pass
    /// over the steps ([`acceptance_input_with`](Self::acceptance_input_with)).
    ///
    /// # Errors
    /// A numerical failure of the discretization.
    pub fn acceptance_input(
        &self,
        ev: &Evidence,
        design: &Design,
    ) -> Result<AcceptanceInput, Error> {
        Ok(self.acceptance_input_with(ev, design, &self.analytic_side(design)?))
    }

    /// The acceptance input of `ev` under `design` against the analytic side `side`: μ_k, P_k at
    /// the checkpoints, the stacked analytic moments of the joint steps, the normality samples,
    /// the measurement moments at checkpoints that are measurement epochs, and the one-step
    /// innovations wherever the sample holds two consecutive steps. Evidence at steps the side
    /// did not reach is left out.
    pub fn acceptance_input_with(
        &self,
        ev: &Evidence,
        design: &Design,
        side: &AnalyticSide,
    ) -> AcceptanceInput {
        let n = self.n();
        let runs = ev.runs as usize;
        let checkpoints = ev
            .checkpoints
            .iter()
            .filter_map(|c| {
                let (mean, cov) = side.at(c.step)?;
                Some(CheckpointMoments {
                    step: c.step,
                    runs,
                    analytic_mean: mean.to_vec(),
                    analytic_cov: cov.to_vec(),
                    sample_mean: c.mean.clone(),
                    sample_cov: c.cov.clone(),
                })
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
            if let (true, Some((sample_mean, sample_cov)), Some((analytic_mean, analytic_cov))) =
                (steps.len() >= 2, sub, side.joint_moments(n, &steps))
            {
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
            measurements: self.measurement_input(ev, side),
            checkpoints,
            joint,
            normality,
            external: Vec::new(),
            innovations: innovations(n, ev, side),
        }
    }

    /// The measurement moments at the checkpoints that are measurement epochs: sample moments
    /// of y from `ev` against H μ_k and H P_k Hᵀ + R of the (correct) model.
    fn measurement_input(&self, ev: &Evidence, side: &AnalyticSide) -> Vec<CheckpointMoments> {
        let model = &self.scenario.model;
        let (Some(h), Some(r)) = (model.h(), model.r()) else {
            return Vec::new();
        };
        let (m, n) = (h.nrows(), h.ncols());
        ev.measurements
            .iter()
            .filter(|y| y.mean.len() == m && ev.checkpoints.iter().any(|c| c.step == y.step))
            .filter_map(|y| {
                let k = y.step;
                let (mean, cov) = side.at(k)?;
                let (analytic_mean, analytic_cov) = measurement_moments(
                    h.as_ref(),
                    r.as_ref(),
                    mean,
                    MatRef::from_row_major_slice(cov, n, n),
                );
                Some(CheckpointMoments {
                    step: k,
                    runs: ev.runs as usize,
                    analytic_mean,
                    analytic_cov,
                    sample_mean: y.mean.clone(),
                    sample_cov: y.cov.clone(),
                })
            })
            .collect()
    }
}

/// The one-step innovations of the sampled runs at every step k where the sample holds both k
/// and k+1 (the default checkpoints include the pairs 1, 2 and K − 1, K), against Qd_k
/// ([`AnalyticSide::one_step_innovations`]).
fn innovations(n: usize, ev: &Evidence, side: &AnalyticSide) -> Vec<InnovationSample> {
    ev.samples
        .iter()
        .filter(|s| s.states.len() >= 2 * n)
        .filter_map(|s| {
            let next = ev
                .samples
                .iter()
                .find(|t| t.step == s.step + 1 && t.states.len() == s.states.len())?;
            let (w, scale, qd) = side.one_step_innovations(n, s.step, &s.states, &next.states)?;
            Some(InnovationSample {
                step: s.step,
                qd,
                w,
                scale,
            })
        })
        .collect()
}
