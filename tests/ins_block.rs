//! The `ins_ned` scenario block (`docs/scenario-format.md` §3.8.1, `docs/ins.md` §7): the
//! assembled model equals the error model of `truthsim::ins` along the trajectory, a trajectory
//! is swapped by one line, `truthsim trajectory` writes what the block generates, and bad input
//! (trajectory files, keys, IMU units, `--duration`) is exit 2 naming the file, key or line and
//! column.

use truthsim::ins::{
    ImuDatasheet, ImuSpec, InsModel, InsOptions, InsStates, Quantity, SensorDatasheet,
    TriadDatasheet, geodesy,
};
use truthsim::scenario::{Scenario, builtin_text};

use crate::cli::{Out, TempDir, assert_input_error, truthsim};

fn q(v: f64, u: &str) -> Option<Quantity> {
    Some(Quantity::new(v, u))
}

/// The IMU of `ins_ned_flight`, written here from its datasheet values.
fn flight_imu() -> ImuSpec {
    let accel = SensorDatasheet {
        noise_density: q(100.0, "ug/sqrt(Hz)"),
        bias_sigma: q(0.5, "mg"),
        bias_tau: q(300.0, "s"),
        turn_on_sigma: q(2.0, "mg"),
        ..SensorDatasheet::default()
    };
    let gyro = SensorDatasheet {
        noise_density: q(0.3, "deg/sqrt(hr)"),
        bias_sigma: q(10.0, "deg/hr"),
        bias_tau: q(300.0, "s"),
        turn_on_sigma: q(50.0, "deg/hr"),
        ..SensorDatasheet::default()
    };
    let mut gyro_axes: [SensorDatasheet; 3] = Default::default();
    gyro_axes[2].noise_density = q(0.5, "deg/sqrt(hr)");
    let sheet = ImuDatasheet {
        accel: TriadDatasheet {
            all: accel,
            axes: Default::default(),
        },
        gyro: TriadDatasheet {
            all: gyro,
            axes: gyro_axes,
        },
        ..ImuDatasheet::default()
    };
    ImuSpec::from_datasheet(&sheet, "imu").expect("a valid datasheet")
}

/// The `trajectory = …` line of a scenario's text, as a table.
fn trajectory_line(text: &str) -> String {
    text.lines()
        .find_map(|l| l.strip_prefix("trajectory = "))
        .expect("a one-line trajectory")
        .to_string()
}

#[test]
fn the_flight_scenario_is_the_error_model_along_its_trajectory() {
    let text = builtin_text("ins_ned_flight").expect("built-in");
    let s = Scenario::load("ins_ned_flight").expect("built-in");
    let traj = truthsim::scenario::builtin_trajectory(&trajectory_line(text)).expect("table");
    let ins = InsModel::new(
        "ins",
        InsOptions {
            states: InsStates::Biases15,
            earth_rate_rps: geodesy::EARTH_RATE_RPS,
        },
        flight_imu(),
    )
    .expect("model");
    let m = &s.model;
    assert_eq!(m.state_names(), ins.state_names());
    assert!(m.is_time_varying());
    // The gyros' z axis differs: G·Q·Gᵀ of ψ turns with the attitude (6 entries); the
    // accelerometers are alike, so theirs does not.
    assert_eq!(m.w_varying().len(), 6);
    let p0 = ins.p0(&[
        2.0,
        2.0,
        2.0,
        0.1,
        0.1,
        0.1,
        0.1f64.to_radians(),
        0.1f64.to_radians(),
        1f64.to_radians(),
    ]);
    for i in 0..15 {
        for j in 0..15 {
            let (a, b) = (m.p0()[(i, j)], p0[(i, j)]);
            assert!((a - b).abs() <= 1e-15 * b.abs(), "P0[{i}][{j}] {a} vs {b}");
        }
    }
    // Straight, mid-turn, at a leg boundary, between rows, and at both ends.
    for t in [0.0, 100.005, 240.0, 300.0, 333.337, 360.0, 599.99, 600.0] {
        let pt = ins.point(&traj, t).expect("inside the trajectory");
        let (f, want) = (m.f_at(t), ins.f(&pt));
        for i in 0..15 {
            for j in 0..15 {
                assert_eq!(f[(i, j)], want[(i, j)], "F[{i}][{j}] at t = {t}");
            }
        }
        let (w, want) = (m.w_at(t), ins.gqgt(&pt));
        let scale = (0..15).map(|i| want[(i, i)]).fold(0.0, f64::max);
        for i in 0..15 {
            for j in 0..15 {
                let d = (w[(i, j)] - want[(i, j)]).abs();
                assert!(
                    d <= 1e-14 * scale,
                    "GQGᵀ[{i}][{j}] at t = {t}: {} vs {}",
                    w[(i, j)],
                    want[(i, j)]
                );
            }
        }
    }
}

