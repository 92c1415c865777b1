//! Engine benchmarks (`docs/performance.md`): normals/s per SIMD path, run-steps/s of the
//! ensemble engine on the W1/W2 workloads and on other sizes (LTI and time-varying), 1 vs 2
//! threads, and the hand-written block kernel against faer's matmul.
//!
//! `cargo bench --bench engine` runs everything once (best of a few repetitions);
//! `cargo bench --bench engine -- w1 w2` runs only the named groups
//! (normals, w1, w2, w3, general, dense, segments, matmul, memory).

use std::hint::black_box;
use std::time::Instant;

use faer::Mat;

use truthsim::discrete::{DiscreteModel, DiscretizationReport, QdMethod, Step};
use truthsim::engine::SimdPath;
use truthsim::engine::kernel::dense_affine_for_bench;
use truthsim::engine::normal::LaneNormals;
use truthsim::engine::seed::{Purpose, StreamId, mix64};
use truthsim::engine::{EnsembleSettings, Execution, run_ensemble};
use truthsim::linalg::cholesky_semidefinite as psd_factor;
use truthsim::model::{
    Evaluate, LinearModel, ModelParts, Profile, StateInfo, TimeGrid, VaryingEntry,
};

/// The allocator the `truthsim` binary uses, so the numbers are the product's.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn parts(n: usize, f: Mat<f64>, q: Mat<f64>, p0: Mat<f64>) -> ModelParts {
    ModelParts {
        states: (0..n)
            .map(|i| StateInfo {
                name: format!("x{i}"),
                unit: "u".into(),
            })
            .collect(),
        noise_names: (0..n).map(|i| format!("w{i}")).collect(),
        measurement_names: Vec::new(),
        f,
        f_varying: Vec::new(),
        w_varying: Vec::new(),
        g: Mat::identity(n, n),
        q,
        h: None,
        r: None,
        p0,
        x0_mean: vec![0.0; n],
        input: None,
    }
}

fn diag(d: &[f64]) -> Mat<f64> {
    Mat::from_fn(d.len(), d.len(), |i, j| if i == j { d[i] } else { 0.0 })
}

fn report(what: &str) -> DiscretizationReport {
    DiscretizationReport {
        method: QdMethod::Exact,
        paths: Vec::new(),
        description: format!("closed form ({what}, bench)"),
    }
}

/// W1: ẋ = −βx + w, β = 0.1, PSD 2β, P0 = 1, dt = 0.01 s, 10 000 steps.
fn w1() -> (LinearModel, DiscreteModel) {
    let (beta, dt, steps) = (0.1, 0.01, 10_000);
    let model =
        LinearModel::new(parts(1, diag(&[-beta]), diag(&[2.0 * beta]), diag(&[1.0]))).unwrap();
    let phi = (-beta * dt).exp();
    let qd = 1.0 - phi * phi;
    let step = Step {
        phi: diag(&[phi]),
        qd: diag(&[qd]),
        factor: diag(&[qd.sqrt()]),
    };
    (
        model,
        DiscreteModel::from_parts(steps, vec![step], None, report("W1")),
    )
}

/// W2: Example 4.18, a(t) = sin(0.1 t), F frozen at the left end of each step, closed-form Φ_k
/// (F is nilpotent on the INS chain) and Qd.
fn w2_discretize(dt: f64, steps: usize) -> DiscreteModel {
    let beta = 0.1;
    let (qv, qb, qz) = (1e-2, 1e-4, 2.0 * beta);
    let t = dt;
    let e = (-beta * t).exp();
    let mut qd = Mat::<f64>::zeros(5, 5);
    qd[(0, 0)] = qv * t.powi(3) / 3.0 + qb * t.powi(5) / 20.0;
    qd[(0, 1)] = qv * t * t / 2.0 + qb * t.powi(4) / 8.0;
    qd[(1, 1)] = qv * t + qb * t.powi(3) / 3.0;
    qd[(0, 3)] = qb * t.powi(3) / 6.0;
    qd[(1, 3)] = qb * t * t / 2.0;
    qd[(3, 3)] = qb * t;
    qd[(4, 4)] = qz * (1.0 - e * e) / (2.0 * beta);
    for i in 0..5 {
        for j in 0..i {
            qd[(i, j)] = qd[(j, i)];
        }
    }
    let factor = psd_factor(&qd);
    let steps_v = (0..steps)
        .map(|k| {
            let a = (0.1 * k as f64 * dt).sin();
            let mut phi = Mat::<f64>::identity(5, 5);
            phi[(0, 1)] = t;
            phi[(0, 2)] = a * t * t / 2.0;
            phi[(0, 3)] = t * t / 2.0;
            phi[(1, 2)] = a * t;
            phi[(1, 3)] = t;
            phi[(4, 4)] = e;
            Step {
                phi,
                qd: qd.clone(),
                factor: factor.clone(),
            }
        })
        .collect();
    DiscreteModel::from_parts(steps, steps_v, None, report("W2"))
}

