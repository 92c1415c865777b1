//! Scenario files: every shipped scenario validates, assembles to the book's matrices and converts datasheet units correctly; every malformed fixture fails at its stated key; the parser never panics.

use std::collections::BTreeSet;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use faer::Mat;
use proptest::prelude::*;
use truthsim::blocks::GaussMarkov1;
use truthsim::discrete::QdMethod;
use truthsim::model::Profile;
use truthsim::scenario::{NoiseDistribution, Scenario, builtin_names, builtin_text};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn files_in(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == ext))
        .collect();
    v.sort();
    v
}

fn builtin(name: &str) -> Scenario {
    Scenario::load(name).unwrap_or_else(|e| panic!("{e}"))
}

fn no_files(name: &str) -> Result<Vec<u8>, String> {
    Err(format!("no file {name}"))
}

fn parse(text: &str) -> Result<Scenario, truthsim::error::InputError> {
    Scenario::from_str(text, "test.toml", &no_files)
}

fn assert_mat(a: &Mat<f64>, b: &[&[f64]], what: &str) {
    assert_eq!(a.nrows(), b.len(), "{what}: rows");
    for (i, row) in b.iter().enumerate() {
        assert_eq!(a.ncols(), row.len(), "{what}: cols");
        for (j, v) in row.iter().enumerate() {
            assert_eq!(a[(i, j)], *v, "{what}[{i}][{j}]");
        }
    }
}

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs()) || a == b
}

