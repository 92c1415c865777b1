//! Must-fail variants (`scenarios/must-fail/`): each is its correct twin with one defect, and the binary must reject it — `truthsim check LOG --against TWIN` exits 1, and so do `run` and `check LOG` alone when the defect is a `[mutation]` of the simulated side.
//!
//! Everything here runs at α = 1e-3 (the fixed-seed level of `docs/statistics.md` §6), stricter
//! than the scenarios' CLI level 0.01, at the N the issue binds each variant to. Controls: the twin
//! itself passes at the variant's N and seed, and each variant file differs from its twin in
//! exactly the defect it names.

use std::path::{Path, PathBuf};
use std::process::Command;

use truthsim::pipeline::Overrides;
use truthsim::scenario::Scenario;

use crate::acceptance_scenarios::{ALPHA_FIXED_SEED, prepare, rejections, run_acceptance};

/// The shipped variants: (file stem in `scenarios/must-fail/`, correct twin, N).
pub const VARIANTS: &[(&str, &str, u64)] = &[
    (
        "double_integrator_first_order_qd",
        "double_integrator",
        1000,
    ),
    ("double_integrator_qd_diagonal", "double_integrator", 1000),
    ("ex4_17_qd_x1.1", "ex4_17_rw_bias", 20_000),
    ("gauss_markov_beta_x1.1", "gauss_markov_stationary", 10_000),
    ("random_walk_noise_per_sample", "random_walk", 1000),
    ("random_walk_uniform_noise", "random_walk", 10_000),
    ("ins_ned_gyro_bias_sign", "ins_ned_stationary", 1000),
];

pub fn variant_path(stem: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join("must-fail")
        .join(format!("{stem}.toml"))
}

