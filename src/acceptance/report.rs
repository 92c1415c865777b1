//! The [`AcceptanceReport`]: what an evaluation returns, and its human-readable form.
//!
//! Owns the report's vocabulary — the [`Verdict`], every [`StructuralFinding`], every
//! [`TestResult`] of the family, the [`SkippedTest`]s, the [`CheckpointSummary`]s and the name
//! prefixes of the derived moment sets ([`MEASUREMENT_PREFIX`], [`INNOVATION_PREFIX`]) — its
//! JSON form (no NaN or Inf anywhere: [`sanitize`]; `docs/statistics.md` §1) and the text table
//! ([`format_table`]): per checkpoint and state, analytic σ vs sample σ, the p-values and the
//! verdict. The decisions are made in `evaluation` and `structural`; none is made here.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

/// Prefix of the names of the tests and structural checks on measurement moments.
pub const MEASUREMENT_PREFIX: &str = "y_";

/// Prefix of the names of the tests and structural checks on one-step innovations.
pub const INNOVATION_PREFIX: &str = "w_";

/// Prefix of the tests and checks of a design filter's estimation error: `e_<filter>_`
/// ([`ErrorSet`](super::ErrorSet)).
pub const ERROR_PREFIX: &str = "e_";

/// The decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// No structural check failed and Holm rejects no test.
    Accepted,
    /// A structural check failed or Holm rejects a test.
    Rejected,
    /// No structural check failed, but no test could be run (every one was skipped, e.g. a
    /// state whose mean is so far from zero that its variance is lost in rounding): nothing was
    /// shown either way. Not accepted (exit 1).
    Untested,
}

impl Verdict {
    /// `"accepted"`, `"rejected"` or `"untested"` (the JSON form).
    pub fn as_str(&self) -> &'static str {
        match self {
            Verdict::Accepted => "accepted",
            Verdict::Rejected => "rejected",
            Verdict::Untested => "untested",
        }
    }
}

/// One deterministic check of the structural pass (not part of the α budget).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StructuralFinding {
    /// `"zero_variance_state"`, `"null_space"` or `"finite"`.
    pub check: String,
    /// The step checked (the last step of the stack for a joint stack's whole-set checks).
    pub step: usize,
    /// State index, or −1 for a null direction (which mixes states) or a whole checkpoint.
    pub state: i64,
    /// Null-direction index (eigenvalue order, descending), −1 otherwise.
    pub component: i64,
    /// The measured quantity: max(|x̄ − μ|, s) in the state's unit for a deterministic state,
    /// the sample second moment for a null direction, the number of non-finite sample entries.
    pub value: f64,
    /// The largest `value` that passes.
    pub tolerance: f64,
    /// Whether the check holds.
    pub passed: bool,
    /// The numbers behind the check, in words.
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
    /// The raw p-value.
    pub p_value: f64,
    /// Holm-adjusted p-value over the whole family.
    pub p_adjusted: f64,
    /// `p_adjusted > alpha`.
    pub passed: bool,
}

/// A test that could not be computed (and is therefore not in the family), with the reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedTest {
    /// The test's name; `"checkpoint"` (after the set's prefix) when no test of a moment set
    /// was computed.
    pub test: String,
    /// State index, or −1 for a joint test or a whole set.
    pub state: i64,
    /// The step the test would have been reported at.
    pub step: usize,
    /// Why it was not computed.
    pub reason: String,
}

/// Analytic vs sample moments of every state at one checkpoint, for the table. Non-finite
/// sample values (a diverged simulator) are reported as ±`f64::MAX`: JSON has no NaN/Inf.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointSummary {
    /// The checkpoint step.
    pub step: usize,
    /// N, the number of runs behind the sample moments.
    pub runs: usize,
    /// μ_k per state.
    pub analytic_mean: Vec<f64>,
    /// x̄_k per state.
    pub sample_mean: Vec<f64>,
    /// √P_ii per state.
    pub analytic_std: Vec<f64>,
    /// √C_ii per state.
    pub sample_std: Vec<f64>,
}

/// The result of [`evaluate`](super::evaluate). Serializes to JSON without NaN or Inf.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcceptanceReport {
    /// The family-wise level Holm was run at.
    pub alpha: f64,
    /// The decision.
    pub verdict: Verdict,
    /// Every structural check made.
    pub structural: Vec<StructuralFinding>,
    /// Every test of the family, in the order computed.
    pub tests: Vec<TestResult>,
    /// The tests that could not be computed.
    pub skipped: Vec<SkippedTest>,
    /// The states' names.
    pub states: Vec<String>,
    /// The states' units.
    pub units: Vec<String>,
    /// Analytic vs sample moments at each checkpoint.
    pub checkpoints: Vec<CheckpointSummary>,
    /// The step sets of the joint stacks, in the order of their `joint_lrt` tests.
    pub joint_steps: Vec<Vec<usize>>,
}

