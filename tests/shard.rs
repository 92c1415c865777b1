//! Shards and their merge end to end (`docs/distributed.md`): for every shipped scenario and
//! K ∈ {1, 2, 3, 7}, the merged log's messages (topic, log_time, payload bytes), metadata,
//! attachments and exit code equal the single-machine run's; the refusals are exit 2 naming the
//! file; a partial merge is marked and valid; `inspect` and `check` know shards; the shard
//! ranges cover the blocks exactly once (a property test).
//!
//! No statistical bound of its own: the verdicts compared are the scenarios' (their α, fixed
//! seeds), and the comparison is bit-exact equality.

use std::collections::BTreeMap;
use std::path::Path;

use proptest::prelude::*;
use truthsim::log::{LogWriter, RunLog, Status};
use truthsim::shard::shard_blocks;

use super::cli::{Out, TempDir, assert_input_error, command, manifest, ok, truthsim};

/// 1 800 runs: 8 reduction blocks (the last one of 8 runs), so K = 3 and K = 7 do not divide
/// the block count.
const RUNS: &str = "1800";

/// Everything of a log that carries data: sorted messages, metadata by name, attachments.
#[derive(Debug, PartialEq)]
struct Digest {
    messages: Vec<(String, u64, Vec<u8>)>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    attachments: Vec<(String, Vec<u8>)>,
}

fn digest(path: &Path) -> Digest {
    let bytes = std::fs::read(path).expect("read a log");
    let mut messages: Vec<(String, u64, Vec<u8>)> = mcap::MessageStream::new(&bytes)
        .expect("an MCAP file")
        .map(|m| {
            let m = m.expect("a message");
            (m.channel.topic.clone(), m.log_time, m.data.into_owned())
        })
        .collect();
    messages.sort();
    let summary = mcap::Summary::read(&bytes)
        .expect("a summary")
        .expect("a summary");
    let metadata = summary
        .metadata_indexes
        .iter()
        .map(|i| {
            let m = mcap::read::metadata(&bytes, i).expect("metadata");
            (m.name, m.metadata)
        })
        .collect();
    let attachments = summary
        .attachment_indexes
        .iter()
        .map(|i| {
            let a = mcap::read::attachment(&bytes, i).expect("an attachment");
            (a.name, a.data.into_owned())
        })
        .collect();
    Digest {
        messages,
        metadata,
        attachments,
    }
}

/// A merged log's digest with its `merged_from` removed (the one difference allowed), after
/// checking it is there.
fn merged_digest(path: &Path) -> Digest {
    let mut d = digest(path);
    let cfg = d
        .metadata
        .get_mut("truthsim.run_config")
        .expect("a run config");
    assert!(
        cfg.remove("merged_from").is_some(),
        "{}: no merged_from",
        path.display()
    );
    d
}

/// The first difference of two digests, for a readable failure.
fn first_difference(a: &Digest, b: &Digest) -> String {
    if a.metadata != b.metadata {
        return format!("metadata: {:?}\nvs {:?}", a.metadata, b.metadata);
    }
    if a.attachments != b.attachments {
        return "attachments differ".into();
    }
    if a.messages.len() != b.messages.len() {
        return format!("{} vs {} messages", a.messages.len(), b.messages.len());
    }
    for (x, y) in a.messages.iter().zip(&b.messages) {
        if x != y {
            return format!(
                "message {} @ {}: {:.200}\nvs {} @ {}: {:.200}",
                x.0,
                x.1,
                String::from_utf8_lossy(&x.2),
                y.0,
                y.1,
                String::from_utf8_lossy(&y.2)
            );
        }
    }
    "none".into()
}

fn code(o: &Out, what: &str) -> i32 {
    let c = o.code.unwrap_or(-1);
    assert!(c == 0 || c == 1, "{what}: exit {c}: {}", o.stderr);
    c
}