fn w2_model() -> LinearModel {
    let beta = 0.1;
    let mut f = Mat::<f64>::zeros(5, 5);
    f[(0, 1)] = 1.0;
    f[(1, 3)] = 1.0;
    f[(4, 4)] = -beta;
    LinearModel::new(parts(
        5,
        f,
        diag(&[0.0, 1e-2, 0.0, 1e-4, 2.0 * beta]),
        diag(&[1.0, 0.1, 0.01, 0.01, 1.0]),
    ))
    .unwrap()
}

/// W2 as ModelParts with a(t) = sin(0.1 t) as a varying F entry, discretized by
/// `DiscreteModel::new` (exact, F frozen at the left end of each step).
fn w2_exact() -> (LinearModel, TimeGrid) {
    let model = w2_model()
        .with_parts(|p| {
            p.f_varying = vec![VaryingEntry {
                row: 1,
                col: 2,
                scale: 1.0,
                profile: Profile::Sinusoid {
                    amplitude: 1.0,
                    frequency_hz: 0.1 / std::f64::consts::TAU,
                    phase_rad: 0.0,
                    offset: 0.0,
                },
            }];
        })
        .unwrap();
    (
        model,
        TimeGrid::new(0.01, 100.0, Evaluate::Left, 1).unwrap(),
    )
}

fn uniform(seed: u64, i: u64) -> f64 {
    (mix64(seed ^ mix64(i.wrapping_add(0x9E37_79B9_7F4A_7C15))) >> 11) as f64 * 2f64.powi(-53) * 2.0
        - 1.0
}

/// A dense stable n-state model (every Φ and L entry nonzero — the worst case for the kernel),
/// LTI or with Φ_k changing every step.
fn dense(n: usize, steps: usize, time_varying: bool) -> (LinearModel, DiscreteModel) {
    let r = Mat::from_fn(n, n, |i, j| uniform(1, (i * n + j) as u64));
    let r2 = Mat::from_fn(n, n, |i, j| uniform(2, (i * n + j) as u64));
    let a = Mat::from_fn(n, n, |i, j| uniform(3, (i * n + j) as u64));
    let base = Mat::from_fn(n, n, |i, j| {
        (if i == j { 1.0 - 1e-3 } else { 0.0 }) + 4e-4 * r[(i, j)] / (n as f64).sqrt()
    });
    let qd = Mat::from_fn(n, n, |i, j| {
        1e-3 * (0..n).map(|k| a[(i, k)] * a[(j, k)]).sum::<f64>() + if i == j { 1e-4 } else { 0.0 }
    });
    let factor = psd_factor(&qd);
    let model = LinearModel::new(parts(
        n,
        Mat::zeros(n, n),
        diag(&vec![1.0; n]),
        diag(&vec![1.0; n]),
    ))
    .unwrap();
    let mk = |k: usize| {
        let s = if time_varying {
            1e-4 * (0.01 * k as f64).sin()
        } else {
            0.0
        };
        Step {
            phi: Mat::from_fn(n, n, |i, j| base[(i, j)] + s * r2[(i, j)]),
            qd: qd.clone(),
            factor: factor.clone(),
        }
    };
    let steps_v = if time_varying {
        (0..steps).map(mk).collect()
    } else {
        vec![mk(0)]
    };
    (
        model,
        DiscreteModel::from_parts(steps, steps_v, None, report("dense")),
    )
}

