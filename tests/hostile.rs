//! Hostile and careless input, by class (`docs/scenario-format.md`, "Resource limits";
//! `docs/cli.md`): paths that leave the scenario's folder and device files, Ctrl-C in every
//! phase, the samples CSV's malformations, logs without CRCs, a verdict over zero tests, the
//! kept-run clamp. (Overflow from finite input, unbounded substeps, too many checkpoints, dt in
//! whole nanoseconds, sinusoid frequencies, empty units and duplicate names are fixtures in
//! `tests/data/bad/`, checked by `scenarios.rs` and `cli.rs`.)
//!
//! No statistical bound of its own: verdicts asserted here are of deterministic cases.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use truthsim::log::RunLog;

use super::cli::{
    TempDir, assert_input_error, command, manifest, ok, signal, truthsim, wait_timeout,
};

fn write(dir: &TempDir, name: &str, text: &str) -> String {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).unwrap();
    }
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

/// A double integrator whose acceleration is the profile `accel` read from `file`.
fn csv_scenario(file: &str) -> String {
    format!(
        r#"name = "csvpath"
[time]
dt_s = 1.0
duration_s = 10.0
[profiles]
accel = {{ kind = "csv", file = "{file}" }}
[model]
states = ["x", "v"]
F = [[0.0, 1.0], [0.0, 0.0]]
F_varying = [{{ row = 0, col = 1, profile = "accel" }}]
G = [[0.0], [1.0]]
Q = [[1.0]]
P0 = [[1.0, 0.0], [0.0, 1.0]]
[ensemble]
runs = 10
seed = 1
"#
    )
}

#[test]
fn a_scenario_reads_no_file_outside_its_folder_and_no_device() {
    let dir = TempDir::new("paths");
    write(&dir, "secret.csv", "t_s,value\n0,1\n10,1\n");
    write(&dir, "s/ok.csv", "t_s,value\n0,1\n10,1\n");
    let good = write(&dir, "s/good.toml", &csv_scenario("ok.csv"));
    ok(&dir.0, &["analytic", &good]);
    let up = write(&dir, "s/up.toml", &csv_scenario("../secret.csv"));
    let o = truthsim(&dir.0, &["analytic", &up]);
    assert_input_error(&o, &["analytic", &up], &["up.toml", "profiles.accel", ".."]);
    let abs = write(
        &dir,
        "s/abs.toml",
        &csv_scenario(&dir.join("secret.csv").display().to_string()),
    );
    let o = truthsim(&dir.0, &["analytic", &abs]);
    assert_input_error(
        &o,
        &["analytic", &abs],
        &["abs.toml", "profiles.accel", "relative"],
    );
    #[cfg(unix)]
    {
        std::os::unix::fs::symlink(dir.join("secret.csv"), dir.join("s/link.csv")).unwrap();
        let link = write(&dir, "s/link.toml", &csv_scenario("link.csv"));
        let o = truthsim(&dir.0, &["analytic", &link]);
        assert_input_error(&o, &["analytic", &link], &["profiles.accel", "leads out"]);
        std::os::unix::fs::symlink("/dev/zero", dir.join("s/zero.csv")).unwrap();
        let zero = write(&dir, "s/zero.toml", &csv_scenario("zero.csv"));
        let t0 = Instant::now();
        let o = truthsim(&dir.0, &["analytic", &zero]);
        assert!(t0.elapsed() < Duration::from_secs(10));
        assert_input_error(&o, &["analytic", &zero], &["profiles.accel"]);
        // A device as the scenario, the log, the samples.
        for args in [
            vec!["analytic", "/dev/zero"],
            vec!["run", "/dev/zero", "--quiet"],
            vec!["inspect", "/dev/zero"],
            vec!["check", "/dev/zero"],
            vec!["plot", "/dev/zero"],
            vec![
                "check",
                "--samples",
                "/dev/zero",
                "--against",
                "double_integrator",
            ],
        ] {
            let t0 = Instant::now();
            let o = truthsim(&dir.0, &args);
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "{args:?} took too long"
            );
            assert_input_error(&o, &args, &["/dev/zero", "not a regular file"]);
        }
    }
    let o = truthsim(&dir.0, &["inspect", &dir.s("s")]);
    assert_input_error(&o, &["inspect"], &["directory"]);
}

/// Spawns `truthsim ARGS` with `TRUTHSIM_TEST_PAUSE_AT=<mark>`, waits until it pauses there
/// (the phase "runs long"), sends SIGINT and requires exit 130 within 2 s; returns the folder's
/// entries afterwards.
fn interrupt_at(dir: &TempDir, mark: &str, args: &[&str]) -> Vec<String> {
    let mut c = command(&dir.0, args);
    c.env("TRUTHSIM_TEST_PAUSE_AT", mark)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let mut child = c.spawn().expect("spawn truthsim");
    let stderr = child.stderr.take().expect("stderr");
    let mut lines = BufReader::new(stderr).lines();
    let t0 = Instant::now();
    loop {
        let line = lines
            .next()
            .unwrap_or_else(|| panic!("{args:?}: ended before pausing at {mark:?}"))
            .expect("read stderr");
        if line.contains("pausing at") {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{args:?}: no pause at {mark:?}"
        );
    }
    signal(&child, "-INT");
    let t1 = Instant::now();
    let o = wait_timeout(child, Duration::from_secs(30));
    let took = t1.elapsed();
    assert_eq!(o.code, Some(130), "{args:?} paused at {mark:?}: {o:?}");
    assert!(
        took < Duration::from_secs(2),
        "{args:?} paused at {mark:?}: exit took {took:?} after SIGINT"
    );
    dir.entries()
}

