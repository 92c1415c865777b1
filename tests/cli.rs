//! The `truthsim` binary end to end (`docs/cli.md`): exit codes and one-paragraph messages
//! for bad input, the analytic JSON, run/replay/inspect/plot, determinism, crash safety, check.
//!
//! Every test spawns the built binary in its own folder under the system temp dir (removed on
//! drop) and keeps runs small; statistical verdicts use α = 1e-3 on the scenarios' fixed seeds.

use std::collections::BTreeSet;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use faer::Mat;
use serde_json::Value;
use truthsim::discrete::{DiscreteModel, QdMethod};
use truthsim::log::{RunLog, Status};
use truthsim::pipeline::{self, Prepared};
use truthsim::propagate::propagate;
use truthsim::scenario::Scenario;

const BIN: &str = env!("CARGO_BIN_EXE_truthsim");

// ---------------------------------------------------------------------------------------------
// Harness
// ---------------------------------------------------------------------------------------------

/// A fresh folder under the system temp dir, removed with everything in it on drop.
pub(crate) struct TempDir(pub(crate) PathBuf);

impl TempDir {
    pub(crate) fn new(tag: &str) -> TempDir {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let k = COUNTER.fetch_add(1, Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("truthsim-cli-{}-{tag}-{k}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).expect("create a temp dir");
        TempDir(p)
    }

    pub(crate) fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }

    pub(crate) fn s(&self, name: &str) -> String {
        self.join(name).display().to_string()
    }

    /// Names of the entries of the folder (hidden ones included), sorted.
    pub(crate) fn entries(&self) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(&self.0)
            .expect("read the temp dir")
            .map(|e| {
                e.expect("dir entry")
                    .file_name()
                    .to_string_lossy()
                    .into_owned()
            })
            .collect();
        v.sort();
        v
    }

