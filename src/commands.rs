//! The commands of the binary: each turns parsed flags into library calls and returns the exit
//! code of a completed command (0 or 1); errors carry their own code (2, 3, 130).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use serde_json::{Value, json};

use truthsim::acceptance;
use truthsim::discrete::QdMethod;
use truthsim::engine::{Flow, Observer};
use truthsim::error::{Error, InputError, NumericalError};
use truthsim::log::{RunLog, Status};
use truthsim::pipeline::{self, AnalyticWalk, Design, Evidence, Overrides, Prepared};
use truthsim::propagate::AnalyticPlan;
use truthsim::scenario::{self, Scenario};
use truthsim::shard::{MergeOptions, ShardArg, parse_shard_arg, shard_from_env};
use truthsim::timing;

use crate::cli::{
    AnalyticArgs, CheckArgs, InspectArgs, MergeArgs, PlotArgs, Progress, RunArgs, TrajectoryArgs,
};

/// Raised by the Ctrl-C handler; the progress observer turns it into [`Flow::Stop`].
static STOP: AtomicBool = AtomicBool::new(false);

type Outcome = Result<i32, Error>;

/// Set once stdout turned out to be a closed pipe.
static STDOUT_CLOSED: AtomicBool = AtomicBool::new(false);

/// Writes to stdout. A closed pipe (`truthsim … | head`) is not an error and does not panic:
/// the rest of the output is dropped quietly, as Unix tools do, and the command still finishes
/// and returns its own exit code (a rejected run stays exit 1 under `set -o pipefail`).
fn emit(text: &str) {
    use std::io::Write;
    if STDOUT_CLOSED.load(Ordering::Relaxed) {
        return;
    }
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            STDOUT_CLOSED.store(true, Ordering::Relaxed);
            return;
        }
        eprintln!("error: writing to stdout: {e}");
        std::process::exit(3);
    }
}

pub fn scenarios() -> Outcome {
    let list = scenario::builtin_names();
    let width = list.iter().map(|(n, _)| n.len()).max().unwrap_or(0);
    for (name, description) in list {
        let mark = if name == Scenario::default_name() {
            " (default)"
        } else {
            ""
        };
        emit(&format!("{name:width$}  {description}{mark}\n"));
    }
    Ok(0)
}

fn load(arg: Option<&str>) -> Result<Scenario, Error> {
    Ok(Scenario::load(arg.unwrap_or(Scenario::default_name()))?)
}

/// `truthsim analytic SCENARIO [--json] [--qd …]`.
pub fn analytic(args: AnalyticArgs) -> Outcome {
    let method = QdMethod::parse(&args.qd).ok_or_else(|| {
        InputError::at(
            "--qd",
            format!("must be exact, taylor or first-order, got {:?}", args.qd),
        )
    })?;
    let s = load(Some(&args.scenario))?;
    let design = Design::of(&s);
    let mut checkpoints = vec![0];
    checkpoints.extend(&design.checkpoints);
    let plan = AnalyticPlan {
        record_every: if args.json { s.record_every.max(1) } else { 0 },
        checkpoints,
        ..AnalyticPlan::default()
    };
    let mut recorded: Vec<(usize, Vec<f64>, Vec<f64>)> = Vec::new();
    let walk = pipeline::walk_analytic(
        &s,
        method,
        plan,
        &mut |k, mean, cov| recorded.push((k, mean.to_vec(), cov.to_vec())),
        &mut StopOnCtrlC,
    )?;
    timing::mark("analytic walked");
    // The filters at the same steps as the state: the recorded ones (JSON), the checkpoints.
    let steps: std::collections::BTreeSet<usize> = if args.json {
        recorded.iter().map(|r| r.0).collect()
    } else {
        walk.side.checkpoints.keys().copied().collect()
    };
    let filters = pipeline::analyze_filters(&s, &|k| steps.contains(&k))?;
    if args.json {
        let text = analytic_json(&s, &walk, &recorded, &filters)?;
        emit(&format!("{text}\n"));
        return Ok(0);
    }
    emit(&analytic_table(&s, &walk));
    for f in &filters {
        emit(&filter_table(&s, f));
    }
    Ok(0)
}

