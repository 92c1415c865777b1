//! The acceptance design of a scenario: at which steps the ensemble is tested how.
//!
//! Owns the choice of steps (the scenario's own `[acceptance]` lists, else the acceptance
//! module's defaults) and the rule that every step a test needs is a checkpoint the engine
//! records. It computes nothing else.

use crate::scenario::Scenario;

/// Which steps the acceptance tests look at.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Design {
    /// Every step the engine records for the tests (sorted, unique, ≤ K): the per-checkpoint
    /// tests run at each; the joint and normality steps are among them.
    pub checkpoints: Vec<usize>,
    /// The steps of the joint-in-time test (a subset of `checkpoints`; none below two).
    pub joint: Vec<usize>,
    /// The steps of the normality test (a subset of `checkpoints`).
    pub normality: Vec<usize>,
}

impl Design {
    /// The design of `s`: scenario values win; otherwise the acceptance module's defaults
    /// (`docs/statistics.md`, checkpoints).
    pub fn of(s: &Scenario) -> Design {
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
        Design {
            checkpoints,
            joint,
            normality,
        }
    }
}