/// Runs the shards of `scenario` for K = `k` in `dir`, merges them (in reversed order) and
/// requires the merged log to equal `single` with the same exit code.
fn shard_and_merge(dir: &TempDir, scenario: &str, k: usize, single: &Digest, single_code: i32) {
    let mut shards: Vec<String> = Vec::new();
    for i in 0..k {
        let out = dir.s(&format!("{k}-{i}.mcap"));
        let shard = format!("{i}/{k}");
        let o = truthsim(
            &dir.0,
            &[
                "run",
                scenario,
                "--runs",
                RUNS,
                "--quiet",
                "--threads",
                "2",
                "--shard",
                &shard,
                "--out",
                &out,
            ],
        );
        code(&o, &format!("{scenario} shard {shard}"));
        shards.push(out);
    }
    shards.reverse();
    let merged = dir.s(&format!("{k}-merged.mcap"));
    let mut args = vec!["merge", "--quiet", "--out", &merged];
    args.extend(shards.iter().map(String::as_str));
    let o = truthsim(&dir.0, &args);
    assert_eq!(
        code(&o, &format!("{scenario} merge of {k}")),
        single_code,
        "{scenario}, K = {k}: the merge's exit code differs from the single-machine run's"
    );
    let got = merged_digest(Path::new(&merged));
    assert!(
        got == *single,
        "{scenario}, K = {k}: the merged log differs from the single-machine log; first \
         difference: {}",
        first_difference(single, &got)
    );
    for s in &shards {
        std::fs::remove_file(s).expect("remove a shard");
    }
}

/// The shipped scenarios: every built-in one (measurements, known inputs, time-varying) and
/// two must-fail variants (a rejected verdict must merge to the same rejection). Scenarios with
/// `[[filter]]` tables are left out: their shards are an input error for now
/// (`tests/filter_runs.rs`).
fn shipped() -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(manifest("scenarios"))
        .expect("scenarios/")
        .filter_map(|e| {
            let p = e.expect("an entry").path();
            let filters = std::fs::read_to_string(&p).is_ok_and(|t| t.contains("[[filter]]"));
            (p.extension().is_some_and(|x| x == "toml") && !filters)
                .then(|| p.display().to_string())
        })
        .collect();
    v.sort();
    for f in [
        "gauss_markov_beta_x1.1.toml",
        "random_walk_uniform_noise.toml",
    ] {
        let p = manifest("scenarios/must-fail").join(f);
        if p.exists() {
            v.push(p.display().to_string());
        }
    }
    v
}

#[test]
fn every_shipped_scenario_merges_to_the_single_machine_log_at_k_1_2_3_7() {
    let scenarios = shipped();
    assert!(scenarios.len() >= 12, "{scenarios:?}");
    std::thread::scope(|scope| {
        // Two scenarios at a time (each process uses two threads).
        for chunk in scenarios.chunks(scenarios.len().div_ceil(2)) {
            scope.spawn(move || {
                for scenario in chunk {
                    let dir = TempDir::new("shard");
                    let single = dir.s("single.mcap");
                    let o = truthsim(
                        &dir.0,
                        &[
                            "run",
                            scenario,
                            "--runs",
                            RUNS,
                            "--quiet",
                            "--threads",
                            "2",
                            "--out",
                            &single,
                        ],
                    );
                    let single_code = code(&o, scenario);
                    let reference = digest(Path::new(&single));
                    for k in [1, 2, 3, 7] {
                        shard_and_merge(&dir, scenario, k, &reference, single_code);
                    }
                }
            });
        }
    });
}

/// Three shards of the double integrator (1 800 runs) in `dir`: paths.
fn three_shards(dir: &TempDir, extra: &[&str]) -> Vec<String> {
    (0..3)
        .map(|i| {
            let out = dir.s(&format!("s{i}.mcap"));
            let shard = format!("{i}/3");
            let mut args = vec![
                "run",
                "double_integrator",
                "--runs",
                RUNS,
                "--quiet",
                "--shard",
                &shard,
                "--out",
                &out,
            ];
            args.extend_from_slice(extra);
            ok(&dir.0, &args);
            out
        })
        .collect()
}