/// One filter's block of the `analytic` table: actual and reported σ per design state at the
/// checkpoints, and the largest ratio over the whole run.
fn filter_table(s: &Scenario, f: &pipeline::FilterAnalysis) -> String {
    let mut out = format!(
        "\nfilter {}: covariance analysis, actual σ (√P_e) / reported σ (√P̂)\n{:>10} {:>12}",
        f.name, "step", "t [s]"
    );
    for st in &f.states {
        out.push_str(&format!(" {:>24}", st));
    }
    out.push('\n');
    for m in &f.moments {
        out.push_str(&format!("{:>10} {:>12.4}", m.step, s.grid.time(m.step)));
        for i in 0..f.states.len() {
            out.push_str(&format!(
                " {:>11.4e} / {:>10.4e}",
                m.error_cov[(i, i)].max(0.0).sqrt(),
                m.reported[(i, i)].max(0.0).sqrt()
            ));
        }
        out.push('\n');
    }
    out.push_str("largest actual / reported σ over every step:");
    for (name, r) in f.states.iter().zip(&f.summary.max_sigma_ratio) {
        out.push_str(&format!(" {name} {r:.4}"));
    }
    out.push('\n');
    out
}

fn mat_json(a: &faer::Mat<f64>) -> Value {
    Value::Array(
        (0..a.nrows())
            .map(|i| Value::Array((0..a.ncols()).map(|j| json!(a[(i, j)])).collect()))
            .collect(),
    )
}

/// Refuses NaN/∞ anywhere in a JSON document (serde_json would print `null`).
fn all_finite(v: &Value) -> bool {
    match v {
        Value::Number(_) => true,
        Value::Null => false,
        Value::Array(a) => a.iter().all(all_finite),
        Value::Object(o) => o.values().all(all_finite),
        _ => true,
    }
}

/// The `analytic --json` object of `docs/cli.md`, its keys in the order listed there (`format`
/// first).
#[derive(serde::Serialize)]
struct AnalyticJson<'a> {
    format: &'static str,
    scenario: &'a str,
    states: Vec<String>,
    dt: f64,
    time_varying: bool,
    model: ModelJson<'a>,
    phi: Value,
    qd: Value,
    times: Vec<f64>,
    mean: Vec<&'a [f64]>,
    covariance: Vec<Value>,
    filters: Vec<FilterJson<'a>>,
}

/// One design filter of `analytic --json` (`docs/cli.md`): its covariance analysis at the same
/// recorded times as the state's moments.
#[derive(serde::Serialize)]
struct FilterJson<'a> {
    name: &'a str,
    states: &'a [String],
    times: Vec<f64>,
    error_mean: Vec<&'a [f64]>,
    error_covariance: Vec<Value>,
    reported_covariance: Vec<Value>,
    max_sigma_ratio: Vec<Value>,
}

/// F, G at t = 0 when time-varying; H, R are `[]` without a measurement.
#[derive(serde::Serialize)]
#[allow(non_snake_case)]
struct ModelJson<'a> {
    F: Value,
    G: Value,
    Q: Value,
    H: Value,
    R: Value,
    P0: Value,
    x0_mean: &'a [f64],
}

/// An n × n row-major matrix as JSON rows.
fn rows_json(n: usize, a: &[f64]) -> Value {
    Value::Array(
        a.chunks(n.max(1))
            .map(|row| Value::Array(row.iter().map(|v| json!(v)).collect()))
            .collect(),
    )
}