#[test]
fn folder_and_builtins_match_and_all_validate() {
    let folder: BTreeSet<String> = files_in(&root().join("scenarios"), "toml")
        .iter()
        .map(|p| p.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    let builtins: BTreeSet<String> = builtin_names().into_iter().map(|(n, _)| n).collect();
    assert_eq!(folder, builtins, "scenarios/ and the built-in list differ");
    for (name, description) in builtin_names() {
        assert!(!description.is_empty(), "{name} has no description");
        let from_builtin = builtin(&name);
        assert_eq!(
            from_builtin.name, name,
            "the name key must equal the file stem"
        );
        assert_eq!(from_builtin.source.origin, format!("builtin:{name}"));
        let path = root().join("scenarios").join(format!("{name}.toml"));
        let from_file = Scenario::load(path.to_str().unwrap()).unwrap_or_else(|e| panic!("{e}"));
        // The compiled-in text is the file's text, and both routes give the same model.
        assert_eq!(
            builtin_text(&name).unwrap(),
            std::fs::read_to_string(&path).unwrap()
        );
        assert_eq!(from_file.source.text, from_builtin.source.text);
        assert_eq!(
            from_file.source.attachments,
            from_builtin.source.attachments
        );
        assert_eq!(
            format!("{:?}", from_file.model.parts()),
            format!("{:?}", from_builtin.model.parts())
        );
        // Each file opens with a comment naming what it must match.
        let text = builtin_text(&name).unwrap();
        assert!(
            text.starts_with("# "),
            "{name} must open with a header comment"
        );
        assert!(
            text.contains("closed form") || text.contains("book values"),
            "{name}"
        );
        // Sensible defaults for a quick `run`.
        let s = &from_builtin;
        assert!((1000..=10_000).contains(&s.ensemble.runs), "{name}: runs");
        let run_steps = s.ensemble.runs as f64 * s.grid.steps() as f64;
        // ins_ned_flight is the INS speed workload its issue fixes (10 min at 100 Hz, 1 000
        // runs: 6·10⁷ run-steps, a few seconds), and ins_ned_gnss is that flight aided; every
        // other scenario is a quick run.
        let limit = if name.starts_with("ins_ned_") {
            6e7
        } else {
            2.5e7
        };
        assert!(
            run_steps <= limit,
            "{name}: {run_steps} run-steps is not a quick run"
        );
        let cps = s.acceptance.checkpoints.as_ref().expect("checkpoints");
        assert_eq!(
            cps[0], 1,
            "{name}: checkpoints must start at the first step"
        );
        assert_eq!(
            *cps.last().unwrap(),
            s.grid.steps(),
            "{name}: and include the last"
        );
        assert!(s.acceptance.joint.as_ref().is_some_and(|j| j.len() >= 2));
        assert!(s.ensemble.keep_runs >= 1);
    }
    assert_eq!(Scenario::default_name(), "ex4_18_ins_1d");
    assert!(
        builtin_names()
            .iter()
            .any(|(n, _)| n == Scenario::default_name())
    );
}

#[test]
fn example_4_18_assembles_to_the_spec_matrices() {
    let s = builtin("ex4_18_ins_1d");
    let m = &s.model;
    assert_eq!(m.state_names(), ["dp", "dv", "dk", "db_a", "zeta"]);
    let units: Vec<&str> = m.states().iter().map(|s| s.unit.as_str()).collect();
    assert_eq!(units, ["m", "m/s", "1", "m/s^2", "m"]);
    assert!(m.is_time_varying());
    let beta = 1.0 / 60.0;
    for t in [0.0, 0.37, 5.0, 12.5, 99.99] {
        let a = (2.0 * PI * t / 20.0).sin();
        let f = m.f_at(t);
        let expect: [&[f64]; 5] = [
            &[0.0, 1.0, 0.0, 0.0, 0.0],
            &[0.0, 0.0, f[(1, 2)], 1.0, 0.0],
            &[0.0; 5],
            &[0.0; 5],
            &[0.0, 0.0, 0.0, 0.0, -beta],
        ];
        assert_mat(&f, &expect, "F");
        assert!(
            rel_close(f[(1, 2)], a, 1e-15),
            "a({t}) = {} vs {a}",
            f[(1, 2)]
        );
    }
    // G w = [0, ν_a, 0, ω_b, ω_ζ]ᵀ (columns in block order: ν_a, ω_b, ω_ζ).
    assert_mat(
        m.g(),
        &[
            &[0.0, 0.0, 0.0],
            &[1.0, 0.0, 0.0],
            &[0.0, 0.0, 0.0],
            &[0.0, 1.0, 0.0],
            &[0.0, 0.0, 1.0],
        ],
        "G",
    );
    assert_eq!(m.noise_names(), ["nu_a", "w_db_a", "w_zeta"]);
    assert_mat(m.h().unwrap(), &[&[1.0, 0.0, 0.0, 0.0, 1.0]], "H");
    assert_eq!(m.measurement_names(), ["y_p"]);
    assert!(rel_close(m.r().unwrap()[(0, 0)], 1.0, 1e-15));
    let q = m.q();
    let g0: f64 = 9.80665;
    assert!(rel_close(q[(0, 0)], (0.1f64 / 60.0).powi(2), 1e-14), "VRW");
    assert!(
        rel_close(q[(1, 1)], (0.3e-3 * g0 / 60.0).powi(2), 1e-14),
        "bias RW"
    );
    assert!(
        rel_close(q[(2, 2)], 2.0 * 0.25 / 60.0, 1e-14),
        "GM Q = 2σ²/τ"
    );
    let p0 = m.p0();
    assert!(rel_close(p0[(0, 0)], 1.0, 1e-15));
    assert!(rel_close(p0[(1, 1)], 0.0025, 1e-14));
    assert!(rel_close(p0[(2, 2)], 2.5e-7, 1e-14), "500 ppm");
    assert!(rel_close(p0[(3, 3)], (2e-3 * g0).powi(2), 1e-14), "2 mg");
    assert!(rel_close(p0[(4, 4)], 0.25, 1e-14), "GM starts stationary");
    assert_eq!(s.grid.steps(), 10_000);
    assert_eq!(s.grid.dt_ns(), 10_000_000);
    assert_eq!(s.measurement_every, 100);
    // 10 000 steps are decimated to about 1 000 records by default.
    assert_eq!(s.record_every, 10);
    // Conversions are recorded for the CLI.
    assert!(
        s.notes
            .iter()
            .any(|n| n.contains("model.blocks[0].density") && n.contains("m/s/sqrt(hr)")),
        "{:#?}",
        s.notes
    );
}

#[test]
fn example_4_18_raw_and_block_forms_are_the_same_model() {
    let a = builtin("ex4_18_ins_1d").model;
    let b = builtin("ex4_18_raw").model;
    assert_eq!(a.state_names(), b.state_names());
    assert_eq!(a.noise_names(), b.noise_names());
    let same = |x: &Mat<f64>, y: &Mat<f64>, what: &str| {
        assert_eq!((x.nrows(), x.ncols()), (y.nrows(), y.ncols()), "{what}");
        for i in 0..x.nrows() {
            for j in 0..x.ncols() {
                assert!(
                    rel_close(x[(i, j)], y[(i, j)], 1e-14),
                    "{what}[{i}][{j}]: {} vs {}",
                    x[(i, j)],
                    y[(i, j)]
                );
            }
        }
    };
    for t in [0.0, 1.0, 7.3, 50.0] {
        same(&a.f_at(t), &b.f_at(t), "F(t)");
    }
    same(a.g(), b.g(), "G");
    same(a.q(), b.q(), "Q");
    same(a.p0(), b.p0(), "P0");
    same(a.h().unwrap(), b.h().unwrap(), "H");
    same(a.r().unwrap(), b.r().unwrap(), "R");
}

#[test]
fn example_4_17_mixes_raw_nominal_and_a_block() {
    let s = builtin("ex4_17_rw_bias");
    let m = &s.model;
    assert_eq!(m.state_names(), ["dp", "dv", "db_a"]);
    assert_mat(
        m.f0(),
        &[&[0.0, 1.0, 0.0], &[0.0, 0.0, 1.0], &[0.0, 0.0, 0.0]],
        "F",
    );
    assert_mat(m.g(), &[&[0.0], &[0.0], &[1.0]], "G");
    assert!(rel_close(m.q()[(0, 0)], 9e-10, 1e-14));
    assert_eq!(m.p0()[(0, 1)], 0.05);
    assert!(rel_close(m.p0()[(2, 2)], (9.80665e-3f64).powi(2), 1e-14));
    assert_eq!(m.p0()[(0, 2)], 0.0);
}

#[test]
fn schuler_and_ex4_16_match_the_golden_inputs() {
    // The golden discretization cases use these exact doubles for Q.
    let qa = 6.944444444444446e-7;
    let qg = 7.615435494667713e-9;
    let s = builtin("schuler");
    let m = &s.model;
    assert_eq!(s.g_mps2, 9.81);
    assert_mat(
        m.f0(),
        &[
            &[0.0, 1.0, 0.0],
            &[0.0, 0.0, -9.81],
            &[0.0, 1.5678896205707118e-7, 0.0],
        ],
        "F",
    );
    assert_mat(m.g(), &[&[0.0, 0.0], &[1.0, 0.0], &[0.0, 1.0]], "G");
    assert!(rel_close(m.q()[(0, 0)], qa, 1e-14), "{}", m.q()[(0, 0)]);
    assert!(rel_close(m.q()[(1, 1)], qg, 1e-14), "{}", m.q()[(1, 1)]);
    assert!(rel_close(m.x0_mean()[2], 1e-3, 1e-15), "1 mrad tilt");
    assert!(rel_close(m.p0()[(2, 2)], 1e-8, 1e-14), "0.1 mrad");
    let s16 = builtin("ex4_16_accel_bias");
    assert_eq!(s16.model.q()[(0, 0)], qa);
    assert_eq!(s16.model.q()[(1, 1)], qg);
    assert_eq!(s16.model.f0()[(1, 3)], 1.0);
}

#[test]
fn datasheet_units_convert_with_the_stated_convention() {
    // ARW 4 deg/√hr → σ = 4/60 deg/√s → Q = (4/60)² deg²/s.
    let s = builtin("random_walk");
    let q = s.model.q()[(0, 0)];
    assert!(rel_close(q, (4.0f64 / 60.0).powi(2), 1e-14), "{q}");
    assert!(
        s.notes
            .iter()
            .any(|n| n.contains("deg/sqrt(hr)") && n.contains("PSD"))
    );
    // The same ARW into a state kept in rad.
    let text = builtin_text("random_walk")
        .unwrap()
        .replace("unit = \"deg\"", "unit = \"rad\"");
    let r = parse(&text).unwrap();
    let qr = r.model.q()[(0, 0)];
    assert!(
        rel_close(qr, (4.0 / 60.0 * PI / 180.0f64).powi(2), 1e-14),
        "{qr}"
    );
    // µg/√Hz, written three ways, into a velocity random walk.
    for density in [
        "\"50 ug/sqrt(Hz)\"",
        "\"50 µg/√Hz\"",
        "{ value = 50.0, unit = \"ug/sqrt(Hz)\" }",
    ] {
        let t = format!(
            "name = \"x\"\n[time]\ndt_s = 1.0\nduration_s = 10.0\n[model]\nstates = [{{ name = \"v\", unit = \"m/s\" }}]\nF = [[0.0]]\nP0 = [[0.0]]\n[[model.blocks]]\nkind = \"white\"\nname = \"nu\"\ndensity = {density}\ndrives = \"v\"\n[ensemble]\nruns = 2\nseed = 1\n"
        );
        let s = parse(&t).unwrap();
        let q = s.model.q()[(0, 0)];
        assert!(
            rel_close(q, (50e-6 * 9.80665f64).powi(2), 1e-14),
            "{density}: {q}"
        );
    }
    // g follows [units] g_mps2.
    let t = "name = \"x\"\n[units]\ng_mps2 = 9.81\n[time]\ndt_s = 1.0\nduration_s = 10.0\n[model]\n[[model.blocks]]\nkind = \"random_constant\"\nname = \"b\"\nunit = \"m/s^2\"\nsigma0 = \"2 mg\"\n[ensemble]\nruns = 2\nseed = 1\n";
    let s = parse(t).unwrap();
    assert!(rel_close(
        s.model.p0()[(0, 0)],
        (2e-3 * 9.81f64).powi(2),
        1e-14
    ));
    // A state in deg/hr with sigma0 in deg/s converts by 3600.
    let t = "name = \"x\"\n[time]\ndt_s = 1.0\nduration_s = 10.0\n[model]\n[[model.blocks]]\nkind = \"random_constant\"\nname = \"b\"\nunit = \"deg/hr\"\nsigma0 = \"0.001 deg/s\"\n[ensemble]\nruns = 2\nseed = 1\n";
    let s = parse(t).unwrap();
    assert!(rel_close(s.model.p0()[(0, 0)], 3.6f64.powi(2), 1e-14));
    // A bias kept in mg driving a velocity in m/s carries the unit factor into F.
    let t = "name = \"x\"\n[time]\ndt_s = 1.0\nduration_s = 10.0\n[model]\nstates = [{ name = \"v\", unit = \"m/s\" }]\nF = [[0.0]]\nP0 = [[0.0]]\n[[model.blocks]]\nkind = \"random_constant\"\nname = \"b\"\nunit = \"mg\"\nsigma0 = 2.0\ndrives = \"v\"\n[ensemble]\nruns = 2\nseed = 1\n";
    let s = parse(t).unwrap();
    assert!(rel_close(s.model.f0()[(0, 1)], 9.80665e-3, 1e-15));
    assert_eq!(s.model.p0()[(1, 1)], 4.0);
}

#[test]
fn gauss_markov_blocks_carry_their_closed_forms() {
    let s = builtin("gauss_markov");
    let m = &s.model;
    let beta = -m.f0()[(0, 0)];
    assert!(rel_close(beta, 0.01, 1e-15));
    let q = m.q()[(0, 0)];
    assert!(rel_close(q, 2.0 * 0.01, 1e-15), "Q = 2βσ²");
    assert_eq!(m.p0()[(0, 0)], 0.0);
    let gm = GaussMarkov1 {
        beta,
        psd: q,
        p0: 0.0,
    };
    assert!(rel_close(gm.stationary_variance(), 1.0, 1e-15));
    assert!(rel_close(gm.variance(100.0), 1.0 - (-2.0f64).exp(), 1e-14));
    let s2 = builtin("gauss_markov2");
    let m2 = &s2.model;
    assert_eq!(m2.state_names(), ["x", "x_rate"]);
    let (w, z) = (0.1, 0.3);
    assert!(rel_close(m2.f0()[(1, 0)], -w * w, 1e-15));
    assert!(rel_close(m2.f0()[(1, 1)], -2.0 * z * w, 1e-15));
    assert!(rel_close(m2.q()[(0, 0)], 4.0 * z * w * w * w, 1e-14));
    assert!(rel_close(m2.p0()[(0, 0)], 1.0, 1e-14));
    assert!(rel_close(m2.p0()[(1, 1)], w * w, 1e-14));
}

#[test]
fn known_input_reads_and_attaches_its_csv() {
    let s = builtin("known_input");
    let inp = s.model.input().expect("known input");
    assert_eq!(inp.names, ["a_cmd"]);
    assert_mat(&inp.b, &[&[0.0], &[1.0]], "B");
    let Profile::Table { t_s, value } = &inp.u[0] else {
        panic!("CSV becomes a table profile");
    };
    assert_eq!(t_s.len(), 8);
    assert_eq!(value[1], 0.5);
    assert_eq!(s.model.u_at(5.5), [0.5]);
    assert_eq!(s.model.x0_mean(), [10.0, 0.0]);
    assert_eq!(s.source.attachments.len(), 1);
    let (name, bytes) = &s.source.attachments[0];
    assert_eq!(name, "known_input_command.csv");
    let on_disk = std::fs::read(root().join("scenarios").join(name)).unwrap();
    assert_eq!(bytes, &on_disk);
    // A log carries the text and the attachment: that is enough to rebuild the scenario.
    let again = Scenario::parse_with_attachments(&s.source.text, "run.mcap", &s.source.attachments)
        .unwrap();
    assert_eq!(
        format!("{:?}", again.model.parts()),
        format!("{:?}", s.model.parts())
    );
    let e = Scenario::parse_with_attachments(&s.source.text, "run.mcap", &[]).unwrap_err();
    assert_eq!(e.key, "model.input.u[0].file");
    assert_eq!(e.file, "run.mcap");
}

#[test]
fn bad_fixtures_fail_at_their_stated_key() {
    let dir = root().join("tests/data/bad");
    let files = files_in(&dir, "toml");
    assert!(files.len() >= 40, "only {} fixtures", files.len());
    for path in files {
        let text = std::fs::read_to_string(&path).unwrap();
        let expect = text
            .lines()
            .find_map(|l| l.strip_prefix("# expect-key:"))
            .unwrap_or_else(|| panic!("{} has no `# expect-key:` line", path.display()))
            .trim()
            .to_string();
        let arg = path.to_str().unwrap();
        let e = match Scenario::load(arg) {
            Ok(_) => panic!("{} was accepted", path.display()),
            Err(e) => e,
        };
        assert_eq!(e.key, expect, "{}: {e}", path.display());
        assert_eq!(e.file, arg);
        assert!(!e.reason.trim().is_empty());
        let shown = e.to_string();
        assert!(!shown.contains('\n'), "one paragraph: {shown}");
        let want = if expect.is_empty() {
            format!("{arg}: {}", e.reason)
        } else {
            format!("{arg}: {expect}: {}", e.reason)
        };
        assert_eq!(shown, want);
    }
}

#[test]
fn error_messages_say_what_is_wrong() {
    let dir = root().join("tests/data/bad");
    let load = |f: &str| Scenario::load(dir.join(f).to_str().unwrap()).unwrap_err();
    let e = load("unknown_key.toml");
    assert!(e.reason.contains("unknown field `tau`"), "{e}");
    assert!(e.reason.contains("line 7, column 1"), "{e}");
    let e = load("syntax_error.toml");
    assert!(e.reason.contains("TOML syntax error at line"), "{e}");
    let e = load("tau_negative.toml");
    assert!(e.reason.contains("must be > 0, got -1"), "{e}");
    let e = load("bad_unit.toml");
    assert!(e.reason.contains("fortnight"), "{e}");
    let e = load("density_given_as_sigma.toml");
    assert!(e.reason.contains("density"), "{e}");
    let e = load("runs_one.toml");
    assert!(e.reason.contains(">= 2"), "{e}");
    let e = load("malformed_csv.toml");
    assert!(e.reason.contains("malformed.csv line 3"), "{e}");
    let e = Scenario::load("no_such_builtin").unwrap_err();
    assert!(
        e.reason.contains("ex4_18_ins_1d"),
        "lists the built-ins: {e}"
    );
    let e = Scenario::load("missing/file.toml").unwrap_err();
    assert_eq!(e.file, "missing/file.toml");
}

#[test]
fn oversized_models_are_input_errors() {
    let mut t = String::from(
        "name = \"big\"\n[time]\ndt_s = 1.0\nduration_s = 1.0\n[model]\n[ensemble]\nruns = 2\nseed = 1\n",
    );
    for i in 0..1001 {
        t.push_str(&format!(
            "[[model.blocks]]\nkind = \"random_walk\"\nname = \"b{i}\"\npsd = 1.0\n"
        ));
    }
    let e = parse(&t).unwrap_err();
    assert_eq!(e.key, "model.blocks");
    assert!(e.reason.contains("1001 states"), "{e}");
}

#[test]
fn optional_sections_parse() {
    let base = builtin_text("double_integrator").unwrap();
    let text = format!(
        "{base}\n[mutation]\ndescription = \"crude Qd\"\nqd_method = \"first-order\"\nqd_diagonal = true\nqd_scale = 1.1\nnoise_per_sample = true\ndistribution = \"uniform\"\n"
    );
    let s = parse(&text).unwrap();
    let m = s.mutation.unwrap();
    assert_eq!(m.qd_method, Some(QdMethod::FirstOrder));
    assert_eq!(m.qd_scale, 1.1);
    assert!(m.qd_diagonal && m.noise_per_sample);
    assert_eq!(m.distribution, NoiseDistribution::Uniform);
    assert!(builtin("double_integrator").mutation.is_none());
    // Defaults: record every step up to 2 000 steps, then ≈ 1 000 records.
    let long = base.replace("duration_s = 100.0", "duration_s = 50000.0");
    let s = parse(&long).unwrap();
    assert_eq!(s.record_every, 50);
    assert!(!s.record_every_is_explicit());
    let s = parse(&long.replace("dt_s = 1.0", "dt_s = 1.0\nrecord_every = 7")).unwrap();
    assert_eq!(s.record_every, 7);
    // --duration override keeps the grid rules and drops epochs beyond the end.
    let s = builtin("double_integrator").with_duration(20.0).unwrap();
    assert_eq!(s.grid.steps(), 20);
    assert_eq!(
        s.acceptance.checkpoints.as_deref(),
        Some(&[1, 2, 5, 10, 20][..])
    );
    assert_eq!(s.acceptance.joint.as_deref(), Some(&[1, 10][..]));
    assert!(builtin("double_integrator").with_duration(20.5).is_err());
    // Defaults without [acceptance].
    let bare = "name = \"x\"\n[time]\ndt_s = 1.0\nduration_s = 10.0\n[model]\nstates = [\"x\"]\nF = [[0.0]]\nP0 = [[1.0]]\n[ensemble]\nruns = 2\nseed = 1\n";
    let s = parse(bare).unwrap();
    assert_eq!(s.acceptance.alpha, 0.01);
    assert!(s.acceptance.checkpoints.is_none());
    assert_eq!(s.ensemble.keep_runs, 0);
    assert_eq!(s.model.state_names(), ["x"]);
    assert_eq!(s.model.states()[0].unit, "");
}

#[test]
fn time_varying_entries_and_profiles() {
    let t = "name = \"x\"\n[time]\ndt_s = 1.0\nduration_s = 10.0\nevaluate = \"midpoint\"\nsubsteps = 4\n[profiles]\nramp = { kind = \"table\", t_s = [0.0, 10.0], values = [0.0, 5.0] }\n[model]\nstates = [\"p\", \"v\"]\nF = [[0.0, 1.0], [0.0, 0.0]]\nP0 = [[1.0, 0.0], [0.0, 1.0]]\n[[model.F_varying]]\nrow = 1\ncol = \"p\"\nscale = -2.0\nprofile = \"ramp\"\n[[model.F_varying]]\nrow = \"v\"\ncol = \"v\"\nprofile = { kind = \"sinusoid\", amplitude = 0.5, frequency_hz = 0.25, phase_rad = 1.5707963267948966, offset = -1.0 }\n[ensemble]\nruns = 2\nseed = 1\n";
    let s = parse(t).unwrap();
    assert_eq!(s.grid.substeps(), 4);
    assert_eq!(s.grid.evaluate(), truthsim::model::Evaluate::Midpoint);
    let f = s.model.f_at(4.0);
    assert!(rel_close(f[(1, 0)], -2.0 * 2.0, 1e-15));
    assert!(rel_close(
        f[(1, 1)],
        -1.0 + 0.5 * (2.0 * PI + PI / 2.0).sin(),
        1e-14
    ));
}

/// Perturbs valid scenario text: deletes, duplicates or replaces a few characters.
fn mutate(text: &str, edits: &[(usize, u8, char)]) -> String {
    let mut chars: Vec<char> = text.chars().collect();
    for &(pos, op, c) in edits {
        if chars.is_empty() {
            chars.push(c);
            continue;
        }
        let i = pos % chars.len();
        match op % 4 {
            0 => {
                chars.remove(i);
            }
            1 => chars.insert(i, c),
            2 => chars[i] = c,
            _ => {
                // Swap a digit run for a hostile number.
                let hostile = ["-1", "0", "1e308", "nan", "-inf", "99999999999", "0.3"];
                let h = hostile[(c as usize) % hostile.len()];
                chars.splice(i..i, h.chars());
            }
        }
    }
    chars.into_iter().collect()
}

/// Hostile replacement values for value-level fuzzing.
fn hostile(k: usize) -> toml::Value {
    use toml::Value as V;
    let table = |pairs: &[(&str, V)]| {
        V::Table(
            pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.clone()))
                .collect(),
        )
    };
    match k % 18 {
        0 => V::Integer(-1),
        1 => V::Integer(0),
        2 => V::Integer(i64::MAX),
        3 => V::Float(f64::NAN),
        4 => V::Float(f64::NEG_INFINITY),
        5 => V::Float(1e308),
        6 => V::Float(-0.0),
        7 => V::String("x".into()),
        8 => V::String("nan deg/sqrt(hr)".into()),
        9 => V::String("1 m/s^99".into()),
        10 => V::Array(vec![]),
        11 => V::Array(vec![V::Array(vec![V::Float(1.0), V::Float(-1.0)])]),
        12 => table(&[]),
        13 => V::Boolean(true),
        14 => table(&[
            ("kind", V::String("csv".into())),
            ("file", V::String("/etc/passwd".into())),
        ]),
        15 => table(&[
            ("kind", V::String("table".into())),
            ("t_s", V::Array(vec![])),
            ("values", V::Array(vec![])),
        ]),
        16 => V::Integer(1_000_000_000_000),
        _ => V::String("dv".into()),
    }
}