#[test]
fn the_stationary_scenario_is_time_invariant() {
    let s = Scenario::load("ins_ned_stationary").expect("built-in");
    assert!(!s.model.is_time_varying());
    assert!(s.model.w_varying().is_empty());
    // At rest, 45° N, 300 m: the vertical channel is δṙ_D = δv_D, δv̇_D = −(∂γ/∂h) δr_D (the
    // instability, −∂γ/∂h ≈ 2γ/R > 0), and no transport-rate terms (v = 0).
    let f = s.model.f0();
    let g = geodesy::gravity(45f64.to_radians(), 300.0);
    assert_eq!(f[(2, 5)], 1.0);
    assert_eq!(f[(5, 2)], -g.d_gamma_dh);
    assert!((f[(5, 2)] / (2.0 * g.gamma_mps2 / 6.371e6) - 1.0).abs() < 0.01);
    for (i, j) in [(0, 0), (0, 2), (1, 0), (1, 1), (1, 2)] {
        assert_eq!(f[(i, j)], 0.0, "F_rr[{i}][{j}] at rest");
    }
}

/// A copy of `ins_ned_flight` with `edit` applied to its text, written into `dir`.
fn flight_copy(dir: &TempDir, name: &str, edit: impl Fn(&str) -> String) -> String {
    let text = builtin_text("ins_ned_flight").expect("built-in");
    let p = dir.join(name);
    std::fs::write(&p, edit(text)).expect("write");
    p.display().to_string()
}

