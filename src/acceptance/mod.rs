//! Statistical acceptance tests: does an ensemble agree with the analytic μ(t), P(t)?
//! (SPEC §2.3, STATISTICS §1–§9.)
//!
//! Owns the whole decision: the structural check (outside the α budget), the ensemble tests on
//! the whitened range of P, the single-long-run tests ([`single_run`], [`allan`], [`welch`]),
//! Holm's family-wise α and the [`AcceptanceReport`]. Everything here is a pure function over
//! plain data that the engine, the log reader or a user's own `cargo test` fills in: no I/O,
//! no threads, no randomness.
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
//! `docs/statistics.md` for the measured numbers.

pub mod allan;
pub mod calibration;
pub mod holm;
pub mod normality;
mod report;
pub mod single_run;
pub mod statistics;
pub mod welch;
mod whiten;

use serde::{Deserialize, Serialize};

use crate::error::InputError;
use crate::model::StateInfo;

pub use calibration::{clopper_pearson, ks_uniform};
pub use holm::{holm_adjust, holm_family_p};
pub use report::format_table;

use statistics::Statistic;
use whiten::Whitening;

/// Ensemble and analytic moments of the n states at one checkpoint step.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointMoments {
    pub step: usize,
    /// N, the number of runs the sample moments are over (≥ 2).
    pub runs: usize,
    /// μ_k (n).
    pub analytic_mean: Vec<f64>,
    /// P_k (n·n, row-major).
    pub analytic_cov: Vec<f64>,
    /// x̄_k (n).
    pub sample_mean: Vec<f64>,
    /// Unbiased sample covariance about x̄_k (n·n, row-major, divisor N − 1).
    pub sample_cov: Vec<f64>,
}

/// Moments of the states stacked over 2–3 checkpoints, [x(k₁); x(k₂); …] (dimension n·m), for
/// the joint-in-time test. The caller builds the analytic covariance: diagonal blocks P_{kᵢ},
/// block (j, i) for kⱼ > kᵢ equal to Φ(kⱼ, kᵢ) P_{kᵢ}.
#[derive(Debug, Clone, PartialEq)]
pub struct JointMoments {
    pub steps: Vec<usize>,
    pub runs: usize,
    pub analytic_mean: Vec<f64>,
    pub analytic_cov: Vec<f64>,
    pub sample_mean: Vec<f64>,
    pub sample_cov: Vec<f64>,
}

/// Raw states of the first runs (at most 10 000) at one checkpoint, for the normality test.
/// The analytic μ, P are those of the checkpoint with the same step.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalitySample {
    pub step: usize,
    /// Row-major: run r's state is `states[r·n .. (r+1)·n]`.
    pub states: Vec<f64>,
}

/// One-step innovations of the sampled runs over step k → k+1: w = x_{k+1} − Φ_k x_k − Γ_k u_k
/// with the exact Φ_k. Under the model w ~ N(0, Qd_k), independent of x_k whatever P_k is, so
/// the tests on w see a wrong Qd (its scale, its cross-covariances, its distribution) that the
/// moments of x_k hide under a large P_k.
#[derive(Debug, Clone, PartialEq)]
pub struct InnovationSample {
    /// k: the innovation is over the step k → k+1.
    pub step: usize,
    /// Qd_k (n·n, row-major).
    pub qd: Vec<f64>,
    /// Row-major: run r's innovation is `w[r·n .. (r+1)·n]`.
    pub w: Vec<f64>,
    /// Per state, the size of the terms whose difference w_i is, |x_{k+1,i}| + Σ_j |Φ_ij x_{k,j}|
    /// (e.g. with |μ| + σ for |x|): the scale of the rounding error in w, which sets the
    /// tolerance of the exact-zero check of a state whose Qd variance is zero.
    pub scale: Vec<f64>,
}

impl InnovationSample {
    /// Number of runs in the sample.
    pub fn runs(&self, n: usize) -> usize {
        self.w.len() / n.max(1)
    }
}

/// A p-value computed elsewhere (a single-run test, a measurement test) that joins the Holm
/// family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExternalTest {
    pub test: String,
    pub state: i64,
    pub step: usize,
    pub statistic: f64,
    pub dof: f64,
    pub p_value: f64,
}

/// Everything the acceptance tests look at. Plain data: fill it from the engine or from a log.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AcceptanceInput {
    pub states: Vec<StateInfo>,
    pub checkpoints: Vec<CheckpointMoments>,
    pub joint: Vec<JointMoments>,
    pub normality: Vec<NormalitySample>,
    pub external: Vec<ExternalTest>,
    /// Moments of the measurements y_k = H x_k + v_k at measurement epochs (analytic side:
    /// H μ_k and H P_k Hᵀ + R), tested like a checkpoint with the per-component and whole-vector
    /// tests, named with a `y_` prefix (`state` is then the measurement component). Empty
    /// without a measurement model.
    pub measurements: Vec<CheckpointMoments>,
    /// One-step innovations at the steps where the sample holds both k and k+1, tested against
    /// N(0, Qd_k) with the per-component and whole-vector tests and Anderson–Darling, named
    /// with a `w_` prefix ([`INNOVATION_PREFIX`]; `state` is the state component of w).
    pub innovations: Vec<InnovationSample>,
}

