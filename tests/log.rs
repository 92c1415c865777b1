//! The MCAP log contract (`docs/log-format.md`): round trip, schemas, determinism, crash safety,
//! bad files, report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;
use truthsim::error::Error;
use truthsim::log::schema;
use truthsim::log::{
    AcceptanceRecord, AcceptanceSummary, LogOptions, LogWriter, MomentsAt, RunConfig, RunLog,
    Status,
};

// ---------------------------------------------------------------------------------------------
// Synthetic run: a small, genuinely simulated ensemble of three independent blocks, so every
// topic carries realistic numbers (and the report looks like a real one).
//   x0: random walk, PSD q = 0.04 m²/s, x(0) = 0            var = q t
//   x1: first-order Gauss–Markov, τ = 0.5 s, P∞ = 0.25, μ0 = 1, P0 = 1
//   x2: random constant, μ0 = 1e-3 deg/s, var 1e-8 (deg/s)²
// measurement y = x0 + x1 + v, R = 0.01, every 5 steps.
// ---------------------------------------------------------------------------------------------

const DT_S: f64 = 0.01;
const STEPS: u64 = 200;
const N_RUNS: usize = 3000;
const Q_RW: f64 = 0.04;
const TAU_S: f64 = 0.5;
const P_INF: f64 = 0.25;

/// splitmix64 + Box–Muller: a tiny, fixed generator for test data only.
struct Gen(u64);