    /// Leftover temporary logs `.<name>.tmp-<pid>-<k>`.
    pub(crate) fn temp_logs(&self) -> Vec<String> {
        self.entries()
            .into_iter()
            .filter(|n| n.starts_with('.') && n.contains(".tmp-"))
            .collect()
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// What a finished process left.
#[derive(Debug)]
pub(crate) struct Out {
    /// `None` when a signal ended it.
    pub(crate) code: Option<i32>,
    pub(crate) stdout: String,
    pub(crate) stderr: String,
}

pub(crate) fn command(dir: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.args(args)
        .current_dir(dir)
        .env_remove("RUST_BACKTRACE")
        .stdin(Stdio::null());
    c
}

/// Runs `truthsim ARGS` in `dir` with RUST_BACKTRACE unset, stdout and stderr piped.
pub(crate) fn truthsim(dir: &Path, args: &[&str]) -> Out {
    finish_output(command(dir, args).output().expect("spawn truthsim"))
}

/// The same with RUST_BACKTRACE=1 (a panic would then print a backtrace).
fn truthsim_backtrace(dir: &Path, args: &[&str]) -> Out {
    let mut c = command(dir, args);
    c.env("RUST_BACKTRACE", "1");
    finish_output(c.output().expect("spawn truthsim"))
}

fn finish_output(o: std::process::Output) -> Out {
    Out {
        code: o.status.code(),
        stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

/// Asserts success (exit 0) and returns stdout.
pub(crate) fn ok(dir: &Path, args: &[&str]) -> String {
    let o = truthsim(dir, args);
    assert_eq!(
        o.code,
        Some(0),
        "truthsim {args:?} should succeed; stderr: {}",
        o.stderr
    );
    o.stdout
}

/// Bad input per `docs/cli.md` ("Errors and output files"): exit 2, nothing on stdout, one
/// paragraph (here: one line) on stderr that contains every needle, and no trace of a panic.
pub(crate) fn assert_input_error(o: &Out, args: &[&str], needles: &[&str]) {
    let ctx = format!("truthsim {args:?} → {o:?}");
    assert_eq!(o.code, Some(2), "exit code, {ctx}");
    assert!(o.stdout.is_empty(), "stdout must stay empty, {ctx}");
    let msg = o.stderr.trim_end();
    assert!(!msg.is_empty(), "an empty message, {ctx}");
    assert_eq!(msg.lines().count(), 1, "one paragraph, {ctx}");
    assert!(msg.starts_with("error: "), "{ctx}");
    for bad in ["panicked", "backtrace", "RUST_BACKTRACE", "internal error"] {
        assert!(!msg.contains(bad), "panic text {bad:?}, {ctx}");
    }
    for n in needles {
        assert!(msg.contains(n), "the message must name {n:?}, {ctx}");
    }
}

/// Spawns a long run with stdout/stderr piped (small outputs only) for the signal tests.
pub(crate) fn spawn(dir: &Path, args: &[&str]) -> Child {
    command(dir, args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn truthsim")
}

pub(crate) fn wait_timeout(mut child: Child, limit: Duration) -> Out {
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait for truthsim") {
            break s;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("truthsim did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut stdout = String::new();
    let mut stderr = String::new();
    if let Some(mut s) = child.stdout.take() {
        let _ = s.read_to_string(&mut stdout);
    }
    if let Some(mut s) = child.stderr.take() {
        let _ = s.read_to_string(&mut stderr);
    }
    Out {
        code: status.code(),
        stdout,
        stderr,
    }
}

pub(crate) fn signal(child: &Child, sig: &str) {
    let st = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .expect("run kill");
    assert!(st.success(), "kill {sig} failed");
}

/// Waits until the run has its temporary log open (it is past loading and discretizing).
pub(crate) fn wait_for_temp_log(dir: &TempDir, child: &mut Child) {
    let t0 = Instant::now();
    while dir.temp_logs().is_empty() {
        if let Some(s) = child.try_wait().expect("poll truthsim") {
            panic!("truthsim ended ({s}) before its temporary log appeared");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no temporary log after 60 s"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

pub(crate) fn manifest(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// A run long enough to be interrupted: Example 4.18 (10 000 steps) with many runs.
const LONG_RUNS: &str = "400000";

/// A small good log: the double integrator (100 steps), 300 runs, all kept.
fn good_log(dir: &TempDir, name: &str) -> PathBuf {
    let out = dir.s(name);
    ok(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            "300",
            "--keep-runs",
            "300",
            "--alpha",
            "0.001",
            "--quiet",
            "--out",
            &out,
        ],
    );
    PathBuf::from(out)
}

// ---------------------------------------------------------------------------------------------
// JSON helpers (bit-exact comparisons: serde_json round-trips f64 exactly)
// ---------------------------------------------------------------------------------------------

fn num(v: &Value, what: &str) -> f64 {
    v.as_f64()
        .unwrap_or_else(|| panic!("{what}: not a number: {v}"))
}

fn vec_of(v: &Value, what: &str) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("{what}: not an array: {v}"))
        .iter()
        .enumerate()
        .map(|(i, x)| num(x, &format!("{what}[{i}]")))
        .collect()
}

fn same_bits(a: &[f64], b: &[f64], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert_eq!(x.to_bits(), y.to_bits(), "{what}[{i}]: {x:e} vs {y:e}");
    }
}

fn mat_bits(v: &Value, m: &Mat<f64>, what: &str) {
    let rows = v
        .as_array()
        .unwrap_or_else(|| panic!("{what}: not an array of rows"));
    assert_eq!(rows.len(), m.nrows(), "{what}: rows");
    for (i, row) in rows.iter().enumerate() {
        let r = vec_of(row, &format!("{what}[{i}]"));
        assert_eq!(r.len(), m.ncols(), "{what}[{i}]: columns");
        let lib: Vec<f64> = (0..m.ncols()).map(|j| m[(i, j)]).collect();
        same_bits(&r, &lib, &format!("{what}[{i}]"));
    }
}

fn keys(v: &Value) -> BTreeSet<String> {
    v.as_object()
        .expect("a JSON object")
        .keys()
        .cloned()
        .collect()
}

fn key_set(ks: &[&str]) -> BTreeSet<String> {
    ks.iter().map(|k| k.to_string()).collect()
}

/// The single JSON object of a command's stdout (exactly one line).
fn one_json(stdout: &str, what: &str) -> Value {
    assert_eq!(
        stdout.lines().count(),
        1,
        "{what}: one JSON object on one line"
    );
    let v: Value = serde_json::from_str(stdout).unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(v.is_object(), "{what}: not an object");
    v
}

// ---------------------------------------------------------------------------------------------
// 1. Malformed scenarios
// ---------------------------------------------------------------------------------------------

/// `docs/cli.md`, `docs/scenario-format.md` §4: every malformed scenario is exit 2 with one
/// paragraph naming the file and the key, for both commands that read one, with and without
/// RUST_BACKTRACE, and leaves no file behind.
#[test]
fn every_bad_scenario_is_exit_2_naming_its_file_and_key() {
    let dir = TempDir::new("bad");
    let bad = manifest("tests/data/bad");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&bad)
        .expect("tests/data/bad")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    assert!(
        files.len() >= 58,
        "expected the 58 fixtures, found {}",
        files.len()
    );
    let out = dir.s("never.mcap");
    for f in &files {
        let text = std::fs::read_to_string(f).expect("read fixture");
        let key = text
            .lines()
            .find_map(|l| l.strip_prefix("# expect-key:"))
            .unwrap_or_else(|| panic!("{} has no `# expect-key:` line", f.display()))
            .trim()
            .to_string();
        let shown = f.display().to_string();
        let needles = [shown.as_str(), key.as_str()];
        let analytic = ["analytic", shown.as_str()];
        let run = ["run", shown.as_str(), "--runs", "4", "--out", out.as_str()];
        for args in [&analytic[..], &run[..]] {
            assert_input_error(&truthsim(&dir.0, args), args, &needles);
            assert_input_error(&truthsim_backtrace(&dir.0, args), args, &needles);
        }
    }
    assert!(dir.entries().is_empty(), "left behind: {:?}", dir.entries());
}

// ---------------------------------------------------------------------------------------------
// 2. Bad flags and bad logs
// ---------------------------------------------------------------------------------------------

/// `docs/cli.md`: every bad flag or unreadable log is exit 2 with a clear one-line message naming
/// the flag or file, never a panic, and no log is written by a refused run.
#[test]
fn bad_flags_and_bad_logs_are_exit_2_with_a_clear_message() {
    let dir = TempDir::new("flags");
    let good = good_log(&dir, "good.mcap");
    let good_s = good.display().to_string();
    let bytes = std::fs::read(&good).expect("read good log");
    std::fs::write(dir.join("trunc.mcap"), &bytes[..bytes.len() / 2]).expect("write");
    std::fs::write(dir.join("text.mcap"), "this is not an MCAP file\n").expect("write");
    std::fs::write(dir.join("empty.mcap"), b"").expect("write");
    std::fs::write(dir.join("bad.csv"), "a,b,c\n1,2,3\n").expect("write");
    std::fs::create_dir(dir.join("folder.mcap")).expect("mkdir");
    let (trunc, text, empty) = (dir.s("trunc.mcap"), dir.s("text.mcap"), dir.s("empty.mcap"));
    let (bad_csv, folder, missing) = (
        dir.s("bad.csv"),
        dir.s("folder.mcap"),
        dir.s("missing.mcap"),
    );
    let out = dir.s("refused.mcap");
    let o = out.as_str();
    let before = dir.entries();

    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (
            vec!["run", "--runs", "1", "--out", o],
            vec!["--runs", "at least 2"],
        ),
        (
            vec!["run", "--runs", "0", "--out", o],
            vec!["--runs", "at least 2"],
        ),
        (vec!["run", "--runs", "-3", "--out", o], vec!["--runs"]),
        (
            vec!["run", "--runs", "many", "--out", o],
            vec!["--runs", "many"],
        ),
        (
            vec!["run", "--threads", "0", "--out", o],
            vec!["--threads", ">= 1"],
        ),
        (
            vec!["run", "--threads", "5000", "--out", o],
            vec!["--threads", "5000"],
        ),
        (
            vec![
                "run",
                "--runs",
                "100000",
                "--keep-runs",
                "100000",
                "--out",
                o,
            ],
            vec!["--keep-runs", "log channels"],
        ),
        (
            vec!["run", "--alpha", "0", "--out", o],
            vec!["--alpha", "(0, 1)"],
        ),
        (
            vec!["run", "--alpha", "1.5", "--out", o],
            vec!["--alpha", "1.5"],
        ),
        (
            vec!["run", "--alpha", "-0.5", "--out", o],
            vec!["--alpha", "-0.5"],
        ),
        (vec!["run", "--alpha", "nan", "--out", o], vec!["--alpha"]),
        (
            vec!["run", "--duration", "0.015", "--out", o],
            vec!["--duration", "whole number of steps"],
        ),
        (
            vec!["run", "--duration", "-1", "--out", o],
            vec!["--duration", "> 0"],
        ),
        (
            vec!["run", "--duration", "0", "--out", o],
            vec!["--duration", "> 0"],
        ),
        (
            vec!["run", "--duration", "inf", "--out", o],
            vec!["--duration"],
        ),
        (vec!["run", "--seed", "-1", "--out", o], vec!["--seed"]),
        (
            vec!["run", "no_such_scenario", "--out", o],
            vec!["no_such_scenario", "built-in"],
        ),
        (
            vec!["run", "nowhere/missing.toml", "--out", o],
            vec!["nowhere/missing.toml", "no such scenario file"],
        ),
        (vec!["run", "--bogus"], vec!["--bogus"]),
        (
            vec!["run", "--replay-run", "5", "--runs", "3"],
            vec!["--replay-run", "5"],
        ),
        (
            vec!["run", "--runs", "2", "--out", folder.as_str()],
            vec!["folder.mcap", "not a file path"],
        ),
        (vec!["frobnicate"], vec!["frobnicate"]),
        (vec!["analytic"], vec!["<SCENARIO>"]),
        (
            vec!["analytic", "double_integrator", "--qd", "bogus"],
            vec!["--qd", "bogus"],
        ),
        (
            vec!["analytic", "no_such_scenario"],
            vec!["no_such_scenario"],
        ),
        (vec!["check"], vec!["check", "--samples"]),
        (vec!["check", "--samples", "x.csv"], vec!["--against"]),
        (
            vec!["check", &good_s, "--samples", &good_s],
            vec!["--samples"],
        ),
        (vec!["check", &good_s, "--alpha", "2"], vec!["--alpha"]),
        (
            vec!["check", &good_s, "--against", "no_such_scenario"],
            vec!["no_such_scenario"],
        ),
        (vec!["check", &text], vec!["text.mcap", "not an MCAP file"]),
        (
            vec!["check", &empty],
            vec!["empty.mcap", "not an MCAP file"],
        ),
        (vec!["check", &trunc], vec!["trunc.mcap", "truncated"]),
        (
            vec!["check", &missing],
            vec!["missing.mcap", "cannot be read"],
        ),
        (vec!["check", &folder], vec!["folder.mcap"]),
        (
            vec![
                "check",
                "--samples",
                &missing,
                "--against",
                "double_integrator",
            ],
            vec!["missing.mcap"],
        ),
        (
            vec![
                "check",
                "--samples",
                &bad_csv,
                "--against",
                "double_integrator",
            ],
            vec!["bad.csv", "run"],
        ),
        (
            vec![
                "check",
                "--samples",
                &trunc,
                "--against",
                "double_integrator",
            ],
            vec!["trunc.mcap", "truncated"],
        ),
        (
            vec!["inspect", &text],
            vec!["text.mcap", "not an MCAP file"],
        ),
        (vec!["inspect", &trunc], vec!["trunc.mcap", "truncated"]),
        (vec!["plot", &trunc], vec!["trunc.mcap", "truncated"]),
        (vec!["plot", &missing], vec!["missing.mcap"]),
    ];
    for (args, needles) in &cases {
        assert_input_error(&truthsim(&dir.0, args), args, needles);
        assert_input_error(&truthsim_backtrace(&dir.0, args), args, needles);
    }
    assert_eq!(dir.entries(), before, "a refused command wrote a file");
}

/// A time-varying run of any length streams through time: Example 4.18 over 9e8 steps (what
/// would once have needed about 2 TB of per-step matrices) starts, keeps its memory far below
/// 200 MB while it runs, and stops on Ctrl-C with exit 130 and a valid interrupted log that
/// covers a prefix of the steps (`docs/cli.md`).
#[test]
fn a_very_long_time_varying_run_streams_in_bounded_memory() {
    let dir = TempDir::new("steps");
    let out = dir.s("long.mcap");
    let args = [
        "run",
        "ex4_18_raw",
        "--duration",
        "9000000",
        "--runs",
        "300",
        "--keep-runs",
        "0",
        "--out",
        out.as_str(),
    ];
    let mut child = spawn(&dir.0, &args);
    wait_for_temp_log(&dir, &mut child);
    std::thread::sleep(Duration::from_millis(1500));
    let status =
        std::fs::read_to_string(format!("/proc/{}/status", child.id())).unwrap_or_default();
    if let Some(kib) = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<u64>().ok())
    {
        assert!(kib < 200 * 1024, "resident {kib} KiB while streaming");
    }
    signal(&child, "-INT");
    let started = std::time::Instant::now();
    let o = wait_timeout(child, Duration::from_secs(60));
    assert_eq!(o.code, Some(130), "{o:?}");
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "{:?}",
        started.elapsed()
    );
    let log = RunLog::open(&out).expect("an interrupted log is a valid log");
    assert_eq!(log.status, Status::Interrupted);
    let through = log.steps_completed.expect("a time prefix of the steps");
    assert!(through > 0 && through < log.config.steps, "{through}");
    assert!(log.ensemble.iter().all(|m| m.step as u64 <= through));
}

/// Help and version are not errors: exit 0 on stdout.
#[test]
fn help_and_version_exit_0() {
    let dir = TempDir::new("help");
    let help = ok(&dir.0, &["--help"]);
    for cmd in ["run", "check", "analytic", "inspect", "plot", "scenarios"] {
        assert!(help.contains(cmd), "--help lists {cmd}");
    }
    assert!(ok(&dir.0, &["run", "--help"]).contains("--replay-run"));
    assert!(ok(&dir.0, &["--version"]).contains(env!("CARGO_PKG_VERSION")));
}

// ---------------------------------------------------------------------------------------------
// 3. analytic --json
// ---------------------------------------------------------------------------------------------

/// `docs/cli.md` ("analytic --json"): for every built-in scenario, exactly the documented keys
/// and shapes, and every value equal to the library's (exact discretization, `propagate`) to the
/// last bit.
#[test]
fn analytic_json_matches_the_spec_and_the_library_bit_for_bit() {
    let dir = TempDir::new("analytic");
    let listed: Vec<String> = ok(&dir.0, &["scenarios"])
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect();
    let lib: Vec<String> = truthsim::scenario::builtin_names()
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    assert_eq!(listed, lib, "`truthsim scenarios` lists the built-ins");
    let (mut with_h, mut without_h, mut varying) = (0, 0, 0);
    for name in &listed {
        let text = ok(&dir.0, &["analytic", name, "--json"]);
        assert!(
            text.starts_with("{\"format\":\"truthsim.analytic/1\","),
            "{name}: the keys come in the order of docs/cli.md, `format` first"
        );
        let v = one_json(&text, name);
        let s = Scenario::load(name).expect("built-in loads");
        let p = Prepared::new(s.clone()).expect("built-in prepares");
        let m = &s.model;
        let n = m.n();
        assert_eq!(
            keys(&v),
            key_set(&[
                "format",
                "scenario",
                "states",
                "dt",
                "time_varying",
                "model",
                "phi",
                "qd",
                "times",
                "mean",
                "covariance",
                "filters"
            ]),
            "{name}: top-level keys"
        );
        assert_eq!(
            v["filters"].as_array().map(Vec::len),
            Some(s.filters.len()),
            "{name}: one entry per [[filter]]"
        );
        assert_eq!(v["format"], "truthsim.analytic/1");
        assert_eq!(v["scenario"], s.name.as_str());
        let states: Vec<String> = v["states"]
            .as_array()
            .expect("states")
            .iter()
            .map(|x| x.as_str().expect("state name").to_string())
            .collect();
        assert_eq!(states, m.state_names(), "{name}: states");
        same_bits(&[num(&v["dt"], "dt")], &[s.grid.dt_s()], "dt");
        assert_eq!(
            v["time_varying"],
            m.is_time_varying(),
            "{name}: time_varying"
        );
        varying += usize::from(m.is_time_varying());

        let model = &v["model"];
        assert_eq!(
            keys(model),
            key_set(&["F", "G", "Q", "H", "R", "P0", "x0_mean"]),
            "{name}: model keys"
        );
        mat_bits(&model["F"], &m.f_at(0.0), &format!("{name} F"));
        mat_bits(&model["G"], m.g(), &format!("{name} G"));
        mat_bits(&model["Q"], m.q(), &format!("{name} Q"));
        mat_bits(&model["P0"], m.p0(), &format!("{name} P0"));
        same_bits(
            &vec_of(&model["x0_mean"], "x0_mean"),
            m.x0_mean(),
            "x0_mean",
        );
        match (m.h(), m.r()) {
            (Some(h), Some(r)) => {
                with_h += 1;
                mat_bits(&model["H"], h, &format!("{name} H"));
                mat_bits(&model["R"], r, &format!("{name} R"));
            }
            _ => {
                without_h += 1;
                assert_eq!(
                    model["H"],
                    Value::Array(vec![]),
                    "{name}: H without measurement"
                );
                assert_eq!(
                    model["R"],
                    Value::Array(vec![]),
                    "{name}: R without measurement"
                );
            }
        }
        mat_bits(&v["phi"], &p.dm().step(0).phi, &format!("{name} phi"));
        mat_bits(&v["qd"], &p.dm().step(0).qd, &format!("{name} qd"));

        let steps = pipeline::recorded_steps(s.grid.steps(), s.record_every);
        let times = vec_of(&v["times"], "times");
        let lib_times: Vec<f64> = steps.iter().map(|&k| s.grid.time(k)).collect();
        same_bits(&times, &lib_times, &format!("{name} times"));
        assert_eq!(times[0], 0.0, "{name}: times start at 0");
        assert!(
            times.windows(2).all(|w| w[0] < w[1]),
            "{name}: times increase"
        );
        same_bits(
            &times[times.len() - 1..],
            &[s.grid.time(s.grid.steps())],
            "last time",
        );
        let mean = v["mean"].as_array().expect("mean");
        let cov = v["covariance"].as_array().expect("covariance");
        assert_eq!(mean.len(), steps.len(), "{name}: one mean per time");
        assert_eq!(cov.len(), steps.len(), "{name}: one covariance per time");
        for (i, &k) in steps.iter().enumerate() {
            let mu = vec_of(&mean[i], "mean");
            assert_eq!(mu.len(), n);
            same_bits(
                &mu,
                &p.analytic().mean[k],
                &format!("{name} mean at step {k}"),
            );
            mat_bits(
                &cov[i],
                &p.analytic().cov[k],
                &format!("{name} P at step {k}"),
            );
        }
    }
    assert!(
        with_h > 0 && without_h > 0 && varying > 0,
        "the built-ins cover H/no H/time-varying"
    );
}

/// The discretization audit on Examples 4.21–4.23: the first-order Qd is the book's wrong
/// diag(0, q·T); exact (and Taylor, exact for a nilpotent F) give q·[[T³/3, T²/2], [T²/2, T]].
#[test]
fn analytic_qd_methods_on_the_double_integrator() {
    let dir = TempDir::new("qd");
    let s = Scenario::load("double_integrator").expect("built-in");
    let q = 1e-2;
    let expect_exact = [[q / 3.0, q / 2.0], [q / 2.0, q]];
    for (method, flag) in [
        (QdMethod::Exact, "exact"),
        (QdMethod::Taylor, "taylor"),
        (QdMethod::FirstOrder, "first-order"),
    ] {
        let v = one_json(
            &ok(
                &dir.0,
                &["analytic", "double_integrator", "--json", "--qd", flag],
            ),
            flag,
        );
        let phi: Vec<Vec<f64>> = v["phi"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| vec_of(r, "phi"))
            .collect();
        assert_eq!(phi, vec![vec![1.0, 1.0], vec![0.0, 1.0]], "{flag}: Φ");
        let qd: Vec<Vec<f64>> = v["qd"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| vec_of(r, "qd"))
            .collect();
        if method == QdMethod::FirstOrder {
            assert_eq!(
                qd,
                vec![vec![0.0, 0.0], vec![0.0, q]],
                "first-order Qd = G Q Gᵀ T"
            );
        } else {
            for i in 0..2 {
                for j in 0..2 {
                    let e = expect_exact[i][j];
                    assert!(
                        (qd[i][j] - e).abs() <= 4.0 * f64::EPSILON * e,
                        "{flag}: Qd[{i}][{j}] = {:e}, expected {e:e}",
                        qd[i][j]
                    );
                }
            }
        }
        // The propagated moments follow the chosen Qd, bit for bit with the library.
        let dm = DiscreteModel::new(&s.model, &s.grid, method).expect("discretize");
        let an = propagate(&s.model, &s.grid, &dm);
        let steps = pipeline::recorded_steps(s.grid.steps(), s.record_every);
        let cov = v["covariance"].as_array().unwrap();
        for (i, &k) in steps.iter().enumerate() {
            mat_bits(&cov[i], &an.cov[k], &format!("{flag} P at step {k}"));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 4. run, inspect, plot, replay, determinism
// ---------------------------------------------------------------------------------------------

fn status_line(inspect: &str) -> &str {
    inspect
        .lines()
        .find(|l| l.trim_start().starts_with("status"))
        .expect("inspect prints a status line")
}

/// Parses a `--replay-run` CSV: (run, step, t, x, y) per row, with y empty off the measurement
/// epochs.
/// One CSV row of `--replay-run`: (run, step, t, x, y).
type ReplayRow = (u64, u64, f64, Vec<f64>, Vec<f64>);

fn parse_replay(csv: &str, n: usize, m: usize) -> Vec<ReplayRow> {
    let mut lines = csv.lines();
    let header = lines.next().expect("a header");
    assert_eq!(header.split(',').count(), 3 + n + m, "header {header}");
    assert!(header.starts_with("run,step,t,"));
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 3 + n + m, "row {l}");
            let x = f[3..3 + n]
                .iter()
                .map(|v| v.parse().expect("state"))
                .collect();
            let y = f[3 + n..]
                .iter()
                .filter(|v| !v.is_empty())
                .map(|v| v.parse().expect("measurement"))
                .collect();
            (
                f[0].parse().expect("run"),
                f[1].parse().expect("step"),
                f[2].parse().expect("t"),
                x,
                y,
            )
        })
        .collect()
}

/// `--replay-run i` prints exactly the trajectory (and measurements) run i has in the log.
fn assert_replay_matches_log(dir: &TempDir, log: &RunLog, flags: &[&str], runs: &[u64]) {
    let (n, m) = (log.config.n(), log.config.m());
    for &i in runs {
        let istr = i.to_string();
        let mut args = flags.to_vec();
        args.extend(["--replay-run", istr.as_str()]);
        let rows = parse_replay(&ok(&dir.0, &args), n, m);
        let kept = log
            .runs
            .iter()
            .find(|r| r.run == i)
            .unwrap_or_else(|| panic!("run {i} is kept in the log"));
        // The log keeps the recorded epochs and the measurement epochs; replay prints all.
        assert_eq!(
            rows.len() as u64,
            log.config.steps + 1,
            "run {i}: replay epochs"
        );
        let logged: Vec<&ReplayRow> = kept
            .states
            .iter()
            .map(|st| &rows[st.step as usize])
            .collect();
        for ((run, step, t, x, y), st) in logged.into_iter().zip(&kept.states) {
            assert_eq!((*run, *step), (i, st.step));
            same_bits(&[*t], &[st.t], &format!("run {i} t at step {step}"));
            same_bits(x, &st.x, &format!("run {i} x at step {step}"));
            same_bits(
                y,
                st.y.as_deref().unwrap_or(&[]),
                &format!("run {i} y at step {step}"),
            );
        }
    }
}

/// A correct scenario: exit 0, a complete log, `inspect` says so, `plot` writes an SVG, and
/// `--replay-run i` equals run i of the log bit for bit (first block, block edges, last run).
#[test]
fn run_writes_a_complete_log_that_replay_reproduces() {
    let dir = TempDir::new("run");
    let log_path = good_log(&dir, "dbl.mcap");
    let log = RunLog::open(&log_path).expect("the log reads back");
    assert_eq!(log.status, Status::Complete);
    assert_eq!(
        (log.runs_completed, log.config.runs, log.config.seed),
        (300, 300, 421)
    );
    assert_eq!(log.runs.len(), 300);
    assert_eq!(
        log.acceptance_summary.as_ref().expect("acceptance").verdict,
        "accepted"
    );
    let inspect = ok(&dir.0, &["inspect", &log_path.display().to_string()]);
    let status = status_line(&inspect);
    assert!(
        status.contains("complete") && !status.contains("interrupted"),
        "{status}"
    );
    let svg = dir.s("report.svg");
    ok(
        &dir.0,
        &["plot", &log_path.display().to_string(), "--out", &svg],
    );
    let svg_text = std::fs::read_to_string(&svg).expect("the SVG exists");
    assert!(svg_text.contains("<svg") && svg_text.trim_end().ends_with("</svg>"));
    assert_replay_matches_log(
        &dir,
        &log,
        &["run", "double_integrator", "--runs", "300"],
        &[0, 1, 255, 256, 299],
    );

    // With a measurement model (Example 4.18: y_p every 100 steps) and overridden duration.
    let out = dir.s("ins.mcap");
    let flags = ["run", "ex4_18_ins_1d", "--runs", "64", "--duration", "3"];
    let mut args = flags.to_vec();
    args.extend([
        "--keep-runs",
        "3",
        "--alpha",
        "0.001",
        "--quiet",
        "--out",
        &out,
    ]);
    ok(&dir.0, &args);
    let log = RunLog::open(&out).expect("the log reads back");
    assert_eq!(log.config.steps, 300);
    assert!(
        log.runs[0].states.iter().any(|s| s.y.is_some()),
        "y is logged"
    );
    assert_replay_matches_log(&dir, &log, &flags, &[0, 2]);
}

/// `run` without a scenario runs the default (Example 4.18) into `<name>.mcap` in the folder.
#[test]
fn run_without_arguments_uses_the_default_scenario_and_path() {
    let dir = TempDir::new("default");
    ok(
        &dir.0,
        &[
            "run",
            "--runs",
            "16",
            "--duration",
            "1",
            "--alpha",
            "0.001",
            "--quiet",
        ],
    );
    assert_eq!(dir.entries(), vec!["ex4_18_ins_1d.mcap".to_string()]);
    let log = RunLog::open(dir.join("ex4_18_ins_1d.mcap")).expect("read");
    assert_eq!(
        (log.config.scenario.as_str(), log.status),
        ("ex4_18_ins_1d", Status::Complete)
    );
}

/// `docs/reproducibility.md`: the same seed gives a byte-identical log (hence identical
/// statistics) at 1 and 2 threads; another seed gives another log. 600 runs = 3 reduction
/// blocks, so threads matter.
#[test]
fn same_seed_same_bytes_for_any_thread_count() {
    let dir = TempDir::new("threads");
    let base = [
        "run",
        "ex4_18_ins_1d",
        "--runs",
        "600",
        "--duration",
        "5",
        "--alpha",
        "0.001",
    ];
    let run = |threads: &str, seed: Option<&str>, name: &str| -> (Vec<u8>, String) {
        let out = dir.s(name);
        let mut args = base.to_vec();
        args.extend(["--threads", threads, "--out", &out]);
        if let Some(s) = seed {
            args.extend(["--seed", s]);
        }
        let stdout = ok(&dir.0, &args);
        let table: String = stdout
            .lines()
            .filter(|l| !l.starts_with("log: "))
            .collect::<Vec<_>>()
            .join("\n");
        (std::fs::read(&out).expect("log"), table)
    };
    let (one, table1) = run("1", None, "t1.mcap");
    let (two, table2) = run("2", None, "t2.mcap");
    assert!(one == two, "--threads 1 and 2 wrote different logs");
    assert_eq!(table1, table2, "the printed statistics differ");
    let (other, _) = run("2", Some("7"), "seed7.mcap");
    assert!(one != other, "another seed wrote the same log");
    let a = RunLog::open(dir.join("t1.mcap")).expect("read");
    let b = RunLog::open(dir.join("seed7.mcap")).expect("read");
    assert_eq!(b.config.seed, 7);
    assert_ne!(
        a.ensemble[1].mean, b.ensemble[1].mean,
        "another seed, same moments"
    );
}

/// Without a terminal nothing but the summary appears (no progress bar on stderr); `--quiet`
/// prints nothing at all.
#[test]
fn no_progress_bar_without_a_terminal() {
    let dir = TempDir::new("notty");
    let out = dir.s("a.mcap");
    let o = truthsim(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            "300",
            "--alpha",
            "0.001",
            "--out",
            &out,
        ],
    );
    assert_eq!(o.code, Some(0), "{o:?}");
    assert_eq!(
        o.stderr, "",
        "stderr must be empty when it is not a terminal"
    );
    assert!(o.stdout.contains("acceptance: ACCEPTED"), "{}", o.stdout);
    assert!(
        o.stdout.trim_end().ends_with(&format!("log: {out}")),
        "{}",
        o.stdout
    );
    let o = truthsim(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            "300",
            "--alpha",
            "0.001",
            "--quiet",
            "--out",
            &out,
        ],
    );
    assert_eq!(
        (o.code, o.stdout.as_str(), o.stderr.as_str()),
        (Some(0), "", "")
    );
}