/// Which tests form the family and the structural tolerances. The defaults are the suite of
/// `docs/statistics.md`; changing them after looking at results invalidates the α.
#[derive(Debug, Clone, PartialEq)]
pub struct AcceptanceConfig {
    /// Per-state mean z-test.
    pub mean_z: bool,
    /// Per-state variance χ²_N about the analytic mean.
    pub var_known_mean: bool,
    /// Per-state variance χ²_{N−1} about the sample mean.
    pub var_sample_mean: bool,
    /// Joint mean χ²_r on the whitened range.
    pub mean_chi2: bool,
    /// Bartlett-corrected covariance LRT about the sample mean (n = N − 1).
    pub cov_lrt: bool,
    /// Bartlett-corrected covariance LRT about the analytic mean (n = N). Off by default: it
    /// mixes the mean into the covariance test, and the mean is tested on its own.
    pub cov_lrt_known_mean: bool,
    /// Scale (trace) test (N − 1) tr S_z ~ χ²_{(N−1)r} about the sample mean at each
    /// checkpoint: pools a common variance error over the r whitened directions.
    pub cov_trace: bool,
    /// Joint-in-time LRT on each [`JointMoments`].
    pub joint_lrt: bool,
    /// Scale (trace) test on each [`JointMoments`] stack: pools a common variance error over
    /// every whitened direction of the stack, i.e. over the increments between its steps
    /// (needs `joint_lrt`, which builds the stack's whitening).
    pub joint_trace: bool,
    /// Anderson–Darling on each whitened component of each [`NormalitySample`] whose step is
    /// ≤ `normality_max_step`, and of every [`InnovationSample`] (whatever its step: an
    /// innovation is one step of noise, not yet Gaussianised by the propagation).
    pub normality_ad: bool,
    pub normality_max_step: usize,
    /// Relative tolerance of the deterministic-state check.
    pub zero_rel_tol: f64,
    /// Magnitude floor (in each state's own unit) below which |μ_i| is not used as the scale
    /// of the deterministic-state tolerance; only matters when μ_i ≈ 0.
    pub zero_magnitude_floor: f64,
    /// Per-state override of `zero_magnitude_floor` (empty: use the default for every state).
    pub zero_magnitude_floor_per_state: Vec<f64>,
    /// Null-space threshold on the correlation-matrix eigenvalues, relative to λ_max.
    pub null_rel: f64,
    /// Allowed sample second moment in a null direction, in units of `null_rel` λ_max.
    pub null_moment_factor: f64,
}

impl Default for AcceptanceConfig {
    fn default() -> Self {
        AcceptanceConfig {
            mean_z: true,
            var_known_mean: true,
            var_sample_mean: true,
            mean_chi2: true,
            cov_lrt: true,
            cov_lrt_known_mean: false,
            cov_trace: true,
            joint_lrt: true,
            joint_trace: true,
            normality_ad: true,
            normality_max_step: 2,
            zero_rel_tol: 1e-9,
            zero_magnitude_floor: 1e-6,
            zero_magnitude_floor_per_state: Vec::new(),
            null_rel: 1e-10,
            null_moment_factor: 100.0,
        }
    }
}

/// The decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Accepted,
    Rejected,
}

impl Verdict {
    pub fn as_str(&self) -> &'static str {
        match self {
            Verdict::Accepted => "accepted",
            Verdict::Rejected => "rejected",
        }
    }
}

/// One deterministic check of the structural pass (not part of the α budget).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StructuralFinding {
    /// `"zero_variance_state"`, `"null_space"` or `"finite"`.
    pub check: String,
    pub step: usize,
    /// State index, or −1 for a null direction (which mixes states) or a whole checkpoint.
    pub state: i64,
    /// Null-direction index (eigenvalue order, descending), −1 otherwise.
    pub component: i64,
    /// The measured quantity: max(|x̄ − μ|, s) in the state's unit for a deterministic state,
    /// the sample second moment for a null direction, the number of non-finite sample entries.
    pub value: f64,
    pub tolerance: f64,
    pub passed: bool,
    pub detail: String,
}

/// One hypothesis test of the family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TestResult {
    /// `"mean_z"`, `"var_chi2_known_mean"`, `"var_chi2_sample_mean"`, `"mean_chi2"`,
    /// `"cov_lrt_bartlett"`, `"cov_lrt_bartlett_known_mean"`, `"cov_trace"`, `"joint_lrt"`,
    /// `"joint_trace"`, `"normality_ad"`,
    /// or an external test's name.
    pub test: String,
    /// State index, or −1 for a joint test.
    pub state: i64,
    /// Whitened-direction index for `normality_ad` (eigenvalue order, descending), else −1.
    pub component: i64,
    /// Checkpoint step (the last step of the stack for `joint_lrt` and `joint_trace`).
    pub step: usize,
    /// Always finite: a statistic that is +∞ (e.g. the LRT of a sample with no variance in a
    /// range direction) is reported as `f64::MAX`, with p = 0.
    pub statistic: f64,
    /// Degrees of freedom of the null law; 0 for N(0, 1) statistics; the sample size for AD.
    pub dof: f64,
    pub p_value: f64,
    /// Holm-adjusted p-value over the whole family.
    pub p_adjusted: f64,
    /// `p_adjusted > alpha`.
    pub passed: bool,
}

/// A test that could not be computed (and is therefore not in the family), with the reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedTest {
    pub test: String,
    pub state: i64,
    pub step: usize,
    pub reason: String,
}

/// Analytic vs sample moments of every state at one checkpoint, for the table. Non-finite
/// sample values (a diverged simulator) are reported as ±`f64::MAX`: JSON has no NaN/Inf.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointSummary {
    pub step: usize,
    pub runs: usize,
    pub analytic_mean: Vec<f64>,
    pub sample_mean: Vec<f64>,
    pub analytic_std: Vec<f64>,
    pub sample_std: Vec<f64>,
}

