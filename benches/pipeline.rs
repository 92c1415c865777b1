//! Whole-process cost against the engine alone (issues #3 and #4).
//!
//! For each workload it times, alternating the three in every repetition so machine load hits
//! them alike, and reports medians and their ratios measured in this one run:
//!
//! - **engine**: the exact discretization (`DiscreteModel::new`) plus `run_ensemble` with the
//!   scenario's statistics, no analytic side, no acceptance, no log;
//! - **no log**: everything `truthsim run` does except the log (`Prepared::new`, the ensemble,
//!   the acceptance tests);
//! - **with log**: the same plus writing the complete MCAP log exactly as `truthsim run` does
//!   (the same library calls), in this process — "log share" is (with − no log) / with;
//! - **process**: the real `truthsim run SCENARIO --quiet --out …` binary (a fresh process:
//!   start-up, first-touch memory and the log included) — "process/engine" is process / engine.
//!
//! Run: `cargo bench --bench pipeline` (add `-- --reps 9` for more repetitions).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use truthsim::discrete::{DiscreteModel, QdMethod};
use truthsim::engine::{Execution, run_ensemble};
use truthsim::log::{LogWriter, Status};
use truthsim::pipeline::{Design, Evidence, Prepared, ensemble_settings};
use truthsim::scenario::Scenario;

/// The allocator the `truthsim` binary uses, so the numbers are the product's.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn engine(s: &Scenario) -> f64 {
    let t = Instant::now();
    let dm = DiscreteModel::new(&s.model, &s.grid, QdMethod::Exact).expect("discretize");
    let p_cfg = ensemble_settings(s, &Design::of(s).checkpoints, Execution::default());
    let r = run_ensemble(&dm, &s.model, &p_cfg, &mut ()).expect("run");
    std::hint::black_box(r.runs_completed);
    t.elapsed().as_secs_f64()
}

fn no_log(s: &Scenario, log_to: Option<&PathBuf>) -> f64 {
    let t = Instant::now();
    let p = Prepared::new(s.clone()).expect("prepare");
    let design = Design::of(&p.scenario);
    let log = log_to.map(|path| {
        let config = p.run_config(&design.checkpoints, &design.joint);
        let mut log = LogWriter::create(path, &config).expect("log");
        log.attach("scenario.toml", p.scenario.source.text.as_bytes())
            .expect("attach");
        log
    });
    let ex = Execution::default();
    let rep = match log {
        Some(mut log) => {
            let run = p.run_logged(&mut log, &design, ex, &mut ()).expect("run");
            log.finish(Status::Complete, run.ensemble.runs_completed)
                .expect("finish");
            run.report.expect("a complete run has its report")
        }
        None => {
            let (r, side) = p.simulate(&design, ex, &mut ()).expect("run");
            let ev = Evidence::from_result(&r);
            let input = p.acceptance_input_with(&ev, &design, &side);
            truthsim::acceptance::evaluate(&input, p.scenario.acceptance.alpha)
        }
    };
    std::hint::black_box(rep.accepted());
    t.elapsed().as_secs_f64()
}

fn process(arg: &str, out: &PathBuf) -> f64 {
    let t = Instant::now();
    let st = Command::new(env!("CARGO_BIN_EXE_truthsim"))
        .args(["run", arg, "--quiet", "--out"])
        .arg(out)
        .status()
        .expect("spawn truthsim");
    let dt = t.elapsed().as_secs_f64();
    assert!(
        st.code().is_some_and(|c| c == 0 || c == 1),
        "truthsim run {arg}: {st}"
    );
    dt
}

/// Normals a run-step of scenario `s` draws: the nonzero columns of its first step's factor.
fn normals_per_step(s: &Scenario) -> usize {
    let grid = truthsim::model::TimeGrid::new(
        s.grid.dt_s(),
        s.grid.dt_s(),
        s.grid.evaluate(),
        s.grid.substeps(),
    )
    .expect("one step");
    let dm = DiscreteModel::new(&s.model, &grid, QdMethod::Exact).expect("discretize");
    let l = &dm.step(0).factor;
    (0..l.ncols())
        .filter(|&j| (0..l.nrows()).any(|i| l[(i, j)] != 0.0))
        .count()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let reps = args
        .iter()
        .position(|a| a == "--reps")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(5usize);
    let root = env!("CARGO_MANIFEST_DIR");
    let workloads = [
        ("ex4_18_ins_1d (default)", "ex4_18_ins_1d".to_string()),
        (
            "W1",
            format!("{root}/benches/scenarios/w1_gauss_markov.toml"),
        ),
        ("W2", format!("{root}/benches/scenarios/w2_ins_1d.toml")),
        (
            "W3 (600 s)",
            format!("{root}/benches/scenarios/w3_ins15.toml"),
        ),
        // The INS block flown along its trajectory (issue #13): held to W3's bound.
        ("ins_ned_flight", "ins_ned_flight".to_string()),
    ];
    let out = std::env::temp_dir().join(format!("truthsim-bench-{}.mcap", std::process::id()));
    println!(
        "{:<26} {:>10} {:>9} {:>9} {:>9} {:>10} {:>15} {:>10}",
        "workload",
        "run-steps",
        "engine s",
        "no-log s",
        "log s",
        "process s",
        "process/engine",
        "log share"
    );
    // The W1 engine rate of this run: W1 draws one normal per run-step, so it is the rate the
    // engine's generator sustains with everything else a run-step does.
    let mut w1_rate = None;
    for (label, arg) in &workloads {
        let s = Scenario::load(arg).expect("scenario");
        let run_steps = s.ensemble.runs as f64 * s.grid.steps() as f64;
        let (mut e, mut n, mut l, mut p) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..reps {
            e.push(engine(&s));
            n.push(no_log(&s, None));
            l.push(no_log(&s, Some(&out)));
            p.push(process(arg, &out));
        }
        let (e, n, l, p) = (median(e), median(n), median(l), median(p));
        println!(
            "{label:<26} {run_steps:>10.2e} {e:>9.3} {n:>9.3} {l:>9.3} {p:>10.3} {:>15.2} {:>9.1}%",
            p / e,
            100.0 * (l - n) / l
        );
        println!(
            "{:<26} engine {:.3e} run-steps/s, process {:.3e} run-steps/s",
            "",
            run_steps / e,
            run_steps / p
        );
        if label.starts_with("W1") {
            w1_rate = Some(run_steps / e);
        }
        let bounded = label.starts_with("W3") || label.starts_with("ins_ned");
        if let (true, Some(rate)) = (bounded, w1_rate) {
            let normals = run_steps * normals_per_step(&s) as f64;
            let t_normals = normals / rate;
            println!(
                "{:<26} {normals:.3e} normals at the W1 rate: {t_normals:.3} s; process / that = {:.2}",
                "",
                p / t_normals
            );
        }
    }
    let _ = std::fs::remove_file(&out);
}
