//! The family of hypothesis tests before Holm: the `Family` collector and the batteries that
//! fill it, one per kind of moment set (`docs/statistics.md` §3).
//!
//! Owns what each battery computes and pushes, in a fixed order: per active state the mean z
//! and the two variance χ² tests; on the whitened range the mean χ², the Bartlett covariance
//! LRT, the scale (trace) test and the known-mean LRT; on a joint stack its LRT and scale test;
//! Anderson–Darling per whitened component. A test that cannot be computed, or whose statistic
//! is NaN, is recorded as skipped with the reason (§5) and never given a made-up p-value.
//! Which battery runs on which set is `evaluation`'s business. Pure functions, no I/O.

use super::design::AcceptanceConfig;
use super::input::{JointMoments, View};
use super::normality;
use super::report::{SkippedTest, TestResult, sanitize};
use super::statistics::{self, Statistic};
use super::whiten::Whitening;

/// The per-checkpoint tests on one moment set (states, or measurements with `prefix` "y_"):
/// the per-state tests on the active states, then the tests on the whitened range.
pub(super) fn checkpoint_tests(
    v: &View<'_>,
    step: usize,
    w: &Whitening,
    config: &AcceptanceConfig,
    prefix: &str,
    fam: &mut Family,
) {
    marginal_tests(v, step, w, config, prefix, fam);
    if w.rank > 0 {
        whitened_tests(v, step, w, config, prefix, fam);
    }
}

/// Per active state: the mean z-test and the two variance χ² tests.
fn marginal_tests(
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
}

/// On the r ≥ 1 whitened range coordinates: the mean χ², the covariance LRT about the sample
/// mean, the scale (trace) test and the known-mean LRT.
fn whitened_tests(
    v: &View<'_>,
    step: usize,
    w: &Whitening,
    config: &AcceptanceConfig,
    prefix: &str,
    fam: &mut Family,
) {
    let name = |t: &str| format!("{prefix}{t}");
    let wm = w.matrix();
    let d: Vec<f64> = v.xbar.iter().zip(v.mu).map(|(a, b)| a - b).collect();
    let zbar = w.whiten(&wm, &d);
    let sz = w.congruence(&wm, v.c, v.dim);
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

/// The joint-in-time LRT and scale test on the whitened stack `jm` (finite sample moments),
/// reported at its `last` step.
pub(super) fn joint_tests(
    jm: &JointMoments,
    view: &View<'_>,
    w: &Whitening,
    last: usize,
    config: &AcceptanceConfig,
    fam: &mut Family,
) {
    let wm = w.matrix();
    let s = w.congruence(&wm, view.c, view.dim);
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

/// Smallest sample for which Marsaglia's finite-n p-value is accurate (their advice: n ≥ 7).
const AD_MIN_SAMPLE: usize = 8;

/// AD on each whitened component of the runs `states` (row-major, n per run) at `step`.
pub(super) fn normality_tests(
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
    for (j, z) in whitened_components(states, n, mu, w).iter().enumerate() {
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

/// The whitened coordinates of the runs `states` (row-major, n per run) about `mu`, one
/// vector of runs per range direction of `w`.
fn whitened_components(states: &[f64], n: usize, mu: &[f64], w: &Whitening) -> Vec<Vec<f64>> {
    let runs = states.len() / n;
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
    comps
}

/// Collects test results before Holm.
pub(super) struct Family {
    /// The tests computed, in order; Holm fills in `p_adjusted` and `passed`.
    pub tests: Vec<TestResult>,
    /// The tests that could not be computed.
    pub skipped: Vec<SkippedTest>,
}

impl Family {
    /// An empty family.
    pub fn new() -> Self {
        Family {
            tests: Vec::new(),
            skipped: Vec::new(),
        }
    }

    /// Adds a test (its p-value provisionally its adjusted one); a NaN statistic or a p-value
    /// outside [0, 1] is skipped instead, so the family stays valid for Holm.
    pub fn push(&mut self, test: &str, state: i64, component: i64, step: usize, s: Statistic) {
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

    /// Takes in every test and skipped test of `other`, their names prefixed with `prefix`.
    pub fn absorb(&mut self, other: Family, prefix: &str) {
        self.tests.extend(other.tests.into_iter().map(|mut t| {
            t.test = format!("{prefix}{}", t.test);
            t
        }));
        self.skipped.extend(other.skipped.into_iter().map(|mut t| {
            t.test = format!("{prefix}{}", t.test);
            t
        }));
    }

    /// Records a test that could not be computed.
    pub fn skip(&mut self, test: &str, state: i64, step: usize, reason: &str) {
        self.skipped.push(SkippedTest {
            test: test.into(),
            state,
            step,
            reason: reason.into(),
        });
    }
}