// ---------------------------------------------------------------------------------------------
// 5. Crash safety
// ---------------------------------------------------------------------------------------------

fn long_run_args(out: &str) -> Vec<&str> {
    vec!["run", "ex4_18_ins_1d", "--runs", LONG_RUNS, "--out", out]
}

/// Interrupts a long run once it is simulating; returns what it printed.
fn interrupt_long_run(dir: &TempDir, out: &str) -> Out {
    let mut child = spawn(&dir.0, &long_run_args(out));
    wait_for_temp_log(dir, &mut child);
    std::thread::sleep(Duration::from_millis(1500));
    signal(&child, "-INT");
    wait_timeout(child, Duration::from_secs(120))
}

fn assert_interrupted_log(path: &Path) {
    let log = RunLog::open(path).expect("an interrupted log is a valid log");
    assert_eq!(log.status, Status::Interrupted);
    assert_eq!(log.config.runs, LONG_RUNS.parse::<u64>().unwrap());
    assert!(
        log.runs_completed < log.config.runs,
        "{} runs",
        log.runs_completed
    );
    assert!(
        log.acceptance_summary.is_none(),
        "no verdict on a partial ensemble"
    );
}

/// `docs/cli.md` ("Exit codes"): Ctrl-C ends with exit 130 and a valid log marked `interrupted`.
#[test]
fn sigint_gives_exit_130_and_an_interrupted_log() {
    let dir = TempDir::new("sigint");
    let out = dir.s("long.mcap");
    let o = interrupt_long_run(&dir, &out);
    assert_eq!(o.code, Some(130), "{o:?}");
    assert!(
        o.stderr.contains("interrupted") && o.stderr.contains(&out),
        "{}",
        o.stderr
    );
    assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
    assert_interrupted_log(Path::new(&out));
    let inspect = ok(&dir.0, &["inspect", &out]);
    assert!(status_line(&inspect).contains("interrupted"), "{inspect}");
    assert_eq!(
        dir.entries(),
        vec!["long.mcap".to_string()],
        "no temporary file is left"
    );
    // `check` judges the runs the partial log holds and says that it is partial; a log that
    // holds no finished run is bad input for it.
    let o = truthsim(&dir.0, &["check", &out, "--alpha", "0.001"]);
    let done = RunLog::open(&out).expect("read").runs_completed;
    if done >= 2 {
        assert!(matches!(o.code, Some(0 | 1)), "{o:?}");
        assert!(
            o.stdout.contains("note: the log is interrupted"),
            "{}",
            o.stdout
        );
    } else {
        assert_input_error(&o, &["check", &out], &["long.mcap"]);
    }
}