impl Gen {
    fn u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f64 {
        ((self.u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// One kept run: (step, x, y at measurement epochs).
type KeptTrace = Vec<(u64, Vec<f64>, Option<Vec<f64>>)>;

struct Synthetic {
    config: RunConfig,
    analytic: Vec<(u64, Vec<f64>, Vec<f64>)>,
    ensemble: Vec<(u64, Vec<f64>, Vec<f64>)>,
    measurements: Vec<(u64, Vec<f64>, Vec<f64>)>,
    joint: (Vec<u64>, Vec<f64>, Vec<f64>),
    samples: BTreeMap<u64, Vec<f64>>,
    kept: Vec<KeptTrace>,
    acceptance: Vec<AcceptanceRecord>,
    summary: AcceptanceSummary,
    attachments: Vec<(String, Vec<u8>)>,
}

fn config() -> RunConfig {
    RunConfig {
        scenario: "three_blocks".into(),
        seed: 20240917,
        runs: N_RUNS as u64,
        dt_s: DT_S,
        dt_ns: 10_000_000,
        steps: STEPS,
        states: vec!["x_rw".into(), "x_gm".into(), "b".into()],
        units: vec!["m".into(), "m/s".into(), "deg/s".into()],
        measurements: vec!["y".into()],
        measurement_every: 5,
        qd_method: "exact (van-loan)".into(),
        rng: "splitmix64 + Box-Muller (test data)".into(),
        record_every: 1,
        checkpoints: vec![1, 2, 5, 10, 50, 100, 200],
        joint_checkpoints: vec![vec![5, 10, 200]],
        keep_runs: 2,
        sample_runs: N_RUNS as u64,
        extra: BTreeMap::from([("duration_override_s".to_string(), "2".to_string())]),
        ..RunConfig::default()
    }
}

fn analytic_at(k: u64) -> (Vec<f64>, Vec<f64>) {
    let t = k as f64 * DT_S;
    let mean = vec![0.0, (-t / TAU_S).exp(), 1e-3];
    let var_gm = P_INF + (1.0 - P_INF) * (-2.0 * t / TAU_S).exp();
    let mut cov = vec![0.0; 9];
    cov[0] = Q_RW * t;
    cov[4] = var_gm;
    cov[8] = 1e-8;
    (mean, cov)
}

/// Sample mean and unbiased sample covariance of rows of `x` (rows × d).
fn moments(x: &[f64], d: usize) -> (Vec<f64>, Vec<f64>) {
    let rows = x.len() / d;
    let mut mean = vec![0.0; d];
    for r in x.chunks(d) {
        for i in 0..d {
            mean[i] += r[i];
        }
    }
    mean.iter_mut().for_each(|m| *m /= rows as f64);
    let mut cov = vec![0.0; d * d];
    for r in x.chunks(d) {
        for i in 0..d {
            for j in 0..d {
                cov[i * d + j] += (r[i] - mean[i]) * (r[j] - mean[j]);
            }
        }
    }
    cov.iter_mut().for_each(|c| *c /= (rows - 1) as f64);
    (mean, cov)
}

fn synthetic() -> Synthetic {
    let cfg = config();
    let n = 3;
    let phi = (-DT_S / TAU_S).exp();
    let sd_gm = (P_INF * (1.0 - phi * phi)).sqrt();
    let sd_rw = (Q_RW * DT_S).sqrt();
    let mut g = Gen(7);
    // states[k] = all runs' states at epoch k, runs × n.
    let mut x: Vec<f64> = (0..N_RUNS)
        .flat_map(|_| [0.0, 1.0 + g.normal(), 1e-3 + 1e-4 * g.normal()])
        .collect();
    let mut epochs = vec![x.clone()];
    for _ in 0..STEPS {
        for r in x.chunks_mut(n) {
            r[0] += sd_rw * g.normal();
            r[1] = phi * r[1] + sd_gm * g.normal();
        }
        epochs.push(x.clone());
    }
    let mut analytic = Vec::new();
    let mut ensemble = Vec::new();
    let mut measurements = Vec::new();
    let mut kept = vec![Vec::new(); cfg.keep_runs as usize];
    for (k, xs) in epochs.iter().enumerate() {
        let k = k as u64;
        let (m, c) = analytic_at(k);
        analytic.push((k, m, c));
        let (m, c) = moments(xs, n);
        ensemble.push((k, m, c));
        let y: Option<Vec<f64>> = k.is_multiple_of(cfg.measurement_every).then(|| {
            xs.chunks(n)
                .map(|r| r[0] + r[1] + 0.1 * g.normal())
                .collect()
        });
        if let Some(y) = &y {
            let (m, c) = moments(y, 1);
            measurements.push((k, m, c));
        }
        for (i, run) in kept.iter_mut().enumerate() {
            run.push((
                k,
                xs[i * n..(i + 1) * n].to_vec(),
                y.as_ref().map(|y| vec![y[i]]),
            ));
        }
    }
    let joint_steps = cfg.joint_checkpoints[0].clone();
    let stacked: Vec<f64> = (0..N_RUNS)
        .flat_map(|r| {
            joint_steps
                .iter()
                .flat_map(|&k| epochs[k as usize][r * n..(r + 1) * n].to_vec())
                .collect::<Vec<_>>()
        })
        .collect();
    let (jm, jc) = moments(&stacked, n * joint_steps.len());
    let samples = cfg
        .checkpoints
        .iter()
        .map(|&k| (k, epochs[k as usize].clone()))
        .collect();
    let mut acceptance = Vec::new();
    for &k in &cfg.checkpoints {
        for i in 0..2i64 {
            acceptance.push(AcceptanceRecord {
                test: "variance".into(),
                state: i,
                step: k,
                statistic: 2950.0 + k as f64,
                dof: (N_RUNS - 1) as f64,
                p_value: 0.5 - 0.001 * k as f64,
                p_adjusted: 1.0,
                passed: true,
            });
        }
    }
    acceptance.push(AcceptanceRecord {
        test: "joint_lrt".into(),
        state: -1,
        step: 200,
        statistic: 41.5,
        dof: 45.0,
        p_value: 0.62,
        p_adjusted: 1.0,
        passed: true,
    });
    let summary = AcceptanceSummary {
        verdict: "accepted".into(),
        alpha: 0.01,
        tests: acceptance.len() as u64,
        rejected: 0,
        extra: BTreeMap::from([("method".to_string(), "holm".to_string())]),
    };
    let scenario = "# three independent blocks\nname = \"three_blocks\"\n[time]\ndt_s = 0.01\nduration_s = 2.0\n";
    Synthetic {
        config: cfg,
        analytic,
        ensemble,
        measurements,
        joint: (joint_steps, jm, jc),
        samples,
        kept,
        acceptance,
        summary,
        attachments: vec![
            ("scenario.toml".into(), scenario.as_bytes().to_vec()),
            (
                "accel.csv".into(),
                b"t_s,a_mps2\n0,0\n1,0.5\n2,1\n".to_vec(),
            ),
        ],
    }
}

fn tmp(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("log_tests")
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes the whole synthetic run in the order a real run would.
fn write(path: &Path, s: &Synthetic, options: &LogOptions, status: Status) {
    write_split(path, s, options, status, 1234);
}

/// [`write`], handing the raw sample over in two calls split after `cut` runs.
fn write_split(path: &Path, s: &Synthetic, options: &LogOptions, status: Status, cut: usize) {
    let mut w = LogWriter::create_with(path, &s.config, options).unwrap();
    for (name, bytes) in &s.attachments {
        w.attach(name, bytes).unwrap();
    }
    for ((k, am, ac), (_, em, ec)) in s.analytic.iter().zip(&s.ensemble) {
        w.write_analytic(*k, am, ac).unwrap();
        w.write_ensemble(*k, N_RUNS as u64, em, ec).unwrap();
    }
    for (k, m, c) in &s.measurements {
        w.write_measurement_moments(*k, N_RUNS as u64, m, c)
            .unwrap();
    }
    for (run, states) in s.kept.iter().enumerate() {
        for (k, x, y) in states {
            w.write_run_state(run as u64, *k, x, y.as_deref()).unwrap();
        }
    }
    for &k in &s.config.checkpoints {
        let (_, m, c) = &s.ensemble[k as usize];
        w.write_checkpoint(k, N_RUNS as u64, m, c).unwrap();
        let x = &s.samples[&k];
        w.write_samples(k, 0, &x[..3 * cut]).unwrap();
        if cut < N_RUNS {
            w.write_samples(k, cut as u64, &x[3 * cut..]).unwrap();
        }
    }
    w.write_joint(&s.joint.0, N_RUNS as u64, &s.joint.1, &s.joint.2)
        .unwrap();
    w.write_acceptance(&s.acceptance, &s.summary).unwrap();
    w.finish(status, N_RUNS as u64).unwrap();
}

// ---------------------------------------------------------------------------------------------
// A validator for the subset of JSON Schema the log uses: type, properties, required,
// additionalProperties: false, items, minimum, maximum.
// ---------------------------------------------------------------------------------------------

fn validate(schema: &Value, v: &Value, at: &str) -> Result<(), String> {
    if let Some(t) = schema.get("type").and_then(Value::as_str) {
        let ok = match t {
            "object" => v.is_object(),
            "array" => v.is_array(),
            "number" => v.is_number(),
            "integer" => v.is_i64() || v.is_u64(),
            "string" => v.is_string(),
            "boolean" => v.is_boolean(),
            other => return Err(format!("{at}: schema type `{other}` not supported")),
        };
        if !ok {
            return Err(format!("{at}: {v} is not of type {t}"));
        }
    }
    if let Some(min) = schema.get("minimum").and_then(Value::as_f64)
        && v.as_f64().is_some_and(|x| x < min)
    {
        return Err(format!("{at}: {v} < minimum {min}"));
    }
    if let Some(max) = schema.get("maximum").and_then(Value::as_f64)
        && v.as_f64().is_some_and(|x| x > max)
    {
        return Err(format!("{at}: {v} > maximum {max}"));
    }
    if let Some(obj) = v.as_object() {
        let props = schema.get("properties").and_then(Value::as_object);
        for r in schema
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            let r = r.as_str().unwrap();
            if !obj.contains_key(r) {
                return Err(format!("{at}: required property `{r}` missing"));
            }
        }
        for (k, x) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(s) => validate(s, x, &format!("{at}.{k}"))?,
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return Err(format!("{at}: property `{k}` not in the schema"));
                }
                None => {}
            }
        }
    }
    if let (Some(items), Some(arr)) = (schema.get("items"), v.as_array()) {
        for (i, x) in arr.iter().enumerate() {
            validate(items, x, &format!("{at}[{i}]"))?;
        }
    }
    Ok(())
}

#[test]
fn schema_validator_rejects_what_it_should() {
    let s: Value = serde_json::from_str(schema::MOMENTS_JSON).unwrap();
    let good = serde_json::json!({"t": 0.0, "step": 0, "runs": 0, "mean": [1.0], "std": [0.0], "cov": [0.0]});
    validate(&s, &good, "m").unwrap();
    for bad in [
        serde_json::json!({"t": 0.0, "step": 0, "runs": 0, "mean": [1.0], "std": [0.0]}),
        serde_json::json!({"t": 0.0, "step": 0.5, "runs": 0, "mean": [1.0], "std": [0.0], "cov": [0.0]}),
        serde_json::json!({"t": 0.0, "step": 0, "runs": 0, "mean": [null], "std": [0.0], "cov": [0.0]}),
        serde_json::json!({"t": 0.0, "step": 0, "runs": 0, "mean": [1.0], "std": [-1.0], "cov": [0.0]}),
        serde_json::json!({"t": 0.0, "step": 0, "runs": 0, "mean": [1.0], "std": [0.0], "cov": [0.0], "x": 1}),
    ] {
        assert!(validate(&s, &bad, "m").is_err(), "{bad}");
    }
}

// ---------------------------------------------------------------------------------------------

#[test]
fn round_trip_through_the_mcap_crate() {
    let s = synthetic();
    let dir = tmp("round_trip_mcap");
    let path = dir.join("run.mcap");
    write(&path, &s, &LogOptions::default(), Status::Complete);
    let bytes = std::fs::read(&path).unwrap();

    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("indexed log has a summary");
    assert!(!summary.chunk_indexes.is_empty());
    for schema in summary.schemas.values() {
        assert_eq!(schema.encoding, "jsonschema");
        let text = std::str::from_utf8(&schema.data).unwrap();
        assert_eq!(
            Some(text),
            schema::schema_text(&schema.name),
            "{}",
            schema.name
        );
        let v: Value = serde_json::from_str(text).unwrap();
        assert_eq!(v["type"], "object");
    }
    let mut topics: Vec<&str> = summary
        .channels
        .values()
        .map(|c| c.topic.as_str())
        .collect();
    topics.sort();
    assert_eq!(
        topics,
        [
            "/acceptance/results",
            "/analytic/moments",
            "/checkpoints/joint",
            "/checkpoints/moments",
            "/checkpoints/samples",
            "/ensemble/moments",
            "/measurements/moments",
            "/runs/0/state",
            "/runs/1/state",
        ]
    );

    // Every message: json on a jsonschema channel, valid against its schema, log_time =
    // publish_time = step · dt_ns, per-channel sequence 0, 1, 2, ...
    let mut seq: BTreeMap<String, u32> = BTreeMap::new();
    let mut count = 0u64;
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        let ch = &msg.channel;
        assert_eq!(ch.message_encoding, "json");
        let sch = ch.schema.as_ref().expect("every channel has a schema");
        let sv: Value = serde_json::from_slice(&sch.data).unwrap();
        let v: Value = serde_json::from_slice(&msg.data).unwrap();
        validate(&sv, &v, &ch.topic).unwrap();
        let step = v["step"].as_u64().unwrap();
        assert_eq!(msg.log_time, step * 10_000_000, "{}", ch.topic);
        assert_eq!(msg.publish_time, msg.log_time);
        let expect = seq.entry(ch.topic.clone()).or_insert(0);
        assert_eq!(msg.sequence, *expect, "{}", ch.topic);
        *expect += 1;
        count += 1;
    }
    let stats = summary.stats.as_ref().unwrap();
    assert_eq!(stats.message_count, count);
    assert_eq!(stats.message_start_time, 0);
    assert_eq!(stats.message_end_time, STEPS * 10_000_000);
    // Sample messages: 3000 runs of 3 states in blocks of 2730 runs aligned to multiples of it.
    assert_eq!(
        seq["/checkpoints/samples"],
        2 * s.config.checkpoints.len() as u32
    );