/// The result of [`evaluate`]. Serializes to JSON without NaN or Inf.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcceptanceReport {
    pub alpha: f64,
    pub verdict: Verdict,
    pub structural: Vec<StructuralFinding>,
    pub tests: Vec<TestResult>,
    pub skipped: Vec<SkippedTest>,
    pub states: Vec<String>,
    pub units: Vec<String>,
    pub checkpoints: Vec<CheckpointSummary>,
    pub joint_steps: Vec<Vec<usize>>,
}

impl AcceptanceReport {
    pub fn accepted(&self) -> bool {
        self.verdict == Verdict::Accepted
    }
    /// Tests Holm rejects.
    pub fn rejected_tests(&self) -> impl Iterator<Item = &TestResult> {
        self.tests.iter().filter(|t| !t.passed)
    }
    /// Structural checks that failed.
    pub fn structural_failures(&self) -> impl Iterator<Item = &StructuralFinding> {
        self.structural.iter().filter(|f| !f.passed)
    }
    /// The human-readable table ([`format_table`]).
    pub fn table(&self) -> String {
        format_table(self)
    }
}

/// Runs the default suite at family-wise level `alpha`. Panics if `input` is invalid (call
/// [`try_evaluate_with`] on untrusted input).
pub fn evaluate(input: &AcceptanceInput, alpha: f64) -> AcceptanceReport {
    evaluate_with(input, alpha, &AcceptanceConfig::default())
}

/// [`evaluate`] with a chosen configuration. Panics if `input` is invalid.
pub fn evaluate_with(
    input: &AcceptanceInput,
    alpha: f64,
    config: &AcceptanceConfig,
) -> AcceptanceReport {
    try_evaluate_with(input, alpha, config)
        .unwrap_or_else(|e| panic!("invalid acceptance input: {e}"))
}

/// Default checkpoint steps for a K-step run: the early steps 1, 2, 5, 10 (those ≤ K), where
/// discretization errors and non-Gaussian noise are most visible, six log-spaced later steps,
/// and the last two steps K − 1 and K (with 1, 2 the pairs whose one-step innovations are
/// tested). Sorted, distinct. Empty for K = 0.
pub fn default_checkpoints(n_steps: usize) -> Vec<usize> {
    let k = n_steps;
    let mut out: Vec<usize> = [1usize, 2, 5, 10].into_iter().filter(|&s| s <= k).collect();
    if k > 10 {
        let (lo, hi) = (10f64.ln(), (k as f64).ln());
        for i in 1..=6 {
            let s = (lo + (hi - lo) * i as f64 / 7.0).exp().round() as usize;
            out.push(s.clamp(11, k));
        }
    }
    if k >= 1 {
        out.push(k);
    }
    if k >= 2 {
        out.push(k - 1);
    }
    out.sort_unstable();
    out.dedup();
    out
}

/// A default joint-in-time subset of `checkpoints`: the first, the one nearest K/10 and the
/// last (K = the last checkpoint), distinct; empty when fewer than two checkpoints exist.
/// The joint test has power against a wrong correlation time only where the stacked epochs
/// are correlated, so scenarios with a known correlation time should choose their own.
pub fn default_joint_steps(checkpoints: &[usize]) -> Vec<usize> {
    let mut c: Vec<usize> = checkpoints.to_vec();
    c.sort_unstable();
    c.dedup();
    if c.len() < 2 {
        return Vec::new();
    }
    let (first, last) = (c[0], c[c.len() - 1]);
    let target = last as f64 / 10.0;
    let mid = c[1..c.len() - 1].iter().copied().min_by(|a, b| {
        ((*a as f64) - target)
            .abs()
            .total_cmp(&((*b as f64) - target).abs())
    });
    let mut out = vec![first];
    out.extend(mid);
    out.push(last);
    out
}

/// Rows/columns of a stack over `all_steps` (each block `n` wide) restricted to the steps in
/// `subset`, in `subset` order: returns (mean, cov) of the sub-stack, or `None` when a step of
/// `subset` is not in `all_steps` or the lengths do not match. Use it to cut the joint-in-time
/// subset out of moments stacked over every checkpoint (analytic and sample alike).
pub fn select_stack(
    all_steps: &[usize],
    n: usize,
    mean: &[f64],
    cov: &[f64],
    subset: &[usize],
) -> Option<(Vec<f64>, Vec<f64>)> {
    let dim = all_steps.len() * n;
    if mean.len() != dim || cov.len() != dim * dim {
        return None;
    }
    let mut rows = Vec::with_capacity(subset.len() * n);
    for s in subset {
        let b = all_steps.iter().position(|k| k == s)?;
        rows.extend(b * n..(b + 1) * n);
    }
    let m = rows.iter().map(|&i| mean[i]).collect();
    let c = rows
        .iter()
        .flat_map(|&i| rows.iter().map(move |&j| cov[i * dim + j]))
        .collect();
    Some((m, c))
}

/// Splits states laid out `[run][checkpoint][state]` (runs × steps.len() × n) into one
/// [`NormalitySample`] per checkpoint step.
pub fn split_checkpoint_sample(steps: &[usize], n: usize, states: &[f64]) -> Vec<NormalitySample> {
    let c = steps.len();
    assert!(
        c > 0 && n > 0 && states.len().is_multiple_of(c * n),
        "split_checkpoint_sample: {} values are not runs × {c} × {n}",
        states.len()
    );
    let runs = states.len() / (c * n);
    steps
        .iter()
        .enumerate()
        .map(|(b, &step)| NormalitySample {
            step,
            states: (0..runs)
                .flat_map(|r| states[(r * c + b) * n..(r * c + b + 1) * n].iter().copied())
                .collect(),
        })
        .collect()
}