/// `docs/cli.md`: an interrupted run does not clobber an existing log; it writes
/// `<stem>.interrupted.mcap` beside it.
#[test]
fn sigint_keeps_an_existing_log_and_writes_beside_it() {
    let dir = TempDir::new("sigint-existing");
    let good = good_log(&dir, "out.mcap");
    let before = std::fs::read(&good).expect("read");
    let out = good.display().to_string();
    let o = interrupt_long_run(&dir, &out);
    assert_eq!(o.code, Some(130), "{o:?}");
    let beside = dir.join("out.interrupted.mcap");
    assert!(
        o.stderr.contains(&beside.display().to_string()),
        "{}",
        o.stderr
    );
    assert!(
        std::fs::read(&good).expect("read") == before,
        "the good log changed"
    );
    assert_interrupted_log(&beside);
    assert!(dir.temp_logs().is_empty(), "left: {:?}", dir.temp_logs());
}

/// `docs/log-format.md` ("Crash safety"): a killed run (SIGKILL, no chance to clean up) never
/// leaves a file at --out, let alone one claiming `complete`, and an existing log stays byte for
/// byte. What it does leave is its temporary sibling `.<name>.tmp-<pid>-<k>`, which no reader
/// takes for a log.
#[test]
fn sigkill_leaves_no_log_claiming_complete() {
    let dir = TempDir::new("sigkill");
    // (1) No log there before: none after.
    let fresh = dir.s("fresh.mcap");
    let mut child = spawn(&dir.0, &long_run_args(&fresh));
    wait_for_temp_log(&dir, &mut child);
    std::thread::sleep(Duration::from_millis(500));
    signal(&child, "-KILL");
    let o = wait_timeout(child, Duration::from_secs(30));
    assert_eq!(o.code, None, "ended by a signal");
    assert!(
        !Path::new(&fresh).exists(),
        "a killed run left a file at --out"
    );
    let leftovers = dir.temp_logs();
    assert_eq!(leftovers.len(), 1, "{leftovers:?}");
    let tmp = dir.s(&leftovers[0]);
    let o = truthsim(&dir.0, &["inspect", &tmp]);
    assert_input_error(&o, &["inspect", &tmp], &["truncated or was never finished"]);
    std::fs::remove_file(&tmp).expect("remove the leftover");

    // (2) A good log there before: untouched.
    let good = good_log(&dir, "good.mcap");
    let before = std::fs::read(&good).expect("read");
    let mut child = spawn(&dir.0, &long_run_args(&good.display().to_string()));
    wait_for_temp_log(&dir, &mut child);
    std::thread::sleep(Duration::from_millis(500));
    signal(&child, "-KILL");
    let o = wait_timeout(child, Duration::from_secs(30));
    assert_eq!(o.code, None);
    assert!(
        std::fs::read(&good).expect("read") == before,
        "the good log changed"
    );
    assert_eq!(RunLog::open(&good).expect("read").status, Status::Complete);
    let names = dir.entries();
    assert!(
        names
            .iter()
            .all(|n| n == "good.mcap" || n.starts_with(".good.mcap.tmp-")),
        "{names:?}"
    );
}

