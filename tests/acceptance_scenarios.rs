//! Every shipped scenario passes its own acceptance test at family-wise α = 1e-3 with its fixed seed and its own N, run in-process through the library (`Prepared`, `Design`, `Evidence`).
//!
//! A failure here is a 0.1 % event for a correct engine (`docs/statistics.md` §6): investigate it
//! (the discretization, the engine, the analytic side or a test's null law), never re-pick the
//! seed. No scenario is shortened: every one runs at the N, seed and duration of its file (the
//! whole module takes a few seconds in release).

use truthsim::acceptance::{self, AcceptanceConfig, AcceptanceReport};
use truthsim::engine::{EnsembleResult, Execution, run_ensemble};
use truthsim::pipeline::{Design, Evidence, Overrides, Prepared};
use truthsim::scenario::{Scenario, builtin_names};

/// The fixed-seed family-wise level of the project's own tests (`docs/statistics.md` §6).
pub const ALPHA_FIXED_SEED: f64 = 1e-3;

/// Runs the ensemble of `prepared` (its simulated side, so a `[mutation]` applies) on the
/// scenario's acceptance design and evaluates the default suite at `alpha` against the exact
/// analytic side — the same steps as `truthsim run`, without the log.
pub fn run_acceptance(prepared: &Prepared, alpha: f64) -> (EnsembleResult, AcceptanceReport) {
    evaluate_against(prepared, prepared, prepared.scenario.ensemble.seed, alpha)
}

/// Simulates `sim` (its simulated side) under `seed` and tests the ensemble against the
/// analytic side and acceptance design of `reference` at `alpha` — what
/// `truthsim check LOG --against REFERENCE` decides for a log of `sim`. Both must have the same
/// states, grid and N. Moments are recorded only at the checkpoints (and steps 0 and K): what
/// the acceptance tests read is unchanged.
pub fn evaluate_against(
    sim: &Prepared,
    reference: &Prepared,
    seed: u64,
    alpha: f64,
) -> (EnsembleResult, AcceptanceReport) {
    evaluate_against_with(sim, reference, seed, alpha, &AcceptanceConfig::default())
}

/// [`evaluate_against`] with a chosen test configuration (for studies that compare suites).
pub fn evaluate_against_with(
    sim: &Prepared,
    reference: &Prepared,
    seed: u64,
    alpha: f64,
    config: &AcceptanceConfig,
) -> (EnsembleResult, AcceptanceReport) {
    let (s, r) = (&sim.scenario, &reference.scenario);
    assert_eq!(s.model.state_names(), r.model.state_names(), "{}", s.name);
    assert_eq!(s.grid.dt_ns(), r.grid.dt_ns(), "{}", s.name);
    assert_eq!(s.grid.steps(), r.grid.steps(), "{}", s.name);
    assert_eq!(s.ensemble.runs, r.ensemble.runs, "{}", s.name);
    let design = Design::of(r);
    let mut cfg = sim.ensemble_settings(&design.checkpoints, Execution::default());
    cfg.seed = seed;
    cfg.record_every = s.grid.steps().max(1);
    cfg.keep_runs = 0;
    let result = run_ensemble(sim.simulated(), &s.model, &cfg, &mut ())
        .unwrap_or_else(|e| panic!("{}: {e}", s.name));
    let ev = Evidence::from_result(&result);
    let input = reference
        .acceptance_input(&ev, &design)
        .expect("the analytic side");
    let report = acceptance::evaluate_with(&input, alpha, config);
    (result, report)
}