/// The `analytic --json` object (`docs/cli.md`) as one line of JSON text.
fn analytic_json(
    s: &Scenario,
    walk: &AnalyticWalk,
    recorded: &[(usize, Vec<f64>, Vec<f64>)],
    filters: &[pipeline::FilterAnalysis],
) -> Result<String, Error> {
    let m = &s.model;
    let n = m.n();
    let empty = Value::Array(Vec::new());
    let doc = AnalyticJson {
        format: "truthsim.analytic/1",
        scenario: &s.name,
        states: m.state_names(),
        dt: s.grid.dt_s(),
        time_varying: m.is_time_varying(),
        model: ModelJson {
            F: mat_json(&m.f_at(0.0)),
            G: mat_json(m.g()),
            Q: mat_json(m.q()),
            H: m.h().map_or(empty.clone(), mat_json),
            R: m.r().map_or(empty.clone(), mat_json),
            P0: mat_json(m.p0()),
            x0_mean: m.x0_mean(),
        },
        phi: rows_json(n, &walk.first.phi),
        qd: rows_json(n, &walk.first.qd),
        times: recorded.iter().map(|(k, _, _)| s.grid.time(*k)).collect(),
        mean: recorded
            .iter()
            .map(|(_, mean, _)| mean.as_slice())
            .collect(),
        covariance: recorded
            .iter()
            .map(|(_, _, cov)| rows_json(n, cov))
            .collect(),
        filters: filters
            .iter()
            .map(|f| FilterJson {
                name: &f.name,
                states: &f.states,
                times: f.moments.iter().map(|m| s.grid.time(m.step)).collect(),
                error_mean: f.moments.iter().map(|m| m.error_mean.as_slice()).collect(),
                error_covariance: f.moments.iter().map(|m| mat_json(&m.error_cov)).collect(),
                reported_covariance: f.moments.iter().map(|m| mat_json(&m.reported)).collect(),
                // ∞ (P̂_ii = 0 < P_e,ii) is the string "inf": JSON has no infinity.
                max_sigma_ratio: pipeline::sigma_ratios_json(&f.summary.max_sigma_ratio),
            })
            .collect(),
    };
    let diverged = || -> Error {
        NumericalError::new(
            format!("analytic output of {}", s.name),
            "a value is NaN or infinite (the model diverges in double precision)",
        )
        .into()
    };
    // serde_json writes NaN and ±∞ as `null`: look for them before printing anything.
    let finite = serde_json::to_value(&doc).map_err(|_| diverged())?;
    if !all_finite(&finite) {
        return Err(diverged());
    }
    serde_json::to_string(&doc).map_err(|_| diverged())
}

/// An n × n row-major matrix as indented text rows.
fn fmt_mat(n: usize, a: &[f64], indent: &str) -> String {
    let mut out = String::new();
    for row in a.chunks(n.max(1)) {
        out.push_str(indent);
        for v in row {
            out.push_str(&format!("{v:>13.5e}"));
        }
        out.push('\n');
    }
    out
}

fn analytic_table(s: &Scenario, walk: &AnalyticWalk) -> String {
    let m = &s.model;
    let mut out = format!(
        "scenario {}: {}\n{} states, dt = {} s, {} steps ({} s){}\ndiscretization: {}\n",
        s.name,
        s.description,
        m.n(),
        s.grid.dt_s(),
        s.grid.steps(),
        s.grid.duration_s(),
        if m.is_time_varying() {
            format!(
                ", time-varying F ({} evaluation, {} substeps)",
                s.grid.evaluate().as_str(),
                s.grid.substeps()
            )
        } else {
            String::new()
        },
        walk.report.description
    );
    for note in &s.notes {
        out.push_str(&format!("  note: {note}\n"));
    }
    let n = m.n();
    out.push_str("Φ (first step):\n");
    out.push_str(&fmt_mat(n, &walk.first.phi, "  "));
    out.push_str("Qd (first step):\n");
    out.push_str(&fmt_mat(n, &walk.first.qd, "  "));
    out.push_str(&format!("\n{:>10} {:>12}", "step", "t [s]"));
    for st in m.states() {
        out.push_str(&format!(" {:>14}", format!("σ {} [{}]", st.name, st.unit)));
    }
    out.push('\n');
    for (k, (_, cov)) in &walk.side.checkpoints {
        out.push_str(&format!("{k:>10} {:>12.4}", s.grid.time(*k)));
        for i in 0..n {
            out.push_str(&format!(" {:>14.6e}", cov[i * n + i].max(0.0).sqrt()));
        }
        out.push('\n');
    }
    if !m.is_time_varying()
        && m.input().is_none()
        && let Ok(p) = truthsim::propagate::steady_state(m)
    {
        out.push_str("\nsteady state (continuous Lyapunov F P + P Fᵀ + G Q Gᵀ = 0), σ:");
        for i in 0..m.n() {
            out.push_str(&format!(" {:.6e}", p[(i, i)].max(0.0).sqrt()));
        }
        out.push('\n');
    }
    out
}

/// Progress hook of the engine: draws the bar and stops the run once Ctrl-C was pressed.
struct Bar(Progress);

/// Stop once Ctrl-C was pressed.
fn flow() -> Flow {
    if STOP.load(Ordering::Relaxed) {
        Flow::Stop
    } else {
        Flow::Continue
    }
}

impl Observer for Bar {
    fn on_start(&mut self, _total: u64) -> Flow {
        flow()
    }