    // Metadata: run_config first, run_status last of all.
    let mut metas = summary.metadata_indexes.clone();
    metas.sort_by_key(|m| m.offset);
    let names: Vec<&str> = metas.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "truthsim.run_config",
            "truthsim.acceptance",
            "truthsim.run_status"
        ]
    );
    let cfg = mcap::read::metadata(&bytes, &metas[0]).unwrap().metadata;
    assert_eq!(cfg["format"], "truthsim.log/1");
    assert_eq!(cfg["seed"], "20240917");
    assert_eq!(cfg["states"], r#"["x_rw","x_gm","b"]"#);
    assert_eq!(cfg["units"], r#"["m","m/s","deg/s"]"#);
    assert_eq!(cfg["dt_s"], "0.01");
    assert_eq!(cfg["steps"], "200");
    assert_eq!(cfg["duration_s"], "2.0");
    assert_eq!(cfg["checkpoints"], "[1,2,5,10,50,100,200]");
    assert_eq!(cfg["joint_checkpoints"], "[[5,10,200]]");
    assert_eq!(cfg["duration_override_s"], "2");
    let acc = mcap::read::metadata(&bytes, &metas[1]).unwrap().metadata;
    assert_eq!(acc["verdict"], "accepted");
    assert_eq!(acc["alpha"], "0.01");
    assert_eq!(acc["tests"], s.acceptance.len().to_string());
    assert_eq!(acc["rejected"], "0");
    let status = mcap::read::metadata(&bytes, &metas[2]).unwrap().metadata;
    assert_eq!(status["status"], "complete");
    assert_eq!(status["runs_completed"], "3000");

    // Attachments: exact bytes, no wall-clock time.
    assert_eq!(summary.attachment_indexes.len(), 2);
    for (index, (name, data)) in summary.attachment_indexes.iter().zip(&s.attachments) {
        let a = mcap::read::attachment(&bytes, index).unwrap();
        assert_eq!(&a.name, name);
        assert_eq!(a.data.as_ref(), data.as_slice());
        assert_eq!((a.log_time, a.create_time), (0, 0));
    }
    assert_eq!(summary.attachment_indexes[0].media_type, "application/toml");
    assert_eq!(summary.attachment_indexes[1].media_type, "text/csv");
}

#[test]
fn round_trip_through_runlog() {
    let s = synthetic();
    let dir = tmp("round_trip_runlog");
    let path = dir.join("run.mcap");
    write(&path, &s, &LogOptions::default(), Status::Complete);
    let log = RunLog::open(&path).unwrap();

    assert_eq!(log.config, s.config);
    assert_eq!(log.status, Status::Complete);
    assert_eq!(log.runs_completed, N_RUNS as u64);
    assert_eq!(log.acceptance_summary.as_ref(), Some(&s.summary));
    assert_eq!(log.acceptance, s.acceptance);
    let same = |got: &[truthsim::Moments], want: &[(u64, Vec<f64>, Vec<f64>)], runs: u64| {
        assert_eq!(got.len(), want.len());
        for (g, (k, m, c)) in got.iter().zip(want) {
            assert_eq!((g.step as u64, g.runs, &g.mean, &g.cov), (*k, runs, m, c));
            // The reader checks t = step · dt_s and std = √cov_ii on every message it reads.
            assert_eq!(log.config.time(g.step as u64), *k as f64 * DT_S);
            let d = m.len();
            for i in 0..d {
                assert_eq!(g.std()[i], c[i * d + i].sqrt());
            }
        }
    };
    same(&log.analytic, &s.analytic, 0);
    same(&log.ensemble, &s.ensemble, N_RUNS as u64);
    same(&log.measurements, &s.measurements, N_RUNS as u64);
    let cps: Vec<_> = s
        .config
        .checkpoints
        .iter()
        .map(|&k| s.ensemble[k as usize].clone())
        .collect();
    same(&log.checkpoints, &cps, N_RUNS as u64);
    assert_eq!(log.joint.len(), 1);
    assert_eq!(
        (
            &log.joint[0].steps,
            log.joint[0].runs,
            &log.joint[0].mean,
            &log.joint[0].cov
        ),
        (
            &s.joint.0.iter().map(|&k| k as usize).collect::<Vec<_>>(),
            N_RUNS as u64,
            &s.joint.1,
            &s.joint.2
        )
    );
    assert_eq!(log.samples.len(), s.config.checkpoints.len());
    for sample in &log.samples {
        assert_eq!(sample.runs, N_RUNS as u64);
        assert_eq!(&sample.x, &s.samples[&sample.step]);
    }
    assert_eq!(log.runs.len(), 2);
    for (got, want) in log.runs.iter().zip(&s.kept) {
        assert_eq!(got.states.len(), want.len());
        for (g, (k, x, y)) in got.states.iter().zip(want) {
            assert_eq!((g.step, &g.x, &g.y), (*k, x, y));
        }
    }
    // Measurement epochs only carry y.
    assert!(log.runs[0].states[1].y.is_none());
    assert!(log.runs[0].states[5].y.is_some());
    assert_eq!(
        log.scenario_text().unwrap(),
        std::str::from_utf8(&s.attachments[0].1).unwrap()
    );
    assert_eq!(
        log.attachment("accel.csv").unwrap(),
        s.attachments[1].1.as_slice()
    );
    assert_eq!(log.time_range_ns, Some((0, STEPS * 10_000_000)));

    let text = log.summary();
    for needle in [
        "truthsim.log/1",
        "status        complete (3000 of 3000 runs completed)",
        "scenario      three_blocks",
        "seed          20240917",
        "x_rw [m], x_gm [m/s], b [deg/s]",
        "accepted (as stored in the log; `truthsim check` re-runs the tests): 0 of 15 tests rejected",
        "/ensemble/moments",
        "truthsim.Moments",
        "201 messages",
        "scenario.toml  application/toml",
        "duration_override_s",
    ] {
        assert!(text.contains(needle), "summary lacks `{needle}`:\n{text}");
    }
}

#[test]
fn identical_input_gives_identical_bytes() {
    let s = synthetic();
    let dir = tmp("identical");
    let one = LogOptions::default();
    let two = LogOptions {
        compression_threads: 2,
        ..LogOptions::default()
    };
    let zero = LogOptions {
        compression_threads: 0,
        ..LogOptions::default()
    };
    write(&dir.join("a.mcap"), &s, &one, Status::Complete);
    write(&dir.join("b.mcap"), &s, &one, Status::Complete);
    write(&dir.join("c.mcap"), &s, &two, Status::Complete);
    write(&dir.join("d.mcap"), &s, &zero, Status::Complete);
    write(&dir.join("e.mcap"), &s, &zero, Status::Complete);
    write_split(&dir.join("f.mcap"), &s, &one, Status::Complete, N_RUNS);
    let read = |f: &str| std::fs::read(dir.join(f)).unwrap();
    let a = read("a.mcap");
    assert!(
        a == read("b.mcap"),
        "same input, same options, different bytes"
    );
    assert!(
        a == read("f.mcap"),
        "the sample messages depend on how the caller split them"
    );
    assert!(
        a == read("c.mcap"),
        "1 and 2 compression threads give different bytes"
    );
    assert!(
        read("d.mcap") == read("e.mcap"),
        "0 threads is not deterministic"
    );
    // Whatever the bytes, the content is the same.
    let (la, ld) = (
        RunLog::open(dir.join("a.mcap")).unwrap(),
        RunLog::open(dir.join("d.mcap")).unwrap(),
    );
    assert_eq!(la.ensemble, ld.ensemble);
}

#[test]
fn interrupted_log_is_valid_and_says_so() {
    let s = synthetic();
    let dir = tmp("interrupted");
    let path = dir.join("run.mcap");
    let mut w = LogWriter::create(&path, &s.config).unwrap();
    w.attach("scenario.toml", &s.attachments[0].1).unwrap();
    for (k, m, c) in &s.analytic[..50] {
        w.write_analytic(*k, m, c).unwrap();
    }
    for (k, m, c) in &s.ensemble[..50] {
        w.write_ensemble(*k, 1234, m, c).unwrap();
    }
    w.finish(Status::Interrupted, 1234).unwrap();

    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("indexed");
    assert!(!summary.chunk_indexes.is_empty());
    let log = RunLog::open(&path).unwrap();
    assert_eq!(log.status, Status::Interrupted);
    assert_eq!(log.runs_completed, 1234);
    assert_eq!(log.ensemble.len(), 50);
    assert!(log.acceptance_summary.is_none());
    assert!(
        log.summary()
            .contains("status        interrupted (1234 of 3000 runs completed)")
    );
    assert!(log.summary().contains("acceptance    not run"));
}

/// Files in `dir` other than `keep`.
fn others(dir: &Path, keep: &str) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n != keep)
        .collect()
}