fn shortened(text: &str, duration: &str) -> String {
    text.lines()
        .filter(|l| !l.starts_with("checkpoints") && !l.starts_with("joint"))
        .map(|l| {
            if l.starts_with("duration_s") {
                format!("duration_s = {duration}")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn a_trajectory_is_swapped_by_one_line() {
    let dir = TempDir::new("ins-swap");
    // The shipped file, shortened and without its checkpoint lists: the defaults apply.
    let short = flight_copy(&dir, "short.toml", |t| shortened(t, "20.0"));
    let Out {
        code,
        stdout: out,
        stderr: err,
    } = truthsim(
        &dir.0,
        &[
            "run",
            &short,
            "--runs",
            "60",
            "--quiet",
            "--out",
            "short.mcap",
        ],
    );
    assert_eq!(code, Some(0), "{out}{err}");
    // The same trajectory as a file written by `truthsim trajectory`: the same model, bit for
    // bit (radian columns read back exactly).
    let Out {
        code,
        stdout: out,
        stderr: err,
    } = truthsim(
        &dir.0,
        &[
            "trajectory",
            "flight",
            "--lat",
            "45 deg",
            "--lon",
            "7 deg",
            "--h",
            "1000 m",
            "--speed",
            "60 m/s",
            "--heading",
            "30 deg",
            "--leg",
            "straight,240 s",
            "--leg",
            "turn,120 s,rate=3 deg/s",
            "--leg",
            "straight,240 s",
            "--out",
            "flight.csv",
        ],
    );
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("601 rows"), "{out}");
    let from_file = flight_copy(&dir, "file.toml", |t| {
        t.lines()
            .map(|l| {
                if l.starts_with("trajectory = ") {
                    r#"trajectory = { file = "flight.csv" }"#.to_string()
                } else {
                    l.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("\n")
    });
    let a = Scenario::load("ins_ned_flight").expect("built-in");
    let b = Scenario::load(&from_file).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        b.source.attachments.len(),
        1,
        "the trajectory file is attached"
    );
    for t in [0.0, 123.456, 300.0, 480.01, 600.0] {
        assert_eq!(a.model.f_at(t), b.model.f_at(t), "F at {t}");
        assert_eq!(a.model.w_at(t), b.model.w_at(t), "W at {t}");
    }
    // The log carries the file: `check LOG` rebuilds the scenario from the log alone.
    let short_file = flight_copy(&dir, "short_file.toml", |_| {
        shortened(&std::fs::read_to_string(&from_file).unwrap(), "20.0")
    });
    let Out {
        code,
        stdout: out,
        stderr: err,
    } = truthsim(
        &dir.0,
        &[
            "run",
            &short_file,
            "--runs",
            "60",
            "--quiet",
            "--out",
            "f.mcap",
        ],
    );
    assert_eq!(code, Some(0), "{out}{err}");
    std::fs::remove_file(dir.join("flight.csv")).expect("remove the trajectory");
    let Out {
        code,
        stdout: out,
        stderr: err,
    } = truthsim(&dir.0, &["check", "f.mcap"]);
    assert_eq!(code, Some(0), "{out}{err}");
}

/// A small INS scenario flown along the trajectory file `traj.csv` of `dir`.
const FILE_SCENARIO: &str = r#"
name = "ins_file"
version = 1
[time]
dt_s = 0.1
duration_s = 2.0
[[model.blocks]]
kind = "ins_ned"
name = "ins"
trajectory = { file = "traj.csv" }
sigma0_position = "1 m"
[model.blocks.imu.accel]
noise_density = "100 ug/sqrt(Hz)"
[model.blocks.imu.gyro]
noise_density = "0.3 deg/sqrt(hr)"
[ensemble]
runs = 50
seed = 1
"#;

const GOOD_CSV: &str = "t_s,lat_deg,lon_deg,h_m,vn,ve,vd,roll_deg,pitch_deg,yaw_deg,fn,fe,fd
0,45,7,100,0,0,0,0,0,0,0,0,-9.8
1,45,7,100,0,0,0,0,0,0,0,0,-9.8
2,45,7,100,0,0,0,0,0,0,0,0,-9.8
";

/// Runs FILE_SCENARIO (edited by `scenario`) on `csv` in a fresh folder.
fn run_with(scenario: &str, csv: &str) -> Out {
    let dir = TempDir::new("ins-bad");
    std::fs::write(dir.join("s.toml"), scenario).expect("write");
    std::fs::write(dir.join("traj.csv"), csv).expect("write");
    truthsim(&dir.0, &["run", "s.toml", "--quiet", "--out", "x.mcap"])
}

/// Bad input: exit 2 with one paragraph naming every `wants` (`cli::assert_input_error`).
fn bad(scenario: &str, csv: &str, wants: &[&str]) {
    let o = run_with(scenario, csv);
    assert_input_error(&o, &["run", "s.toml"], wants);
}

#[test]
fn the_file_scenario_runs() {
    let o = run_with(FILE_SCENARIO, GOOD_CSV);
    assert_eq!(o.code, Some(0), "{}", o.stderr);
}

#[test]
fn bad_trajectory_files_name_the_file_line_and_column() {
    let csv = |edit: &dyn Fn(&str) -> String| edit(GOOD_CSV);
    // A missing column.
    bad(
        FILE_SCENARIO,
        &csv(&|t| t.replace(",fd\n", "\n").replace(",-9.8\n", "\n")),
        &["traj.csv", "fd"],
    );
    // Time not increasing.
    bad(
        FILE_SCENARIO,
        &csv(&|t| t.replace("\n2,45", "\n1,45")),
        &["traj.csv", "line 4", "t_s"],
    );
    // NaN.
    bad(
        FILE_SCENARIO,
        &csv(&|t| t.replacen("0,0,-9.8\n1", "0,NaN,-9.8\n1", 1)),
        &["traj.csv", "line 2", "fe"],
    );
    // An attitude angle out of range.
    bad(
        FILE_SCENARIO,
        &csv(&|t| t.replacen("100,0,0,0,0,0,0", "100,0,0,0,200,0,0", 1)),
        &["traj.csv", "line 2", "roll_deg", "out of range"],
    );
    // Shorter than the scenario.
    bad(
        FILE_SCENARIO,
        &csv(&|t| t.replace("2,45,7,100,0,0,0,0,0,0,0,0,-9.8\n", "")),
        &["traj.csv", "line 3", "t_s", "shorter than the scenario"],
    );
}

#[test]
fn bad_block_keys_are_exit_2_with_the_key_path() {
    let with = |from: &str, to: &str| {
        assert!(FILE_SCENARIO.contains(from), "{from}");
        FILE_SCENARIO.replacen(from, to, 1)
    };
    // IMU units of the wrong dimension: an ARW written as a rate.
    bad(
        &with("\"0.3 deg/sqrt(hr)\"", "\"0.3 deg/hr\""),
        GOOD_CSV,
        &[
            "model.blocks[0].imu.gyro.noise_density",
            "angle random walk",
        ],
    );
    // A datasheet value without its unit.
    bad(
        &with("\"100 ug/sqrt(Hz)\"", "100"),
        GOOD_CSV,
        &["model.blocks[0].imu.accel.noise_density", "unit"],
    );
    // A missing triad.
    bad(
        &with(
            "[model.blocks.imu.gyro]\nnoise_density = \"0.3 deg/sqrt(hr)\"",
            "",
        ),
        GOOD_CSV,
        &["model.blocks[0].imu.gyro", "missing"],
    );
    // A state set that does not exist.
    bad(
        &with("name = \"ins\"", "name = \"ins\"\nstates = 12"),
        GOOD_CSV,
        &["model.blocks[0].states", "9", "15", "21"],
    );
    // A key the block does not take.
    bad(
        &with("name = \"ins\"", "name = \"ins\"\ntau_s = 3.0"),
        GOOD_CSV,
        &["model.blocks[0].tau_s", "ins_ned"],
    );
    // Built-in kinds: an angle without its unit, a key the kind does not take, an unknown kind.
    let builtin = |table: &str| with("trajectory = { file = \"traj.csv\" }", table);
    bad(
        &builtin("trajectory = { kind = \"stationary\", lat = 45 }"),
        GOOD_CSV,
        &["model.blocks[0].trajectory.lat", "unit"],
    );
    bad(
        &builtin("trajectory = { kind = \"straight\", lat = \"45 deg\", speed = 10, radius = 5 }"),
        GOOD_CSV,
        &["model.blocks[0].trajectory.radius", "straight"],
    );
    bad(
        &builtin("trajectory = { kind = \"orbit\", lat = \"45 deg\" }"),
        GOOD_CSV,
        &["model.blocks[0].trajectory.kind", "orbit"],
    );
    bad(
        &builtin(
            "trajectory = { kind = \"turn\", lat = \"45 deg\", speed = 10, rate = \"3 deg\" }",
        ),
        GOOD_CSV,
        &["model.blocks[0].trajectory.rate"],
    );
    bad(
        &builtin("trajectory = { kind = \"stationary\", lat = \"45 deg\", duration = 1.0 }"),
        GOOD_CSV,
        &[
            "model.blocks[0].trajectory.duration",
            "shorter than the scenario",
        ],
    );
    // The block after a scalar block.
    bad(
        &with(
            "[[model.blocks]]\nkind = \"ins_ned\"",
            "[[model.blocks]]\nkind = \"random_constant\"\nname = \"c\"\nsigma0 = 1.0\n[[model.blocks]]\nkind = \"ins_ned\"",
        ),
        GOOD_CSV,
        &["model.blocks[1].kind", "before the scalar blocks"],
    );
}

#[test]
fn a_duration_beyond_the_trajectory_is_exit_2() {
    let dir = TempDir::new("ins-duration");
    std::fs::write(dir.join("s.toml"), FILE_SCENARIO).expect("write");
    std::fs::write(dir.join("traj.csv"), GOOD_CSV).expect("write");
    let Out {
        code, stderr: err, ..
    } = truthsim(&dir.0, &["run", "s.toml", "--duration", "3", "--quiet"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("--duration") && err.contains("trajectory"),
        "{err}"
    );
}

#[test]
fn truthsim_trajectory_writes_what_the_block_generates() {
    let dir = TempDir::new("ins-trajectory");
    let Out {
        code,
        stdout: out,
        stderr: err,
    } = truthsim(
        &dir.0,
        &[
            "trajectory",
            "turn",
            "--lat",
            "30 deg",
            "--speed",
            "100",
            "--radius",
            "2 km",
            "--duration",
            "60 s",
            "--dt",
            "0.5",
            "--out",
            "turn.csv",
        ],
    );
    assert_eq!(code, Some(0), "{out}{err}");
    let text = std::fs::read_to_string(dir.join("turn.csv")).expect("written");
    let read = truthsim::ins::Trajectory::parse_csv("turn.csv", &text).expect("reads back");
    let made = truthsim::scenario::builtin_trajectory(
        r#"{ kind = "turn", lat = "30 deg", speed = 100, radius = "2 km", duration = "60 s", dt = 0.5 }"#,
    )
    .expect("table");
    assert_eq!(read.samples(), made.samples(), "bit for bit in radians");
    assert_eq!(read.samples().len(), 121);
    // Bad flags name the flag.
    for (args, want) in [
        (
            vec![
                "turn",
                "--lat",
                "30",
                "--speed",
                "1",
                "--rate",
                "1 deg/s",
                "--duration",
                "1",
            ],
            "--lat",
        ),
        (
            vec!["turn", "--lat", "30 deg", "--speed", "1", "--duration", "1"],
            "radius",
        ),
        (
            vec![
                "flight",
                "--lat",
                "30 deg",
                "--speed",
                "1",
                "--leg",
                "loop,10 s",
            ],
            "--leg 0",
        ),
        (vec!["stationary", "--lat", "30 deg"], "--duration"),
    ] {
        let mut a = vec!["trajectory"];
        a.extend(args.iter().copied());
        a.extend(["--out", "x.csv"]);
        let Out {
            code, stderr: err, ..
        } = truthsim(&dir.0, &a);
        assert_eq!(code, Some(2), "{a:?}: {err}");
        assert!(err.contains(want), "{a:?}: {want:?} not in {err}");
        assert!(!dir.join("x.csv").exists(), "nothing written on an error");
    }
}

/// A scenario of any length builds at once at rest (nothing to integrate), and a moving
/// trajectory whose position integration would take longer than its bound is exit 2 — found by
/// the scenario fuzzer (a stationary `duration_s = 1e9` took minutes in the RK4 loop).
#[test]
fn long_built_in_trajectories_build_at_once_or_are_refused() {
    let text = builtin_text("ins_ned_stationary")
        .expect("built-in")
        .replace("duration_s = 3600.0", "duration_s = 1e9");
    let none = |n: &str| -> Result<Vec<u8>, String> { Err(format!("no file {n}")) };
    let t0 = std::time::Instant::now();
    let s = Scenario::from_str(&text, "long.toml", &none).unwrap_or_else(|e| panic!("{e}"));
    assert!(t0.elapsed().as_secs_f64() < 1.0, "{:?}", t0.elapsed());
    assert!(!s.model.is_time_varying());
    let flight = builtin_text("ins_ned_flight").expect("built-in").replace(
        r#"duration = "240 s" }, { kind = "turn""#,
        r#"duration = "1e8 s" }, { kind = "turn""#,
    );
    let t0 = std::time::Instant::now();
    let e = Scenario::from_str(&flight, "long.toml", &none).unwrap_err();
    assert!(t0.elapsed().as_secs_f64() < 1.0, "{:?}", t0.elapsed());
    assert!(e.key.starts_with("model.blocks[0].trajectory"), "{e}");
}