impl AcceptanceReport {
    /// Whether the verdict is [`Verdict::Accepted`].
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

/// A finite stand-in for a reported value (JSON has no NaN or Inf): NaN becomes `f64::MAX`,
/// ±∞ becomes ±`f64::MAX`, anything else is kept.
pub(super) fn sanitize(x: f64) -> f64 {
    if x.is_nan() {
        f64::MAX
    } else {
        x.clamp(-f64::MAX, f64::MAX)
    }
}

fn find<'a>(
    tests: &'a [TestResult],
    name: &str,
    state: i64,
    step: usize,
) -> Option<&'a TestResult> {
    tests
        .iter()
        .find(|t| t.test == name && t.state == state && t.step == step)
}

fn p_cell(t: Option<&TestResult>) -> String {
    match t {
        Some(t) => format!("{:.3}", t.p_value),
        None => "-".into(),
    }
}

/// A test or structural check on the measurement moments.
fn is_measurement(name: &str) -> bool {
    name.starts_with(MEASUREMENT_PREFIX)
}

fn is_innovation(name: &str) -> bool {
    name.starts_with(INNOVATION_PREFIX)
}

fn is_error(name: &str) -> bool {
    name.starts_with(ERROR_PREFIX)
}

/// Tests and checks of the state moments themselves (not of y, not of the innovations, not of
/// a filter's error).
fn is_state_moment(name: &str) -> bool {
    !is_measurement(name) && !is_innovation(name) && !is_error(name)
}

/// Who a test or structural finding is about: a state name, a measurement component `y[i]`
/// (the report carries no measurement names), the measurement vector, a null direction / a
/// component, or the whole checkpoint.
fn subject(r: &AcceptanceReport, name: &str, state: i64, component: i64, whole: &str) -> String {
    match (is_measurement(name), state >= 0) {
        (true, true) => format!("y[{state}]"),
        (true, false) => "measurements".into(),
        (false, true) => r
            .states
            .get(state as usize)
            .cloned()
            .unwrap_or_else(|| format!("state {state}")),
        (false, false) if component >= 0 => format!("component {component}"),
        (false, false) => whole.into(),
    }
}

/// One line for the tests of a derived moment set at `step` (measurements, innovations): how
/// many, the smallest raw p and whether any of them, or a structural check of the set, rejects.
fn summary_line(
    out: &mut String,
    r: &AcceptanceReport,
    step: usize,
    label: &str,
    belongs: fn(&str) -> bool,
) {
    let tests: Vec<&TestResult> = r
        .tests
        .iter()
        .filter(|t| t.step == step && belongs(&t.test))
        .collect();
    let structural: Vec<_> = r
        .structural
        .iter()
        .filter(|f| f.step == step && belongs(&f.check))
        .collect();
    let failed = structural.iter().any(|f| !f.passed) || tests.iter().any(|t| !t.passed);
    let verdict = if failed { "REJECT" } else { "ok" };
    match tests.iter().min_by(|a, b| a.p_value.total_cmp(&b.p_value)) {
        Some(worst) => {
            let _ = writeln!(
                out,
                "  {label}: {} tests, smallest p {} = {:.3} (adj {:.3}) {verdict}",
                tests.len(),
                worst.test,
                worst.p_value,
                worst.p_adjusted,
            );
        }
        None if !structural.is_empty() => {
            let checks = if structural.len() == 1 {
                "check"
            } else {
                "checks"
            };
            let _ = writeln!(
                out,
                "  {label}: {} structural {checks} {verdict}",
                structural.len()
            );
        }
        None => {}
    }
}

/// Renders the report as a plain-text table (ends with a newline).
pub fn format_table(r: &AcceptanceReport) -> String {
    let mut out = String::new();
    summary_header(&mut out, r);
    let widths = column_widths(r);
    for cp in &r.checkpoints {
        checkpoint_block(&mut out, r, cp, widths);
    }
    joint_in_time_lines(&mut out, r);
    other_tests(&mut out, r);
    structural_failures(&mut out, r);
    rejected_tests(&mut out, r);
    skipped_tests(&mut out, r);
    out
}

