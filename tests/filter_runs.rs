//! The design filters inside the simulator (`docs/filters.md` §4–§5): the truth's runs are the
//! runs without filters, bit for bit; the filters' errors do not depend on the thread count;
//! the error tests reject a wrong analytic side (a test double without the K R Kᵀ term); the
//! consistency verdict sees a filter tuned with Q̂ = Q/4 (optimistic) and Q̂ = 4Q
//! (pessimistic); the log carries the filter topics and `truthsim.filters`;
//! `--require-consistent-filter` turns an optimistic filter into exit 1. Every statistical
//! test here runs at the scenario's α = 0.01 on a fixed seed.

use truthsim::acceptance::{AcceptanceConfig, ErrorSet, try_evaluate_family};
use truthsim::engine::{Collect, Execution};
use truthsim::filter::analyze;
use truthsim::log::RunLog;
use truthsim::pipeline::{
    AnalyticRecords, Design, FilterRun, Prepared, Streamed, filter_verdicts, row_major,
};
use truthsim::scenario::{Scenario, builtin_text};

use crate::cli::{TempDir, truthsim};

fn scenario(text: &str) -> Scenario {
    let none = |n: &str| -> Result<Vec<u8>, String> { Err(format!("no file {n}")) };
    Scenario::from_str(text, "test.toml", &none).unwrap_or_else(|e| panic!("{e}"))
}

/// The streamed run of `s` on `threads` threads: the truth's recorded moments and the filters.
fn stream(s: Scenario, threads: usize) -> (Vec<truthsim::moments::Moments>, Vec<FilterRun>) {
    let p = Prepared::new(s).expect("prepared");
    let design = Design::of(&p.scenario);
    let (st, sink) = streamed(&p, &design, Execution::Parallel { threads });
    let r = sink.into_result(st.ensemble);
    (r.epochs, st.filters)
}

/// The streamed run of `p` under `design` into an in-memory sink.
fn streamed(p: &Prepared, design: &Design, execution: Execution) -> (Streamed, Collect) {
    let mut sink = Collect::new(p.n(), p.scenario.grid.steps());
    let records = AnalyticRecords::default();
    let st = p
        .stream(design, execution, 1, &mut (), &mut sink, &records)
        .expect("run");
    (st, sink)
}

/// `text` without its `[[filter]]` tables.
fn without_filters(text: &str) -> String {
    text[..text.find("[[filter]]").expect("a filter")].to_string()
}

#[test]
fn the_truths_runs_do_not_change_when_filters_ride_along() {
    let text = builtin_text("ex4_18_filters").expect("built-in");
    let (with, filters) = stream(scenario(text), 2);
    let (alone, none) = stream(scenario(&without_filters(text)), 2);
    assert_eq!(filters.len(), 2);
    assert!(none.is_empty());
    assert_eq!(with, alone, "the truth's moments changed with the filters");
}

#[test]
fn the_filters_errors_are_the_same_at_any_thread_count() {
    let text = builtin_text("double_integrator_tracking").expect("built-in");
    let (a, fa) = stream(scenario(text), 1);
    let (b, fb) = stream(scenario(text), 2);
    assert_eq!(a, b);
    for (x, y) in fa.iter().zip(&fb) {
        assert_eq!(x.errors, y.errors);
        assert_eq!(x.innovations, y.innovations);
        assert_eq!(x.joint, y.joint);
        assert_eq!(x.sample, y.sample);
    }
}

/// Example 4.18's scenario with its reduced filter's R̂ written out and the truth's position
/// fix at σ = `sigma` m.
fn ex4_18_explicit_r(sigma: &str) -> String {
    builtin_text("ex4_18_filters")
        .expect("built-in")
        .replace("inflate_R = 1.25", "R = [[1.25]]")
        .replace(
            "sigma = \"1.0 m\"                    # μ",
            &format!("sigma = \"{sigma} m\""),
        )
}