    fn on_progress(&mut self, done: u64, _total: u64) -> Flow {
        self.0.set(done);
        flow()
    }
}

/// How long a phase may go on after the first Ctrl-C before the process ends anyway.
const STOP_GRACE: std::time::Duration = std::time::Duration::from_millis(1500);

/// The Ctrl-C (and SIGTERM) handler of every command. The first signal raises [`STOP`]: the
/// engine, the analytic walk and the merge stop at their next poll and the command finishes
/// what it has (a valid log marked `interrupted`, exit 130). A phase that does not poll — a
/// discretization, the acceptance tests, the log's last records — gets [`STOP_GRACE`]; then, as
/// on a second signal, the process ends with 130 after removing every unfinished log's
/// temporary file: what is left on disk is finished logs only.
pub fn install_ctrlc() {
    let _ = ctrlc::set_handler(|| {
        if STOP.swap(true, Ordering::SeqCst) {
            truthsim::log::exit_removing_unfinished(130);
        }
        let _ = std::thread::Builder::new()
            .name("truthsim-stop".into())
            .spawn(|| {
                std::thread::sleep(STOP_GRACE);
                eprintln!("interrupted: the running phase did not stop in time; no log written");
                truthsim::log::exit_removing_unfinished(130);
            });
    });
}

fn default_out(s: &Scenario) -> PathBuf {
    PathBuf::from(format!("{}.mcap", s.name))
}

/// `truthsim run`.
pub fn run(args: RunArgs) -> Outcome {
    let base = load(args.scenario.as_deref())?;
    let overrides = Overrides {
        runs: args.runs,
        seed: args.seed,
        duration_s: args.duration,
        keep_runs: args.keep_runs,
        alpha: args.alpha,
    };
    let s = overrides.apply(&base)?;
    let execution = pipeline::execution(args.threads)?;
    if args.replay_run.is_none() {
        pipeline::check_kept_runs(&s, args.keep_runs.is_some())?;
    }

    timing::mark("scenario loaded");
    let mut prepared = Prepared::new(s)?;
    if let Some(run) = args.replay_run {
        if args.shard.is_some() {
            return Err(
                InputError::at("--replay-run", "replays one run: no --shard with it").into(),
            );
        }
        return replay(&prepared, run);
    }
    match (&args.shard, args.shards) {
        (Some(text), shards) => {
            let spec = match parse_shard_arg(text).map_err(|r| InputError::at("--shard", r))? {
                ShardArg::Fixed(spec) => {
                    if shards.is_some_and(|k| k != spec.count) {
                        return Err(InputError::at(
                            "--shards",
                            format!(
                                "says {} shards, --shard {text} says {}",
                                shards.unwrap_or(0),
                                spec.count
                            ),
                        )
                        .into());
                    }
                    spec
                }
                ShardArg::Auto => shard_from_env(&|k| std::env::var(k).ok(), shards)?,
            };
            prepared = prepared.with_shard(spec, "--shard")?;
        }
        (None, Some(_)) => {
            return Err(InputError::at("--shards", "goes with --shard auto").into());
        }
        (None, None) => {}
    }
    let s = &prepared.scenario;
    let design = Design::of(s);
    let out = args.out.clone().unwrap_or_else(|| match prepared.shard() {
        Some(sh) => PathBuf::from(format!(
            "{}.shard-{}-of-{}.mcap",
            s.name, sh.index, sh.count
        )),
        None => default_out(s),
    });
    let mut log = pipeline::create_log(&prepared, &design, &out)?;

    // Once the run starts (so no note precedes an input error's one paragraph).
    for note in s.notes.iter().filter(|n| n.ends_with("every run is kept")) {
        eprintln!("note: {note}");
    }
    timing::mark("log created");
    let total = prepared
        .ensemble_settings(&[], truthsim::engine::Execution::Serial)
        .range_runs();
    let progress = Progress::new(total, args.quiet);
    let mut bar = Bar(progress);
    let run = prepared.run_logged(&mut log, &design, execution, &mut bar);
    bar.0.finish();
    let run = run?;
    let (result, report, filters) = (run.ensemble, run.report, run.filters);

    if result.interrupted {
        // Never clobber an existing log with a partial one: finish_log writes beside it.
        let target = pipeline::finish_log(log, &out, &result)?;
        let steps = if result.steps_completed < s.grid.steps() {
            format!(
                " over steps 0..={} of {}",
                result.steps_completed,
                s.grid.steps()
            )
        } else {
            String::new()
        };
        eprintln!(
            "interrupted: {} of {} runs finished{steps}; partial log (status `interrupted`) \
             written to {}",
            result.runs_completed,
            result.runs_requested,
            target.display()
        );
        return Err(Error::Interrupted);
    }

    let report = report.expect("a complete ensemble has its acceptance report");
    pipeline::finish_log(log, &out, &result)?;
    timing::mark("log finished");
    if !args.quiet {
        let shard = prepared.shard().map_or(String::new(), |sh| {
            format!(
                " (shard {} of {}: blocks {}…{} of the {}-run ensemble)",
                sh.index,
                sh.count,
                sh.blocks.start,
                sh.blocks.end - 1,
                s.ensemble.runs
            )
        });
        emit(&format!(
            "{} — {} runs{shard} × {} steps, seed {}, {}\n",
            s.name,
            result.runs_completed,
            s.grid.steps(),
            s.ensemble.seed,
            prepared.simulated_description()
        ));
        emit(&report.table());
        emit(&filter_block(s, &filters));
        emit(&format!("log: {}\n", out.display()));
    }
    let consistent = filters
        .iter()
        .all(|f| f.consistency.verdict == truthsim::filter::consistency::Consistency::Consistent);
    Ok(
        if !report.accepted() || (args.require_consistent_filter && !consistent) {
            1
        } else {
            0
        },
    )
}