impl AcceptanceInput {
    /// Checks shapes, finiteness of the analytic side, symmetry and the run counts, naming the
    /// offending entry. Sample moments may be non-finite (that is a finding, not an input error).
    pub fn validate(&self) -> Result<(), InputError> {
        let n = self.states.len();
        if n == 0 {
            return Err(InputError::at("states", "at least one state is needed"));
        }
        let mut steps = std::collections::BTreeSet::new();
        for (i, c) in self.checkpoints.iter().enumerate() {
            let key = format!("checkpoints[{i}]");
            check_moments(
                &key,
                n,
                c.runs,
                &c.analytic_mean,
                &c.analytic_cov,
                &c.sample_mean,
                &c.sample_cov,
            )?;
            distinct_step(&mut steps, &key, c.step)?;
        }
        let mut y_steps = std::collections::BTreeSet::new();
        let m = self
            .measurements
            .first()
            .map_or(0, |y| y.analytic_mean.len());
        for (i, y) in self.measurements.iter().enumerate() {
            let key = format!("measurements[{i}]");
            if m == 0 {
                return Err(InputError::at(
                    format!("{key}.analytic_mean"),
                    "a measurement vector needs at least one component",
                ));
            }
            check_moments(
                &key,
                m,
                y.runs,
                &y.analytic_mean,
                &y.analytic_cov,
                &y.sample_mean,
                &y.sample_cov,
            )?;
            distinct_step(&mut y_steps, &key, y.step)?;
        }
        for (i, j) in self.joint.iter().enumerate() {
            let key = format!("joint[{i}]");
            let m = j.steps.len();
            let mut distinct = j.steps.clone();
            distinct.sort_unstable();
            distinct.dedup();
            if m < 2 || distinct.len() != m {
                return Err(InputError::at(
                    format!("{key}.steps"),
                    format!("needs at least two distinct steps, got {:?}", j.steps),
                ));
            }
            check_moments(
                &key,
                n * m,
                j.runs,
                &j.analytic_mean,
                &j.analytic_cov,
                &j.sample_mean,
                &j.sample_cov,
            )?;
        }
        for (i, s) in self.normality.iter().enumerate() {
            let key = format!("normality[{i}]");
            if !steps.contains(&s.step) {
                return Err(InputError::at(
                    format!("{key}.step"),
                    format!("no checkpoint at step {}", s.step),
                ));
            }
            rows_of(&format!("{key}.states"), &s.states, n)?;
        }
        let mut w_steps = std::collections::BTreeSet::new();
        for (i, w) in self.innovations.iter().enumerate() {
            let key = format!("innovations[{i}]");
            if !steps.contains(&w.step) {
                return Err(InputError::at(
                    format!("{key}.step"),
                    format!("no checkpoint at step {}", w.step),
                ));
            }
            rows_of(&format!("{key}.w"), &w.w, n)?;
            if w.scale.len() != n || w.scale.iter().any(|v| !v.is_finite() || *v < 0.0) {
                return Err(InputError::at(
                    format!("{key}.scale"),
                    format!("expected {n} finite magnitudes ≥ 0"),
                ));
            }
            check_analytic(&key, n, w.runs(n), &vec![0.0; n], &w.qd)?;
            distinct_step(&mut w_steps, &key, w.step)?;
        }
        for (i, e) in self.external.iter().enumerate() {
            let key = format!("external[{i}]");
            if !(0.0..=1.0).contains(&e.p_value) {
                return Err(InputError::at(
                    format!("{key}.p_value"),
                    format!("must be in [0, 1], got {}", e.p_value),
                ));
            }
            if !e.statistic.is_finite() || !e.dof.is_finite() {
                return Err(InputError::at(
                    format!("{key}.statistic"),
                    "statistic and dof must be finite",
                ));
            }
        }
        Ok(())
    }
}

/// Records `step` for the entry `key`; an error when an earlier entry had it.
fn distinct_step(
    seen: &mut std::collections::BTreeSet<usize>,
    key: &str,
    step: usize,
) -> Result<(), InputError> {
    if seen.insert(step) {
        return Ok(());
    }
    Err(InputError::at(
        format!("{key}.step"),
        format!("step {step} appears twice"),
    ))
}

/// `rows` is a non-empty row-major table of `n`-vectors.
fn rows_of(key: &str, rows: &[f64], n: usize) -> Result<(), InputError> {
    if rows.is_empty() || !rows.len().is_multiple_of(n) {
        return Err(InputError::at(
            key,
            format!(
                "length {} is not a positive multiple of {n} states",
                rows.len()
            ),
        ));
    }
    Ok(())
}

fn check_moments(
    key: &str,
    n: usize,
    runs: usize,
    mu: &[f64],
    p: &[f64],
    xbar: &[f64],
    c: &[f64],
) -> Result<(), InputError> {
    for (name, v, len) in [("sample_mean", xbar, n), ("sample_cov", c, n * n)] {
        if v.len() != len {
            return Err(InputError::at(
                format!("{key}.{name}"),
                format!("expected {len} entries, got {}", v.len()),
            ));
        }
    }
    check_analytic(key, n, runs, mu, p)
}