/// `docs/cli.md`: a run that fails — bad input (2) or a runtime failure (3, here a model whose
/// covariance overflows, caught when the log refuses ∞) — never clobbers an existing log and
/// removes its temporary file.
#[test]
fn a_failing_run_never_clobbers_an_existing_log() {
    let dir = TempDir::new("failing");
    let good = good_log(&dir, "good.mcap");
    let g = good.display().to_string();
    let before = std::fs::read(&good).expect("read");
    let diverges = dir.join("diverges.toml");
    std::fs::write(
        &diverges,
        "name = \"diverges\"\n[time]\ndt_s = 1.0\nduration_s = 1000.0\n[model]\nstates = [\"x\"]\n\
         F = [[0.8]]\nG = [[1.0]]\nQ = [[1.0]]\nP0 = [[1.0]]\n[ensemble]\nruns = 10\nseed = 1\n",
    )
    .expect("write");
    let d = diverges.display().to_string();
    let bad = manifest("tests/data/bad/dt_zero.toml")
        .display()
        .to_string();
    for (args, code) in [
        (vec!["run", "--runs", "1", "--out", &g], 2),
        (vec!["run", &bad, "--out", &g], 2),
        (
            vec!["run", "double_integrator", "--duration", "0.5", "--out", &g],
            2,
        ),
        (vec!["run", &d, "--out", &g], 3),
    ] {
        let o = truthsim(&dir.0, &args);
        assert_eq!(o.code, Some(code), "{args:?}: {o:?}");
        assert_eq!(o.stderr.trim_end().lines().count(), 1, "{o:?}");
        assert!(!o.stderr.contains("panicked"), "{o:?}");
        assert!(
            std::fs::read(&good).expect("read") == before,
            "{args:?} changed the log"
        );
    }
    // The analytic side alone diverges too: a runtime failure, and no `null` in the JSON.
    let o = truthsim(&dir.0, &["analytic", &d, "--json"]);
    assert_eq!(o.code, Some(3), "{o:?}");
    assert!(
        o.stdout.is_empty() && o.stderr.contains("NaN or infinite"),
        "{o:?}"
    );
    let mut names = dir.entries();
    names.retain(|n| n != "diverges.toml");
    assert_eq!(names, vec!["good.mcap".to_string()]);
}

