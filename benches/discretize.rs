//! Discretization cost: one exact step (Φ and Qd) for 5 and 10 states by the default path and by
//! Van Loan, the pieces (expm, PSD factor), and the whole discretization of
//! a 10 000-step time-varying 5-state model (Example 4.18).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use faer::Mat;
use truthsim::discrete::{DiscreteModel, ExactChoice, QdMethod, exact_qd};
use truthsim::linalg::{expm, psd_factor};
use truthsim::model::{
    Evaluate, LinearModel, ModelParts, Profile, StateInfo, TimeGrid, VaryingEntry,
};

/// The allocator the `truthsim` binary uses, so the numbers are the product's.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn diag(v: &[f64]) -> Mat<f64> {
    Mat::from_fn(v.len(), v.len(), |i, j| if i == j { v[i] } else { 0.0 })
}

/// Example 4.18 (`docs/scenario-format.md` §7), 100 Hz, a(t) = 2 sin(2π t/20).
fn example_4_18(duration_s: f64) -> (LinearModel, TimeGrid) {
    let beta = 1.0 / 60.0;
    let mut f = Mat::<f64>::zeros(5, 5);
    f[(0, 1)] = 1.0;
    f[(1, 3)] = 1.0;
    f[(4, 4)] = -beta;
    let mut g = Mat::<f64>::zeros(5, 3);
    g[(1, 0)] = 1.0;
    g[(3, 1)] = 1.0;
    g[(4, 2)] = 1.0;
    let parts = ModelParts {
        states: ["dp", "dv", "dk", "db", "zeta"]
            .iter()
            .map(|s| StateInfo {
                name: s.to_string(),
                unit: "1".into(),
            })
            .collect(),
        noise_names: vec!["nu_a".into(), "w_b".into(), "w_z".into()],
        measurement_names: vec![],
        f,
        f_varying: vec![VaryingEntry {
            row: 1,
            col: 2,
            scale: 1.0,
            profile: Profile::Sinusoid {
                amplitude: 2.0,
                frequency_hz: 0.05,
                phase_rad: 0.0,
                offset: 0.0,
            },
        }],
        g,
        w_varying: Vec::new(),
        q: diag(&[(0.1f64 / 60.0).powi(2), 1e-8, 2.0 * beta * 0.25]),
        h: None,
        r: None,
        p0: diag(&[1.0, 0.01, 2.5e-7, 4e-4, 0.25]),
        x0_mean: vec![0.0; 5],
        input: None,
    };
    let model = LinearModel::new(parts).unwrap();
    let grid = TimeGrid::new(0.01, duration_s, Evaluate::Left, 1).unwrap();
    (model, grid)
}

/// A dense stable 10-state model with 3 noise inputs (deterministic entries).
fn dense10() -> (Mat<f64>, Mat<f64>) {
    let mut s = 0x2545_F491_4F6C_DD1Du64;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let mut f = Mat::from_fn(10, 10, |_, _| next());
    for i in 0..10 {
        f[(i, i)] -= 1.0;
    }
    let g = Mat::from_fn(10, 3, |_, _| next());
    let w = &g * g.transpose();
    (f, w)
}

fn bench(c: &mut Criterion) {
    let (m5, _) = example_4_18(1.0);
    let f5 = m5.f_at(3.0);
    let w5 = m5.gqgt();
    let dt = 0.01;
    c.bench_function("exact step n=5 (default path)", |b| {
        b.iter(|| exact_qd(black_box(f5.as_ref()), w5.as_ref(), dt, ExactChoice::Auto))
    });
    c.bench_function("exact step n=5 (Van Loan, 10x10 expm)", |b| {
        b.iter(|| {
            exact_qd(
                black_box(f5.as_ref()),
                w5.as_ref(),
                dt,
                ExactChoice::VanLoan,
            )
        })
    });
    let (f10, w10) = dense10();
    c.bench_function("exact step n=10 (default path)", |b| {
        b.iter(|| {
            exact_qd(
                black_box(f10.as_ref()),
                w10.as_ref(),
                0.1,
                ExactChoice::Auto,
            )
        })
    });
    c.bench_function("exact step n=10 (Van Loan, 20x20 expm)", |b| {
        b.iter(|| {
            exact_qd(
                black_box(f10.as_ref()),
                w10.as_ref(),
                0.1,
                ExactChoice::VanLoan,
            )
        })
    });
    let ft10 = &f10 * faer::Scale(0.1);
    c.bench_function("expm 10x10", |b| b.iter(|| expm(black_box(ft10.as_ref()))));
    let (_, qd5, _) = exact_qd(f5.as_ref(), w5.as_ref(), dt, ExactChoice::Auto);
    c.bench_function("psd_factor 5x5 (rank 3)", |b| {
        b.iter(|| psd_factor(black_box(qd5.as_ref())).unwrap())
    });
    let (_, qd10, _) = exact_qd(f10.as_ref(), w10.as_ref(), 0.1, ExactChoice::Auto);
    c.bench_function("psd_factor 10x10", |b| {
        b.iter(|| psd_factor(black_box(qd10.as_ref())).unwrap())
    });
    let (lti, grid1) = {
        let (m, g) = example_4_18(1.0);
        let lti = m.with_parts(|p| p.f_varying.clear()).unwrap();
        (lti, g)
    };
    c.bench_function("DiscreteModel::new LTI n=5 (Φ, Qd, L)", |b| {
        b.iter(|| DiscreteModel::new(black_box(&lti), &grid1, QdMethod::Exact).unwrap())
    });
    let (tv, grid) = example_4_18(100.0);
    assert_eq!(grid.steps(), 10_000);
    let mut group = c.benchmark_group("time-varying");
    group.sample_size(10);
    group.bench_function("DiscreteModel::new n=5, 10 000 steps, 1 substep", |b| {
        b.iter(|| DiscreteModel::new(black_box(&tv), &grid, QdMethod::Exact).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
