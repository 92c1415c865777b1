//! The human-readable form of an [`AcceptanceReport`]: per checkpoint and state, analytic σ vs
//! sample σ, the p-values and the verdict. Formatting only; no decisions are made here.

use std::fmt::Write as _;

use super::{AcceptanceReport, TestResult};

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
    name.starts_with(super::MEASUREMENT_PREFIX)
}

fn is_innovation(name: &str) -> bool {
    name.starts_with(super::INNOVATION_PREFIX)
}

/// Tests and checks of the state moments themselves (not of y, not of the innovations).
fn is_state_moment(name: &str) -> bool {
    !is_measurement(name) && !is_innovation(name)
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
    for cp in &r.checkpoints {
        let _ = writeln!(out, "\nstep {} (N = {})", cp.step, cp.runs);
        let _ = writeln!(
            out,
            "  {:<name_w$}  {:<unit_w$}  {:>11}  {:>11}  {:>7}  {:>7}  {:>7}  {:>7}  {:>8}",
            "state",
            "unit",
            "σ analytic",
            "σ sample",
            "ratio",
            "p mean",
            "p var",
            "p adj",
            "verdict"
        );
        for (i, name) in r.states.iter().enumerate() {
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
            let structural_fail = r.structural.iter().any(|f| {
                !f.passed && f.state == state && f.step == cp.step && is_state_moment(&f.check)
            });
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
        let what = [
            (
                "measurements y".to_string(),
                is_measurement as fn(&str) -> bool,
            ),
            (
                format!("innovations w ({} → {})", cp.step, cp.step + 1),
                is_innovation,
            ),
        ];
        for (label, belongs) in what {
            summary_line(&mut out, r, cp.step, &label, belongs);
        }
    }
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
    for s in &r.skipped {
        let _ = writeln!(
            out,
            "skipped: {} (state {}, step {}): {}",
            s.test, s.state, s.step, s.reason
        );
    }
    out
}

/// The report as the terminal shows it ([`AcceptanceReport::table`]).
impl std::fmt::Display for AcceptanceReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.table())
    }
}