/// One block per design filter: its consistency verdict, the NEES and NIS tests' extremes and
/// the analytic actual / reported σ (`docs/filters.md` §5).
fn filter_block(s: &truthsim::scenario::Scenario, filters: &[pipeline::FilterVerdicts]) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    for (d, f) in s.filters.iter().zip(filters) {
        let c = &f.consistency;
        let _ = writeln!(
            out,
            "\nfilter {} ({} states): {} (NEES at {} checkpoints, Holm at α = {}; the verdict is about the filter, not truthsim)",
            d.name,
            d.m_d(),
            c.verdict.as_str().to_uppercase(),
            c.nees.len(),
            s.acceptance.alpha
        );
        for (kind, tests) in [("NEES", &c.nees), ("NIS", &c.nis)] {
            if tests.is_empty() {
                continue;
            }
            let worst = tests
                .iter()
                .min_by(|a, b| a.p_value.total_cmp(&b.p_value))
                .expect("non-empty");
            let rejected = tests.iter().filter(|t| !t.passed).count();
            let (lo, hi) = tests.iter().fold((f64::MAX, f64::MIN), |(lo, hi), t| {
                (lo.min(t.mean / t.dof as f64), hi.max(t.mean / t.dof as f64))
            });
            let _ = writeln!(
                out,
                "  {kind}: {} tests, {rejected} rejected; mean / dof in [{lo:.3}, {hi:.3}]; smallest p {:.3e} at step {} (adj {:.3e})",
                tests.len(),
                worst.p_value,
                worst.step,
                worst.p_adjusted
            );
        }
        let ratios: Vec<String> = d
            .states
            .iter()
            .zip(&f.max_sigma_ratio)
            .map(|(st, r)| format!("{} {r:.3}", st.name))
            .collect();
        let _ = writeln!(
            out,
            "  largest actual σ / reported σ (analytic): {}",
            ratios.join(", ")
        );
    }
    out
}

/// `--replay-run I`: run I alone, printed as CSV `run,step,t,<states>[,<measurements>]`.
fn replay(p: &Prepared, run: u64) -> Outcome {
    let s = &p.scenario;
    if run >= s.ensemble.runs {
        return Err(InputError::at(
            "--replay-run",
            format!(
                "run {run} does not exist: the ensemble has runs 0..{}",
                s.ensemble.runs
            ),
        )
        .into());
    }
    let meas = s.model.measurement_names();
    let mut out = String::from("run,step,t");
    for name in s.model.state_names() {
        out.push(',');
        out.push_str(&name);
    }
    for name in meas {
        out.push(',');
        out.push_str(name);
    }
    // Each design filter's estimate: `<filter>.<state>_hat`.
    for d in &s.filters {
        for st in d.state_names() {
            out.push_str(&format!(",{}.{st}_hat", d.name));
        }
    }
    out.push('\n');
    p.replay_with_filters(run, &mut |k, x, y, x_hat| {
        out.push_str(&format!("{run},{k},{}", s.grid.time(k)));
        for v in x {
            out.push_str(&format!(",{v:e}"));
        }
        match y {
            Some(y) => {
                for v in y {
                    out.push_str(&format!(",{v:e}"));
                }
            }
            None => out.push_str(&",".repeat(meas.len())),
        }
        for v in x_hat {
            out.push_str(&format!(",{v:e}"));
        }
        out.push('\n');
        // Stream the rows out as they come: a long run's replay does not build up in memory.
        if out.len() > 1 << 16 {
            emit(&std::mem::take(&mut out));
        }
        Ok(())
    })?;
    emit(&out);
    Ok(0)
}