/// The first line: verdict, α and the counts.
fn summary_header(out: &mut String, r: &AcceptanceReport) {
    let n_rejected = r.tests.iter().filter(|t| !t.passed).count();
    let n_struct_fail = r.structural.iter().filter(|f| !f.passed).count();
    let _ = writeln!(
        out,
        "acceptance: {} at family-wise α = {} (Holm over {} tests: {} rejected; structural \
         checks: {} of {} failed; {} skipped)",
        r.verdict.as_str().to_uppercase(),
        r.alpha,
        r.tests.len(),
        n_rejected,
        n_struct_fail,
        r.structural.len(),
        r.skipped.len()
    );
}

/// Widths of the state-name and unit columns.
fn column_widths(r: &AcceptanceReport) -> (usize, usize) {
    let name_w = r
        .states
        .iter()
        .map(|s| s.chars().count())
        .max()
        .unwrap_or(5)
        .max(5);
    let unit_w = r
        .units
        .iter()
        .map(|s| s.chars().count())
        .max()
        .unwrap_or(4)
        .max(4);
    (name_w, unit_w)
}

/// One checkpoint: the per-state rows, the joint tests' line and the lines of the derived
/// moment sets (measurements, innovations) at its step.
fn checkpoint_block(
    out: &mut String,
    r: &AcceptanceReport,
    cp: &CheckpointSummary,
    (name_w, unit_w): (usize, usize),
) {
    let _ = writeln!(out, "\nstep {} (N = {})", cp.step, cp.runs);
    let _ = writeln!(
        out,
        "  {:<name_w$}  {:<unit_w$}  {:>11}  {:>11}  {:>7}  {:>7}  {:>7}  {:>7}  {:>8}",
        "state", "unit", "σ analytic", "σ sample", "ratio", "p mean", "p var", "p adj", "verdict"
    );
    for (i, name) in r.states.iter().enumerate() {
        state_row(out, r, cp, i, name, (name_w, unit_w));
    }
    joint_line(out, r, cp);
    let what = [
        (
            "measurements y".to_string(),
            is_measurement as fn(&str) -> bool,
        ),
        (
            format!("innovations w ({} → {})", cp.step, cp.step + 1),
            is_innovation,
        ),
        ("filter errors e".to_string(), is_error),
    ];
    for (label, belongs) in what {
        summary_line(out, r, cp.step, &label, belongs);
    }
}

/// The row of state `i` (`name`) at the checkpoint: σ analytic and sample, their ratio, the
/// mean and variance p-values, the smallest adjusted p of its tests and its verdict.
fn state_row(
    out: &mut String,
    r: &AcceptanceReport,
    cp: &CheckpointSummary,
    i: usize,
    name: &str,
    (name_w, unit_w): (usize, usize),
) {
    let state = i as i64;
    let (sa, ss) = (cp.analytic_std[i], cp.sample_std[i]);
    let ratio = if sa > 0.0 {
        format!("{:.4}", ss / sa)
    } else {
        "-".into()
    };
    let mine: Vec<&TestResult> = r
        .tests
        .iter()
        .filter(|t| t.state == state && t.step == cp.step && is_state_moment(&t.test))
        .collect();
    let structural_fail = r
        .structural
        .iter()
        .any(|f| !f.passed && f.state == state && f.step == cp.step && is_state_moment(&f.check));
    let p_adj = mine
        .iter()
        .map(|t| t.p_adjusted)
        .fold(f64::INFINITY, f64::min);
    let verdict = if structural_fail || mine.iter().any(|t| !t.passed) {
        "REJECT"
    } else if mine.is_empty() && sa == 0.0 {
        "fixed"
    } else {
        "ok"
    };
    let _ = writeln!(
        out,
        "  {:<name_w$}  {:<unit_w$}  {:>11.4e}  {:>11.4e}  {:>7}  {:>7}  {:>7}  {:>7}  {:>8}",
        name,
        r.units.get(i).map(String::as_str).unwrap_or(""),
        sa,
        ss,
        ratio,
        p_cell(find(&r.tests, "mean_z", state, cp.step)),
        p_cell(find(&r.tests, "var_chi2_known_mean", state, cp.step)),
        if p_adj.is_finite() {
            format!("{p_adj:.3}")
        } else {
            "-".into()
        },
        verdict
    );
}