#[test]
fn unfinished_writer_leaves_no_log_and_keeps_an_existing_one() {
    let s = synthetic();
    let dir = tmp("dropped");
    let path = dir.join("run.mcap");

    // No file before: none after.
    {
        let mut w = LogWriter::create(&path, &s.config).unwrap();
        let (k, m, c) = &s.analytic[3];
        w.write_analytic(*k, m, c).unwrap();
        assert_eq!(
            others(&dir, "").len(),
            1,
            "the temporary file exists while writing"
        );
        assert!(!path.exists());
    }
    assert!(!path.exists());
    assert!(
        others(&dir, "").is_empty(),
        "temporary file left behind: {:?}",
        others(&dir, "")
    );

    // A good log before: untouched after a writer that never finished.
    write(&path, &s, &LogOptions::default(), Status::Complete);
    let before = std::fs::read(&path).unwrap();
    {
        let mut w = LogWriter::create(&path, &s.config).unwrap();
        for (k, m, c) in &s.analytic {
            w.write_analytic(*k, m, c).unwrap();
        }
        // A numerical failure mid-run: the caller bails out with `?`, dropping the writer.
        let (k, m, mut c) = s.ensemble[4].clone();
        c[4] = f64::NAN;
        assert!(matches!(
            w.write_ensemble(k, 3, &m, &c),
            Err(Error::Numerical(_))
        ));
    }
    assert!(
        std::fs::read(&path).unwrap() == before,
        "existing log was modified"
    );
    assert!(others(&dir, "run.mcap").is_empty());
    RunLog::open(&path).unwrap();
}

