//! Design filters (`docs/filters.md`): the `[[filter]]` scenario keys and the covariance
//! analysis of `truthsim::filter` — the matched filter's actual error covariance equals what it
//! reports, the scalar steady state is the discrete Riccati root, no correction leaves the
//! truth's P, and a Monte Carlo of the filter written independently here agrees with the
//! analysis (α stated at the test). Bad `[[filter]]` tables are exit 2 with the key path.

use faer::Mat;
use rand::RngExt;
use rand_core::SeedableRng;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use statrs::distribution::{ChiSquared, ContinuousCDF, Normal};
use truthsim::discrete::{DiscreteModel, QdMethod};
use truthsim::filter::{DesignDynamics, FilterMoments, analyze};
use truthsim::linalg::cholesky_semidefinite;
use truthsim::propagate::propagate;
use truthsim::scenario::{Scenario, builtin_text};

use crate::cli::{TempDir, assert_input_error, ok, truthsim};

fn scenario(text: &str) -> Scenario {
    let none = |n: &str| -> Result<Vec<u8>, String> { Err(format!("no file {n}")) };
    Scenario::from_str(text, "test.toml", &none).unwrap_or_else(|e| panic!("{e}"))
}

/// Every step's moments of filter `i` of `s`.
fn walk(s: &Scenario, i: usize) -> (Vec<FilterMoments>, truthsim::filter::AnalysisSummary) {
    let mut out = Vec::new();
    let sum = analyze(
        &s.model,
        &s.grid,
        s.measurement_every,
        &s.filters[i],
        &|_| true,
        &mut |m| out.push(m),
    )
    .expect("analysis");
    (out, sum)
}

fn max_rel(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let scale = (0..a.nrows()).map(|i| b[(i, i)].abs()).fold(0.0, f64::max);
    let mut worst: f64 = 0.0;
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            worst = worst.max((a[(i, j)] - b[(i, j)]).abs() / scale);
        }
    }
    worst
}

/// Example 4.18 with a matched filter and the reduced-order one of `docs/filters.md` §5.
fn ex4_18_with_filters(duration: Option<f64>) -> String {
    let mut text = builtin_text("ex4_18_ins_1d").expect("built-in").to_string();
    if let Some(d) = duration {
        text = text.replace("duration_s = 100.0", &format!("duration_s = {d}"));
        // Drop the acceptance lists: they name steps beyond a shorter run.
        text = text
            .lines()
            .filter(|l| !l.starts_with("checkpoints") && !l.starts_with("joint"))
            .collect::<Vec<_>>()
            .join("\n");
    }
    text.push_str(
        r#"

[[filter]]
name = "matched"
same_as_truth = true

[[filter]]
name = "reduced"
states = ["dp", "dv"]

[filter.model]
F = [[0.0, 1.0], [0.0, 0.0]]

[[filter.model.blocks]]
kind = "white"
name = "nu_a"
density = "0.1 m/s/sqrt(hr)"
drives = "dv"

[[filter.model.blocks]]
kind = "random_walk"
name = "db_a"
unit = "m/s^2"
sigma0 = "2 mg"
density = "0.3 mg/sqrt(hr)"
drives = "dv"

[filter.measurement]
channels = ["y_p"]
H = [[1.0, 0.0, 0.0]]
inflate_R = 1.25
"#,
    );
    text
}

#[test]
fn the_matched_filter_reports_its_actual_error_covariance() {
    let s = scenario(&ex4_18_with_filters(None));
    assert_eq!(s.filters.len(), 2);
    let (moments, summary) = walk(&s, 0);
    assert_eq!(moments.len(), s.grid.steps() + 1);
    let mut worst: f64 = 0.0;
    for m in &moments {
        worst = worst.max(max_rel(&m.error_cov, &m.reported));
        for v in &m.error_mean {
            assert!(v.abs() < 1e-12, "matched filter is unbiased: {v}");
        }
    }
    assert!(worst <= 1e-10, "P_e vs P̂: {worst:e}");
    for r in &summary.max_sigma_ratio {
        assert!((r - 1.0).abs() < 1e-9, "{r}");
    }
    println!("matched filter, Example 4.18: max |P_e − P̂| / max P̂_ii = {worst:.1e}");
}