/// The whole-vector tests of the state moments at the checkpoint, on one line (AD as the
/// smallest p over its components); nothing when there are none.
fn joint_line(out: &mut String, r: &AcceptanceReport, cp: &CheckpointSummary) {
    let joint: Vec<&TestResult> = r
        .tests
        .iter()
        .filter(|t| {
            t.state == -1
                && t.step == cp.step
                && !t.test.starts_with("joint_")
                && is_state_moment(&t.test)
        })
        .collect();
    if !joint.is_empty() {
        let mut line = String::from("  joint:");
        let mut ad_min: Option<&TestResult> = None;
        for t in &joint {
            if t.test == "normality_ad" {
                if ad_min.is_none_or(|m| t.p_value < m.p_value) {
                    ad_min = Some(t);
                }
                continue;
            }
            let _ = write!(
                line,
                " {} p = {:.3} (adj {:.3}){}",
                t.test,
                t.p_value,
                t.p_adjusted,
                if t.passed { "" } else { " REJECT" }
            );
        }
        if let Some(t) = ad_min {
            let count = joint.iter().filter(|t| t.test == "normality_ad").count();
            let _ = write!(
                line,
                " normality_ad min p over {count} components = {:.3} (adj {:.3}){}",
                t.p_value,
                t.p_adjusted,
                if joint.iter().all(|t| t.test != "normality_ad" || t.passed) {
                    ""
                } else {
                    " REJECT"
                }
            );
        }
        let _ = writeln!(out, "{line}");
    }
}

/// One line per joint-in-time LRT and scale test.
fn joint_in_time_lines(out: &mut String, r: &AcceptanceReport) {
    for (steps, t) in r
        .joint_steps
        .iter()
        .zip(r.tests.iter().filter(|t| t.test == "joint_lrt"))
    {
        let _ = writeln!(
            out,
            "\njoint-in-time LRT over steps {:?}: statistic {:.3} (dof {}), p = {:.3} (adj {:.3}) {}",
            steps,
            t.statistic,
            t.dof,
            t.p_value,
            t.p_adjusted,
            if t.passed { "ok" } else { "REJECT" }
        );
    }
    for t in r.tests.iter().filter(|t| t.test == "joint_trace") {
        let _ = writeln!(
            out,
            "joint-in-time scale (trace) test of the stack ending at step {}: statistic {:.3} (dof {}), p = {:.3} (adj {:.3}) {}",
            t.step,
            t.statistic,
            t.dof,
            t.p_value,
            t.p_adjusted,
            if t.passed { "ok" } else { "REJECT" }
        );
    }
}

/// Tests at a step that is no checkpoint (external tests, mostly).
fn other_tests(out: &mut String, r: &AcceptanceReport) {
    let other: Vec<&TestResult> = r
        .tests
        .iter()
        .filter(|t| {
            !r.checkpoints.iter().any(|c| c.step == t.step) && !t.test.starts_with("joint_")
        })
        .collect();
    if !other.is_empty() {
        let _ = writeln!(out, "\nother tests:");
        for t in other {
            let _ = writeln!(
                out,
                "  {} (state {}, step {}): statistic {:.4}, p = {:.3} (adj {:.3}) {}",
                t.test,
                t.state,
                t.step,
                t.statistic,
                t.p_value,
                t.p_adjusted,
                if t.passed { "ok" } else { "REJECT" }
            );
        }
    }
}

/// The structural checks that failed.
fn structural_failures(out: &mut String, r: &AcceptanceReport) {
    let failures: Vec<_> = r.structural.iter().filter(|f| !f.passed).collect();
    if !failures.is_empty() {
        let _ = writeln!(out, "\nstructural failures (outside the α budget):");
        for f in failures {
            let who = if f.state < 0 && f.component >= 0 {
                format!("null direction {}", f.component)
            } else {
                subject(r, &f.check, f.state, -1, "checkpoint")
            };
            let _ = writeln!(
                out,
                "  step {} {} [{}]: {:.3e} > {:.3e}: {}",
                f.step, who, f.check, f.value, f.tolerance, f.detail
            );
        }
    }
}

/// The tests Holm rejects.
fn rejected_tests(out: &mut String, r: &AcceptanceReport) {
    let rejected: Vec<_> = r.tests.iter().filter(|t| !t.passed).collect();
    if !rejected.is_empty() {
        let _ = writeln!(out, "\nrejected tests:");
        for t in rejected {
            let who = subject(r, &t.test, t.state, t.component, "joint");
            let _ = writeln!(
                out,
                "  {} step {} {}: statistic {:.4} (dof {}), p = {:.3e}, adjusted {:.3e}",
                t.test, t.step, who, t.statistic, t.dof, t.p_value, t.p_adjusted
            );
        }
    }
}

/// The tests that could not be computed.
fn skipped_tests(out: &mut String, r: &AcceptanceReport) {
    for s in &r.skipped {
        let _ = writeln!(
            out,
            "skipped: {} (state {}, step {}): {}",
            s.test, s.state, s.step, s.reason
        );
    }
}

/// The report as the terminal shows it ([`AcceptanceReport::table`]).
impl std::fmt::Display for AcceptanceReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.table())
    }
}