/// CPU seconds used by this process so far (user + system, all threads; 10 ms ticks).
fn process_cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the ")" of the command name: state is field 3; utime, stime are 14, 15.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// CPU seconds used by the calling thread (ns resolution, from the scheduler's accounting).
fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(0.0, |ns| ns * 1e-9)
}

fn best_of<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut last = None;
    for _ in 0..reps {
        let t0 = Instant::now();
        let v = f();
        best = best.min(t0.elapsed().as_secs_f64());
        last = Some(v);
    }
    (best, last.unwrap())
}

fn ensemble_rate(
    dm: &DiscreteModel,
    model: &LinearModel,
    runs: u64,
    threads: usize,
    reps: usize,
) -> (f64, f64) {
    let mut cfg = EnsembleSettings::new(runs, 1);
    cfg.execution = if threads == 1 {
        Execution::Serial
    } else {
        Execution::Parallel { threads }
    };
    let c0 = process_cpu_s();
    let (t, res) = best_of(reps, || run_ensemble(dm, model, &cfg, &mut ()).unwrap());
    let cpu = (process_cpu_s() - c0) / reps as f64;
    black_box(&res);
    let work = runs as f64 * dm.n_steps() as f64;
    (work / t, work / cpu)
}

fn bench_normals() {
    println!("## normals (1 thread, 256 lanes × 64 per fill)");
    for path in SimdPath::all_available() {
        let mut g = LaneNormals::new(1, 0, 256, 32, StreamId::of(Purpose::ProcessNoise));
        let mut buf = vec![0.0; 64 * 256];
        let fills = if path == SimdPath::portable() {
            50
        } else {
            2000
        };
        let mut best_cpu = f64::INFINITY;
        let (t, _) = best_of(3, || {
            let c0 = thread_cpu_s();
            for _ in 0..fills {
                g.fill(path, 64, &mut buf);
            }
            best_cpu = best_cpu.min(thread_cpu_s() - c0);
            black_box(buf[7])
        });
        let count = (fills * 64 * 256) as f64;
        println!(
            "normals/s  {:<9} wall {:.3e}, per CPU-s {:.3e}",
            path.as_str(),
            count / t,
            count / best_cpu
        );
    }
}

fn bench_workload(name: &str, dm: &DiscreteModel, model: &LinearModel, runs: u64, reps: usize) {
    let (r1, c1) = ensemble_rate(dm, model, runs, 1, reps);
    let (r2, c2) = ensemble_rate(dm, model, runs, 2, reps);
    println!(
        "{name:<27} runs {runs:>5} steps {:>5}: wall 1 thr {r1:.3e}, 2 thr {r2:.3e} (×{:.2}); per CPU-s 1 thr {c1:.3e}, 2 thr {c2:.3e} run-steps/s",
        dm.n_steps(),
        r2 / r1
    );
}