#[test]
fn merge_refusals_are_exit_2_naming_the_file() {
    let dir = TempDir::new("refuse");
    let s = three_shards(&dir, &[]);
    let out = dir.s("m.mcap");
    let merge = |files: &[&str]| {
        let mut a = vec!["merge", "--quiet", "--out", &out];
        a.extend_from_slice(files);
        (
            truthsim(&dir.0, &a),
            a.iter().map(|x| x.to_string()).collect::<Vec<_>>(),
        )
    };
    let check = |files: &[&str], needles: &[&str]| {
        let (o, a) = merge(files);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        assert_input_error(&o, &a, needles);
        assert!(!Path::new(&out).exists(), "a refused merge wrote {out}");
    };
    // A missing shard (and --allow-partial is not given).
    check(
        &[&s[0], &s[2]],
        &["shard 1 of 3", "missing", "--allow-partial"],
    );
    // A duplicate.
    check(&[&s[0], &s[1], &s[1], &s[2]], &["s1.mcap", "twice"]);
    // A different seed.
    let other = dir.s("seed.mcap");
    ok(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            RUNS,
            "--quiet",
            "--shard",
            "1/3",
            "--seed",
            "9",
            "--out",
            &other,
        ],
    );
    check(&[&s[0], &other, &s[2]], &["seed.mcap", "seed"]);
    // Different runs.
    let other = dir.s("runs.mcap");
    ok(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            "1700",
            "--quiet",
            "--shard",
            "1/3",
            "--out",
            &other,
        ],
    );
    check(&[&s[0], &other, &s[2]], &["runs.mcap", "runs"]);
    // A different K.
    let other = dir.s("k.mcap");
    ok(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            RUNS,
            "--quiet",
            "--shard",
            "1/4",
            "--out",
            &other,
        ],
    );
    check(&[&s[0], &other, &s[2]], &["k.mcap", "shard 1 of 4"]);
    // A different scenario text (the same states and run settings).
    let text = std::fs::read_to_string(manifest("scenarios/double_integrator.toml")).unwrap();
    let edited = dir.join("edited.toml");
    std::fs::write(&edited, format!("{text}\n# edited\n")).unwrap();
    let other = dir.s("text.mcap");
    ok(
        &dir.0,
        &[
            "run",
            &edited.display().to_string(),
            "--runs",
            RUNS,
            "--quiet",
            "--shard",
            "1/3",
            "--out",
            &other,
        ],
    );
    check(&[&s[0], &other, &s[2]], &["text.mcap", "scenario"]);
    // Not a shard log.
    let plain = dir.s("plain.mcap");
    ok(
        &dir.0,
        &[
            "run",
            "double_integrator",
            "--runs",
            RUNS,
            "--quiet",
            "--out",
            &plain,
        ],
    );
    check(&[&s[0], &plain, &s[2]], &["plain.mcap", "not a shard log"]);
    // Not a log at all.
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file").unwrap();
    check(&[&junk.display().to_string()], &["junk.mcap", "MCAP"]);
    // The good set still merges.
    let (o, _) = merge(&[&s[1], &s[2], &s[0]]);
    assert_eq!(o.code, Some(0), "{}", o.stderr);
}