#[test]
fn non_finite_numbers_and_bad_values_are_refused() {
    let s = synthetic();
    let dir = tmp("non_finite");
    let mut w = LogWriter::create(dir.join("run.mcap"), &s.config).unwrap();
    let (k, m, c) = s.analytic[10].clone();
    let mut bad = m.clone();
    bad[1] = f64::INFINITY;
    let e = w.write_analytic(k, &bad, &c).unwrap_err().to_string();
    assert!(
        e.contains("/analytic/moments at step 10") && e.contains("mean[1] is inf"),
        "{e}"
    );
    let mut neg = c.clone();
    neg[8] = -1e-30;
    let e = w.write_ensemble(k, 3, &m, &neg).unwrap_err().to_string();
    assert!(e.contains("cov[2][2] = -1e-30 is negative"), "{e}");
    let e = w
        .write_run_state(1, 3, &[0.0, f64::NAN, 1.0], None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("/runs/1/state") && e.contains("x[1] is NaN"),
        "{e}"
    );
    let e = w
        .write_run_state(1, 5, &[0.0, 0.0, 1.0], Some(&[f64::NAN]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("y[0] is NaN"), "{e}");
    let mut x = s.samples[&5].clone();
    x[7] = f64::NEG_INFINITY;
    assert!(matches!(
        w.write_samples(5, 0, &x),
        Err(Error::Numerical(_))
    ));
    let mut r = s.acceptance[0].clone();
    r.p_adjusted = 1.5;
    let e = w
        .write_acceptance(&[r], &s.summary)
        .unwrap_err()
        .to_string();
    assert!(e.contains("p_adjusted = 1.5 is not in [0, 1]"), "{e}");
    // Good data still goes through on the same writer, and the log is valid.
    w.write_analytic(k, &m, &c).unwrap();
    w.finish(Status::Complete, 3).unwrap();
    let log = RunLog::open(dir.join("run.mcap")).unwrap();
    assert_eq!(log.analytic.len(), 1);
    assert!(log.ensemble.is_empty() && log.runs.is_empty() && log.samples.is_empty());
}

#[test]
fn attachments_are_unique_by_name() {
    let s = synthetic();
    let dir = tmp("attach");
    let mut w = LogWriter::create(dir.join("run.mcap"), &s.config).unwrap();
    w.attach("accel.csv", b"t,a\n0,1\n").unwrap();
    w.attach("accel.csv", b"t,a\n0,1\n").unwrap();
    assert!(matches!(
        w.attach("accel.csv", b"t,a\n0,2\n"),
        Err(Error::Input(_))
    ));
    w.finish(Status::Complete, 0).unwrap();
    assert_eq!(
        RunLog::open(dir.join("run.mcap"))
            .unwrap()
            .attachments
            .len(),
        1
    );
}

#[test]
fn bad_run_config_is_an_input_error_before_any_file_exists() {
    let dir = tmp("bad_config");
    let mut cfg = config();
    cfg.units.pop();
    let e = LogWriter::create(dir.join("run.mcap"), &cfg).err().unwrap();
    assert!(
        matches!(&e, Error::Input(i) if i.key == "truthsim.run_config.units"),
        "{e}"
    );
    assert!(others(&dir, "").is_empty());
    let e = LogWriter::create(&dir, &config()).err().unwrap();
    assert!(matches!(e, Error::Input(_)));
}

fn open_err(path: &Path) -> String {
    match RunLog::open(path) {
        Ok(_) => panic!("{} opened", path.display()),
        Err(e) => {
            assert_eq!(e.file, path.display().to_string());
            e.to_string()
        }
    }
}

#[test]
fn truncated_damaged_and_foreign_files_are_input_errors() {
    let s = synthetic();
    let dir = tmp("bad_files");
    let good = dir.join("good.mcap");
    write(&good, &s, &LogOptions::default(), Status::Complete);
    let bytes = std::fs::read(&good).unwrap();

    // Truncated anywhere: an InputError naming the file, never a panic.
    let cut = dir.join("cut.mcap");
    for len in [
        bytes.len() - 1,
        bytes.len() - 9,
        bytes.len() / 2,
        4096,
        100,
        8,
        3,
        0,
    ] {
        std::fs::write(&cut, &bytes[..len]).unwrap();
        let e = open_err(&cut);
        assert!(
            e.contains("truncated") || e.contains("not an MCAP file"),
            "{len}: {e}"
        );
    }
    // One flipped byte anywhere: an InputError naming the file, never a panic or an abort.
    let flip = dir.join("flip.mcap");
    let (mut tried, mut refused) = (0, 0);
    for at in (16..bytes.len() - 16).step_by(bytes.len() / 97) {
        let mut b = bytes.clone();
        b[at] ^= 0x55;
        std::fs::write(&flip, &b).unwrap();
        tried += 1;
        if let Err(e) = RunLog::open(&flip) {
            assert_eq!(e.file, flip.display().to_string());
            refused += 1;
        }
    }
    // Every record is under a CRC (chunks, data section, summary section, attachments).
    assert_eq!(refused, tried, "a flipped byte went unnoticed");
    // Not MCAP at all.
    let text = dir.join("notes.mcap");
    std::fs::write(&text, "just some text\n").unwrap();
    assert!(open_err(&text).contains("not an MCAP file"));
    // A missing file.
    assert!(open_err(&dir.join("missing.mcap")).contains("the log cannot be read"));
    // A valid MCAP file that some other program wrote.
    let foreign = dir.join("foreign.mcap");
    {
        let mut w = mcap::Writer::new(std::io::BufWriter::new(
            std::fs::File::create(&foreign).unwrap(),
        ))
        .unwrap();
        let ch = w
            .add_channel(0, "/chatter", "json", &BTreeMap::new())
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: 0,
            log_time: 1,
            publish_time: 1,
        };
        w.write_to_known_channel(&header, b"{\"data\": 1}").unwrap();
        w.finish().unwrap();
    }
    assert!(open_err(&foreign).contains("not a truthsim log"));
}