// ---------------------------------------------------------------------------------------------
// 6. check
// ---------------------------------------------------------------------------------------------

/// The double integrator with 4× the noise PSD: same states and grid, wrong noise.
fn wrong_noise_scenario(dir: &TempDir) -> String {
    let text = truthsim::scenario::builtin_text("double_integrator").expect("built-in");
    let wrong = text
        .replace(
            "name = \"double_integrator\"",
            "name = \"double_integrator_4q\"",
        )
        .replacen("Q  = [[0.01]]", "Q  = [[0.04]]", 1);
    assert_ne!(wrong, text);
    let path = dir.join("wrong_noise.toml");
    std::fs::write(&path, wrong).expect("write");
    path.display().to_string()
}

/// `check` re-runs the tests from the log alone: its own scenario accepts (with exactly the
/// results `run` logged), a wrong-noise scenario rejects (exit 1), other states are exit 2;
/// `--json` is one object with the verdict, α and every test.
#[test]
fn check_a_log_against_right_wrong_and_incompatible_scenarios() {
    let dir = TempDir::new("check");
    let log_path = good_log(&dir, "dbl.mcap");
    let l = log_path.display().to_string();
    let wrong = wrong_noise_scenario(&dir);

    let text = ok(&dir.0, &["check", &l, "--alpha", "0.001"]);
    assert!(text.contains("ACCEPTED"), "{text}");
    let o = truthsim(
        &dir.0,
        &["check", &l, "--against", &wrong, "--alpha", "0.001"],
    );
    assert_eq!(o.code, Some(1), "a 4× noise model must be rejected: {o:?}");
    assert!(o.stdout.contains("REJECTED"), "{}", o.stdout);
    let args = ["check", l.as_str(), "--against", "ex4_18_ins_1d"];
    assert_input_error(
        &truthsim(&dir.0, &args),
        &args,
        &["dbl.mcap", "--against", "states"],
    );

    let v = one_json(
        &ok(&dir.0, &["check", &l, "--json", "--alpha", "0.001"]),
        "check --json",
    );
    assert_eq!(v["verdict"], "accepted");
    assert_eq!(num(&v["alpha"], "alpha"), 0.001);
    assert_eq!(v["runs"], 300);
    let tests = v["report"]["tests"].as_array().expect("report.tests");
    let log = RunLog::open(&log_path).expect("read");
    assert_eq!(
        tests.len(),
        log.acceptance.len(),
        "the same tests as the run logged"
    );
    for (t, r) in tests.iter().zip(&log.acceptance) {
        for k in ["test", "state", "step", "statistic", "p_value", "passed"] {
            assert!(t.get(k).is_some(), "test without {k}: {t}");
        }
        assert_eq!(t["test"].as_str(), Some(r.test.as_str()));
        assert_eq!(t["state"].as_i64(), Some(r.state));
        assert_eq!(t["step"].as_u64(), Some(r.step));
        assert_eq!(t["passed"].as_bool(), Some(r.passed));
        let what = format!("{} state {} step {}", r.test, r.state, r.step);
        same_bits(
            &[
                num(&t["statistic"], "statistic"),
                num(&t["p_value"], "p_value"),
            ],
            &[r.statistic, r.p_value],
            &what,
        );
    }
}