#[test]
fn run_shard_refusals_are_exit_2() {
    let dir = TempDir::new("shardarg");
    let out = dir.s("x.mcap");
    let run = |extra: &[&str], env: &[(&str, &str)]| {
        let mut a = vec![
            "run",
            "double_integrator",
            "--runs",
            RUNS,
            "--quiet",
            "--out",
            &out,
        ];
        a.extend_from_slice(extra);
        let mut c = command(&dir.0, &a);
        for v in [
            "SLURM_ARRAY_TASK_ID",
            "SLURM_ARRAY_TASK_MIN",
            "SLURM_ARRAY_TASK_MAX",
            "SLURM_ARRAY_TASK_COUNT",
            "SLURM_ARRAY_TASK_STEP",
            "JOB_COMPLETION_INDEX",
        ] {
            c.env_remove(v);
        }
        for (k, v) in env {
            c.env(k, v);
        }
        let o = c.output().expect("spawn truthsim");
        (
            Out {
                code: o.status.code(),
                stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
                stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
            },
            a.iter().map(|x| x.to_string()).collect::<Vec<_>>(),
        )
    };
    let expect_2 = |extra: &[&str], env: &[(&str, &str)], needles: &[&str]| {
        let (o, a) = run(extra, env);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        assert_input_error(&o, &a, needles);
    };
    // K above the number of reduction blocks (8).
    expect_2(&["--shard", "0/9"], &[], &["--shard", "8 reduction block"]);
    expect_2(&["--shard", "3/3"], &[], &["--shard"]);
    expect_2(&["--shard", "one/3"], &[], &["--shard", "I/K"]);
    expect_2(
        &["--shard", "auto"],
        &[],
        &["--shard auto", "SLURM_ARRAY_TASK_ID"],
    );
    expect_2(
        &["--shard", "auto"],
        &[("JOB_COMPLETION_INDEX", "1")],
        &["--shards K"],
    );
    expect_2(&["--shards", "3"], &[], &["--shards", "--shard auto"]);
    // --shard auto from a Slurm array, and from a Kubernetes indexed job.
    let (o, _) = run(
        &["--shard", "auto"],
        &[
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "3"),
        ],
    );
    assert!(o.code == Some(0) || o.code == Some(1), "{}", o.stderr);
    let log = RunLog::open(&out).unwrap();
    assert_eq!(
        log.config.extra["shard"],
        r#"{"blocks":[4,5],"count":4,"index":2}"#
    );
    let (o, _) = run(
        &["--shard", "auto", "--shards", "8"],
        &[("JOB_COMPLETION_INDEX", "7")],
    );
    assert!(o.code == Some(0) || o.code == Some(1), "{}", o.stderr);
    let log = RunLog::open(&out).unwrap();
    assert_eq!(
        log.config.extra["shard"],
        r#"{"blocks":[7,7],"count":8,"index":7}"#
    );
    assert_eq!(log.runs_completed, 1800 - 7 * 256);
    assert_eq!(log.config.runs, 1800);
}

#[test]
fn a_partial_merge_is_marked_and_holds_the_shards_it_had() {
    let dir = TempDir::new("partial");
    let s = three_shards(&dir, &[]);
    let out = dir.s("partial.mcap");
    let o = truthsim(
        &dir.0,
        &[
            "merge",
            "--quiet",
            "--allow-partial",
            "--out",
            &out,
            &s[2],
            &s[0],
        ],
    );
    assert!(o.code == Some(0) || o.code == Some(1), "{}", o.stderr);
    let log = RunLog::open(&out).unwrap();
    assert_eq!(log.status, Status::Partial);
    let r = |i: usize| shard_blocks(i, 3, 8);
    let runs = |b: std::ops::Range<usize>| ((b.end * 256).min(1800) - b.start * 256) as u64;
    assert_eq!(log.runs_completed, runs(r(0)) + runs(r(2)));
    assert_eq!(log.checkpoints[0].runs, log.runs_completed);
    assert_eq!(
        log.config.extra["shards_missing"],
        format!("[[{},{}]]", r(1).start, r(1).end - 1)
    );
    let inspect = ok(&dir.0, &["inspect", &out]);
    assert!(inspect.contains("partial"), "{inspect}");
    assert!(inspect.contains("missing"), "{inspect}");
    // Its tests are those of the smaller ensemble: check re-runs them on the same numbers.
    let o = truthsim(&dir.0, &["check", &out]);
    assert!(o.code == Some(0) || o.code == Some(1), "{}", o.stderr);
    assert!(
        o.stdout
            .contains(&format!("checked {} runs", log.runs_completed)),
        "{}",
        o.stdout
    );
}