#[test]
fn inconsistent_truthsim_log_is_an_input_error() {
    let dir = tmp("inconsistent");
    // A raw MCAP with truthsim metadata but a message at the wrong log_time.
    let forged = dir.join("forged.mcap");
    {
        let mut w = mcap::Writer::new(std::io::BufWriter::new(
            std::fs::File::create(&forged).unwrap(),
        ))
        .unwrap();
        let mut meta = BTreeMap::new();
        for (k, v) in [
            ("format", "truthsim.log/1"),
            ("version", "0"),
            ("scenario", "x"),
            ("seed", "1"),
            ("runs", "10"),
            ("dt_s", "0.5"),
            ("dt_ns", "500000000"),
            ("steps", "4"),
            ("duration_s", "2.0"),
            ("states", "[\"a\"]"),
            ("units", "[\"m\"]"),
            ("measurements", "[]"),
            ("measurement_every", "0"),
            ("qd_method", "exact"),
            ("rng", "r"),
            ("record_every", "1"),
            ("checkpoints", "[]"),
            ("joint_checkpoints", "[]"),
            ("keep_runs", "0"),
            ("sample_runs", "0"),
        ] {
            meta.insert(k.to_string(), v.to_string());
        }
        w.write_metadata(&mcap::records::Metadata {
            name: "truthsim.run_config".into(),
            metadata: meta,
        })
        .unwrap();
        let sid = w
            .add_schema(
                schema::SCHEMA_MOMENTS,
                "jsonschema",
                schema::MOMENTS_JSON.as_bytes(),
            )
            .unwrap();
        let ch = w
            .add_channel(sid, "/analytic/moments", "json", &BTreeMap::new())
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: 0,
            log_time: 7,
            publish_time: 7,
        };
        let body = br#"{"t":0.5,"step":1,"runs":0,"mean":[0.0],"std":[1.0],"cov":[1.0]}"#;
        w.write_to_known_channel(&header, body).unwrap();
        let status = BTreeMap::from([
            ("status".to_string(), "complete".to_string()),
            ("runs_completed".to_string(), "10".to_string()),
        ]);
        w.write_metadata(&mcap::records::Metadata {
            name: "truthsim.run_status".into(),
            metadata: status,
        })
        .unwrap();
        w.finish().unwrap();
    }
    let e = open_err(&forged);
    assert!(
        e.contains("/analytic/moments step 1") && e.contains("expected step * dt_ns = 500000000"),
        "{e}"
    );
}