/// An observer that only stops the work once Ctrl-C was pressed.
struct StopOnCtrlC;

impl Observer for StopOnCtrlC {
    fn on_start(&mut self, _total: u64) -> Flow {
        flow()
    }

    fn on_progress(&mut self, _done: u64, _total: u64) -> Flow {
        flow()
    }
}

/// `truthsim merge`.
pub fn merge(args: MergeArgs) -> Outcome {
    let options = MergeOptions {
        allow_partial: args.allow_partial,
    };
    // Progress in shards folded.
    let mut bar = Bar(Progress::new(args.shards.len() as u64, args.quiet));
    let outcome = truthsim::shard::merge(&args.shards, &args.out, &options, &mut bar);
    bar.0.finish();
    let o = outcome?;
    if !args.quiet {
        emit(&format!(
            "{} — merged {} of {} shards: {} of {} runs{}\n",
            o.scenario,
            o.merged,
            o.shards,
            o.runs,
            o.runs_requested,
            if o.missing.is_empty() {
                String::new()
            } else {
                let m: Vec<String> = o
                    .missing
                    .iter()
                    .map(|r| format!("{}…{}", r.start, r.end - 1))
                    .collect();
                format!(" (PARTIAL: blocks {} missing)", m.join(", "))
            }
        ));
        emit(&o.report.table());
        emit(&format!("log: {}\n", o.out.display()));
    }
    Ok(if o.report.accepted() { 0 } else { 1 })
}

pub fn inspect(args: InspectArgs) -> Outcome {
    let log = RunLog::open(&args.log)?;
    emit(&log.summary());
    Ok(0)
}

pub fn plot(args: PlotArgs) -> Outcome {
    let log = RunLog::open(&args.log)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.log.with_extension("svg"));
    truthsim::plot::write_report(&log, &out)?;
    emit(&format!("{}\n", out.display()));
    Ok(0)
}