#[test]
fn the_reduced_filter_is_optimistic_about_position() {
    let s = scenario(&ex4_18_with_filters(None));
    let d = &s.filters[1];
    assert_eq!(d.state_names(), ["dp", "dv", "db_a"]);
    // T selects dp, dv, db_a of [dp, dv, dk, db_a, zeta].
    let want = [[1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, 0, 1, 0]];
    for (i, row) in want.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            assert_eq!(d.t[(i, j)], *v as f64);
        }
    }
    // R̂ = 1.25 R, P̂0 = T P0 Tᵀ, x̂0 = T μ0.
    assert_eq!(d.r[(0, 0)], 1.25 * s.model.r().unwrap()[(0, 0)]);
    assert_eq!(d.p0()[(0, 0)], s.model.p0()[(0, 0)]);
    let (_, summary) = walk(&s, 1);
    // It ignores δk and the correlation of ζ: optimistic about position (1.87×).
    assert!(
        summary.max_sigma_ratio[0] > 1.5,
        "{:?}",
        summary.max_sigma_ratio
    );
}

/// P_{k+1}⁻ of the scalar filter, predicted from P_k.
fn riccati_steady_state(phi: f64, qd: f64, r: f64) -> (f64, f64) {
    // P⁻ = Φ² P⁻R/(P⁻ + R) + Qd ⇔ P⁻² + P⁻(R(1 − Φ²) − Qd) − Qd R = 0.
    let b = r * (1.0 - phi * phi) - qd;
    let pm = 0.5 * (-b + (b * b + 4.0 * qd * r).sqrt());
    (pm, pm * r / (pm + r))
}

const GM_FILTER: &str = r#"
name = "gm_filter"
version = 1
[time]
dt_s = 1.0
duration_s = 400.0
[model]
states = [{ name = "x", unit = "m" }]
F = [[-0.01]]
G = [[1.0]]
Q = [[0.02]]
P0 = [[4.0]]
[measurement]
every_steps = 1
[[measurement.channels]]
name = "y"
H = { x = 1.0 }
sigma = 0.5
[ensemble]
runs = 1000
seed = 1
[[filter]]
name = "matched"
same_as_truth = true
"#;

#[test]
fn the_scalar_steady_state_is_the_discrete_riccati_root() {
    let s = scenario(GM_FILTER);
    let (moments, _) = walk(&s, 0);
    let (beta, q, r, dt) = (0.01f64, 0.02, 0.25, 1.0);
    let phi = (-beta * dt).exp();
    let qd = q / (2.0 * beta) * (1.0 - (-2.0 * beta * dt).exp());
    let (_, p_post) = riccati_steady_state(phi, qd, r);
    let last = moments.last().unwrap();
    let rel = (last.reported[(0, 0)] - p_post).abs() / p_post;
    assert!(
        rel <= 1e-12,
        "P̂ {} vs Riccati {p_post}: {rel:e}",
        last.reported[(0, 0)]
    );
    let rel_e = (last.error_cov[(0, 0)] - p_post).abs() / p_post;
    assert!(
        rel_e <= 1e-12,
        "P_e {} vs Riccati {p_post}: {rel_e:e}",
        last.error_cov[(0, 0)]
    );
    println!("scalar Riccati: P̂∞ = {p_post}, rel. error {rel:.1e} (P_e {rel_e:.1e})");
}

