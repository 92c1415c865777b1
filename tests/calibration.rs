//! Calibration and power of the acceptance suite on the engine's own ensembles (`#[ignore]`d studies, run with `cargo test --release --test main -- --ignored calibration --nocapture --test-threads=1`): family-wise false-alarm rate over ≥ 500 seeds per scenario, power over ≥ 200 seeds per must-fail variant; prints the tables of `docs/statistics.md` §10.
//!
//! Every seed is a full ensemble of the scenario as shipped (its N, duration, checkpoints,
//! joint subset and normality steps) evaluated by the default suite, exactly as
//! `truthsim run` / `truthsim check --against` decide. One evaluation gives the family
//! decision at every α: the run is rejected at α iff a structural check fails or the smallest
//! Holm-adjusted p-value is ≤ α. Seeds: calibration 1 000 000 + i, power 2 000 000 + i,
//! beyond-the-list 3 000 000 + i (disjoint from every fixed seed in `scenarios/`).
//!
//! Knobs (environment): `TRUTHSIM_CAL_SEEDS` (default 500), `TRUTHSIM_POWER_SEEDS` (default 200),
//! `TRUTHSIM_BEYOND_SEEDS` (default 100), `TRUTHSIM_CAL_ONLY` (calibrate only the models whose
//! label contains this text).
//!
//! One quick test is not ignored: the two scale (trace) tests are uniform under the null on the
//! engine's own ensembles (a small double integrator, 400 seeds, about a second).

use std::collections::BTreeMap;
use std::time::Instant;

use truthsim::acceptance::{
    AcceptanceConfig, AcceptanceReport, clopper_pearson, evaluate, ks_uniform,
};
use truthsim::discrete::QdMethod;
use truthsim::engine::{Moments, StackedMoments};
use truthsim::model::ModelParts;
use truthsim::pipeline::{Design, Evidence, Overrides, Prepared, row_major};
use truthsim::propagate::{cross_covariance, propagate};
use truthsim::scenario::builtin_names;
use truthsim::scenario::{Mutation, NoiseDistribution, Scenario};

use crate::acceptance_scenarios::{evaluate_against_with, prepare};
use crate::must_fail::{VARIANTS, variant_path};

const CAL_SEED_BASE: u64 = 1_000_000;
const POWER_SEED_BASE: u64 = 2_000_000;
const BEYOND_SEED_BASE: u64 = 3_000_000;

/// The correct models whose family-wise false-alarm rate is measured: shipped scenarios as
/// they are, plus Example 4.16 with a zero-variance bias (b_a(0) = 0 exactly, so the bias is a
/// deterministic state at every epoch and the structural check meets exact zeros,
/// `docs/models.md` §3).
fn calibrated() -> Vec<(String, Prepared)> {
    let mut out: Vec<(String, Prepared)> = [
        "double_integrator",
        "ex4_16_accel_bias",
        "ex4_18_ins_1d",
        "gauss_markov_stationary",
        "schuler",
    ]
    .iter()
    .map(|&name| (format!("`{name}`"), prepare(name, &Overrides::default())))
    .collect();
    let mut s = Scenario::load("ex4_16_accel_bias").expect("built-in");
    s.model = s
        .model
        .with_parts(|p| p.p0[(3, 3)] = 0.0)
        .expect("P0 with a zero bias variance");
    out.push((
        "`ex4_16_accel_bias` with σ_b = 0".into(),
        Prepared::new(s).expect("prepared"),
    ));
    out
}