#[test]
fn report_svg_shows_states_bands_and_verdict() {
    let s = synthetic();
    let dir = tmp("report");
    let path = dir.join("run.mcap");
    write(&path, &s, &LogOptions::default(), Status::Complete);
    let log = RunLog::open(&path).unwrap();
    let svg = truthsim::plot::report_svg(&log).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    for needle in [
        "truthsim report — three_blocks",
        "3000 runs · seed 20240917",
        "Verdict: ACCEPTED — 0 of 15 tests rejected",
        "x_rw: standard deviation",
        "x_gm: mean",
        "σ(x_rw) [m]",
        "mean(b) [1e-3 deg/s]",
        "99 % band",
        "t [s]",
        "<polygon",
    ] {
        assert!(svg.contains(needle), "report lacks `{needle}`");
    }
    assert_eq!(svg.matches("<svg").count(), 1);
    // A rejected test shows in the verdict and as a red checkpoint.
    let mut log = log;
    log.acceptance[3].passed = false;
    log.acceptance[3].p_adjusted = 1e-6;
    let sm = log.acceptance_summary.as_mut().unwrap();
    sm.rejected = 1;
    sm.verdict = "rejected".into();
    let svg = truthsim::plot::report_svg(&log).unwrap();
    assert!(svg.contains("Verdict: REJECTED — 1 of 15"));
    assert!(
        svg.contains("Rejected: variance on x_gm at t = 0.02 s (Holm p = 1.00e-6)"),
        "{svg}"
    );
    assert_eq!(
        svg.matches(r##"stroke="#d62728" stroke-width="2.5"/>"##)
            .count(),
        2 + 1
    );
    std::fs::write(dir.join("report.svg"), svg).unwrap();
}

/// Writes `docs/img/example-report.svg` and a log for the Python check; run on purpose with
/// `cargo test --release --test main log::example_report -- --ignored`.
#[test]
#[ignore]
fn example_report() {
    let s = synthetic();
    let dir = tmp("example");
    let path = dir.join("example.mcap");
    write(&path, &s, &LogOptions::default(), Status::Complete);
    let log = RunLog::open(&path).unwrap();
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/img/example-report.svg");
    truthsim::plot::write_report(&log, &out).unwrap();
    println!("log: {}\nreport: {}", path.display(), out.display());
}

/// The write cost of a typical run's log: 10 000 epochs × n = 5 of both moment topics and
/// 10 kept runs. A measurement, not a timed test: `cargo test --release --test main
/// log::write_cost -- --ignored --nocapture`.
#[test]
#[ignore]
fn write_cost() {
    let n = 5;
    let epochs = 10_001u64;
    let cfg = RunConfig {
        scenario: "cost".into(),
        seed: 1,
        runs: 1000,
        dt_s: 0.01,
        dt_ns: 10_000_000,
        steps: epochs - 1,
        states: (0..n).map(|i| format!("s{i}")).collect(),
        units: vec!["m".into(); n],
        qd_method: "exact".into(),
        rng: "test".into(),
        keep_runs: 10,
        ..RunConfig::default()
    };
    let mut g = Gen(3);
    let mean: Vec<Vec<f64>> = (0..epochs)
        .map(|_| (0..n).map(|_| g.normal()).collect())
        .collect();
    let cov: Vec<Vec<f64>> = (0..epochs)
        .map(|_| {
            let a: Vec<f64> = (0..n * n).map(|_| g.normal()).collect();
            let mut c = vec![0.0; n * n];
            for i in 0..n {
                for j in 0..n {
                    c[i * n + j] = (0..n).map(|k| a[i * n + k] * a[j * n + k]).sum();
                }
            }
            c
        })
        .collect();
    let xs: Vec<Vec<f64>> = (0..epochs * 10)
        .map(|_| (0..n).map(|_| g.normal()).collect())
        .collect();
    let dir = tmp("cost");
    for options in [
        LogOptions::default(),
        LogOptions {
            compression_threads: 0,
            ..LogOptions::default()
        },
        LogOptions {
            compression_level: 3,
            ..LogOptions::default()
        },
    ] {
        let path = dir.join("cost.mcap");
        let start = std::time::Instant::now();
        let mut w = LogWriter::create_with(&path, &cfg, &options).unwrap();
        for k in 0..epochs {
            let (m, c) = (&mean[k as usize], &cov[k as usize]);
            w.write_analytic(k, m, c).unwrap();
            w.write_ensemble(k, 1000, m, c).unwrap();
        }
        for r in 0..10u64 {
            for k in 0..epochs {
                w.write_run_state(r, k, &xs[(r * epochs + k) as usize], None)
                    .unwrap();
            }
        }
        w.finish(Status::Complete, 1000).unwrap();
        let secs = start.elapsed().as_secs_f64();
        let size = std::fs::metadata(&path).unwrap().len();
        println!(
            "threads {} level {}: {:.3} s, {:.1} MB, {} messages",
            options.compression_threads,
            options.compression_level,
            secs,
            size as f64 / 1e6,
            2 * epochs + 10 * epochs
        );
        let start = std::time::Instant::now();
        let log = RunLog::open(&path).unwrap();
        println!(
            "  read back in {:.3} s ({} ensemble epochs)",
            start.elapsed().as_secs_f64(),
            log.ensemble.len()
        );
    }
}

type Epoch = (u64, u64, Vec<f64>, Vec<f64>);

fn view(v: &[Epoch]) -> Vec<MomentsAt<'_>> {
    v.iter()
        .map(|(step, runs, mean, cov)| MomentsAt {
            step: *step,
            runs: *runs,
            mean,
            cov,
        })
        .collect()
}

/// A run config with `steps` steps, one checkpoint at the end, no kept runs, no measurements:
/// a log of moment records only.
fn moments_only(steps: u64) -> RunConfig {
    RunConfig {
        steps,
        checkpoints: vec![steps],
        joint_checkpoints: Vec::new(),
        keep_runs: 0,
        measurements: Vec::new(),
        measurement_every: 0,
        ..config()
    }
}