/// `check --samples`: another simulator's runs as CSV `run,step,<states>` (here: 100
/// `--replay-run` outputs concatenated) or as an MCAP with kept runs pass against the right
/// scenario and fail (exit 1) against a wrong-noise one.
#[test]
fn check_samples_from_csv_and_mcap() {
    let dir = TempDir::new("samples");
    let mut csv = String::new();
    for i in 0..100 {
        let one = ok(
            &dir.0,
            &["run", "double_integrator", "--replay-run", &i.to_string()],
        );
        let mut lines = one.lines();
        let header = lines.next().expect("header");
        if i == 0 {
            csv.push_str(header);
            csv.push('\n');
        }
        for l in lines {
            csv.push_str(l);
            csv.push('\n');
        }
    }
    let csv_path = dir.join("runs.csv");
    std::fs::write(&csv_path, csv).expect("write");
    let c = csv_path.display().to_string();
    let wrong = wrong_noise_scenario(&dir);
    let out = ok(
        &dir.0,
        &[
            "check",
            "--samples",
            &c,
            "--against",
            "double_integrator",
            "--alpha",
            "0.001",
        ],
    );
    assert!(out.contains("checked 100 runs"), "{out}");
    assert!(out.contains("innovations w (1 → 2)"), "{out}");
    let o = truthsim(
        &dir.0,
        &[
            "check",
            "--samples",
            &c,
            "--against",
            &wrong,
            "--alpha",
            "0.001",
        ],
    );
    assert_eq!(o.code, Some(1), "{o:?}");

    // The same runs written with 9 significant digits: the states are still checked (and pass),
    // the one-step innovations, differences of nearly equal numbers, are skipped with a note.
    let text = std::fs::read_to_string(&csv_path).expect("read");
    let mut short = String::new();
    for (i, line) in text.lines().enumerate() {
        if i == 0 {
            short.push_str(line);
        } else {
            let fields: Vec<String> = line
                .split(',')
                .enumerate()
                .map(|(j, f)| match (j, f.parse::<f64>()) {
                    (0 | 1, _) | (_, Err(_)) => f.to_string(),
                    (_, Ok(v)) => format!("{v:.8e}"),
                })
                .collect();
            short.push_str(&fields.join(","));
        }
        short.push('\n');
    }
    let short_path = dir.join("runs9.csv");
    std::fs::write(&short_path, short).expect("write");
    let s9 = short_path.display().to_string();
    let args = [
        "check",
        "--samples",
        &s9,
        "--against",
        "double_integrator",
        "--alpha",
        "0.001",
    ];
    let o = truthsim(&dir.0, &args);
    assert_eq!(o.code, Some(0), "{o:?}");
    assert!(
        o.stderr.contains("innovation tests skipped") && o.stderr.contains("9 significant digits"),
        "{o:?}"
    );
    assert!(!o.stdout.contains("innovations w"), "{}", o.stdout);

    let log = good_log(&dir, "kept.mcap").display().to_string();
    let out = ok(
        &dir.0,
        &[
            "check",
            "--samples",
            &log,
            "--against",
            "double_integrator",
            "--alpha",
            "0.001",
        ],
    );
    assert!(out.contains("checked 300 runs"), "{out}");
    let o = truthsim(
        &dir.0,
        &[
            "check",
            "--samples",
            &log,
            "--against",
            &wrong,
            "--alpha",
            "0.001",
        ],
    );
    assert_eq!(o.code, Some(1), "{o:?}");
}