/// A scenario by built-in name or path, with overrides applied, prepared.
pub fn prepare(name: &str, overrides: &Overrides) -> Prepared {
    let base = Scenario::load(name).unwrap_or_else(|e| panic!("{e}"));
    let s = overrides.apply(&base).unwrap_or_else(|e| panic!("{e}"));
    Prepared::new(s).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// One line per rejected test / failed structural check, for failure messages.
pub fn rejections(report: &AcceptanceReport) -> String {
    let mut out = String::new();
    for f in report.structural_failures() {
        out.push_str(&format!(
            "  structural {} step {} state {}: {}\n",
            f.check, f.step, f.state, f.detail
        ));
    }
    for t in report.rejected_tests() {
        out.push_str(&format!(
            "  {} step {} state {} component {}: p = {:.3e}, adjusted {:.3e}\n",
            t.test, t.step, t.state, t.component, t.p_value, t.p_adjusted
        ));
    }
    out
}

fn passes(name: &str) {
    let prepared = prepare(
        name,
        &Overrides {
            alpha: Some(ALPHA_FIXED_SEED),
            ..Overrides::default()
        },
    );
    let s = &prepared.scenario;
    assert!(
        s.mutation.is_none(),
        "{name}: a correct scenario has no [mutation]"
    );
    let (result, report) = run_acceptance(&prepared, s.acceptance.alpha);
    assert_eq!(result.runs_completed, s.ensemble.runs);
    assert!(
        report.accepted(),
        "{name} (seed {}, N = {}) is rejected at α = {}: investigate, do not re-pick the seed\n{}\n{}",
        s.ensemble.seed,
        s.ensemble.runs,
        report.alpha,
        rejections(&report),
        report.table()
    );
    // The design the scenario promises is really in the family: a test per checkpoint, the
    // joint-in-time LRT, Anderson–Darling at the first step.
    let Design {
        checkpoints, joint, ..
    } = Design::of(s);
    assert_eq!(report.checkpoints.len(), checkpoints.len(), "{name}");
    assert!(
        report.tests.iter().any(|t| t.test == "joint_lrt"),
        "{name}: no joint-in-time test over {joint:?}; skipped: {:?}",
        report.skipped
    );
    assert!(
        report
            .tests
            .iter()
            .any(|t| t.test == "normality_ad" && t.step == 1),
        "{name}: no normality test at k = 1"
    );
    let min_adj = report
        .tests
        .iter()
        .map(|t| t.p_adjusted)
        .fold(1.0, f64::min);
    println!(
        "{name}: N = {}, seed {}, {} tests, {} structural checks, smallest Holm-adjusted p = {min_adj:.3}",
        s.ensemble.runs,
        s.ensemble.seed,
        report.tests.len(),
        report.structural.len()
    );
}

macro_rules! scenario_tests {
    ($($test:ident => $name:literal,)*) => {
        $(
            #[test]
            fn $test() {
                passes($name);
            }
        )*
        /// The scenarios with a test above.
        const TESTED: &[&str] = &[$($name),*];
    };
}

scenario_tests! {
    random_constant_passes => "random_constant",
    random_walk_passes => "random_walk",
    gauss_markov_passes => "gauss_markov",
    gauss_markov_stationary_passes => "gauss_markov_stationary",
    gauss_markov2_passes => "gauss_markov2",
    double_integrator_passes => "double_integrator",
    schuler_passes => "schuler",
    ex4_16_accel_bias_passes => "ex4_16_accel_bias",
    ex4_17_rw_bias_passes => "ex4_17_rw_bias",
    ex4_18_ins_1d_passes => "ex4_18_ins_1d",
    ex4_18_raw_passes => "ex4_18_raw",
    known_input_passes => "known_input",
    ex4_20_block_triangular_passes => "ex4_20_block_triangular",
    gauss_markov_filter_passes => "gauss_markov_filter",
    double_integrator_tracking_passes => "double_integrator_tracking",
    ex4_18_filters_passes => "ex4_18_filters",
    ins_ned_stationary_passes => "ins_ned_stationary",
    ins_ned_flight_passes => "ins_ned_flight",
    ins_ned_gnss_passes => "ins_ned_gnss",
}

#[test]
fn every_builtin_scenario_has_an_acceptance_test() {
    let mut builtins: Vec<String> = builtin_names().into_iter().map(|(n, _)| n).collect();
    builtins.sort();
    let mut tested: Vec<String> = TESTED.iter().map(|s| s.to_string()).collect();
    tested.sort();
    assert_eq!(
        tested, builtins,
        "add a test for every scenario in scenarios/"
    );
}

/// The measurement model is under test too: a simulator whose R is 1.5× the model's, or
/// which forgets the measurement noise (R = 0), is rejected (Example 4.18, y = δp + ζ + μ,
/// N = 1000, α = 1e-3), and only by the `y_` tests — the states are simulated exactly right.
/// The correct model at the same seed passes (the built-in scenario tests of this file run it
/// with these tests in the family). R × 0.5 is not reliably seen at this N and α (adjusted p
/// 0.006 with this seed): R is a large part of Var(y) only at the first measurement
/// checkpoint (k = 100, Var(y) = 2.25 m², of which R = 1 m²); P grows past it later.
#[test]
fn wrong_measurement_noise_is_rejected_by_the_measurement_tests() {
    let reference = prepare(
        "ex4_18_ins_1d",
        &Overrides {
            alpha: Some(ALPHA_FIXED_SEED),
            ..Overrides::default()
        },
    );
    let s = &reference.scenario;
    let design = Design::of(s);
    let cfg = reference.ensemble_settings(&design.checkpoints, Execution::default());
    for scale in [1.5, 0.0] {
        let wrong = s
            .model
            .with_parts(|p| {
                let r = p.r.clone().expect("Example 4.18 has R");
                p.r = Some(faer::Mat::from_fn(r.nrows(), r.ncols(), |i, j| {
                    scale * r[(i, j)]
                }));
            })
            .expect("a valid model");
        let result =
            run_ensemble(reference.simulated(), &wrong, &cfg, &mut ()).expect("the ensemble runs");
        let ev = Evidence::from_result(&result);
        let input = reference
            .acceptance_input(&ev, &design)
            .expect("the analytic side");
        assert!(!input.measurements.is_empty(), "no measurement moments");
        let report = acceptance::evaluate(&input, ALPHA_FIXED_SEED);
        assert!(
            !report.accepted(),
            "R × {scale} passes:\n{}",
            report.table()
        );
        let rejected: Vec<_> = report.rejected_tests().collect();
        assert!(
            rejected.iter().all(|t| t.test.starts_with("y_"))
                && report.structural_failures().next().is_none(),
            "R × {scale}: a state test rejects exact states:\n{}",
            rejections(&report)
        );
        println!(
            "R × {scale}: rejected by {} measurement tests, e.g. {} at step {} (adjusted p {:.1e})",
            rejected.len(),
            rejected[0].test,
            rejected[0].step,
            rejected[0].p_adjusted
        );
    }
}

/// The one-step innovation tests (`w_`) see Qd defects that the checkpoint moments cannot
/// resolve at the scenario's own N (`docs/statistics.md` §10.5): Example 4.17 simulated with a
/// diagonal Qd (P0 and the turn-on bias dominate every variance) and Example 4.18 simulated with
/// the first-order Qd (1.6e-4 of P at the worst checkpoint). Without the innovations in the
/// family both pass at α = 1e-3; with them both are rejected, by `w_` tests at step 1 only:
/// under the model the innovation over one step is N(0, Qd_k) whatever P_k is.
#[test]
fn innovation_tests_see_qd_defects_the_checkpoints_cannot() {
    use truthsim::discrete::QdMethod;
    use truthsim::scenario::{Mutation, NoiseDistribution};
    let defects = [
        (
            "ex4_17_rw_bias",
            Mutation {
                description: "diagonal Qd".into(),
                qd_method: None,
                qd_scale: 1.0,
                qd_diagonal: true,
                noise_per_sample: false,
                distribution: NoiseDistribution::Normal,
            },
        ),
        (
            "ex4_18_ins_1d",
            Mutation {
                description: "first-order Qd".into(),
                qd_method: Some(QdMethod::FirstOrder),
                qd_scale: 1.0,
                qd_diagonal: false,
                noise_per_sample: false,
                distribution: NoiseDistribution::Normal,
            },
        ),
    ];
    for (name, defect) in defects {
        let reference = prepare(
            name,
            &Overrides {
                alpha: Some(ALPHA_FIXED_SEED),
                ..Overrides::default()
            },
        );
        let mut s = reference.scenario.clone();
        s.mutation = Some(defect.clone());
        let sim = Prepared::new(s).expect("the mutated scenario prepares");
        let design = Design::of(&reference.scenario);
        let cfg = sim.ensemble_settings(&design.checkpoints, Execution::default());
        let result = run_ensemble(sim.simulated(), &sim.scenario.model, &cfg, &mut ())
            .expect("the ensemble runs");
        let ev = Evidence::from_result(&result);
        let mut input = reference
            .acceptance_input(&ev, &design)
            .expect("the analytic side");
        // The shipped checkpoints hold the pair (1, 2) and no other adjacent pair.
        let steps: Vec<usize> = input.innovations.iter().map(|w| w.step).collect();
        assert_eq!(steps, vec![1], "{name}: innovation steps");
        let with = acceptance::evaluate(&input, ALPHA_FIXED_SEED);
        input.innovations.clear();
        let without = acceptance::evaluate(&input, ALPHA_FIXED_SEED);
        assert!(
            without.accepted(),
            "{name} with {}: the checkpoint moments alone now see it:\n{}",
            defect.description,
            rejections(&without)
        );
        assert!(
            !with.accepted(),
            "{name} with {}: the innovation tests miss it:\n{}",
            defect.description,
            with.table()
        );
        let rejected: Vec<_> = with.rejected_tests().collect();
        assert!(
            rejected
                .iter()
                .all(|t| t.test.starts_with(acceptance::INNOVATION_PREFIX)),
            "{name}: a non-innovation test rejects:\n{}",
            rejections(&with)
        );
        println!(
            "{name} with {}: {} innovation tests reject, the smallest adjusted p {:.1e} ({} at step {})",
            defect.description,
            rejected.len(),
            rejected[0].p_adjusted,
            rejected[0].test,
            rejected[0].step
        );
    }
}