/// Replaces the `target`-th node of a depth-first walk (a table entry or an array item) with
/// `with`, or deletes it when `with` is `None`; `seen` counts the nodes visited.
fn edit_node(
    v: &mut toml::Value,
    target: usize,
    with: &Option<toml::Value>,
    seen: &mut usize,
) -> bool {
    match v {
        toml::Value::Table(t) => {
            let keys: Vec<String> = t.keys().cloned().collect();
            for k in keys {
                if *seen == target {
                    match with {
                        Some(w) => t.insert(k, w.clone()),
                        None => t.remove(&k),
                    };
                    return true;
                }
                *seen += 1;
                if edit_node(t.get_mut(&k).expect("key"), target, with, seen) {
                    return true;
                }
            }
            false
        }
        toml::Value::Array(a) => {
            for i in 0..a.len() {
                if *seen == target {
                    match with {
                        Some(w) => a[i] = w.clone(),
                        None => {
                            a.remove(i);
                        }
                    }
                    return true;
                }
                *seen += 1;
                if edit_node(&mut a[i], target, with, seen) {
                    return true;
                }
            }
            false
        }
        _ => false,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 600, ..ProptestConfig::default() })]

    #[test]
    fn validation_never_panics_on_hostile_values(
        which in 0usize..64,
        edits in proptest::collection::vec((0usize..120, 0usize..40), 1..5),
    ) {
        let names = builtin_names();
        let (name, _) = &names[which % names.len()];
        let mut doc: toml::Value = toml::from_str(builtin_text(name).unwrap()).unwrap();
        for (target, k) in &edits {
            // One edit in eight deletes the entry instead.
            let with = (k % 8 != 7).then(|| hostile(*k));
            let mut seen = 0;
            edit_node(&mut doc, *target, &with, &mut seen);
        }
        let text = toml::to_string(&doc).unwrap_or_default();
        let files = |_: &str| -> Result<Vec<u8>, String> { Ok(b"t_s,v\n0,1\n1,2\n".to_vec()) };
        let _ = Scenario::from_str(&text, "fuzz.toml", &files);
    }

    #[test]
    fn parser_never_panics_on_mutated_scenarios(
        which in 0usize..64,
        edits in proptest::collection::vec((0usize..100_000, 0u8..4, proptest::char::any()), 1..6),
    ) {
        let names = builtin_names();
        let (name, _) = &names[which % names.len()];
        let text = mutate(builtin_text(name).unwrap(), &edits);
        let files = |n: &str| -> Result<Vec<u8>, String> {
            match n {
                "known_input_command.csv" => Ok(b"t_s,v\n0,1\n1,2\n".to_vec()),
                _ => Err("missing".into()),
            }
        };
        let _ = Scenario::from_str(&text, "fuzz.toml", &files);
    }

    #[test]
    fn parser_never_panics_on_arbitrary_text(text in "\\PC{0,400}") {
        let _ = parse(&text);
    }

    #[test]
    fn parser_never_panics_on_tomlish_text(
        text in "(name = \"[a-z]{1,4}\"\n)?(\\[(time|model|ensemble|acceptance|measurement|mutation|profiles|units)\\]\n|\\[\\[model\\.blocks\\]\\]\n|[a-zA-Z_0]{1,8} = (-?[0-9]{1,3}(\\.[0-9])?|nan|\"[a-z/ ()0-9]{0,12}\"|\\[\\[[0-9, .-]{0,12}\\]\\]|\\{ [a-z_]{1,6} = [0-9]{1,2} \\})\n){0,25}"
    ) {
        let _ = parse(&text);
    }
}