/// At least two runs, and an analytic mean (n) and covariance (n·n) that are finite, with a
/// non-negative diagonal and symmetric.
fn check_analytic(
    key: &str,
    n: usize,
    runs: usize,
    mu: &[f64],
    p: &[f64],
) -> Result<(), InputError> {
    if runs < 2 {
        return Err(InputError::at(
            format!("{key}.runs"),
            format!("at least 2 runs are needed, got {runs}"),
        ));
    }
    for (name, v, len) in [("analytic_mean", mu, n), ("analytic_cov", p, n * n)] {
        if v.len() != len {
            return Err(InputError::at(
                format!("{key}.{name}"),
                format!("expected {len} entries, got {}", v.len()),
            ));
        }
    }
    if let Some(i) = mu.iter().chain(p).position(|v| !v.is_finite()) {
        let what = if i < n {
            "analytic_mean"
        } else {
            "analytic_cov"
        };
        return Err(InputError::at(format!("{key}.{what}"), "must be finite"));
    }
    for i in 0..n {
        if p[i * n + i] < 0.0 {
            return Err(InputError::at(
                format!("{key}.analytic_cov"),
                format!("variance of entry {i} is negative ({})", p[i * n + i]),
            ));
        }
        for j in 0..i {
            let (a, b) = (p[i * n + j], p[j * n + i]);
            let scale = (p[i * n + i] * p[j * n + j]).sqrt();
            if (a - b).abs() > 1e-9 * scale + f64::MIN_POSITIVE {
                return Err(InputError::at(
                    format!("{key}.analytic_cov"),
                    format!("not symmetric at ({i}, {j}): {a} vs {b}"),
                ));
            }
        }
    }
    Ok(())
}

/// A borrowed view of one moment set (a checkpoint or a joint stack).
struct View<'a> {
    dim: usize,
    runs: usize,
    mu: &'a [f64],
    p: &'a [f64],
    xbar: &'a [f64],
    c: &'a [f64],
}

/// Result of the structural pass over one view.
struct Structure {
    findings: Vec<StructuralFinding>,
    whitening: Whitening,
    /// Whether the sample moments are all finite (tests run only then).
    finite: bool,
}

/// `locate(i)` maps an entry of the view to (step, state index) for the findings.
fn structural_pass(
    v: &View<'_>,
    config: &AcceptanceConfig,
    report_step: usize,
    locate: &dyn Fn(usize) -> (usize, usize),
) -> Result<Structure, String> {
    let mut findings = Vec::new();
    let non_finite = v.xbar.iter().chain(v.c).filter(|x| !x.is_finite()).count();
    let finite = non_finite == 0;
    if !finite {
        findings.push(StructuralFinding {
            check: "finite".into(),
            step: report_step,
            state: -1,
            component: -1,
            value: non_finite as f64,
            tolerance: 0.0,
            passed: false,
            detail: format!("{non_finite} sample mean/covariance entries are NaN or infinite"),
        });
    }
    let mut active = Vec::new();
    for i in 0..v.dim {
        let (step, state) = locate(i);
        let floor = config
            .zero_magnitude_floor_per_state
            .get(state)
            .copied()
            .unwrap_or(config.zero_magnitude_floor);
        let tol = config.zero_rel_tol * v.mu[i].abs().max(floor);
        let var = v.p[i * v.dim + i];
        if var.sqrt() > 0.1 * tol {
            active.push(i);
            continue;
        }
        let dev = (v.xbar[i] - v.mu[i]).abs();
        let s = v.c[i * v.dim + i].max(0.0).sqrt();
        let value = dev.max(s);
        let passed = finite && value <= tol;
        findings.push(StructuralFinding {
            check: "zero_variance_state".into(),
            step,
            state: state as i64,
            component: -1,
            value: sanitize(value),
            tolerance: tol,
            passed,
            detail: format!(
                "analytic σ = {:.3e}; |x̄ − μ| = {:.3e}, sample σ = {:.3e}, tolerance {:.3e} \
                 (own unit)",
                var.sqrt(),
                dev,
                s,
                tol
            ),
        });
    }
    let whitening = Whitening::new(v.p, v.dim, active, config.null_rel)?;
    if finite {
        let nf = v.runs as f64;
        // Second moment about μ: ((N − 1) C + N (x̄ − μ)(x̄ − μ)ᵀ)/N.
        let d: Vec<f64> = v.xbar.iter().zip(v.mu).map(|(a, b)| a - b).collect();
        let m: Vec<f64> = (0..v.dim * v.dim)
            .map(|k| {
                let (i, j) = (k / v.dim, k % v.dim);
                ((nf - 1.0) * v.c[k] + nf * d[i] * d[j]) / nf
            })
            .collect();
        let tol = config.null_moment_factor * config.null_rel * whitening.lambda_max();
        for (j, moment) in whitening.null_moments(&m, v.dim) {
            findings.push(StructuralFinding {
                check: "null_space".into(),
                step: report_step,
                state: -1,
                component: j as i64,
                value: sanitize(moment),
                tolerance: tol,
                passed: moment <= tol,
                detail: format!(
                    "correlation-scaled eigenvalue {:.3e} (λ_max {:.3e}); sample second \
                     moment {:.3e}",
                    whitening.eigenvalues[j],
                    whitening.lambda_max(),
                    moment
                ),
            });
        }
    }
    Ok(Structure {
        findings,
        whitening,
        finite,
    })
}

fn sanitize(x: f64) -> f64 {
    if x.is_nan() {
        f64::MAX
    } else {
        x.clamp(-f64::MAX, f64::MAX)
    }
}

/// Collects test results before Holm.
struct Family {
    tests: Vec<TestResult>,
    skipped: Vec<SkippedTest>,
}

impl Family {
    fn push(&mut self, test: &str, state: i64, component: i64, step: usize, s: Statistic) {
        if s.statistic.is_nan() || !(0.0..=1.0).contains(&s.p_value) {
            self.skip(test, state, step, "statistic or p-value is not a number");
            return;
        }
        self.tests.push(TestResult {
            test: test.into(),
            state,
            component,
            step,
            statistic: sanitize(s.statistic),
            dof: s.dof,
            p_value: s.p_value,
            p_adjusted: s.p_value,
            passed: true,
        });
    }
    fn skip(&mut self, test: &str, state: i64, step: usize, reason: &str) {
        self.skipped.push(SkippedTest {
            test: test.into(),
            state,
            step,
            reason: reason.into(),
        });
    }
}