#[test]
fn without_correction_the_error_covariance_is_the_truths() {
    // A filter with no channels never corrects: e = x − x̂ with x̂ deterministic, P_e = P.
    // A filter with R̂ = 10¹² R barely corrects: P_e → P.
    let mut text = ex4_18_with_filters(Some(20.0));
    text.push_str(
        r#"
[[filter]]
name = "open_loop"
states = ["dp", "dv", "dk", "db_a", "zeta"]
[filter.model]
F = [[0.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, -0.016666666666666666]]
[filter.measurement]
channels = []
"#,
    );
    let s = scenario(&text);
    let dm = DiscreteModel::new(&s.model, &s.grid, QdMethod::Exact).expect("discretize");
    let truth = propagate(&s.model, &s.grid, &dm);
    let (moments, _) = walk(&s, 2);
    for m in &moments {
        let p = &truth.cov[m.step];
        assert!(max_rel(&m.error_cov, p) <= 1e-13, "step {}", m.step);
    }
    let mut huge = s.filters[0].clone();
    huge.r = Mat::from_fn(1, 1, |_, _| 1e12 * s.model.r().unwrap()[(0, 0)]);
    let mut out = Vec::new();
    analyze(
        &s.model,
        &s.grid,
        s.measurement_every,
        &huge,
        &|_| true,
        &mut |m| out.push(m),
    )
    .expect("analysis");
    let worst = out
        .iter()
        .map(|m| max_rel(&m.error_cov, &truth.cov[m.step]))
        .fold(0.0, f64::max);
    assert!(worst <= 1e-9, "R̂ → ∞: {worst:e}");
}

/// A Monte Carlo of the truth and of the filter on each run's own y, written here: the
/// sample mean and variance of every error component at four steps against the analysis.
#[test]
fn a_direct_monte_carlo_of_the_filter_agrees_with_the_analysis() {
    let s = scenario(&ex4_18_with_filters(Some(20.0)));
    let d = &s.filters[1];
    let (moments, _) = walk(&s, 1);
    let truth = DiscreteModel::new(&s.model, &s.grid, QdMethod::Exact).expect("truth");
    let DesignDynamics::Continuous(dmodel) = &d.dynamics else {
        panic!("a continuous design");
    };
    let design = DiscreteModel::new(dmodel, &s.grid, QdMethod::Exact).expect("design");
    let (n, md) = (s.model.n(), d.m_d());
    let h = s.model.h().unwrap().clone();
    let r_true = s.model.r().unwrap()[(0, 0)];
    let l0 = cholesky_semidefinite(s.model.p0());
    let every = s.measurement_every;
    let look = [0usize, 100, 1000, 2000];
    let runs = 4000;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(20261218);
    let mut sums = vec![vec![0.0; md]; look.len()];
    let mut sq = vec![vec![0.0; md]; look.len()];
    let mv = |a: &Mat<f64>, x: &[f64]| -> Vec<f64> {
        (0..a.nrows())
            .map(|i| (0..a.ncols()).map(|j| a[(i, j)] * x[j]).sum())
            .collect()
    };
    for _ in 0..runs {
        let z: Vec<f64> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
        let mut x: Vec<f64> = mv(&l0, &z)
            .iter()
            .zip(s.model.x0_mean())
            .map(|(a, b)| a + b)
            .collect();
        let mut xh = d.x0_mean().to_vec();
        let mut p = d.p0().clone();
        for k in 0..=s.grid.steps() {
            if k % every == 0 {
                let v: f64 = rng.sample(StandardNormal);
                let y: f64 = (0..n).map(|j| h[(0, j)] * x[j]).sum::<f64>() + r_true.sqrt() * v;
                // Scalar measurement: S = ĥ P ĥᵀ + r̂, K = P ĥᵀ / S, Joseph form.
                let hh: Vec<f64> = (0..md).map(|j| d.h[(0, j)]).collect();
                let ph: Vec<f64> = (0..md)
                    .map(|i| (0..md).map(|j| p[(i, j)] * hh[j]).sum())
                    .collect();
                let sv = (0..md).map(|i| hh[i] * ph[i]).sum::<f64>() + d.r[(0, 0)];
                let kg: Vec<f64> = ph.iter().map(|v| v / sv).collect();
                let nu = y - (0..md).map(|j| hh[j] * xh[j]).sum::<f64>();
                for i in 0..md {
                    xh[i] += kg[i] * nu;
                }
                let a = Mat::from_fn(
                    md,
                    md,
                    |i, j| if i == j { 1.0 } else { 0.0 } - kg[i] * hh[j],
                );
                let ap = &a * &p;
                p = &ap * a.transpose();
                for i in 0..md {
                    for j in 0..md {
                        p[(i, j)] += kg[i] * d.r[(0, 0)] * kg[j];
                    }
                }
            }
            if let Some(li) = look.iter().position(|&l| l == k) {
                for i in 0..md {
                    let e = (0..n).map(|j| d.t[(i, j)] * x[j]).sum::<f64>() - xh[i];
                    sums[li][i] += e;
                    sq[li][i] += e * e;
                }
            }
            if k == s.grid.steps() {
                break;
            }
            let st = truth.step(k);
            let w: Vec<f64> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
            let lw = mv(&st.factor, &w);
            x = mv(&st.phi, &x).iter().zip(lw).map(|(a, b)| a + b).collect();
            let sd = design.step(k);
            xh = mv(&sd.phi, &xh);
            let pp = &sd.phi * &p;
            p = &pp * sd.phi.transpose() + &sd.qd;
        }
    }
    // α = 1e-3 over 2·3·4 = 24 tests, Bonferroni: each at 1e-3/24.
    let a_each = 1e-3 / 24.0;
    let z_crit = Normal::new(0.0, 1.0)
        .unwrap()
        .inverse_cdf(1.0 - a_each / 2.0);
    let chi = ChiSquared::new((runs - 1) as f64).unwrap();
    for (li, &k) in look.iter().enumerate() {
        let m = moments.iter().find(|m| m.step == k).unwrap();
        for i in 0..md {
            let mean = sums[li][i] / runs as f64;
            let var = (sq[li][i] - runs as f64 * mean * mean) / (runs - 1) as f64;
            let pe = m.error_cov[(i, i)];
            let z = (mean - m.error_mean[i]) / (pe / runs as f64).sqrt();
            assert!(z.abs() < z_crit, "step {k}, state {i}: mean z = {z}");
            let stat = (runs - 1) as f64 * var / pe;
            let p_hi = 1.0 - chi.cdf(stat);
            let p_two = 2.0 * p_hi.min(1.0 - p_hi);
            assert!(
                p_two > a_each,
                "step {k}, state {i}: sample var {var:e} vs P_e {pe:e} (p = {p_two:e})"
            );
        }
    }
}