#[test]
fn ctrl_c_ends_every_phase_within_two_seconds_and_leaves_no_half_log() {
    let dir = TempDir::new("phases");
    let out = dir.s("r.mcap");
    let run = [
        "run",
        "ex4_18_ins_1d",
        "--runs",
        "300",
        "--quiet",
        "--out",
        &out,
    ];
    // Discretization (Prepared), the acceptance tests, the log's last records: a phase that does
    // not poll the stop flag is ended by the grace period, with no new file at all.
    for mark in ["prepared", "ensemble simulated", "acceptance logged"] {
        let left = interrupt_at(&dir, mark, &run);
        assert!(left.is_empty(), "{mark}: files left behind: {left:?}");
    }
    // The analytic walk of `analytic` and the tests of `check`.
    let left = interrupt_at(&dir, "analytic walked", &["analytic", "ex4_18_ins_1d"]);
    assert!(left.is_empty(), "{left:?}");
    ok(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            "300",
            "--quiet",
            "--out",
            &out,
        ],
    );
    let left = interrupt_at(&dir, "check evaluated", &["check", &out]);
    assert_eq!(
        left,
        vec!["r.mcap".to_string()],
        "check must not touch the log"
    );
    std::fs::remove_file(&out).unwrap();
    // The engine polls the flag: a valid log marked interrupted.
    let long = [
        "run",
        "ex4_18_ins_1d",
        "--runs",
        "400000",
        "--quiet",
        "--out",
        &out,
    ];
    let mut child = command(&dir.0, &long)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while dir.temp_logs().is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(300));
    signal(&child, "-INT");
    let t1 = Instant::now();
    let o = {
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            assert!(t1.elapsed() < Duration::from_secs(30));
            std::thread::sleep(Duration::from_millis(10));
        };
        status.code()
    };
    assert!(t1.elapsed() < Duration::from_secs(2), "{:?}", t1.elapsed());
    assert_eq!(o, Some(130));
    let log = RunLog::open(&out).unwrap();
    assert_eq!(log.status, truthsim::log::Status::Interrupted);
    assert!(dir.temp_logs().is_empty());
}

fn samples_check(dir: &TempDir, name: &str, text: &str) -> super::cli::Out {
    let p = write(dir, name, text);
    truthsim(
        &dir.0,
        &["check", "--samples", &p, "--against", "double_integrator"],
    )
}

/// Samples of the double integrator from its own log, as CSV text (`run,step,t,p,v`).
fn csv_of_log(dir: &TempDir) -> String {
    let out = dir.s("di.mcap");
    ok(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            "300",
            "--keep-runs",
            "300",
            "--quiet",
            "--out",
            &out,
        ],
    );
    let log = RunLog::open(&out).unwrap();
    let mut s = String::from("run,step,t,p,v\n");
    for r in &log.runs {
        for st in &r.states {
            s.push_str(&format!(
                "{},{},{},{:e},{:e}\n",
                r.run, st.step, st.t, st.x[0], st.x[1]
            ));
        }
    }
    s
}

#[test]
fn samples_csv_malformations_are_named() {
    let dir = TempDir::new("csv");
    let good = csv_of_log(&dir);
    let o = samples_check(&dir, "good.csv", &good);
    assert!(o.code == Some(0) || o.code == Some(1), "{o:?}");
    // A byte-order mark (a spreadsheet's "CSV UTF-8") is accepted, with the same verdict.
    let o2 = samples_check(&dir, "bom.csv", &format!("\u{feff}{good}"));
    assert_eq!(o2.code, o.code, "{o2:?}");
    assert_eq!(o2.stdout.lines().nth(1), o.stdout.lines().nth(1));
    // A repeated (run, step) at a checkpoint: both lines named.
    let mut lines: Vec<&str> = good.lines().collect();
    let at = lines
        .iter()
        .position(|l| l.starts_with("0,1,"))
        .expect("run 0 step 1");
    let dup = lines[at].to_string();
    lines.push(&dup);
    let text = lines.join("\n") + "\n";
    let o = samples_check(&dir, "dup.csv", &text);
    let needle_first = format!("line {}", at + 1);
    assert_input_error(
        &o,
        &["check"],
        &["dup.csv", "repeats run 0, step 1", &needle_first],
    );
    // A t that is not a number, or not the step's time.
    let bad_t = good.replacen("0,1,1,", "0,1,one,", 1);
    let o = samples_check(&dir, "badt.csv", &bad_t);
    assert_input_error(&o, &["check"], &["badt.csv", ".t", "not a number"]);
    let wrong_t = good.replacen("0,1,1,", "0,1,7,", 1);
    let o = samples_check(&dir, "wrongt.csv", &wrong_t);
    assert_input_error(
        &o,
        &["check"],
        &["wrongt.csv", ".t", "not the time of step 1"],
    );
    // CR-only line endings, `;` separators with decimal commas.
    let o = samples_check(&dir, "cr.csv", &good.replace('\n', "\r"));
    assert_input_error(&o, &["check"], &["cr.csv", "CR-only"]);
    let semi = good.replace(',', ";").replace('.', ",");
    let o = samples_check(&dir, "semi.csv", &semi);
    assert_input_error(&o, &["check"], &["semi.csv", "separated by `;`"]);
}