/// [`evaluate_with`] returning an error for invalid input (shapes, non-finite or indefinite
/// analytic covariance, α outside (0, 1)).
pub fn try_evaluate_with(
    input: &AcceptanceInput,
    alpha: f64,
    config: &AcceptanceConfig,
) -> Result<AcceptanceReport, InputError> {
    if !(alpha > 0.0 && alpha < 1.0) {
        return Err(InputError::at(
            "alpha",
            format!("must be in (0, 1), got {alpha}"),
        ));
    }
    input.validate()?;
    let n = input.states.len();
    let mut structural = Vec::new();
    let mut fam = Family {
        tests: Vec::new(),
        skipped: Vec::new(),
    };
    let mut summaries = Vec::new();
    let mut whitenings: Vec<(usize, Option<Whitening>)> = Vec::new();

    for (ci, cp) in input.checkpoints.iter().enumerate() {
        let view = View {
            dim: n,
            runs: cp.runs,
            mu: &cp.analytic_mean,
            p: &cp.analytic_cov,
            xbar: &cp.sample_mean,
            c: &cp.sample_cov,
        };
        let step = cp.step;
        let st = structural_pass(&view, config, step, &|i| (step, i))
            .map_err(|e| InputError::at(format!("checkpoints[{ci}].analytic_cov"), e))?;
        summaries.push(CheckpointSummary {
            step,
            runs: cp.runs,
            analytic_mean: cp.analytic_mean.clone(),
            sample_mean: cp.sample_mean.iter().map(|&x| sanitize(x)).collect(),
            analytic_std: (0..n).map(|i| cp.analytic_cov[i * n + i].sqrt()).collect(),
            sample_std: (0..n)
                .map(|i| {
                    let v = cp.sample_cov[i * n + i];
                    // NaN.max(0) would be 0: keep non-finite visible.
                    if v.is_nan() {
                        f64::MAX
                    } else {
                        sanitize(v.max(0.0).sqrt())
                    }
                })
                .collect(),
        });
        structural.extend(st.findings);
        if !st.finite {
            fam.skip(
                "checkpoint",
                -1,
                step,
                "non-finite sample moments: no test computed",
            );
            whitenings.push((step, None));
            continue;
        }
        checkpoint_tests(&view, step, &st.whitening, config, "", &mut fam);
        whitenings.push((step, Some(st.whitening)));
    }

    // The per-state magnitude floors are in the states' units: none apply to measurements.
    let y_config = AcceptanceConfig {
        zero_magnitude_floor_per_state: Vec::new(),
        ..config.clone()
    };
    for (yi, y) in input.measurements.iter().enumerate() {
        let view = View {
            dim: y.analytic_mean.len(),
            runs: y.runs,
            mu: &y.analytic_mean,
            p: &y.analytic_cov,
            xbar: &y.sample_mean,
            c: &y.sample_cov,
        };
        derived_tests(
            &view,
            y.step,
            &y_config,
            MEASUREMENT_PREFIX,
            &format!("measurements[{yi}].analytic_cov"),
            &mut structural,
            &mut fam,
        )?;
    }

    for (wi, inn) in input.innovations.iter().enumerate() {
        let runs = inn.runs(n);
        let (mean, cov) = sample_moments(&inn.w, n);
        let zero = vec![0.0; n];
        let view = View {
            dim: n,
            runs,
            mu: &zero,
            p: &inn.qd,
            xbar: &mean,
            c: &cov,
        };
        // A zero-variance component of w is exact up to the rounding of x_{k+1} − Φ x_k,
        // which scales with x, not with Qd.
        let w_config = AcceptanceConfig {
            zero_magnitude_floor_per_state: inn.scale.clone(),
            ..config.clone()
        };
        let whitening = derived_tests(
            &view,
            inn.step,
            &w_config,
            INNOVATION_PREFIX,
            &format!("innovations[{wi}].qd"),
            &mut structural,
            &mut fam,
        )?;
        let Some(whitening) = whitening else {
            continue;
        };
        if config.normality_ad {
            normality_tests(
                inn.step,
                &inn.w,
                n,
                &zero,
                &whitening,
                INNOVATION_PREFIX,
                &mut fam,
            );
        }
    }

    let mut joint_steps = Vec::new();
    if config.joint_lrt {
        for (ji, jm) in input.joint.iter().enumerate() {
            let m = jm.steps.len();
            let dim = n * m;
            let view = View {
                dim,
                runs: jm.runs,
                mu: &jm.analytic_mean,
                p: &jm.analytic_cov,
                xbar: &jm.sample_mean,
                c: &jm.sample_cov,
            };
            let last = *jm.steps.iter().max().expect("validated: ≥ 2 steps");
            let steps = jm.steps.clone();
            let st = structural_pass(&view, config, last, &|i| (steps[i / n], i % n))
                .map_err(|e| InputError::at(format!("joint[{ji}].analytic_cov"), e))?;
            structural.extend(st.findings);
            joint_steps.push(jm.steps.clone());
            if !st.finite {
                fam.skip("joint_lrt", -1, last, "non-finite sample moments");
                continue;
            }
            let w = &st.whitening;
            let wm = w.matrix();
            let s = w.congruence(&wm, view.c, dim);
            match statistics::cov_lrt(&s, w.rank, jm.runs as f64 - 1.0, true) {
                Some(stat) => fam.push("joint_lrt", -1, -1, last, stat),
                None => fam.skip(
                    "joint_lrt",
                    -1,
                    last,
                    &format!("needs N − 1 > rank = {} runs", w.rank),
                ),
            }
            if config.joint_trace
                && let Some(stat) = statistics::cov_trace(&s, w.rank, jm.runs as f64 - 1.0)
            {
                fam.push("joint_trace", -1, -1, last, stat);
            }
        }
    }

    if config.normality_ad {
        for s in &input.normality {
            if s.step > config.normality_max_step {
                continue;
            }
            let (ci, w) = whitenings
                .iter()
                .enumerate()
                .find(|(_, (st, _))| *st == s.step)
                .map(|(i, (_, w))| (i, w))
                .expect("validated: a checkpoint exists at every normality step");
            let Some(w) = w else {
                fam.skip("normality_ad", -1, s.step, "non-finite sample moments");
                continue;
            };
            let mu = &input.checkpoints[ci].analytic_mean;
            normality_tests(s.step, &s.states, n, mu, w, "", &mut fam);
        }
    }

    for e in &input.external {
        fam.push(
            &e.test,
            e.state,
            -1,
            e.step,
            Statistic {
                statistic: e.statistic,
                dof: e.dof,
                p_value: e.p_value,
            },
        );
    }

    let p: Vec<f64> = fam.tests.iter().map(|t| t.p_value).collect();
    let adjusted = holm_adjust(&p);
    for (t, a) in fam.tests.iter_mut().zip(adjusted) {
        t.p_adjusted = a;
        t.passed = a > alpha;
    }
    let rejected = fam.tests.iter().any(|t| !t.passed) || structural.iter().any(|f| !f.passed);
    Ok(AcceptanceReport {
        alpha,
        verdict: if rejected {
            Verdict::Rejected
        } else {
            Verdict::Accepted
        },
        structural,
        tests: fam.tests,
        skipped: fam.skipped,
        states: input.states.iter().map(|s| s.name.clone()).collect(),
        units: input.states.iter().map(|s| s.unit.clone()).collect(),
        checkpoints: summaries,
        joint_steps,
    })
}