/// `truthsim trajectory KIND … --out FILE.csv`: the flags become the `trajectory` table of an
/// `ins_ned` block, built by the scenario's own rules; the file is written whole or not at all.
pub fn trajectory(args: TrajectoryArgs) -> Outcome {
    let value = |v: &str| -> String {
        if v.trim().parse::<f64>().is_ok() {
            v.trim().to_string()
        } else {
            toml_string(v)
        }
    };
    let mut keys = vec![format!("kind = {}", toml_string(&args.kind))];
    for (k, v) in [
        ("lat", &args.lat),
        ("lon", &args.lon),
        ("h", &args.h),
        ("roll", &args.roll),
        ("pitch", &args.pitch),
        ("yaw", &args.yaw),
        ("speed", &args.speed),
        ("heading", &args.heading),
        ("radius", &args.radius),
        ("rate", &args.rate),
        ("duration", &args.duration),
        ("dt", &args.dt),
    ] {
        if let Some(v) = v {
            keys.push(format!("{k} = {}", value(v)));
        }
    }
    if !args.legs.is_empty() {
        let mut legs = Vec::new();
        for (i, l) in args.legs.iter().enumerate() {
            let mut parts = l.split(',').map(str::trim);
            let kind = parts.next().unwrap_or_default();
            let Some(duration) = parts.next() else {
                return Err(InputError::at(
                    format!("--leg {l}"),
                    format!("leg {i} needs a kind and a duration, e.g. \"straight,240 s\""),
                )
                .into());
            };
            let mut leg = vec![
                format!("kind = {}", toml_string(kind)),
                format!("duration = {}", value(duration)),
            ];
            for p in parts {
                let Some((k, v)) = p.split_once('=') else {
                    return Err(InputError::at(
                        format!("--leg {l}"),
                        format!("{p:?} is not rate=… or radius=…"),
                    )
                    .into());
                };
                leg.push(format!("{} = {}", toml_string(k.trim()), value(v)));
            }
            legs.push(format!("{{ {} }}", leg.join(", ")));
        }
        keys.push(format!("legs = [{}]", legs.join(", ")));
    }
    let table = format!("{{ {} }}", keys.join(", "));
    let traj = scenario::builtin_trajectory(&table).map_err(|mut e| {
        // `trajectory.rate` → `--rate`, `trajectory.legs[1].rate` → `--leg 1: rate`.
        let k = e.key.strip_prefix("trajectory").unwrap_or(&e.key);
        e.key = match k.strip_prefix(".legs[") {
            Some(rest) => format!(
                "--leg {}",
                rest.replacen(']', ":", 1).replacen(":.", ": ", 1)
            ),
            None if k.is_empty() => String::new(),
            None => format!("--{}", k.trim_start_matches('.')),
        };
        e
    })?;
    let angles = if args.degrees {
        truthsim::ins::AngleUnit::Deg
    } else {
        truthsim::ins::AngleUnit::Rad
    };
    let tmp = args.out.with_extension("csv.partial");
    traj.write_csv(&tmp, angles)?;
    std::fs::rename(&tmp, &args.out)
        .map_err(|e| Error::io(format!("writing trajectory {}", args.out.display()), e))?;
    emit(&format!(
        "{}: {} rows, {} … {} s\n",
        args.out.display(),
        traj.samples().len(),
        traj.start_s(),
        traj.end_s()
    ));
    Ok(0)
}