/// The time-varying discretization alone: CPU µs per step and the 1 → 2 thread speed-up of
/// `Discretizer::segment` for W2 (n = 5) and W3 (n = 15), at 10⁴ and 3.6·10⁵ steps.
fn bench_segments() {
    use truthsim::discrete::Discretizer;
    use truthsim::scenario::Scenario;
    let root = env!("CARGO_MANIFEST_DIR");
    for (name, file) in [
        ("W2 (n=5)", "w2_ins_1d.toml"),
        ("W3 (n=15)", "w3_ins15.toml"),
    ] {
        let base = Scenario::load(&format!("{root}/benches/scenarios/{file}")).expect("scenario");
        for duration in [100.0, 3600.0] {
            let s = base.with_duration(duration).expect("duration");
            let d = Discretizer::new(&s.model, &s.grid, QdMethod::Exact).expect("discretizer");
            let steps = s.grid.steps();
            let mut walls = Vec::new();
            for threads in [1usize, 2] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let mut cpu = f64::INFINITY;
                let (t, _) = best_of(5, || {
                    let c0 = truthsim::platform::process_cpu_ms().unwrap_or(0.0);
                    pool.install(|| {
                        // Segments of 4096 steps into recycled buffers, as a streamed run does.
                        let mut k0 = 0;
                        let mut spare = None;
                        while k0 < steps {
                            let k1 = (k0 + 4096).min(steps);
                            let (seg, _) = d.segment_into(k0, k1, spare.take()).unwrap();
                            spare = Some(black_box(seg));
                            k0 = k1;
                        }
                    });
                    let c = truthsim::platform::process_cpu_ms().unwrap_or(0.0) - c0;
                    cpu = cpu.min(c * 1e-3);
                });
                walls.push(t);
                println!(
                    "discretization {name} {steps:>7} steps, {threads} thr: {:.3} s wall, {:.2} µs CPU per step",
                    t,
                    cpu / steps as f64 * 1e6
                );
            }
            println!(
                "discretization {name} {steps:>7} steps: 1 → 2 threads ×{:.2}",
                walls[0] / walls[1]
            );
        }
    }
}

fn bench_matmul() {
    println!(
        "## block update x ← Φx + Lz over 256 lanes: hand-written kernel vs faer matmul (1 thread)"
    );
    let path = SimdPath::detect();
    let stride = 256;
    for n in [1usize, 3, 5, 10, 20, 30] {
        let phi: Vec<f64> = (0..n * n).map(|i| uniform(5, i as u64)).collect();
        let l: Vec<f64> = (0..n * n).map(|i| uniform(6, i as u64)).collect();
        let x: Vec<f64> = (0..n * stride).map(|i| uniform(7, i as u64)).collect();
        let z: Vec<f64> = (0..n * stride).map(|i| uniform(8, i as u64)).collect();
        let mut out = vec![0.0; n * stride];
        let reps = (2_000_000 / (n * n)).max(200);
        let (t_k, _) = best_of(3, || {
            for _ in 0..reps {
                dense_affine_for_bench(path, n, stride, &phi, &x, &l, &z, &mut out);
            }
            black_box(out[0])
        });
        // faer: lanes as columns (n × 256 column-major, the layout faer is built for).
        let fphi = Mat::from_fn(n, n, |i, j| phi[i * n + j]);
        let fl = Mat::from_fn(n, n, |i, j| l[i * n + j]);
        let fx = Mat::from_fn(n, stride, |i, c| x[i * stride + c]);
        let fz = Mat::from_fn(n, stride, |i, c| z[i * stride + c]);
        let mut fo = Mat::<f64>::zeros(n, stride);
        let (t_f, _) = best_of(3, || {
            for _ in 0..reps {
                faer::linalg::matmul::matmul(
                    fo.as_mut(),
                    faer::Accum::Replace,
                    fphi.as_ref(),
                    fx.as_ref(),
                    1.0,
                    faer::Par::Seq,
                );
                faer::linalg::matmul::matmul(
                    fo.as_mut(),
                    faer::Accum::Add,
                    fl.as_ref(),
                    fz.as_ref(),
                    1.0,
                    faer::Par::Seq,
                );
            }
            black_box(fo[(0, 0)])
        });
        let per = |t: f64| t / reps as f64 / stride as f64 * 1e9;
        println!(
            "n = {n:>2}: kernel {:.3} ns/run-step, faer {:.3} ns/run-step (faer/kernel ×{:.2})",
            per(t_k),
            per(t_f),
            t_f / t_k
        );
    }
}

fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let want = |g: &str| args.is_empty() || args.iter().any(|a| a == g);
    println!(
        "# truthsim engine bench — SIMD path {}, {} threads available",
        SimdPath::detect().as_str(),
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    if want("normals") {
        bench_normals();
    }
    if want("w1") {
        let (model, dm) = w1();
        bench_workload("W1 (n=1 GM, LTI)", &dm, &model, 10_000, 3);
    }
    if want("w2") {
        let model = w2_model();
        let (t_disc, dm) = best_of(3, || w2_discretize(0.01, 10_000));
        bench_workload("W2 (Example 4.18, TV n=5)", &dm, &model, 1_000, 3);
        let (r2, _) = ensemble_rate(&dm, &model, 1_000, 2, 3);
        let total = 1e7 / (1e7 / r2 + t_disc);
        println!(
            "W2 closed-form discretization {:.1} ms; 2 threads incl. it: {total:.3e} run-steps/s",
            t_disc * 1e3
        );
    }
    if want("w2") {
        let (model, grid) = w2_exact();
        let (t_disc, dm) = best_of(2, || {
            DiscreteModel::new(&model, &grid, QdMethod::Exact).unwrap()
        });
        let (r2, _) = ensemble_rate(&dm, &model, 1_000, 2, 3);
        let total = 1e7 / (1e7 / r2 + t_disc);
        println!(
            "W2 with DiscreteModel::new: discretization {:.1} ms; engine 2 thr {r2:.3e}; incl. discretization {total:.3e} run-steps/s",
            t_disc * 1e3
        );
    }
    if want("general") {
        for (n, tv, runs, steps) in [
            (3usize, false, 4096u64, 5_000usize),
            (10, true, 1024, 2_000),
            (30, false, 512, 1_000),
        ] {
            let (model, dm) = dense(n, steps, tv);
            let name = format!("dense n={n} {}", if tv { "TV" } else { "LTI" });
            bench_workload(&name, &dm, &model, runs, 2);
        }
    }
    if want("w3") {
        let s = truthsim::scenario::Scenario::load(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/benches/scenarios/w3_ins15.toml"
        ))
        .expect("W3");
        let (t_disc, dm) = best_of(1, || {
            DiscreteModel::new(&s.model, &s.grid, QdMethod::Exact).unwrap()
        });
        println!(
            "W3 DiscreteModel::new: {:.1} ms for {} steps",
            t_disc * 1e3,
            dm.n_steps()
        );
        let mut cfg = EnsembleSettings::new(s.ensemble.runs, 1);
        cfg.record_every = s.record_every;
        for threads in [1usize, 2] {
            cfg.execution = if threads == 1 {
                Execution::Serial
            } else {
                Execution::Parallel { threads }
            };
            let (t, r) = best_of(2, || run_ensemble(&dm, &s.model, &cfg, &mut ()).unwrap());
            black_box(&r);
            println!(
                "W3 (INS n=15, TV, record every {}) runs {} steps {}: {threads} thr {:.3e} run-steps/s",
                s.record_every,
                s.ensemble.runs,
                dm.n_steps(),
                s.ensemble.runs as f64 * dm.n_steps() as f64 / t
            );
        }
    }
    if want("dense") {
        for n in [50usize, 100] {
            let (model, dm) = dense(n, 1_000, false);
            bench_workload(&format!("dense n={n} LTI"), &dm, &model, 1_000, 1);
        }
    }
    if want("segments") {
        bench_segments();
    }
    if want("matmul") {
        bench_matmul();
    }
    if want("memory") {
        // Peak RSS of W1 after 1e4, then 1e5, then 1e6 runs (run this group alone: VmHWM is
        // per process and only grows).
        let (model, dm) = w1();

        let mut peaks = Vec::new();
        for runs in [10_000u64, 100_000, 1_000_000] {
            let mut cfg = EnsembleSettings::new(runs, 1);
            cfg.execution = Execution::Parallel { threads: 2 };
            let t0 = Instant::now();
            let r = run_ensemble(&dm, &model, &cfg, &mut ()).unwrap();
            let t = t0.elapsed().as_secs_f64();
            black_box(&r);
            drop(r);
            peaks.push(peak_rss_kib());
            println!(
                "W1 {runs:>8} runs: peak RSS so far {} KiB (×{:.3} of the 1e4 peak), {:.3e} run-steps/s",
                peaks.last().unwrap(),
                *peaks.last().unwrap() as f64 / peaks[0] as f64,
                runs as f64 * 1e4 / t
            );
        }
    }
}