/// Prefix of the names of the tests and structural checks on measurement moments.
pub const MEASUREMENT_PREFIX: &str = "y_";

/// Prefix of the names of the tests and structural checks on one-step innovations.
pub const INNOVATION_PREFIX: &str = "w_";

/// Mean and unbiased covariance (n·n, row-major, divisor N − 1) of row-major samples of
/// dimension n, by the two-pass formula.
fn sample_moments(rows: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let runs = rows.len() / n.max(1);
    let mut mean = vec![0.0; n];
    for r in rows.chunks_exact(n) {
        for (m, x) in mean.iter_mut().zip(r) {
            *m += x;
        }
    }
    for m in &mut mean {
        *m /= runs as f64;
    }
    let mut cov = vec![0.0; n * n];
    let mut d = vec![0.0; n];
    for r in rows.chunks_exact(n) {
        for i in 0..n {
            d[i] = r[i] - mean[i];
        }
        for i in 0..n {
            for j in 0..=i {
                cov[i * n + j] += d[i] * d[j];
            }
        }
    }
    let div = (runs as f64 - 1.0).max(1.0);
    for i in 0..n {
        for j in 0..=i {
            let v = cov[i * n + j] / div;
            cov[i * n + j] = v;
            cov[j * n + i] = v;
        }
    }
    (mean, cov)
}

/// The structural pass and the per-checkpoint tests of a derived moment set (the measurements,
/// the innovations) at `step`, every check and test named with `prefix`; `key` names the
/// analytic covariance in an input error. Returns the set's whitening when its moments are
/// finite (otherwise the tests are skipped).
fn derived_tests(
    view: &View<'_>,
    step: usize,
    config: &AcceptanceConfig,
    prefix: &str,
    key: &str,
    structural: &mut Vec<StructuralFinding>,
    fam: &mut Family,
) -> Result<Option<Whitening>, InputError> {
    let st =
        structural_pass(view, config, step, &|i| (step, i)).map_err(|e| InputError::at(key, e))?;
    structural.extend(st.findings.into_iter().map(|mut f| {
        f.check = format!("{prefix}{}", f.check);
        f
    }));
    if !st.finite {
        fam.skip(
            &format!("{prefix}checkpoint"),
            -1,
            step,
            "non-finite sample moments: no test computed",
        );
        return Ok(None);
    }
    checkpoint_tests(view, step, &st.whitening, config, prefix, fam);
    Ok(Some(st.whitening))
}