#[test]
fn an_interrupted_shard_is_refused_and_left_out_of_a_partial_merge() {
    let dir = TempDir::new("intshard");
    let s = three_shards(&dir, &[]);
    // Shard 1 as an interrupted run leaves it: its run config and scenario, status
    // `interrupted` (what `truthsim run --shard 1/3` writes on Ctrl-C before its first block).
    let good = RunLog::open(&s[1]).unwrap();
    let cut = dir.s("cut1.mcap");
    let mut w = LogWriter::create(&cut, &good.config).unwrap();
    for a in &good.attachments {
        w.attach(&a.name, &a.data).unwrap();
    }
    w.finish(Status::Interrupted, 0).unwrap();
    let out = dir.s("m.mcap");
    let o = truthsim(
        &dir.0,
        &["merge", "--quiet", "--out", &out, &s[0], &cut, &s[2]],
    );
    assert_input_error(
        &o,
        &["merge"],
        &["cut1.mcap", "interrupted", "--allow-partial"],
    );
    assert!(!Path::new(&out).exists());
    let o = truthsim(
        &dir.0,
        &[
            "merge",
            "--quiet",
            "--allow-partial",
            "--out",
            &out,
            &s[0],
            &cut,
            &s[2],
        ],
    );
    assert!(o.code == Some(0) || o.code == Some(1), "{}", o.stderr);
    let log = RunLog::open(&out).unwrap();
    assert_eq!(log.status, Status::Partial);
    let b = shard_blocks(1, 3, 8);
    assert_eq!(
        log.config.extra["shards_missing"],
        format!("[[{},{}]]", b.start, b.end - 1)
    );
    assert_eq!(log.runs_completed, 1800 - (b.len() * 256) as u64);
}

#[test]
fn inspect_and_check_know_shards() {
    let dir = TempDir::new("inspect");
    let s = three_shards(&dir, &[]);
    let text = ok(&dir.0, &["inspect", &s[1]]);
    let b = shard_blocks(1, 3, 8);
    assert!(
        text.contains(&format!(
            "1 of 3 (0-based), reduction blocks {}…{}",
            b.start,
            b.end - 1
        )),
        "{text}"
    );
    assert!(text.contains("/shard/segments"), "{text}");
    // check on one shard tests that shard's own ensemble.
    let o = truthsim(&dir.0, &["check", &s[1]]);
    assert!(o.code == Some(0) || o.code == Some(1), "{}", o.stderr);
    let runs = (b.end * 256).min(1800) - b.start * 256;
    assert!(
        o.stdout.contains(&format!("checked {runs} runs")),
        "{}",
        o.stdout
    );
    let out = dir.s("m.mcap");
    ok(
        &dir.0,
        &["merge", "--quiet", "--out", &out, &s[0], &s[1], &s[2]],
    );
    let text = ok(&dir.0, &["inspect", &out]);
    assert!(text.contains("merged from   3 shard log(s)"), "{text}");
    assert!(text.contains("s2.mcap"), "{text}");
    assert!(
        !text.contains("/shard/"),
        "a merged log has no shard records: {text}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]
    #[test]
    fn shard_ranges_cover_every_block_exactly_once(nb in 1usize..5_000_000, k_frac in 0.0f64..1.0) {
        let k = ((k_frac * nb.min(5000) as f64) as usize).clamp(1, nb);
        let mut next = 0;
        for i in 0..k {
            let r = shard_blocks(i, k, nb);
            prop_assert_eq!(r.start, next);
            prop_assert!(!r.is_empty());
            prop_assert!(r.len() == nb / k || r.len() == nb / k + 1);
            next = r.end;
        }
        prop_assert_eq!(next, nb);
    }
}