fn seeds(var: &str, default: u64) -> u64 {
    std::env::var(var)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// What one seed's evaluation contributes.
struct Outcome {
    /// Smallest Holm-adjusted p-value of the family (1 if the family is empty).
    min_adjusted: f64,
    structural_failed: bool,
    tests: usize,
    /// (test, state, component, step) → p-value.
    p_values: Vec<(String, f64)>,
    /// Test types with a Holm rejection at the study's α.
    rejecting_types: Vec<String>,
}

impl Outcome {
    fn of(report: &AcceptanceReport, alpha: f64) -> Outcome {
        let mut rejecting_types: Vec<String> = report
            .tests
            .iter()
            .filter(|t| t.p_adjusted <= alpha)
            .map(|t| t.test.clone())
            .collect();
        if report.structural_failures().next().is_some() {
            rejecting_types.push("structural".into());
        }
        rejecting_types.sort();
        rejecting_types.dedup();
        Outcome {
            min_adjusted: report
                .tests
                .iter()
                .map(|t| t.p_adjusted)
                .fold(1.0, f64::min),
            structural_failed: report.structural_failures().next().is_some(),
            tests: report.tests.len(),
            p_values: report
                .tests
                .iter()
                .map(|t| {
                    (
                        format!("{}|{}|{}|{}", t.test, t.state, t.component, t.step),
                        t.p_value,
                    )
                })
                .collect(),
            rejecting_types,
        }
    }
    fn rejected_at(&self, alpha: f64) -> bool {
        self.structural_failed || self.min_adjusted <= alpha
    }
}

/// Simulates `sim` under `seeds` consecutive seeds from `base` and evaluates each against
/// `reference` with the default suite.
fn study(sim: &Prepared, reference: &Prepared, base: u64, seeds: u64, alpha: f64) -> Vec<Outcome> {
    study_with(
        sim,
        reference,
        base,
        seeds,
        alpha,
        &AcceptanceConfig::default(),
    )
}

fn study_with(
    sim: &Prepared,
    reference: &Prepared,
    base: u64,
    seeds: u64,
    alpha: f64,
    config: &AcceptanceConfig,
) -> Vec<Outcome> {
    (0..seeds)
        .map(|i| {
            let (_, report) = evaluate_against_with(sim, reference, base + i, alpha, config);
            Outcome::of(&report, alpha)
        })
        .collect()
}

fn count(outcomes: &[Outcome], alpha: f64) -> u64 {
    outcomes.iter().filter(|o| o.rejected_at(alpha)).count() as u64
}

fn rate_ci(k: u64, n: u64) -> String {
    let (lo, hi) = clopper_pearson(k, n, 0.95);
    format!("{k}/{n} = {:.4} [{lo:.4}, {hi:.4}]", k as f64 / n as f64)
}

/// Per test type: keys, pooled rejection rates at 0.05 and 0.01, keys whose own rate at 0.05
/// lies outside its binomial 95 % band, and the smallest per-key KS p-value (× keys,
/// Bonferroni).
fn per_test_table(outcomes: &[Outcome]) -> String {
    let seeds = outcomes.len() as u64;
    let mut by_key: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for o in outcomes {
        for (k, p) in &o.p_values {
            by_key.entry(k.clone()).or_default().push(*p);
        }
    }
    let (lo05, hi05) = binomial_band(seeds, 0.05);
    let mut by_type: BTreeMap<String, Vec<&Vec<f64>>> = BTreeMap::new();
    for (k, ps) in &by_key {
        by_type
            .entry(k.split('|').next().unwrap_or("?").to_string())
            .or_default()
            .push(ps);
    }
    let mut out = String::from(
        "| test | keys | rate at 0.05 | rate at 0.01 | keys outside 95 % band at 0.05 | min KS p × keys |\n| --- | --- | --- | --- | --- | --- |\n",
    );
    for (ty, keys) in by_type {
        let total: usize = keys.iter().map(|v| v.len()).sum();
        let r05 = keys
            .iter()
            .map(|v| v.iter().filter(|&&p| p <= 0.05).count())
            .sum::<usize>();
        let r01 = keys
            .iter()
            .map(|v| v.iter().filter(|&&p| p <= 0.01).count())
            .sum::<usize>();
        let outside = keys
            .iter()
            .filter(|v| {
                let k = v.iter().filter(|&&p| p <= 0.05).count() as u64;
                k < lo05 || k > hi05
            })
            .count();
        let min_ks = keys.iter().map(|v| ks_uniform(v).1).fold(1.0, f64::min);
        out.push_str(&format!(
            "| `{ty}` | {} | {:.4} | {:.4} | {outside} | {:.3} |\n",
            keys.len(),
            r05 as f64 / total as f64,
            r01 as f64 / total as f64,
            (min_ks * keys.len() as f64).min(1.0)
        ));
    }
    out
}

/// The central 95 % band [lo, hi] of Binomial(n, p) counts.
fn binomial_band(n: u64, p: f64) -> (u64, u64) {
    use statrs::distribution::{Binomial, DiscreteCDF};
    let b = Binomial::new(p, n).expect("binomial");
    let lo = (0..=n).find(|&k| b.cdf(k) >= 0.025).unwrap_or(0);
    let hi = (0..=n).find(|&k| b.cdf(k) >= 0.975).unwrap_or(n);
    (lo, hi)
}

/// The ensemble evidence of `sim` as N → its expectation: the simulated side's own analytic
/// moments at the checkpoints of `reference`'s design (and the stack over all of them), with
/// N = `reference`'s runs and no normality sample.
fn expected_evidence(sim: &Prepared, reference: &Prepared) -> Evidence {
    let an = propagate(&sim.scenario.model, &sim.scenario.grid, sim.simulated());
    let checkpoints = Design::of(&reference.scenario).checkpoints;
    let n = sim.n();
    let c = checkpoints.len();
    let d = c * n;
    let mut mean = vec![0.0; d];
    let mut cov = vec![0.0; d * d];
    for (bi, &ki) in checkpoints.iter().enumerate() {
        mean[bi * n..(bi + 1) * n].copy_from_slice(&an.mean[ki]);
        for (bj, &kj) in checkpoints.iter().enumerate().take(bi + 1) {
            // Cov(x_ki, x_kj) = Φ(ki, kj) P_kj for ki ≥ kj.
            let block = cross_covariance(sim.simulated(), an.cov[kj].as_ref(), kj, ki);
            for i in 0..n {
                for j in 0..n {
                    cov[(bi * n + i) * d + bj * n + j] = block[(i, j)];
                    cov[(bj * n + j) * d + bi * n + i] = block[(i, j)];
                }
            }
        }
    }
    let runs = reference.scenario.ensemble.runs;
    Evidence {
        runs,
        checkpoints: checkpoints
            .iter()
            .map(|&k| Moments {
                step: k,
                runs,
                mean: an.mean[k].clone(),
                cov: row_major(&an.cov[k]),
            })
            .collect(),
        joint: (c >= 2).then_some(StackedMoments {
            steps: checkpoints.clone(),
            runs,
            mean,
            cov,
        }),
        samples: Vec::new(),
        measurements: Vec::new(),
    }
}

/// The smallest Holm-adjusted p-value of the default suite when every sample moment of an
/// N-run ensemble of `sim` sits at its expectation (0 when a structural check fails). A
/// deterministic measure of how visible a defect is at N: the statistics at their expected
/// values cross the critical value at α when this is ≤ α, which is roughly the 50 %-power
/// point (a little beyond it for χ² tests, whose mean also carries the null dof).
fn expected_min_adjusted_p(sim: &Prepared, reference: &Prepared) -> f64 {
    let ev = expected_evidence(sim, reference);
    let input = reference
        .acceptance_input(&ev, &Design::of(&reference.scenario))
        .expect("the analytic side");
    let report = evaluate(&input, 0.01);
    if report.structural_failures().next().is_some() {
        return 0.0;
    }
    report
        .tests
        .iter()
        .map(|t| t.p_adjusted)
        .fold(1.0, f64::min)
}

fn with_mutation(reference: &Prepared, m: Mutation) -> Prepared {
    let mut s: Scenario = reference.scenario.clone();
    s.mutation = Some(m);
    Prepared::new(s).expect("mutated scenario")
}

/// The smallest relative Qd error ε (simulated Qd × (1 ± ε)) whose expected moments the suite
/// rejects at α = 0.01 (see [`expected_min_adjusted_p`]), by bisection on ε ∈ (0, 1).
fn smallest_detectable_qd_error(reference: &Prepared, sign: f64) -> f64 {
    let visible = |eps: f64| {
        let sim = with_mutation(
            reference,
            Mutation {
                qd_scale: 1.0 + sign * eps,
                ..mutation("Qd scaled")
            },
        );
        expected_min_adjusted_p(&sim, reference) <= 0.01
    };
    let (mut lo, mut hi) = (0.0, 0.99);
    if !visible(hi) {
        return f64::NAN;
    }
    for _ in 0..30 {
        let mid = 0.5 * (lo + hi);
        if visible(mid) { hi = mid } else { lo = mid }
    }
    hi
}

#[test]
#[ignore = "calibration study: minutes of CPU; run with --ignored calibration"]
fn calibration_family_wise_false_alarm_rate() {
    let n_seeds = seeds("TRUTHSIM_CAL_SEEDS", 500);
    let mut table = String::from(
        "| scenario | N | steps | tests per run | seeds | structural failures | FWER at α = 0.01 [95 % CI] | at 0.05 | at 1e-3 | time |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    let mut details = String::new();
    let mut failures = Vec::new();
    let only = std::env::var("TRUTHSIM_CAL_ONLY").unwrap_or_default();
    for (name, p) in calibrated().into_iter().filter(|(n, _)| n.contains(&only)) {
        let t0 = Instant::now();
        let outcomes = study(&p, &p, CAL_SEED_BASE, n_seeds, 0.01);
        let secs = t0.elapsed().as_secs_f64();
        let structural = outcomes.iter().filter(|o| o.structural_failed).count();
        let k01 = count(&outcomes, 0.01);
        let tests = outcomes[0].tests;
        table.push_str(&format!(
            "| {name} | {} | {} | {tests} | {n_seeds} | {structural} | {} | {} | {} | {secs:.0} s |\n",
            p.scenario.ensemble.runs,
            p.scenario.grid.steps(),
            rate_ci(k01, n_seeds),
            rate_ci(count(&outcomes, 0.05), n_seeds),
            rate_ci(count(&outcomes, 1e-3), n_seeds),
        ));
        details.push_str(&format!(
            "\n{name} (N = {}, {n_seeds} seeds), individual tests:\n{}",
            p.scenario.ensemble.runs,
            per_test_table(&outcomes)
        ));
        let (lo, _) = clopper_pearson(k01, n_seeds, 0.95);
        if lo > 0.01 || structural > 0 {
            failures.push(format!(
                "{name}: {k01}/{n_seeds} rejected at 0.01, CI lower end {lo:.4}; {structural} structural failures"
            ));
        }
        println!("{name}: done in {secs:.0} s");
    }
    println!("\nFamily-wise false-alarm rate (correct models):\n{table}{details}");
    assert!(failures.is_empty(), "miscalibrated: {failures:?}");
}

#[test]
#[ignore = "power study: minutes of CPU; run with --ignored calibration"]
fn calibration_power_of_must_fail_variants() {
    let n_seeds = seeds("TRUTHSIM_POWER_SEEDS", 200);
    let need = (0.99 * n_seeds as f64).ceil() as u64;
    let mut table = String::from(
        "| variant | against | N | seeds | power at α = 0.01 [95 % CI] | power at α = 1e-3 [95 % CI] | Holm p at the expected moments | test types rejecting at 1e-3 (share of seeds) | time |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    let mut failures = Vec::new();
    // TRUTHSIM_POWER_ONLY=<text>: only the variants whose name contains it.
    let only = std::env::var("TRUTHSIM_POWER_ONLY").unwrap_or_default();
    for &(stem, twin, n) in VARIANTS.iter().filter(|v| v.0.contains(only.as_str())) {
        let path = variant_path(stem);
        let sim = prepare(path.to_str().expect("UTF-8"), &Overrides::default());
        let reference = prepare(
            twin,
            &Overrides {
                runs: Some(n),
                ..Overrides::default()
            },
        );
        let t0 = Instant::now();
        let outcomes = study(&sim, &reference, POWER_SEED_BASE, n_seeds, 1e-3);
        let secs = t0.elapsed().as_secs_f64();
        let k3 = count(&outcomes, 1e-3);
        let mut types: BTreeMap<String, usize> = BTreeMap::new();
        for o in &outcomes {
            for t in &o.rejecting_types {
                *types.entry(t.clone()).or_default() += 1;
            }
        }
        let types = types
            .iter()
            .map(|(t, c)| format!("{t} {:.2}", *c as f64 / n_seeds as f64))
            .collect::<Vec<_>>()
            .join(", ");
        table.push_str(&format!(
            "| `{stem}` | `{twin}` | {n} | {n_seeds} | {} | {} | {:.1e} | {types} | {secs:.0} s |\n",
            rate_ci(count(&outcomes, 0.01), n_seeds),
            rate_ci(k3, n_seeds),
            expected_min_adjusted_p(&sim, &reference),
        ));
        if k3 < need {
            failures.push(format!("{stem}: {k3}/{n_seeds} rejected at 1e-3"));
        }
        println!("{stem}: done in {secs:.0} s");
    }
    println!("\nPower of the must-fail variants:\n{table}");
    assert!(
        failures.is_empty(),
        "power below 0.99 at α = 1e-3: {failures:?}"
    );
}

/// A wrong model that is not in `scenarios/must-fail/`: (label, scenario, how the simulated
/// side is broken: a `[mutation]`, or an edit of the simulated model as a variant file would
/// make it).
struct Beyond {
    label: &'static str,
    scenario: &'static str,
    mutation: Mutation,
    edit: Option<fn(&mut ModelParts)>,
}

fn mutation(description: &str) -> Mutation {
    Mutation {
        description: description.into(),
        qd_method: None,
        qd_scale: 1.0,
        qd_diagonal: false,
        noise_per_sample: false,
        distribution: NoiseDistribution::Normal,
    }
}

fn beyond_the_list() -> Vec<Beyond> {
    let scale = |s: f64| Mutation {
        qd_scale: s,
        ..mutation("Qd scaled")
    };
    let first = Mutation {
        qd_method: Some(QdMethod::FirstOrder),
        ..mutation("first-order Qd")
    };
    let diag = Mutation {
        qd_diagonal: true,
        ..mutation("diagonal Qd")
    };
    let none = mutation("none");
    vec![
        Beyond {
            label: "β × 1.1 with σ∞ kept (only the correlation time is wrong)",
            scenario: "gauss_markov_stationary",
            mutation: none.clone(),
            edit: Some(|p| {
                p.f[(0, 0)] = -0.011;
                p.q[(0, 0)] = 0.022;
            }),
        },
        Beyond {
            label: "input matrix B × 1.01 (1 % gain error on the known input)",
            scenario: "known_input",
            mutation: none,
            edit: Some(|p| {
                if let Some(input) = p.input.as_mut() {
                    input.b[(1, 0)] *= 1.01;
                }
            }),
        },
        Beyond {
            label: "Qd × 1.1",
            scenario: "random_walk",
            mutation: scale(1.1),
            edit: None,
        },
        Beyond {
            label: "Qd × 1.1",
            scenario: "double_integrator",
            mutation: scale(1.1),
            edit: None,
        },
        Beyond {
            label: "Qd × 1.1",
            scenario: "gauss_markov",
            mutation: scale(1.1),
            edit: None,
        },
        Beyond {
            label: "Qd × 1.1",
            scenario: "ex4_18_ins_1d",
            mutation: scale(1.1),
            edit: None,
        },
        Beyond {
            label: "Qd × 1.25",
            scenario: "ex4_18_ins_1d",
            mutation: scale(1.25),
            edit: None,
        },
        Beyond {
            label: "Qd × 1.1",
            scenario: "schuler",
            mutation: scale(1.1),
            edit: None,
        },
        Beyond {
            label: "Qd × 0.9",
            scenario: "gauss_markov2",
            mutation: scale(0.9),
            edit: None,
        },
        Beyond {
            label: "first-order Qd",
            scenario: "ex4_20_block_triangular",
            mutation: first.clone(),
            edit: None,
        },
        Beyond {
            label: "first-order Qd",
            scenario: "gauss_markov2",
            mutation: first.clone(),
            edit: None,
        },
        Beyond {
            label: "first-order Qd",
            scenario: "ex4_18_ins_1d",
            mutation: first,
            edit: None,
        },
        Beyond {
            label: "diagonal Qd",
            scenario: "gauss_markov2",
            mutation: diag.clone(),
            edit: None,
        },
        Beyond {
            label: "diagonal Qd",
            scenario: "ex4_20_block_triangular",
            mutation: diag.clone(),
            edit: None,
        },
        Beyond {
            label: "diagonal Qd",
            scenario: "ex4_17_rw_bias",
            mutation: diag,
            edit: None,
        },
    ]
}

#[test]
#[ignore = "exploratory power study: minutes of CPU; run with --ignored calibration"]
fn calibration_power_beyond_the_list() {
    let n_seeds = seeds("TRUTHSIM_BEYOND_SEEDS", 100);
    let mut table = String::from(
        "| scenario | wrong model | N | seeds | power at α = 0.01 [95 % CI] | power at α = 1e-3 | without the trace tests, at 0.01 | Holm p at the expected moments | test types rejecting at 0.01 (share of seeds) |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for b in beyond_the_list() {
        let reference = prepare(b.scenario, &Overrides::default());
        let sim = match b.edit {
            Some(edit) => {
                let mut s = reference.scenario.clone();
                s.model = s.model.with_parts(edit).expect("edited model");
                Prepared::new(s).expect("edited scenario")
            }
            None => with_mutation(&reference, b.mutation.clone()),
        };
        let outcomes = study(&sim, &reference, BEYOND_SEED_BASE, n_seeds, 0.01);
        let without = study_with(
            &sim,
            &reference,
            BEYOND_SEED_BASE,
            n_seeds,
            0.01,
            &AcceptanceConfig {
                cov_trace: false,
                joint_trace: false,
                ..AcceptanceConfig::default()
            },
        );
        let mut types: BTreeMap<String, usize> = BTreeMap::new();
        for o in &outcomes {
            for t in &o.rejecting_types {
                *types.entry(t.clone()).or_default() += 1;
            }
        }
        let types = types
            .iter()
            .map(|(t, c)| format!("{t} {:.2}", *c as f64 / n_seeds as f64))
            .collect::<Vec<_>>()
            .join(", ");
        table.push_str(&format!(
            "| `{}` | {} | {} | {n_seeds} | {} | {:.2} | {:.2} | {:.1e} | {types} |\n",
            b.scenario,
            b.label,
            reference.scenario.ensemble.runs,
            rate_ci(count(&outcomes, 0.01), n_seeds),
            count(&outcomes, 1e-3) as f64 / n_seeds as f64,
            count(&without, 0.01) as f64 / n_seeds as f64,
            expected_min_adjusted_p(&sim, &reference),
        ));
        println!("{} / {}: done", b.scenario, b.label);
    }
    println!("\nPower against wrong models beyond the must-fail list:\n{table}");
}

#[test]
#[ignore = "sensitivity table (no simulation, seconds); run with --ignored calibration"]
fn calibration_smallest_detectable_noise_error() {
    let mut table = String::from(
        "| scenario | N | tests (without AD) | smallest detectable Qd error, too large | too small |\n| --- | --- | --- | --- | --- |\n",
    );
    for (name, _) in builtin_names() {
        let reference = prepare(&name, &Overrides::default());
        let (_, report) = {
            let ev = expected_evidence(&reference, &reference);
            let input = reference
                .acceptance_input(&ev, &Design::of(&reference.scenario))
                .expect("the analytic side");
            ((), evaluate(&input, 0.01))
        };
        // The exact model at its expected moments is accepted with every p-value at 1.
        assert!(report.accepted(), "{name}");
        let up = smallest_detectable_qd_error(&reference, 1.0);
        let down = smallest_detectable_qd_error(&reference, -1.0);
        let pct = |e: f64, sign: f64| {
            if e.is_nan() {
                "— (no process noise)".to_string()
            } else {
                format!("{:+.1} %", 100.0 * sign * e)
            }
        };
        table.push_str(&format!(
            "| `{name}` | {} | {} | {} | {} |\n",
            reference.scenario.ensemble.runs,
            report.tests.len(),
            pct(up, 1.0),
            pct(down, -1.0)
        ));
    }
    println!("\nSmallest Qd scale error visible at α = 0.01 (expected moments):\n{table}");
}

/// The scale tests' null law on the engine's ensembles: `cov_trace` at k = 1 (the 2-state
/// whitened range) and `joint_trace` over steps {1, 10, 100} have uniform p-values over 400
/// seeds of the double integrator at N = 200 (KS at level 1e-3 per test; the run-to-run
/// dependence of the checkpoints does not enter, one p-value per seed and test).
#[test]
fn trace_tests_are_uniform_on_engine_ensembles() {
    let p = prepare(
        "double_integrator",
        &Overrides {
            runs: Some(200),
            ..Overrides::default()
        },
    );
    let mut by_test: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for i in 0..400 {
        let (_, report) = evaluate_against_with(
            &p,
            &p,
            CAL_SEED_BASE + 500_000 + i,
            0.01,
            &AcceptanceConfig::default(),
        );
        for t in &report.tests {
            match (t.test.as_str(), t.step) {
                ("cov_trace", 1) => by_test.entry("cov_trace@1").or_default().push(t.p_value),
                ("joint_trace", _) => by_test.entry("joint_trace").or_default().push(t.p_value),
                _ => {}
            }
        }
    }
    assert_eq!(by_test.len(), 2, "both trace tests are in the family");
    for (name, ps) in by_test {
        assert_eq!(ps.len(), 400);
        let (d, ks_p) = ks_uniform(&ps);
        println!("{name}: KS D = {d:.4}, p = {ks_p:.3}");
        assert!(
            ks_p > 1e-3,
            "{name}: p-values are not uniform (KS p = {ks_p})"
        );
    }
}