/// Exit 1 = the acceptance tests rejected a run that completed: a must-fail variant (the
/// double integrator simulated with the book's first-order Qd) writes a complete log with the
/// verdict `rejected`, `check` of that log rejects it too, and the code stays 1 when stdout is a
/// closed pipe (`truthsim run … | head` under pipefail).
#[test]
fn a_rejected_run_is_exit_1_with_a_complete_log() {
    let dir = TempDir::new("rejected");
    let text = truthsim::scenario::builtin_text("double_integrator").expect("built-in");
    let mutated = dir.join("first_order.toml");
    std::fs::write(
        &mutated,
        format!(
            "{text}\n[mutation]\ndescription = \"first-order Qd\"\nqd_method = \"first-order\"\n"
        ),
    )
    .expect("write");
    let m = mutated.display().to_string();
    let out = dir.s("mutated.mcap");
    let o = truthsim(
        &dir.0,
        &[
            "run", &m, "--runs", "300", "--alpha", "0.001", "--out", &out,
        ],
    );
    assert_eq!(o.code, Some(1), "{o:?}");
    assert!(
        o.stdout.contains("REJECTED") && o.stderr.is_empty(),
        "{o:?}"
    );
    let log = RunLog::open(&out).expect("read");
    assert_eq!(log.status, Status::Complete);
    assert_eq!(
        log.acceptance_summary.as_ref().expect("acceptance").verdict,
        "rejected"
    );
    let o = truthsim(&dir.0, &["check", &out, "--alpha", "0.001"]);
    assert_eq!(o.code, Some(1), "{o:?}");

    // stdout closed before the summary is printed: still exit 1, no complaint.
    let mut child = command(
        &dir.0,
        &[
            "run", &m, "--runs", "300", "--alpha", "0.001", "--out", &out,
        ],
    )
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .expect("spawn");
    drop(child.stdout.take());
    let o = wait_timeout(child, Duration::from_secs(60));
    assert_eq!(o.code, Some(1), "{o:?}");
    assert_eq!(o.stderr, "", "a closed stdout is not an error");
}

/// A run shortened to one step has one checkpoint and no joint-in-time stack: it is still a
/// complete run whose log `check` accepts (it used to be refused as a bad run config).
#[test]
fn a_one_step_run_is_complete_and_checkable() {
    let dir = TempDir::new("one_step");
    // One step of each scenario's dt.
    for (scenario, duration) in [("ex4_18_ins_1d", "0.01"), ("double_integrator", "1.0")] {
        ok(
            &dir.0,
            &[
                "run",
                scenario,
                "--runs",
                "20",
                "--duration",
                duration,
                "--quiet",
                "--out",
                "one.mcap",
            ],
        );
        let inspect = ok(&dir.0, &["inspect", "one.mcap"]);
        assert!(status_line(&inspect).contains("complete"), "{inspect}");
        ok(&dir.0, &["check", "one.mcap"]);
    }
}

/// More measurement components than states (one state seen by two sensors): the `y_` tests
/// carry measurement indices beyond the state count, and run, check and plot accept them.
#[test]
fn more_measurements_than_states_run_check_and_plot() {
    let dir = TempDir::new("two_sensors");
    std::fs::write(
        dir.0.join("two.toml"),
        "name = \"two_sensors\"\n[time]\ndt_s = 1.0\nduration_s = 20.0\n[model]\nstates = [\"x\"]\n\
         F = [[0.0]]\nG = [[1.0]]\nQ = [[0.01]]\nP0 = [[1.0]]\nH = [[1.0], [2.0]]\n\
         R = [[0.5, 0.1], [0.1, 0.3]]\n[ensemble]\nruns = 500\nseed = 3\n",
    )
    .unwrap();
    ok(&dir.0, &["run", "two.toml", "--quiet", "--out", "two.mcap"]);
    let out = ok(&dir.0, &["check", "two.mcap", "--json"]);
    let v = one_json(&out, "check --json");
    let y_states: BTreeSet<i64> = v["report"]["tests"]
        .as_array()
        .expect("tests")
        .iter()
        .filter(|t| t["test"].as_str().is_some_and(|n| n.starts_with("y_")))
        .filter_map(|t| t["state"].as_i64())
        .collect();
    assert_eq!(y_states, BTreeSet::from([-1, 0, 1]), "{out}");
    ok(&dir.0, &["plot", "two.mcap", "--out", "two.svg"]);
    // Against a scenario with another sensor set: the states are checked, the measurement
    // tests are skipped with a note (they would compare other sensors).
    let one = "name = \"one_sensor\"\n[time]\ndt_s = 1.0\nduration_s = 20.0\n[model]\n\
               states = [\"x\"]\nF = [[0.0]]\nG = [[1.0]]\nQ = [[0.01]]\nP0 = [[1.0]]\n\
               H = [[1.0]]\nR = [[0.5]]\n[ensemble]\nruns = 500\nseed = 3\n";
    std::fs::write(dir.0.join("one.toml"), one).unwrap();
    let o = truthsim(
        &dir.0,
        &["check", "two.mcap", "--against", "one.toml", "--json"],
    );
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    assert!(
        o.stderr.contains("measurement tests skipped"),
        "{}",
        o.stderr
    );
    let v = one_json(&o.stdout, "check --against --json");
    assert!(
        v["report"]["tests"]
            .as_array()
            .expect("tests")
            .iter()
            .all(|t| t["test"].as_str().is_some_and(|n| !n.starts_with("y_"))),
        "y tests against another sensor set"
    );
}
