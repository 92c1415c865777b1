//! Statistical acceptance tests: does an ensemble agree with the analytic μ(t), P(t)?
//! (`docs/statistics.md`: §2 the structural check, §3 the ensemble tests, §4 the single-run
//! tests, §5 the degenerate cases, §6 the Holm family, §7 the calibration protocol.)
//!
//! Owns the whole decision: the structural check (outside the α budget), the ensemble tests on
//! the whitened range of P, the single-long-run tests ([`single_run`], [`allan`], [`welch`]),
//! Holm's family-wise α and the [`AcceptanceReport`]. Everything here is a pure function over
//! plain data that the engine, the log reader or a user's own `cargo test` fills in: no I/O,
//! no threads, no randomness.
//!
//! # Layout
//!
//! Every public item of the private submodules is re-exported here, so its path is
//! `truthsim::acceptance::X` whichever file holds it.
//!
//! * `input`: what the tests look at — [`AcceptanceInput`] and its parts, [`select_stack`],
//!   [`split_checkpoint_sample`];
//! * `design`: where to look and what to test, fixed before any result — [`default_checkpoints`],
//!   [`default_joint_steps`], [`AcceptanceConfig`];
//! * `validation`: whether an input is well-formed — [`AcceptanceInput::validate`] and the α
//!   check, each failure an [`InputError`](crate::error::InputError) naming the entry;
//! * `structural`: the deterministic checks of one moment set (finiteness, deterministic
//!   states, null space) and its whitening;
//! * `evaluation`: [`evaluate`], [`evaluate_with`], [`try_evaluate_with`] — the order of the
//!   work over the moment sets, Holm and the verdict;
//! * `family`: the hypothesis tests before Holm — the batteries run on each moment set and
//!   the skipped tests with their reasons;
//! * `report`: the [`AcceptanceReport`] and its parts, their JSON form and [`format_table`];
//! * `whiten`: the correlation-scaled whitening (range / null split) every ensemble test runs
//!   on;
//! * [`statistics`], [`normality`], [`holm`], [`calibration`]: the statistics and their null
//!   laws, Anderson–Darling, Holm's adjustment, the calibration tools;
//! * [`single_run`], [`allan`], [`welch`]: the single-long-run tests, whose p-values join the
//!   family as [`ExternalTest`]s.
//!
//! # Use
//!
//! Fill an [`AcceptanceInput`] with the moments at each checkpoint (pick the steps with
//! [`default_checkpoints`]), optionally one or more stacked joint-in-time moment sets
//! ([`default_joint_steps`], cut out of a stack over all checkpoints with [`select_stack`]),
//! the raw states of the first runs at early checkpoints for the normality test
//! ([`split_checkpoint_sample`]), the one-step innovations of those runs wherever the sample holds
//! two consecutive steps ([`InnovationSample`]), and any single-run p-values ([`ExternalTest`]);
//! call [`evaluate`].
//!
//! # Algorithm
//!
//! Per checkpoint (and per joint stack):
//! 1. **Structural check** (deterministic, not a hypothesis test). A state whose analytic σ is
//!    below a tenth of its own tolerance tol_i = `zero_rel_tol` · max(|μ_i|, floor_i) — in its
//!    own unit, never borrowed from another state — is deterministic: its sample mean must be
//!    within tol_i of μ_i and its sample σ ≤ tol_i. The other states are correlation-scaled and
//!    eigendecomposed; directions with λ ≤ `null_rel` λ_max are the numerical null space and
//!    must carry a sample second moment (about μ) ≤ `null_moment_factor` · `null_rel` · λ_max.
//! 2. **Tests**: per-state mean z and variance χ² (known and sample mean) on the marginals; on
//!    the r whitened range coordinates the joint mean χ², the Bartlett-corrected covariance LRT
//!    (sample mean, n = N − 1) and the scale test n tr S_z ~ χ²_{nr}; the joint-in-time LRT and
//!    scale test on the stack; and Anderson–Darling on each whitened component at early steps.
//!    The per-checkpoint tests run again on the measurement moments (`y_`) and, with AD, on the
//!    one-step innovations w = x_{k+1} − Φ_k x_k − Γ_k u_k against N(0, Qd_k) (`w_`).
//! 3. **Holm** over every p-value of the run (all tests, states, checkpoints, external tests).
//!
//! The verdict is *rejected* iff a structural check fails or Holm rejects any test.
//!
//! # Correctness
//!
//! Each null law is exact for iid Gaussian runs except the Bartlett LRT (O(n⁻²)) and the
//! Anderson–Darling p-value (Marsaglia's fit, ~1e-5); the integration tests measure the
//! p-value uniformity of every test type and the power against known-wrong ensembles; see
//! `docs/statistics.md` §8 and §10 for the measured numbers.

pub mod allan;
pub mod calibration;
mod design;
mod evaluation;
mod family;
pub mod holm;
mod input;
pub mod normality;
mod report;
pub mod single_run;
pub mod statistics;
mod structural;
mod validation;
pub mod welch;
mod whiten;

pub use calibration::{clopper_pearson, ks_uniform};
pub use design::{AcceptanceConfig, default_checkpoints, default_joint_steps};
pub use evaluation::{evaluate, evaluate_with, try_evaluate_family, try_evaluate_with};
pub use holm::{holm_adjust, holm_family_p};
pub use input::{
    AcceptanceInput, CheckpointMoments, ErrorSet, ExternalTest, InnovationSample, JointMoments,
    NormalitySample, select_stack, split_checkpoint_sample,
};
pub use report::{
    AcceptanceReport, CheckpointSummary, ERROR_PREFIX, INNOVATION_PREFIX, MEASUREMENT_PREFIX,
    SkippedTest, StructuralFinding, TestResult, Verdict, format_table,
};