/// A multi-column CSV (a trajectory file) drives several F entries, one column each: read and
/// attached once, interpolated linearly between rows (held outside), and every malformed file
/// is an input error naming the profile's key, the file, the line and the column.
#[test]
fn multi_column_csv_profiles_drive_f_entries_and_reject_bad_files() {
    let scenario = |csv: &'static str| {
        let text = r#"
name = "traj"
[time]
dt_s = 0.5
duration_s = 2.0
[profiles]
fa = { kind = "csv", file = "traj.csv", column = "f_a" }
fb = { kind = "csv", file = "traj.csv", column = "f_b" }
[model]
states = ["x", "v"]
F = [[0.0, 1.0], [0.0, 0.0]]
G = [[0.0], [1.0]]
Q = [[0.01]]
P0 = [[1.0, 0.0], [0.0, 1.0]]
[[model.F_varying]]
row = "v"
col = "x"
profile = "fa"
[[model.F_varying]]
row = "v"
col = "v"
scale = -1.0
profile = "fb"
[ensemble]
runs = 10
seed = 1
"#;
        let files = move |name: &str| -> Result<Vec<u8>, String> {
            if name == "traj.csv" {
                Ok(csv.as_bytes().to_vec())
            } else {
                Err(format!("no file {name}"))
            }
        };
        Scenario::from_str(text, "traj.toml", &files)
    };
    // A byte-order mark and CRLF line ends are fine; `#` lines are skipped.
    let good = "\u{feff}t_s,f_a,f_b\r\n# comment\r\n0,1,0\r\n1,3,2\r\n2,3,4\r\n";
    let s = scenario(good).expect("a good trajectory file");
    assert_eq!(s.source.attachments.len(), 1, "the file is attached once");
    assert!(s.model.is_time_varying());
    // Linear between rows, held after the last.
    let f = s.model.f_at(0.5);
    assert_eq!((f[(1, 0)], f[(1, 1)]), (2.0, -1.0));
    let f = s.model.f_at(7.0);
    assert_eq!((f[(1, 0)], f[(1, 1)]), (3.0, -4.0));
    for (csv, needles) in [
        ("x,f_a,f_b\n0,1,2\n", &["traj.csv", "line 1", "`t_s`"][..]),
        (
            "t_s,f_a\n0,1\n",
            &["profiles.fb.column", "traj.csv", "f_b"][..],
        ),
        (
            "t_s,f_a,f_a\n0,1,2\n",
            &["traj.csv", "line 1", "named twice"][..],
        ),
        (
            "t_s,f_a,f_b\n0,1,2\n1,2\n",
            &["traj.csv", "line 3", "2 columns", "header has 3"][..],
        ),
        (
            "t_s,f_a,f_b\n0,1,2\n1,,2\n",
            &["traj.csv", "line 3", "column f_a", "missing"][..],
        ),
        (
            "t_s,f_a,f_b\n0,1,2\n1,x,2\n",
            &["traj.csv", "line 3", "column f_a", "not a finite"][..],
        ),
        (
            "t_s,f_a,f_b\n0,1,2\n1,nan,2\n",
            &["traj.csv", "line 3", "column f_a"][..],
        ),
        (
            "t_s,f_a,f_b\n0,1,2\n0,2,2\n",
            &["traj.csv", "line 3", "column t_s", "increasing"][..],
        ),
        ("t_s,f_a,f_b\n", &["traj.csv", "no data rows"][..]),
    ] {
        let e = scenario(csv).expect_err(csv).to_string();
        for needle in needles {
            assert!(e.contains(needle), "{csv:?}: {e} lacks {needle:?}");
        }
        assert!(e.contains("traj.toml"), "{e}");
    }
}