/// Zeroes every CRC of an MCAP file truthsim wrote (what a forger who edits bytes does, since
/// MCAP treats a zero CRC as "not computed").
fn zero_crcs(bytes: &mut [u8]) {
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    let end = bytes.len() - 8;
    bytes[end - 4..end].fill(0);
    let summary_start = u64::from_le_bytes(bytes[end - 20..end - 12].try_into().unwrap()) as usize;
    assert_eq!(bytes[summary_start - 13], 0x0F, "a data end record");
    bytes[summary_start - 4..summary_start].fill(0);
    for c in &summary.chunk_indexes {
        let at = c.chunk_start_offset as usize + 33;
        bytes[at..at + 4].fill(0);
    }
}

#[test]
fn a_log_without_crcs_is_refused_by_check_and_flagged_by_inspect() {
    let dir = TempDir::new("crc");
    let out = dir.s("g.mcap");
    ok(
        &dir.0,
        &[
            "run",
            "gauss_markov",
            "--runs",
            "300",
            "--quiet",
            "--out",
            &out,
        ],
    );
    let text = ok(&dir.0, &["inspect", &out]);
    assert!(text.contains("every CRC present"), "{text}");
    assert!(text.contains("as stored in the log"), "{text}");
    let mut bytes = std::fs::read(&out).unwrap();
    zero_crcs(&mut bytes);
    let forged = dir.s("forged.mcap");
    std::fs::write(&forged, &bytes).unwrap();
    let o = truthsim(&dir.0, &["check", &forged]);
    assert_input_error(
        &o,
        &["check"],
        &["forged.mcap", "no CRC", "--allow-missing-crc"],
    );
    let o = truthsim(&dir.0, &["check", &forged, "--allow-missing-crc"]);
    assert_eq!(o.code, Some(0), "{o:?}");
    let text = ok(&dir.0, &["inspect", &forged]);
    assert!(text.contains("WARNING: no CRC"), "{text}");
}

#[test]
fn a_verdict_over_zero_tests_is_untested_and_exit_1() {
    let dir = TempDir::new("untested");
    // A mean 1e13 σ from zero: the variance is lost in rounding, every test is skipped.
    let s = write(
        &dir,
        "far.toml",
        r#"name = "far"
[time]
dt_s = 1.0
duration_s = 10.0
[model]
[[model.blocks]]
kind = "random_constant"
name = "b"
unit = "m"
sigma0 = "1 m"
mean0 = 1e13
[ensemble]
runs = 100
seed = 1
"#,
    );
    let out = dir.s("far.mcap");
    let o = truthsim(&dir.0, &["run", &s, "--out", &out]);
    assert_eq!(o.code, Some(1), "{o:?}");
    assert!(o.stdout.contains("UNTESTED"), "{}", o.stdout);
    let log = RunLog::open(&out).unwrap();
    assert_eq!(log.status, truthsim::log::Status::Complete);
    assert_eq!(log.acceptance_summary.unwrap().verdict, "untested");
    let o = truthsim(&dir.0, &["check", &out, "--json"]);
    assert_eq!(o.code, Some(1));
    assert!(o.stdout.contains(r#""verdict":"untested""#), "{}", o.stdout);
}

#[test]
fn keep_runs_above_runs_keeps_every_run_from_the_file_and_the_flag() {
    let dir = TempDir::new("keep");
    let file = manifest("tests/data/keep_runs_clamped.toml")
        .display()
        .to_string();
    let out = dir.s("k.mcap");
    let o = truthsim(&dir.0, &["run", &file, "--quiet", "--out", &out]);
    assert!(o.code == Some(0) || o.code == Some(1), "{o:?}");
    assert!(o.stderr.contains("every run is kept"), "{}", o.stderr);
    assert_eq!(RunLog::open(&out).unwrap().config.keep_runs, 10);
    let o = truthsim(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            "20",
            "--keep-runs",
            "50",
            "--quiet",
            "--out",
            &out,
        ],
    );
    assert!(o.code == Some(0) || o.code == Some(1), "{o:?}");
    assert!(o.stderr.contains("every run is kept"), "{}", o.stderr);
    assert_eq!(RunLog::open(&out).unwrap().config.keep_runs, 20);
    assert!(Path::new(&out).exists());
}