/// The batch writers encode in parallel but must give the bytes of one-by-one writing, and
/// report the first bad record in order whatever thread finds one first.
#[test]
fn batch_writers_match_one_by_one_writing() {
    let steps = 5000u64; // ≫ the writers' 256-message pieces and 4096-message windows
    let cfg = moments_only(steps);
    let n = 3;
    let epoch = |k: u64| {
        let x = k as f64;
        let mean: Vec<f64> = (0..n).map(|i| (x * 0.37 + i as f64).sin()).collect();
        let mut cov = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                cov[i * n + j] = if i == j {
                    1.0 + x / 7.0
                } else {
                    0.1 / (1.0 + x)
                };
            }
        }
        (mean, cov)
    };
    let data: Vec<(Vec<f64>, Vec<f64>)> = (0..=steps).map(epoch).collect();
    let at = |data: &[(Vec<f64>, Vec<f64>)], runs: u64| -> Vec<(u64, u64, Vec<f64>, Vec<f64>)> {
        data.iter()
            .enumerate()
            .map(|(k, (m, c))| (k as u64, runs, m.clone(), c.clone()))
            .collect()
    };
    let dir = tmp("batch");
    let one_by_one = dir.join("one.mcap");
    let mut w = LogWriter::create(&one_by_one, &cfg).unwrap();
    for (k, (m, c)) in data.iter().enumerate() {
        w.write_analytic(k as u64, m, c).unwrap();
    }
    for (k, (m, c)) in data.iter().enumerate() {
        w.write_ensemble(k as u64, 1000, m, c).unwrap();
    }
    w.finish(Status::Complete, 1000).unwrap();

    let batch = dir.join("batch.mcap");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    let (analytic, ensemble) = (at(&data, 0), at(&data, 1000));
    pool.install(|| {
        let mut w = LogWriter::create(&batch, &cfg).unwrap();
        w.write_analytic_all(&view(&analytic)).unwrap();
        w.write_ensemble_all(&view(&ensemble)).unwrap();
        w.finish(Status::Complete, 1000).unwrap();
    });
    assert!(
        std::fs::read(&one_by_one).unwrap() == std::fs::read(&batch).unwrap(),
        "batch writing changed the log's bytes"
    );

    // Two bad records far apart: the error names the first one, in any pool.
    let mut bad = ensemble.clone();
    bad[3900].2[1] = f64::NAN; // same 4096-message window, a later piece
    bad[3100].3[4] = -1.0;
    for threads in [1, 4] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let msg = pool.install(|| {
            let mut w = LogWriter::create(dir.join("bad.mcap"), &cfg).unwrap();
            let e = w.write_ensemble_all(&view(&bad)).unwrap_err();
            drop(w);
            e.to_string()
        });
        assert!(
            msg.contains("step 3100") && msg.contains("cov[1][1]"),
            "{threads} threads: {msg}"
        );
    }
    assert!(!dir.join("bad.mcap").exists(), "a failed writer left a log");
    // After the error the log holds what one-by-one writing would: every record before it.
    // Returns the batch writer's error.
    let after_error = |records: &[Epoch], name: &str| -> String {
        let by_one = dir.join(format!("{name}_one.mcap"));
        let mut w = LogWriter::create(&by_one, &cfg).unwrap();
        for (step, runs, mean, cov) in records {
            if w.write_ensemble(*step, *runs, mean, cov).is_err() {
                break;
            }
        }
        w.finish(Status::Interrupted, 1000).unwrap();
        let by_batch = dir.join(format!("{name}_batch.mcap"));
        let msg = pool.install(|| {
            let mut w = LogWriter::create(&by_batch, &cfg).unwrap();
            let e = w
                .write_ensemble_all(&view(records))
                .unwrap_err()
                .to_string();
            w.finish(Status::Interrupted, 1000).unwrap();
            e
        });
        assert!(
            std::fs::read(&by_one).unwrap() == std::fs::read(&by_batch).unwrap(),
            "{name}: after an invalid record the batch writer left other messages than \
             one-by-one writing"
        );
        msg
    };
    after_error(&bad, "bad");
    // A bad record in the second window only: it is found while the first window is being
    // written (the pipelined case).
    let mut late = ensemble.clone();
    late[4500].2[0] = f64::INFINITY;
    let msg = after_error(&late, "late");
    assert!(msg.contains("step 4500"), "{msg}");
}

/// A log of several MiB (so the writer asks the kernel for early write-back a few times, and
/// mcap seeks back over those bytes to patch chunk headers) reads back complete and exact.
#[test]
fn a_log_larger_than_the_write_back_stride_reads_back_exactly() {
    let steps = 80_000u64;
    let cfg = moments_only(steps);
    let n = 3;
    // Digits that do not compress: a cheap hash of (k, i) as the mean.
    let value = |k: u64, i: usize| {
        let h = (k.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (i as u64) << 7)
            .wrapping_mul(0xbf58_476d_1ce4_e5b9);
        (h >> 11) as f64 / (1u64 << 53) as f64
    };
    let cov: Vec<f64> = (0..n * n)
        .map(|e| if e % (n + 1) == 0 { 1.0 } else { 0.0 })
        .collect();
    let dir = tmp("writeback");
    let path = dir.join("big.mcap");
    let mut w = LogWriter::create(&path, &cfg).unwrap();
    for k in 0..=steps {
        let mean: Vec<f64> = (0..n).map(|i| value(k, i)).collect();
        w.write_ensemble(k, 1000, &mean, &cov).unwrap();
    }
    w.finish(Status::Complete, 1000).unwrap();
    let size = std::fs::metadata(&path).unwrap().len();
    assert!(
        size > 3 << 20,
        "only {size} bytes: the write-back path is not exercised"
    );
    let log = RunLog::open(&path).expect("the log reads back");
    assert_eq!(log.ensemble.len() as u64, steps + 1);
    for (k, m) in log.ensemble.iter().enumerate() {
        assert_eq!(m.step, k);
        for i in 0..n {
            assert_eq!(
                m.mean[i].to_bits(),
                value(k as u64, i).to_bits(),
                "step {k}"
            );
        }
    }
}