#[test]
fn the_error_tests_reject_an_analysis_without_the_k_r_kt_term() {
    // The ensemble of the true scenario; the analytic side of a test double: the same filters
    // analysed against a truth whose measurement noise is (almost) zero, i.e. P_e without the
    // K R Kᵀ term of the update (R̂ is written out, so the filter itself is unchanged).
    let real = scenario(&ex4_18_explicit_r("1.0"));
    assert!(
        (real.model.r().expect("R")[(0, 0)] - 1.0).abs() < 1e-12,
        "the truth's σ edit did not apply"
    );
    let twin = scenario(&ex4_18_explicit_r("0.000001"));
    let p = Prepared::new(real.clone()).expect("prepared");
    let mut design = Design::of(&p.scenario);
    design.joint.clear();
    let (st, _) = streamed(&p, &design, Execution::default());
    let alpha = real.acceptance.alpha;
    // The truth's own tests are not the point here: only its states.
    let input = truthsim::acceptance::AcceptanceInput {
        states: real.model.states().to_vec(),
        ..Default::default()
    };
    let verdicts = filter_verdicts(
        &real,
        &design,
        st.ensemble.runs_completed,
        &st.filters,
        alpha,
    );
    let config = AcceptanceConfig::default();
    // The right analysis: accepted.
    let errors: Vec<ErrorSet> = verdicts.iter().map(|v| v.errors.clone()).collect();
    let right = try_evaluate_family(&input, &errors, alpha, &config).expect("valid");
    assert!(right.accepted(), "{}", right.table());
    // The double: every checkpoint's μ_e, P_e from the twin.
    let mut doubled = errors.clone();
    for (f, set) in doubled.iter_mut().enumerate() {
        let mut at = Vec::new();
        analyze(
            &twin.model,
            &twin.grid,
            twin.measurement_every,
            &twin.filters[f],
            &|k| design.checkpoints.contains(&k),
            &mut |m| at.push(m),
        )
        .expect("analysis");
        for c in &mut set.input.checkpoints {
            let m = at.iter().find(|m| m.step == c.step).expect("checkpoint");
            c.analytic_mean = m.error_mean.clone();
            c.analytic_cov = row_major(&m.error_cov);
        }
    }
    let wrong = try_evaluate_family(&input, &doubled, alpha, &config).expect("valid");
    assert!(!wrong.accepted(), "the double was not rejected");
    let rejected: Vec<&str> = wrong.rejected_tests().map(|t| t.test.as_str()).collect();
    assert!(
        rejected.iter().all(|t| t.starts_with("e_")),
        "only the error tests may reject: {rejected:?}"
    );
    assert!(rejected.iter().any(|t| t.starts_with("e_matched_")));
}

/// Double-integrator tracking with one filter, the matched model but Q̂ = `q` (the truth: 1).
fn tuned(q: &str) -> String {
    let base = builtin_text("double_integrator_tracking").expect("built-in");
    format!(
        r#"{}[[filter]]
name = "tuned"
states = ["p", "v"]

[filter.model]
F = [[0.0, 1.0], [0.0, 0.0]]
G = [[0.0], [1.0]]
Q = [[{q}]]
P0 = [[1.0, 0.0], [0.0, 1.0]]

[filter.measurement]
channels = ["y_p"]
H = [[1.0, 0.0]]
R = [[1.0]]
"#,
        without_filters(base)
    )
}

#[test]
fn a_filter_tuned_with_a_quarter_of_q_is_optimistic_and_with_four_times_pessimistic() {
    let dir = TempDir::new("filter-tuned");
    for (q, verdict) in [
        ("0.25", "OPTIMISTIC"),
        ("4.0", "PESSIMISTIC"),
        ("1.0", "CONSISTENT"),
    ] {
        std::fs::write(dir.join("t.toml"), tuned(q)).expect("write");
        let o = truthsim(&dir.0, &["run", "t.toml", "--out", "t.mcap"]);
        assert_eq!(o.code, Some(0), "{}", o.stderr);
        assert!(
            o.stdout
                .contains(&format!("filter tuned (2 states): {verdict}")),
            "Q̂ = {q}: {}",
            o.stdout
        );
    }
}

#[test]
fn the_log_has_the_filter_topics_and_require_consistent_filter_sets_the_exit_code() {
    let dir = TempDir::new("filter-log");
    let o = truthsim(
        &dir.0,
        &["run", "ex4_18_filters", "--out", "f.mcap", "--quiet"],
    );
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    let log = RunLog::open(dir.join("f.mcap")).expect("log");
    for name in ["matched", "reduced"] {
        let f = &log.filters[name];
        assert_eq!(f.error.len(), f.analytic.len());
        assert_eq!(f.error.len(), f.reported.len());
        assert_eq!(f.nees.len(), 9, "one NEES per checkpoint");
        assert_eq!(
            f.nis.len(),
            5,
            "one NIS per checkpoint that is a measurement epoch"
        );
        assert_eq!(f.consistency.len(), 14);
        // The reported moments: mean zero, the filter's P̂.
        assert!(f.reported.iter().all(|m| m.mean.iter().all(|&v| v == 0.0)));
    }
    let meta = &log.metadata["truthsim.filters"]["filters"];
    let list: serde_json::Value = serde_json::from_str(meta).expect("json");
    assert_eq!(list[0]["verdict"], "consistent");
    assert_eq!(list[1]["verdict"], "optimistic");
    assert_eq!(list[1]["states"].as_array().map(Vec::len), Some(3));
    // The acceptance family holds the error tests.
    assert!(
        log.acceptance
            .iter()
            .any(|r| r.test.starts_with("e_reduced_"))
    );
    let o = truthsim(
        &dir.0,
        &[
            "run",
            "ex4_18_filters",
            "--out",
            "g.mcap",
            "--quiet",
            "--require-consistent-filter",
        ],
    );
    assert_eq!(
        o.code,
        Some(1),
        "the reduced filter is optimistic: {}",
        o.stderr
    );
}