/// The per-checkpoint tests on one moment set (states, or measurements with `prefix` "y_").
fn checkpoint_tests(
    v: &View<'_>,
    step: usize,
    w: &Whitening,
    config: &AcceptanceConfig,
    prefix: &str,
    fam: &mut Family,
) {
    let name = |t: &str| format!("{prefix}{t}");
    let n = v.dim;
    for &i in &w.active {
        let var = v.p[i * n + i];
        let svar = v.c[i * n + i];
        let state = i as i64;
        if config.mean_z {
            fam.push(
                &name("mean_z"),
                state,
                -1,
                step,
                statistics::mean_z(v.runs, v.xbar[i], v.mu[i], var),
            );
        }
        if config.var_known_mean {
            fam.push(
                &name("var_chi2_known_mean"),
                state,
                -1,
                step,
                statistics::var_chi2_known_mean(v.runs, v.xbar[i], svar, v.mu[i], var),
            );
        }
        if config.var_sample_mean {
            fam.push(
                &name("var_chi2_sample_mean"),
                state,
                -1,
                step,
                statistics::var_chi2_sample_mean(v.runs, svar, var),
            );
        }
    }
    if w.rank == 0 {
        return;
    }
    let wm = w.matrix();
    let d: Vec<f64> = v.xbar.iter().zip(v.mu).map(|(a, b)| a - b).collect();
    let zbar = w.whiten(&wm, &d);
    let sz = w.congruence(&wm, v.c, n);
    let r = w.rank;
    if config.mean_chi2 {
        fam.push(
            &name("mean_chi2"),
            -1,
            -1,
            step,
            statistics::mean_chi2(v.runs, &zbar),
        );
    }
    let nf = v.runs as f64;
    if config.cov_lrt {
        match statistics::cov_lrt(&sz, r, nf - 1.0, true) {
            Some(s) => fam.push(&name("cov_lrt_bartlett"), -1, -1, step, s),
            None => fam.skip(
                &name("cov_lrt_bartlett"),
                -1,
                step,
                &format!("needs N − 1 > rank = {r} runs"),
            ),
        }
    }
    if config.cov_trace
        && let Some(s) = statistics::cov_trace(&sz, r, nf - 1.0)
    {
        fam.push(&name("cov_trace"), -1, -1, step, s);
    }
    if config.cov_lrt_known_mean {
        let s0: Vec<f64> = (0..r * r)
            .map(|k| ((nf - 1.0) * sz[k] + nf * zbar[k / r] * zbar[k % r]) / nf)
            .collect();
        match statistics::cov_lrt(&s0, r, nf, true) {
            Some(s) => fam.push(&name("cov_lrt_bartlett_known_mean"), -1, -1, step, s),
            None => fam.skip(
                &name("cov_lrt_bartlett_known_mean"),
                -1,
                step,
                &format!("needs N > rank = {r} runs"),
            ),
        }
    }
}

/// Smallest sample for which Marsaglia's finite-n p-value is accurate (their advice: n ≥ 7).
const AD_MIN_SAMPLE: usize = 8;

/// AD on each whitened component of the runs `states` (row-major, n per run) at `step`.
fn normality_tests(
    step: usize,
    states: &[f64],
    n: usize,
    mu: &[f64],
    w: &Whitening,
    prefix: &str,
    fam: &mut Family,
) {
    let name = format!("{prefix}normality_ad");
    let runs = states.len() / n;
    if w.rank == 0 {
        return;
    }
    if runs < AD_MIN_SAMPLE {
        fam.skip(
            &name,
            -1,
            step,
            &format!("needs at least {AD_MIN_SAMPLE} runs, got {runs}"),
        );
        return;
    }
    let wm = w.matrix();
    let mut comps = vec![Vec::with_capacity(runs); w.rank];
    let mut d = vec![0.0; n];
    for r in 0..runs {
        let x = &states[r * n..(r + 1) * n];
        for i in 0..n {
            d[i] = x[i] - mu[i];
        }
        for (j, z) in w.whiten(&wm, &d).into_iter().enumerate() {
            comps[j].push(z);
        }
    }
    for (j, z) in comps.iter().enumerate() {
        if z.iter().any(|v| !v.is_finite()) {
            fam.skip(&name, -1, step, "non-finite states in the sample");
            continue;
        }
        let a2 = normality::anderson_darling_statistic(z);
        fam.push(
            &name,
            -1,
            j as i64,
            step,
            Statistic {
                statistic: a2,
                dof: runs as f64,
                p_value: normality::ad_p_value(runs, a2),
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_checkpoints_cover_early_and_late_steps() {
        assert_eq!(default_checkpoints(0), Vec::<usize>::new());
        assert_eq!(default_checkpoints(1), vec![1]);
        assert_eq!(default_checkpoints(2), vec![1, 2]);
        assert_eq!(default_checkpoints(7), vec![1, 2, 5, 6, 7]);
        assert_eq!(default_checkpoints(10), vec![1, 2, 5, 9, 10]);
        let c = default_checkpoints(100);
        assert_eq!(c, vec![1, 2, 5, 10, 14, 19, 27, 37, 52, 72, 99, 100]);
        let c = default_checkpoints(1_000_000);
        assert_eq!(c.len(), 12);
        assert_eq!(c[c.len() - 2..], [999_999, 1_000_000]);
        assert_eq!(default_checkpoints(12), vec![1, 2, 5, 10, 11, 12]);
    }

    #[test]
    fn stack_selection_and_sample_split() {
        // Two states over steps [1, 5, 9]: entry (i, j) of the stacked cov is 100 i + j.
        let steps = [1usize, 5, 9];
        let dim = 6;
        let mean: Vec<f64> = (0..dim).map(|i| i as f64).collect();
        let cov: Vec<f64> = (0..dim * dim)
            .map(|k| (100 * (k / dim) + k % dim) as f64)
            .collect();
        let (m, c) = select_stack(&steps, 2, &mean, &cov, &[9, 1]).unwrap();
        assert_eq!(m, vec![4.0, 5.0, 0.0, 1.0]);
        assert_eq!(c[0..4], [404.0, 405.0, 400.0, 401.0]);
        assert_eq!(c[8..12], [4.0, 5.0, 0.0, 1.0]);
        assert!(select_stack(&steps, 2, &mean, &cov, &[2]).is_none());
        // [run][checkpoint][state] with 2 runs, 3 checkpoints, 2 states.
        let states: Vec<f64> = (0..12).map(|v| v as f64).collect();
        let s = split_checkpoint_sample(&steps, 2, &states);
        assert_eq!(s[1].step, 5);
        assert_eq!(s[1].states, vec![2.0, 3.0, 8.0, 9.0]);
    }

    #[test]
    fn default_joint_steps_pick_first_tenth_last() {
        assert_eq!(
            default_joint_steps(&default_checkpoints(100)),
            vec![1, 10, 100]
        );
        assert_eq!(default_joint_steps(&[1, 2]), vec![1, 2]);
        assert!(default_joint_steps(&[3]).is_empty());
    }
}