fn truthsim(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_truthsim"))
        .args(args)
        .output()
        .expect("the truthsim binary runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A fresh scratch folder for one test, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Scratch {
        let dir =
            std::env::temp_dir().join(format!("truthsim-must-fail-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        Scratch(dir)
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 temp path")
}

/// `check --json` verdict and the rejected tests it names.
fn check_json(args: &[&str]) -> (i32, serde_json::Value) {
    let mut all = args.to_vec();
    all.push("--json");
    let (code, out, err) = truthsim(&all);
    let v: serde_json::Value = serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("check --json printed no JSON ({e}): {out}\n{err}"));
    (code, v)
}

fn rejected_names(v: &serde_json::Value) -> Vec<String> {
    let mut names: Vec<String> = v["report"]["tests"]
        .as_array()
        .expect("tests")
        .iter()
        .filter(|t| t["passed"] == false)
        .map(|t| format!("{}@{}", t["test"].as_str().unwrap_or("?"), t["step"]))
        .collect();
    for f in v["report"]["structural"].as_array().expect("structural") {
        if f["passed"] == false {
            names.push(format!(
                "structural:{}@{}",
                f["check"].as_str().unwrap_or("?"),
                f["step"]
            ));
        }
    }
    names
}

/// The whole must-fail protocol for one variant.
fn must_fail(stem: &str, twin: &str, n: u64) {
    let path = variant_path(stem);
    let variant = Scenario::load(s(&path)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(variant.name, stem, "name key = file stem");
    assert_eq!(variant.ensemble.runs, n, "{stem}: N bound by the issue");
    let is_mutation = variant.mutation.is_some();
    let alpha = ALPHA_FIXED_SEED.to_string();
    let dir = Scratch::new(stem);
    let log = dir.path("variant.mcap");

    // 1. The variant's own run: a [mutation] breaks only the simulated side, so the run's own
    //    acceptance rejects it; a model edit is a correct simulation of another model and passes.
    let (code, out, err) = truthsim(&[
        "run",
        s(&path),
        "--out",
        s(&log),
        "--quiet",
        "--alpha",
        &alpha,
    ]);
    let expected = if is_mutation { 1 } else { 0 };
    assert_eq!(
        code, expected,
        "{stem}: `truthsim run` exit code\n{out}\n{err}"
    );
    assert!(log.is_file(), "{stem}: no log written");

    // 2. Against the correct twin: rejected.
    let (code, v) = check_json(&["check", s(&log), "--against", twin, "--alpha", &alpha]);
    let rejected = rejected_names(&v);
    assert_eq!(
        (code, v["verdict"].as_str()),
        (1, Some("rejected")),
        "{stem} is not rejected against {twin}"
    );
    assert!(!rejected.is_empty());
    assert_eq!(v["runs"].as_u64(), Some(n));
    println!(
        "{stem}: check --against {twin} rejects {} of {} tests: {}",
        rejected.len(),
        v["report"]["tests"].as_array().map_or(0, Vec::len),
        rejected.join(", ")
    );

    // 3. Against the scenario attached to the log (the variant itself).
    let (code, v) = check_json(&["check", s(&log), "--alpha", &alpha]);
    assert_eq!(
        code,
        expected,
        "{stem}: `check LOG` alone; rejected: {:?}",
        rejected_names(&v)
    );
}

/// Control: the twin passes at the variant's N and seed, so the rejection above is the defect's
/// doing and not a property of N or of the seed.
fn twin_passes_at_variant_settings(stem: &str, twin: &str) {
    let variant = Scenario::load(s(&variant_path(stem))).unwrap_or_else(|e| panic!("{e}"));
    let prepared = prepare(
        twin,
        &Overrides {
            runs: Some(variant.ensemble.runs),
            seed: Some(variant.ensemble.seed),
            alpha: Some(ALPHA_FIXED_SEED),
            ..Overrides::default()
        },
    );
    let (_, report) = run_acceptance(&prepared, ALPHA_FIXED_SEED);
    assert!(
        report.accepted(),
        "{twin} at N = {}, seed {} is rejected: investigate\n{}",
        variant.ensemble.runs,
        variant.ensemble.seed,
        rejections(&report)
    );
}

/// The variant is its twin plus exactly the defect it names: the same grid, design and seed;
/// the same model for a `[mutation]`; for a model edit the same model except the named entry.
fn differs_from_twin_only_by_its_defect(stem: &str, twin: &str) {
    let v = Scenario::load(s(&variant_path(stem))).unwrap_or_else(|e| panic!("{e}"));
    let t = Scenario::load(twin).unwrap_or_else(|e| panic!("{e}"));
    assert!(t.mutation.is_none(), "{twin} is a correct scenario");
    assert_eq!(v.grid.dt_ns(), t.grid.dt_ns(), "{stem}: dt");
    assert_eq!(v.grid.steps(), t.grid.steps(), "{stem}: steps");
    assert_eq!(v.acceptance.checkpoints, t.acceptance.checkpoints, "{stem}");
    assert_eq!(v.acceptance.joint, t.acceptance.joint, "{stem}");
    assert_eq!(v.acceptance.normality, t.acceptance.normality, "{stem}");
    assert_eq!(v.ensemble.seed, t.ensemble.seed, "{stem}: seed");
    assert_eq!(v.model.state_names(), t.model.state_names(), "{stem}");
    assert_eq!(v.model.g(), t.model.g(), "{stem}: G");
    assert_eq!(v.model.q(), t.model.q(), "{stem}: Q");
    assert_eq!(v.model.p0(), t.model.p0(), "{stem}: P0");
    assert_eq!(v.model.x0_mean(), t.model.x0_mean(), "{stem}: mean");
    let (fv, ft) = (v.model.f_at(0.0), t.model.f_at(0.0));
    if v.mutation.is_some() {
        assert_eq!(
            format!("{:?}", v.model.parts()),
            format!("{:?}", t.model.parts()),
            "{stem}: a [mutation] variant keeps the twin's model"
        );
    } else {
        let diff: Vec<(usize, usize)> = (0..fv.nrows())
            .flat_map(|i| (0..fv.ncols()).map(move |j| (i, j)))
            .filter(|&(i, j)| fv[(i, j)] != ft[(i, j)])
            .collect();
        assert!(!diff.is_empty(), "{stem}: a model edit must change F");
        println!("{stem}: F differs from {twin} at {diff:?}");
    }
}

macro_rules! variant_tests {
    ($($test:ident => $idx:literal,)*) => {
        $(
            #[test]
            fn $test() {
                let (stem, twin, n) = VARIANTS[$idx];
                differs_from_twin_only_by_its_defect(stem, twin);
                must_fail(stem, twin, n);
                twin_passes_at_variant_settings(stem, twin);
            }
        )*
    };
}

variant_tests! {
    double_integrator_first_order_qd_is_rejected => 0,
    double_integrator_qd_diagonal_is_rejected => 1,
    ex4_17_qd_x1_1_is_rejected => 2,
    gauss_markov_beta_x1_1_is_rejected => 3,
    random_walk_noise_per_sample_is_rejected => 4,
    random_walk_uniform_noise_is_rejected => 5,
    ins_ned_gyro_bias_sign_is_rejected => 6,
}

#[test]
fn every_must_fail_file_is_tested() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join("must-fail");
    let mut files: Vec<String> = std::fs::read_dir(&dir)
        .expect("scenarios/must-fail")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .map(|p| p.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let mut listed: Vec<String> = VARIANTS.iter().map(|v| v.0.to_string()).collect();
    listed.sort();
    assert_eq!(
        files, listed,
        "every variant file needs an entry in VARIANTS"
    );
    for (stem, twin, _) in VARIANTS {
        let text = std::fs::read_to_string(variant_path(stem)).expect("read");
        assert!(
            text.starts_with("# MUST FAIL"),
            "{stem}: the header comment says what it breaks"
        );
        assert!(
            text.contains(&format!("`{twin}`")) || text.contains(&format!("--against {twin}")),
            "{stem}: the header names its twin {twin}"
        );
    }
}