#[test]
fn a_shard_of_a_scenario_with_filters_is_an_input_error() {
    let dir = TempDir::new("filter-shard");
    let o = truthsim(
        &dir.0,
        &["run", "ex4_18_filters", "--shard", "0/2", "--out", "s.mcap"],
    );
    assert_eq!(o.code, Some(2), "{}", o.stderr);
    assert!(o.stderr.contains("filter"), "{}", o.stderr);
}

#[test]
fn check_re_runs_both_filter_verdicts_from_the_log_and_inspect_lists_them() {
    let dir = TempDir::new("filter-check");
    let run = truthsim(&dir.0, &["run", "ex4_18_filters", "--out", "f.mcap"]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let check = truthsim(&dir.0, &["check", "f.mcap"]);
    assert_eq!(check.code, Some(0), "{}", check.stderr);
    // The same tests, the same p-values, the same filter blocks: everything after the header.
    let body = |t: &str| -> String {
        t.lines()
            .skip(1)
            .filter(|l| !l.starts_with("log:"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(body(&run.stdout), body(&check.stdout));
    assert!(
        check
            .stdout
            .contains("filter reduced (3 states): OPTIMISTIC")
    );
    let json = truthsim(&dir.0, &["check", "f.mcap", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&json.stdout).expect("json");
    assert_eq!(v["filters"][0]["verdict"], "consistent");
    assert_eq!(v["filters"][1]["verdict"], "optimistic");
    assert_eq!(v["filters"][1]["nees"].as_array().map(Vec::len), Some(9));
    let inspect = truthsim(&dir.0, &["inspect", "f.mcap"]);
    assert_eq!(inspect.code, Some(0), "{}", inspect.stderr);
    assert!(
        inspect
            .stdout
            .contains("filter        reduced (3 states): optimistic"),
        "{}",
        inspect.stdout
    );
    // The plot has a row per design state of each filter.
    let plot = truthsim(&dir.0, &["plot", "f.mcap", "--out", "f.svg"]);
    assert_eq!(plot.code, Some(0), "{}", plot.stderr);
    let svg = std::fs::read_to_string(dir.join("f.svg")).expect("svg");
    for title in ["matched e(zeta)", "reduced e(dp)", "reduced e(db_a)"] {
        assert!(svg.contains(title), "no row {title}");
    }
    assert!(svg.contains("stroke-dasharray"), "no reported σ̂ line");
}

/// One seed of `text`: (the whole family accepted, each filter's verdict).
fn verdicts_at(text: &str, seed: u64) -> (bool, Vec<&'static str>) {
    let mut s = scenario(text);
    s.ensemble.seed = seed;
    let p = Prepared::new(s).expect("prepared");
    let design = Design::of(&p.scenario);
    let (st, sink) = streamed(&p, &design, Execution::default());
    let alpha = p.scenario.acceptance.alpha;
    let filters = st.filters.clone();
    let analytic = st.analytic;
    let r = sink.into_result(st.ensemble);
    let ev = truthsim::pipeline::Evidence::from_result(&r);
    let input = p.acceptance_input_with(&ev, &design, &analytic);
    let v = filter_verdicts(&p.scenario, &design, ev.runs, &filters, alpha);
    let errors: Vec<ErrorSet> = v.iter().map(|f| f.errors.clone()).collect();
    let report =
        try_evaluate_family(&input, &errors, alpha, &AcceptanceConfig::default()).expect("valid");
    (
        report.accepted(),
        v.iter().map(|f| f.consistency.verdict.as_str()).collect(),
    )
}

/// Calibration of the whole family with the error tests (FWER ≤ α within the Clopper–Pearson
/// interval) and of the matched filters' `consistent` (rate ≥ 1 − α within it), and the power
/// of the reduced filter's `optimistic`, over `TRUTHSIM_FILTER_SEEDS` seeds (default 500;
/// seeds 1000003·i + 17) at the scenarios' N and α = 0.01. Minutes: run with
/// `cargo test --release --test main -- --ignored filter_family_calibration --nocapture`.
/// Measured values: `docs/filters.md` §4.4.
#[test]
#[ignore]
fn filter_family_calibration() {
    let seeds: u64 = std::env::var("TRUTHSIM_FILTER_SEEDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(500);
    let alpha = 0.01;
    for (name, second) in [
        ("ex4_18_filters", "optimistic"),
        ("double_integrator_tracking", ""),
    ] {
        let text = builtin_text(name).expect("built-in");
        let (mut rejected, mut consistent, mut second_hits) = (0u64, 0u64, 0u64);
        for i in 1..=seeds {
            let (accepted, v) = verdicts_at(text, 1_000_003 * i + 17);
            rejected += u64::from(!accepted);
            consistent += u64::from(v[0] == "consistent");
            second_hits += u64::from(v[1] == second);
        }
        let (lo, hi) = truthsim::acceptance::clopper_pearson(rejected, seeds, 0.95);
        let (clo, chi) = truthsim::acceptance::clopper_pearson(consistent, seeds, 0.95);
        println!(
            "{name}: FWER {rejected}/{seeds} (CP95 [{lo:.4}, {hi:.4}]); matched consistent \
             {consistent}/{seeds} (CP95 [{clo:.4}, {chi:.4}]); second filter {second:?} {second_hits}/{seeds}"
        );
        assert!(lo <= alpha, "{name}: the family rejects too often");
        assert!(
            chi >= 1.0 - alpha,
            "{name}: the matched filter is not consistent often enough"
        );
        if !second.is_empty() {
            assert!(second_hits as f64 >= 0.99 * seeds as f64, "{name}: power");
        }
    }
}

#[test]
fn a_replayed_run_carries_estimates_an_independent_kalman_filter_reproduces() {
    replayed_estimates_match_an_independent_filter(None);
}

#[test]
fn replayed_estimates_between_sparse_measurements_match_an_independent_filter() {
    // Measurements every 7 steps over 20 000 steps: the moments are recorded every 20 steps,
    // so the estimates are advanced at their anchors (measurements, records, checkpoints) by
    // composed steps, and the replay (every step) sees them from the last anchor in between.
    let dir = TempDir::new("filter-replay-sparse");
    let text = truthsim::scenario::builtin_text("double_integrator_tracking")
        .expect("built-in")
        .replace("duration_s = 200.0", "duration_s = 20000.0")
        .replace("every_steps = 1", "every_steps = 7");
    let path = dir.0.join("sparse.toml");
    std::fs::write(&path, text).expect("write");
    replayed_estimates_match_an_independent_filter(Some((&path, 7)));
}

/// Replays run 7 of `double_integrator_tracking` (or of `scenario`, measured every `every`
/// steps) and runs its piecewise filter, written out here: Φ̂ = [[1, 1], [0, 1]],
/// Q̂d = [[1/4, 1/2], [1/2, 1]], H = [1, 0], R̂ = 1, P̂0 = I, x̂0 = 0, predicted every step and
/// updated at every measurement epoch (step 0 included) on the replayed run's own y.
fn replayed_estimates_match_an_independent_filter(scenario: Option<(&std::path::Path, usize)>) {
    let dir = TempDir::new("filter-replay");
    let (arg, every) = match scenario {
        Some((p, e)) => (p.to_str().expect("utf-8").to_string(), e),
        None => ("double_integrator_tracking".to_string(), 1),
    };
    let o = truthsim(&dir.0, &["run", &arg, "--replay-run", "7"]);
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    let mut lines = o.stdout.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (cy, cp, cv) = (col("y_p"), col("piecewise.p_hat"), col("piecewise.v_hat"));
    let (mut x, mut p) = ([0.0f64; 2], [[1.0f64, 0.0], [0.0, 1.0]]);
    let mut worst: f64 = 0.0;
    for (k, line) in lines.enumerate() {
        let f: Vec<f64> = line
            .split(',')
            .map(|v| v.parse().unwrap_or(f64::NAN))
            .collect();
        if k > 0 {
            // Predict.
            x = [x[0] + x[1], x[1]];
            let fp = [[p[0][0] + p[1][0], p[0][1] + p[1][1]], [p[1][0], p[1][1]]];
            p = [
                [fp[0][0] + fp[0][1] + 0.25, fp[0][1] + 0.5],
                [fp[1][0] + fp[1][1] + 0.5, fp[1][1] + 1.0],
            ];
        }
        if k % every != 0 {
            assert!(f[cy].is_nan(), "a measurement at step {k}");
            let scale = 1.0 + x[0].abs() + x[1].abs();
            worst = worst.max((f[cp] - x[0]).abs() / scale);
            worst = worst.max((f[cv] - x[1]).abs() / scale);
            continue;
        }
        // Update with y (Joseph form; for the state update any form is the same).
        let s = p[0][0] + 1.0;
        let kg = [p[0][0] / s, p[1][0] / s];
        let nu = f[cy] - x[0];
        x = [x[0] + kg[0] * nu, x[1] + kg[1] * nu];
        let a = [[1.0 - kg[0], 0.0], [-kg[1], 1.0]];
        let ap = [
            [a[0][0] * p[0][0], a[0][0] * p[0][1]],
            [a[1][0] * p[0][0] + p[1][0], a[1][0] * p[0][1] + p[1][1]],
        ];
        p = [
            [
                ap[0][0] * a[0][0] + kg[0] * kg[0],
                ap[0][0] * a[1][0] + ap[0][1] + kg[0] * kg[1],
            ],
            [
                ap[1][0] * a[0][0] + kg[1] * kg[0],
                ap[1][0] * a[1][0] + ap[1][1] + kg[1] * kg[1],
            ],
        ];
        let scale = 1.0 + x[0].abs() + x[1].abs();
        worst = worst.max((f[cp] - x[0]).abs() / scale);
        worst = worst.max((f[cv] - x[1]).abs() / scale);
    }
    assert!(
        worst < 1e-10,
        "replayed estimates differ from the test's filter by {worst:e}"
    );
}

#[test]
fn a_later_wave_keeps_the_first_waves_analysis() {
    // A run of many waves whose segments are not kept walks the filters again from epoch 0 in
    // each later wave (gains only): the analysis of the first wave must survive.
    use truthsim::discrete::Discretizer;
    use truthsim::filter::augment::engine_model;
    use truthsim::filter::ride::{FilterRecords, FilterSide};
    let s = scenario(builtin_text("double_integrator_tracking").expect("built-in"));
    let design = Design::of(&s);
    let steps = s.grid.steps();
    let disc = Discretizer::new(&s.model, &s.grid, truthsim::discrete::QdMethod::Exact)
        .expect("discretizer");
    let walk = |waves: usize| {
        let (_, layout) = engine_model(&s.model, &s.filters);
        let mut side = FilterSide::new(
            &s.model,
            &s.grid,
            s.measurement_every,
            &s.filters,
            layout,
            0,
            &design.checkpoints,
            &design.joint,
        )
        .expect("side");
        let records = FilterRecords::default();
        for wave in 0..waves {
            for k0 in (0..steps).step_by(64) {
                let seg = disc.segment(k0, (k0 + 64).min(steps)).expect("segment").0;
                side.segment(&seg, &seg, wave, &records, None)
                    .expect("walk");
            }
        }
        side.finish()
    };
    let (one, three) = (walk(1), walk(3));
    for (a, b) in one.iter().zip(&three) {
        assert!(!a.crossed.is_empty());
        assert_eq!(a.crossed.len(), b.crossed.len());
        for (x, y) in a.crossed.iter().zip(&b.crossed) {
            assert_eq!((x.from, x.to), (y.from, y.to));
            assert_eq!(x.cov, y.cov);
        }
        assert_eq!(a.max_sigma_ratio, b.max_sigma_ratio);
        assert_eq!(a.checkpoints.len(), b.checkpoints.len());
    }
}

#[test]
fn a_logged_filter_record_of_the_wrong_size_is_an_input_error_naming_its_topic() {
    let dir = TempDir::new("filter-bad-log");
    let o = truthsim(
        &dir.0,
        &["run", "ex4_18_filters", "--out", "f.mcap", "--quiet"],
    );
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    let s = scenario(builtin_text("ex4_18_filters").expect("built-in"));
    let design = Design::of(&s);
    let log = RunLog::open(dir.join("f.mcap")).expect("log");
    assert!(truthsim::pipeline::filter_runs_from_log(&s, &design, &log).is_ok());
    for edit in [
        |l: &mut RunLog| {
            l.filters.get_mut("reduced").expect("reduced").samples[0]
                .2
                .pop();
        },
        |l: &mut RunLog| {
            l.filters.get_mut("matched").expect("matched").checkpoints[1]
                .mean
                .push(0.0);
        },
    ] {
        let mut bad = log.clone();
        edit(&mut bad);
        let e = truthsim::pipeline::filter_runs_from_log(&s, &design, &bad)
            .expect_err("a wrong size must be refused")
            .to_string();
        assert!(e.contains("/filter/") && e.contains("f.mcap"), "{e}");
    }
}

#[test]
fn a_replayed_runs_estimates_are_its_ensemble_twins_bit_for_bit() {
    // ex4_18_filters measures every 100 steps and records every 10: the estimates are anchored
    // on the recorded epochs in the ensemble and in the replay alike, so the replay's x̂ equals
    // the kept run's logged x̂ exactly (the CSV prints shortest round-trip numbers).
    let (dir, out) = logged_ex4_18_filters("filter-replay-twin", 64);
    let r = truthsim(
        &dir.0,
        &["run", "ex4_18_filters", "--runs", "64", "--replay-run", "2"],
    );
    assert_eq!(r.code, Some(0), "{}", r.stderr);
    let mut lines = r.stdout.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    let bytes = std::fs::read(&out).expect("log");
    let mut compared = 0;
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        let Some(name) = m
            .channel
            .topic
            .strip_prefix("/filter/")
            .and_then(|t| t.strip_suffix("/runs/2/error"))
        else {
            continue;
        };
        let v: serde_json::Value = serde_json::from_slice(&m.data).expect("json");
        let k = v["step"].as_u64().expect("step") as usize;
        let hats = v["x_hat"].as_array().expect("x_hat");
        let cols: Vec<usize> = header
            .iter()
            .enumerate()
            .filter(|(_, h)| h.starts_with(&format!("{name}.")) && h.ends_with("_hat"))
            .map(|(i, _)| i)
            .collect();
        assert_eq!(cols.len(), hats.len(), "{name}: columns");
        for (c, h) in cols.iter().zip(hats) {
            let logged = h.as_f64().expect("number");
            assert_eq!(
                rows[k][*c].to_bits(),
                logged.to_bits(),
                "{name} at step {k}: replay {} vs logged {logged}",
                rows[k][*c]
            );
            compared += 1;
        }
    }
    assert!(compared > 1000, "only {compared} estimates compared");
}

#[test]
fn the_library_experiment_judges_the_filters_as_truthsim_run_does() {
    // `Experiment::run` (what Python's in-memory `run()` uses) has the filters' error tests in
    // its family and their consistency verdicts, as the CLI's logged run.
    let (_dir, out) = logged_ex4_18_filters("filter-experiment", 200);
    let mut s = truthsim::scenario::Scenario::load("ex4_18_filters").expect("built-in");
    s.ensemble.runs = 200;
    let outcome = truthsim::experiment::Experiment::new(s)
        .expect("experiment")
        .run_with(&mut ())
        .expect("run");
    let log = RunLog::open(&out).expect("log");
    let logged = log.acceptance_summary.as_ref().expect("summary");
    assert_eq!(outcome.report.tests.len() as u64, logged.tests);
    assert!(
        outcome
            .report
            .tests
            .iter()
            .any(|t| t.test.starts_with("e_reduced_")),
        "the filters' error tests are in the family"
    );
    let verdicts: Vec<&str> = outcome
        .filters
        .iter()
        .map(|f| f.consistency.verdict.as_str())
        .collect();
    assert_eq!(verdicts, ["consistent", "optimistic"]);
    assert_eq!(log.filters.len(), 2);
    let rejected = outcome.report.tests.iter().filter(|t| !t.passed).count() as u64;
    assert_eq!(rejected, logged.rejected);
}

/// `truthsim run ex4_18_filters --runs RUNS` logged into a fresh temporary folder: the folder
/// and the log's path.
fn logged_ex4_18_filters(name: &str, runs: u64) -> (TempDir, std::path::PathBuf) {
    let dir = TempDir::new(name);
    let out = dir.0.join("f.mcap");
    let runs = runs.to_string();
    let o = truthsim(
        &dir.0,
        &[
            "run",
            "ex4_18_filters",
            "--runs",
            &runs,
            "--quiet",
            "--out",
            out.to_str().expect("utf-8"),
        ],
    );
    assert!(o.code == Some(0) || o.code == Some(1), "{}", o.stderr);
    (dir, out)
}