/// `s` as a TOML basic string.
fn toml_string(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// `truthsim check FILE.mcap [--against S]` or `truthsim check --samples FILE --against S`.
pub fn check(args: CheckArgs) -> Outcome {
    let alpha = args
        .alpha
        .map(|a| pipeline::check_alpha(a).map_err(|r| InputError::at("--alpha", r)))
        .transpose()?;
    // Set when the log is a partial (interrupted) ensemble, to say so beside the verdict.
    let mut partial: Option<(u64, u64)> = None;
    // The significant digits of text samples (None: the states are doubles).
    let mut text_digits: Option<usize> = None;
    // A log's design filters, read back (None for --samples).
    let mut logged_filters: Option<(Vec<pipeline::FilterRun>, Vec<String>)> = None;
    let (prepared, ev, design) = match (&args.log, &args.samples) {
        (Some(_), Some(_)) => {
            return Err(
                InputError::at("--samples", "give either a log or --samples, not both").into(),
            );
        }
        (None, None) => {
            return Err(InputError::at(
                "check",
                "needs a log file, or --samples FILE --against SCENARIO",
            )
            .into());
        }
        (Some(path), None) => {
            let log = RunLog::open(path)?;
            if !log.missing_crcs.is_empty() && !args.allow_missing_crc {
                return Err(InputError::at(
                    "",
                    format!(
                        "has no CRC for {}: truthsim writes every CRC, so this log was changed \
                         after it was written and its numbers cannot be verified (check it anyway \
                         with --allow-missing-crc)",
                        log.missing_crcs.join(", ")
                    ),
                )
                .in_file(path.display().to_string())
                .into());
            }
            if log.status == Status::Interrupted {
                partial = Some((log.runs_completed, log.config.runs));
            }
            let shown = path.display().to_string();
            let base = match &args.against {
                Some(a) => Scenario::load(a)?,
                None => pipeline::attached_scenario(&log.attachments, &shown, "; use --against")?,
            };
            let what = if args.against.is_some() {
                "--against"
            } else {
                "scenario.toml"
            };
            let s = pipeline::scenario_for_log(&base, &log, what).map_err(|e| e.in_file(&shown))?;
            for note in s
                .notes
                .iter()
                .filter(|n| n.starts_with(pipeline::MEASUREMENTS_SKIPPED))
            {
                eprintln!("note: {note}");
            }
            let prepared = Prepared::new(s)?;
            let ev = Evidence::from_log(&log);
            if ev.checkpoints.is_empty() {
                return Err(InputError::at(
                    "/checkpoints/moments",
                    "the log has no checkpoint moments to check",
                )
                .in_file(&shown)
                .into());
            }
            let mut design = Design::of(&prepared.scenario);
            // The joint-in-time test runs on the steps the log says it ran on.
            if let Some(joint) = log
                .config
                .extra
                .get("joint_test_steps")
                .and_then(|t| serde_json::from_str::<Vec<usize>>(t).ok())
            {
                design.joint = joint;
            }
            if !prepared.scenario.filters.is_empty() {
                let (runs, missing) =
                    pipeline::filter_runs_from_log(&prepared.scenario, &design, &log)?;
                for name in &missing {
                    eprintln!(
                        "note: the log holds no checkpoint records of filter {name:?}: its verdicts are not re-run"
                    );
                }
                logged_filters = Some((runs, missing));
            }
            (prepared, ev, design)
        }
        (None, Some(samples)) => {
            let against = args.against.as_deref().ok_or_else(|| {
                InputError::at(
                    "--against",
                    "checking --samples needs the scenario they should follow",
                )
            })?;
            let prepared = Prepared::new(Scenario::load(against)?)?;
            let design = Design::of(&prepared.scenario);
            let read = truthsim::samples::read(samples, &prepared.scenario, &design.checkpoints)?;
            text_digits = read.digits;
            (prepared, read.evidence, design)
        }
    };
    let alpha = alpha.unwrap_or(prepared.scenario.acceptance.alpha);
    let mut input = prepared.acceptance_input(&ev, &design)?;
    // Samples written with fewer digits than a double carries: the exact-zero checks allow
    // their rounding, and the innovations x_{k+1} − Φ_k x_k — differences of nearly equal
    // numbers — are not compared with Qd below 15 digits.
    let mut config = acceptance::AcceptanceConfig::default();
    config.zero_rel_tol = config
        .zero_rel_tol
        .max(10.0 * truthsim::samples::relative_precision(text_digits));
    if let Some(d) = text_digits.filter(|&d| d < truthsim::samples::MIN_INNOVATION_DIGITS)
        && !input.innovations.is_empty()
    {
        input.innovations.clear();
        eprintln!(
            "note: one-step innovation tests skipped: the samples carry {d} significant digits, \
             the innovations x(k+1) − Φ x(k) need at least {} (write them \
             with %.17g or in shortest round-trip form)",
            truthsim::samples::MIN_INNOVATION_DIGITS
        );
    }
    timing::mark("check evaluated");
    // Only the filters the log holds, in scenario order.
    let mut checked = prepared.scenario.clone();
    let filters = match &logged_filters {
        Some((runs, missing)) => {
            checked.filters.retain(|d| !missing.contains(&d.name));
            pipeline::filter_verdicts(&checked, &design, ev.runs, runs, alpha)
        }
        None => {
            checked.filters.clear();
            Vec::new()
        }
    };
    let errors: Vec<acceptance::ErrorSet> = filters.iter().map(|f| f.errors.clone()).collect();
    let report = acceptance::try_evaluate_family(&input, &errors, alpha, &config)?;
    if args.json {
        let v = serde_json::to_value(&report).map_err(|e| {
            NumericalError::new(
                "the acceptance report",
                format!("cannot be written as JSON: {e}"),
            )
        })?;
        if !all_finite(&v) {
            return Err(NumericalError::new(
                "the acceptance report",
                "holds a NaN or infinite number, which JSON cannot carry",
            )
            .into());
        }
        let v = json!({
            "format": "truthsim.check/1",
            "scenario": prepared.scenario.name,
            "runs": ev.runs,
            "verdict": report.verdict.as_str(),
            "alpha": report.alpha,
            "report": v,
        });
        // A scenario's design filters, when it has any (the key is absent otherwise, as before).
        let mut v = v;
        if !filters.is_empty() {
            v["filters"] = pipeline::filters_json(&checked.filters, &filters);
        }
        emit(&format!("{v}\n"));
    } else {
        emit(&format!(
            "{} — checked {} runs against {}\n",
            prepared.scenario.name, ev.runs, prepared.scenario.source.origin
        ));
        if let Some((done, requested)) = partial {
            emit(&format!(
                "note: the log is interrupted ({done} of {requested} runs); the verdict is about \
                 the runs it holds\n"
            ));
        }
        emit(&report.table());
        emit(&filter_block(&checked, &filters));
    }
    Ok(if report.accepted() { 0 } else { 1 })
}