#[test]
fn bad_filter_tables_are_exit_2_with_the_key_path() {
    let base = ex4_18_with_filters(None);
    let cases: Vec<(String, &[&str])> = vec![
        (
            base.replace(r#"states = ["dp", "dv"]"#, r#"states = ["dp", "speed"]"#),
            &["filter[1].states", "speed", "map"],
        ),
        (
            base.replace(r#"channels = ["y_p"]"#, r#"channels = ["gps"]"#),
            &["filter[1].measurement.channels[0]", "gps"],
        ),
        (
            base.replace("H = [[1.0, 0.0, 0.0]]", "H = [[1.0, 0.0]]"),
            &["filter[1].measurement.H"],
        ),
        (
            base.replace("inflate_R = 1.25", "R = [[-1.0]]"),
            &["filter[1].measurement.R"],
        ),
        (
            base.replace(r#"name = "reduced""#, r#"name = "matched""#),
            &["filter[1].name", "unique"],
        ),
        (
            base.replace(
                r#"states = ["dp", "dv"]"#,
                "states = [\"dp\", \"dv\"]\nmap = { dp = { zeta = 0.0 } }",
            ),
            &["filter[1].map.dp", "zeros"],
        ),
        (
            base.replace(
                r#"states = ["dp", "dv"]"#,
                "states = [\"dp\", \"dv\"]\nmap = { dp = { speed = 1.0 } }",
            ),
            &["filter[1].map.dp.speed", "no truth state"],
        ),
        (
            base.replace("F = [[0.0, 1.0], [0.0, 0.0]]", "F = [[0.0, 1.0, 0.0]]"),
            &["filter[1].model.F"],
        ),
        (
            base.replace(
                "same_as_truth = true",
                "same_as_truth = true\nstates = [\"dp\"]",
            ),
            &["filter[0].states", "same_as_truth"],
        ),
        (
            base.replace(
                "F = [[0.0, 1.0], [0.0, 0.0]]",
                "Phi = [[1.0, 0.01], [0.0, 1.0]]\nQd = [[1.0, 0.0], [0.0, 1.0]]",
            ),
            &["filter[1].model.blocks", "discrete design"],
        ),
    ];
    let dir = TempDir::new("filters-bad");
    for (text, wants) in cases {
        std::fs::write(dir.join("bad.toml"), &text).expect("write");
        let args = ["analytic", "bad.toml"];
        assert_input_error(&truthsim(&dir.0, &args), &args, wants);
    }
}

#[test]
fn analytic_json_has_the_filters() {
    let dir = TempDir::new("filters-json");
    std::fs::write(dir.join("f.toml"), ex4_18_with_filters(None)).expect("write");
    let text = ok(&dir.0, &["analytic", "f.toml", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    let times = v["times"].as_array().unwrap().len();
    let f = v["filters"].as_array().expect("filters");
    assert_eq!(f.len(), 2);
    assert_eq!(f[1]["name"], "reduced");
    assert_eq!(f[1]["states"], serde_json::json!(["dp", "dv", "db_a"]));
    for key in [
        "times",
        "error_mean",
        "error_covariance",
        "reported_covariance",
    ] {
        assert_eq!(f[1][key].as_array().unwrap().len(), times, "{key}");
    }
    assert_eq!(f[1]["error_covariance"][0].as_array().unwrap().len(), 3);
    assert_eq!(f[1]["times"], v["times"]);
}

/// Every shipped scenario with a matched filter: P_e = P̂ at every step (≤ 1e-10 relative to
/// the largest reported variance), and the unbiased error mean.
#[test]
fn every_shipped_matched_filter_reports_its_actual_error_covariance() {
    let mut seen = 0;
    for (name, _) in truthsim::scenario::builtin_names() {
        let s = Scenario::load(&name).expect("built-in");
        for (i, d) in s.filters.iter().enumerate() {
            if !matches!(&d.dynamics, DesignDynamics::Continuous(m) if d.t.nrows() == s.model.n() && format!("{:?}", m.parts()) == format!("{:?}", s.model.parts()))
            {
                continue;
            }
            let (moments, _) = walk(&s, i);
            let worst = moments
                .iter()
                .map(|m| max_rel(&m.error_cov, &m.reported))
                .fold(0.0, f64::max);
            assert!(worst <= 1e-10, "{name}/{}: {worst:e}", d.name);
            println!("{name}/{}: max |P_e − P̂| / max P̂_ii = {worst:.1e}", d.name);
            seen += 1;
        }
    }
    assert!(seen >= 4, "matched filters checked: {seen}");
}

/// The reduced filters of the shipped scenarios are optimistic, by the amounts their headers
/// state.
#[test]
fn the_shipped_reduced_filters_are_optimistic_by_what_their_headers_say() {
    for (scenario, filter, state, ratio) in [
        ("ex4_18_filters", "reduced", 0, 1.8688),
        ("double_integrator_tracking", "piecewise", 1, 1.0203),
    ] {
        let s = Scenario::load(scenario).expect("built-in");
        let i = s
            .filters
            .iter()
            .position(|d| d.name == filter)
            .expect("filter");
        let (_, summary) = walk(&s, i);
        let got = summary.max_sigma_ratio[state];
        assert!((got - ratio).abs() < 5e-5, "{scenario}/{filter}: {got}");
    }
}
