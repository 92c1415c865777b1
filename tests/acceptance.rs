//! Acceptance-test library: null calibration, power against known-wrong ensembles, structural check, AD, Holm, single-run, Allan and Welch tests (issue #5).
//!
//! Ensembles are drawn here from known μ, P with a seeded Xoshiro256++ and rand_distr's
//! StandardNormal (not the engine's generator). Every statistical assertion states its α;
//! seeds are fixed and were never re-picked.

use faer::{Mat, Side};
use rand::RngExt;
use rand_core::SeedableRng;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;

use truthsim::acceptance::allan::{
    AllanNoise, allan_moments, allan_tests, octave_cluster_sizes, overlapping_avar,
};
use truthsim::acceptance::normality::{ad_p_value, anderson_darling_statistic};
use truthsim::acceptance::single_run::{
    Ar1Model, ar1_coefficient_test, autocovariance_test, gauss_markov_series_tests, ljung_box_test,
    prewhitened_variance_test, stationary_variance_test,
};
use truthsim::acceptance::statistics::cov_lrt;
use truthsim::acceptance::welch::{welch_expected, welch_psd, welch_tests};
use truthsim::acceptance::{
    AcceptanceConfig, AcceptanceInput, AcceptanceReport, CheckpointMoments, ExternalTest,
    JointMoments, NormalitySample, Verdict, clopper_pearson, evaluate, evaluate_with,
    holm_family_p, ks_uniform, try_evaluate_with,
};
use truthsim::model::StateInfo;

// ---------------------------------------------------------------------------------------------
// Helpers: sampling from N(μ, P) for any PSD P, sample moments, inputs.

fn rng(seed: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed)
}

fn normal(r: &mut Xoshiro256PlusPlus) -> f64 {
    r.sample(StandardNormal)
}

/// A factor L (n × n, row-major) with L Lᵀ = P for a symmetric PSD P: correlation-scaled
/// first (P = D R D, L = D U √Λ with R = U Λ Uᵀ), so badly scaled P keep their small
/// eigendirections accurate; eigenvalues clamped at 0 for singular P.
fn factor(p: &[f64], n: usize) -> Vec<f64> {
    let d: Vec<f64> = (0..n).map(|i| p[i * n + i].sqrt()).collect();
    let m = Mat::<f64>::from_fn(n, n, |i, j| {
        if d[i] > 0.0 && d[j] > 0.0 {
            p[i * n + j] / (d[i] * d[j])
        } else {
            0.0
        }
    });
    let e = m.self_adjoint_eigen(Side::Lower).unwrap();
    let (u, s) = (e.U(), e.S().column_vector());
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            l[i * n + j] = d[i] * u[(i, j)] * s[j].max(0.0).sqrt();
        }
    }
    l
}

/// `runs` samples of N(μ, L Lᵀ), row-major.
fn draw(r: &mut Xoshiro256PlusPlus, mu: &[f64], l: &[f64], runs: usize) -> Vec<f64> {
    let n = mu.len();
    let mut out = Vec::with_capacity(runs * n);
    let mut w = vec![0.0; n];
    for _ in 0..runs {
        for v in w.iter_mut() {
            *v = normal(r);
        }
        for i in 0..n {
            let s: f64 = (0..n).map(|j| l[i * n + j] * w[j]).sum();
            out.push(mu[i] + s);
        }
    }
    out
}

/// Sample mean and unbiased covariance (two-pass) of row-major samples.
fn moments(x: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let runs = x.len() / n;
    let mut mean = vec![0.0; n];
    for r in 0..runs {
        for i in 0..n {
            mean[i] += x[r * n + i];
        }
    }
    for v in mean.iter_mut() {
        *v /= runs as f64;
    }
    let mut cov = vec![0.0; n * n];
    for r in 0..runs {
        for i in 0..n {
            let di = x[r * n + i] - mean[i];
            for j in 0..=i {
                cov[i * n + j] += di * (x[r * n + j] - mean[j]);
            }
        }
    }
    for i in 0..n {
        for j in 0..=i {
            let v = cov[i * n + j] / (runs as f64 - 1.0);
            cov[i * n + j] = v;
            cov[j * n + i] = v;
        }
    }
    (mean, cov)
}

fn checkpoint(step: usize, mu: &[f64], p: &[f64], x: &[f64]) -> CheckpointMoments {
    let n = mu.len();
    let (m, c) = moments(x, n);
    CheckpointMoments {
        step,
        runs: x.len() / n,
        analytic_mean: mu.to_vec(),
        analytic_cov: p.to_vec(),
        sample_mean: m,
        sample_cov: c,
    }
}

fn states(n: usize) -> Vec<StateInfo> {
    (0..n)
        .map(|i| StateInfo {
            name: format!("x{i}"),
            unit: "u".into(),
        })
        .collect()
}

/// P = D R D.
fn scaled(d: &[f64], r: &[f64]) -> Vec<f64> {
    let n = d.len();
    (0..n * n).map(|k| d[k / n] * r[k] * d[k % n]).collect()
}

/// A badly scaled, correlated 3-state covariance (scales 1e3, 1, 1e-3).
fn bad_p3() -> (Vec<f64>, Vec<f64>) {
    let r = [1.0, 0.9, -0.4, 0.9, 1.0, -0.2, -0.4, -0.2, 1.0];
    (vec![5.0e3, -2.0, 3.0e-3], scaled(&[1e3, 1.0, 1e-3], &r))
}

fn p_values<'a>(
    r: &'a AcceptanceReport,
    test: &'a str,
) -> impl Iterator<Item = (i64, i64, f64)> + 'a {
    r.tests
        .iter()
        .filter(move |t| t.test == test)
        .map(|t| (t.state, t.component, t.p_value))
}

fn rejected_by(r: &AcceptanceReport, test: &str) -> bool {
    r.tests.iter().any(|t| t.test == test && !t.passed)
}

/// The Clopper–Pearson interval at confidence 1 − 1e-3 of `k` in `n` contains `alpha`.
fn rate_consistent(k: u64, n: u64, alpha: f64) -> bool {
    let (lo, hi) = clopper_pearson(k, n, 1.0 - 1e-3);
    lo <= alpha && alpha <= hi
}

// ---------------------------------------------------------------------------------------------
// Null distributions: every ensemble test's p-values are U(0, 1) for a correct ensemble.
// KS at α = 1e-3, N = 1000 runs, 2000 replications.

#[test]
fn null_p_values_are_uniform_for_every_ensemble_test() {
    let (mu, p) = bad_p3();
    let l = factor(&p, 3);
    let reps = 2000;
    let runs = 1000;
    let mut collected: std::collections::BTreeMap<&str, Vec<f64>> = Default::default();
    let mut g = rng(0x5eed_0001);
    for rep in 0..reps {
        let x = draw(&mut g, &mu, &l, runs);
        let input = AcceptanceInput {
            states: states(3),
            checkpoints: vec![checkpoint(1, &mu, &p, &x)],
            normality: vec![NormalitySample {
                step: 1,
                states: x.clone(),
            }],
            ..Default::default()
        };
        let cfg = AcceptanceConfig {
            cov_lrt_known_mean: true,
            ..Default::default()
        };
        let r = evaluate_with(&input, 0.01, &cfg);
        assert!(r.structural.iter().all(|f| f.passed));
        // One p-value per test type per replication (rotating the state/component) keeps the
        // KS sample iid.
        let pick = (rep % 3) as i64;
        for test in [
            "mean_z",
            "var_chi2_known_mean",
            "var_chi2_sample_mean",
            "mean_chi2",
            "cov_lrt_bartlett",
            "cov_lrt_bartlett_known_mean",
            "normality_ad",
        ] {
            let p = p_values(&r, test)
                .find(|&(s, c, _)| s == pick || c == pick || (s == -1 && c == -1))
                .map(|(_, _, p)| p)
                .unwrap_or_else(|| panic!("{test} missing"));
            collected.entry(test).or_default().push(p);
        }
    }
    for (test, ps) in &collected {
        let (d, pks) = ks_uniform(ps);
        assert!(pks > 1e-3, "{test}: KS D = {d:.4}, p = {pks:.2e}");
        let k = ps.iter().filter(|&&p| p <= 0.01).count() as u64;
        println!("{test}: KS p = {pks:.3}, rate at 0.01 = {k}/{reps}");
    }
}

/// Samples of a 2-state system stacked over two epochs: x₁ ~ N(0, P₁), x₂ = Φ x₁ + w,
/// w ~ N(0, Q). Returns (analytic stacked mean, stacked cov, per-run stacked samples).
fn stacked_two_epochs(
    g: &mut Xoshiro256PlusPlus,
    runs: usize,
    phi: [f64; 4],
    q_true: [f64; 4],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let p1 = [2.0, 0.6, 0.6, 1.0];
    let q = [0.5, 0.1, 0.1, 0.3];
    let l1 = factor(&p1, 2);
    let lq = factor(&q_true, 2);
    let mut x = Vec::with_capacity(runs * 4);
    for _ in 0..runs {
        let a = draw(g, &[1.0, -1.0], &l1, 1);
        let w = draw(g, &[0.0, 0.0], &lq, 1);
        let b0 = phi[0] * a[0] + phi[1] * a[1] + w[0];
        let b1 = phi[2] * a[0] + phi[3] * a[1] + w[1];
        x.extend([a[0], a[1], b0, b1]);
    }
    // Analytic: μ₂ = Φ μ₁, P₂ = Φ P₁ Φᵀ + Q, cross block Φ P₁.
    let mu1 = [1.0, -1.0];
    let mu2 = [phi[0] - phi[1], phi[2] - phi[3]];
    let fp = [
        phi[0] * p1[0] + phi[1] * p1[2],
        phi[0] * p1[1] + phi[1] * p1[3],
        phi[2] * p1[0] + phi[3] * p1[2],
        phi[2] * p1[1] + phi[3] * p1[3],
    ];
    let p2 = [
        fp[0] * phi[0] + fp[1] * phi[1] + q[0],
        fp[0] * phi[2] + fp[1] * phi[3] + q[1],
        fp[2] * phi[0] + fp[3] * phi[1] + q[2],
        fp[2] * phi[2] + fp[3] * phi[3] + q[3],
    ];
    let mut s = vec![0.0; 16];
    for i in 0..2 {
        for j in 0..2 {
            s[i * 4 + j] = p1[i * 2 + j];
            s[(i + 2) * 4 + (j + 2)] = p2[i * 2 + j];
            s[(i + 2) * 4 + j] = fp[i * 2 + j]; // Cov(x₂, x₁) = Φ P₁
            s[j * 4 + (i + 2)] = fp[i * 2 + j];
        }
    }
    (vec![mu1[0], mu1[1], mu2[0], mu2[1]], s, x)
}

fn joint_input(mu: &[f64], s: &[f64], x: &[f64]) -> AcceptanceInput {
    let (m, c) = moments(x, 4);
    let runs = x.len() / 4;
    let half = |v: &[f64], off: usize| -> Vec<f64> {
        (0..4).map(|k| v[(off + k / 2) * 4 + off + k % 2]).collect()
    };
    let cp = |step: usize, off: usize| CheckpointMoments {
        step,
        runs,
        analytic_mean: mu[off..off + 2].to_vec(),
        analytic_cov: half(s, off),
        sample_mean: m[off..off + 2].to_vec(),
        sample_cov: half(&c, off),
    };
    AcceptanceInput {
        states: states(2),
        checkpoints: vec![cp(1, 0), cp(5, 2)],
        joint: vec![JointMoments {
            steps: vec![1, 5],
            runs,
            analytic_mean: mu.to_vec(),
            analytic_cov: s.to_vec(),
            sample_mean: m,
            sample_cov: c,
        }],
        ..Default::default()
    }
}

#[test]
fn null_p_values_are_uniform_for_the_joint_in_time_lrt() {
    let phi = [0.9, 0.2, -0.1, 0.8];
    let q = [0.5, 0.1, 0.1, 0.3];
    let mut g = rng(0x5eed_0002);
    let mut ps = Vec::new();
    for _ in 0..2000 {
        let (mu, s, x) = stacked_two_epochs(&mut g, 1000, phi, q);
        let r = evaluate(&joint_input(&mu, &s, &x), 0.01);
        ps.push(p_values(&r, "joint_lrt").next().unwrap().2);
    }
    let (d, pks) = ks_uniform(&ps);
    let k = ps.iter().filter(|&&p| p <= 0.01).count();
    println!("joint_lrt: KS p = {pks:.3}, rate at 0.01 = {k}/2000");
    assert!(pks > 1e-3, "joint_lrt: KS D = {d:.4}, p = {pks:.2e}");
}

/// The Bartlett-corrected LRT at p = 10, N = 100 is calibrated; the uncorrected one is
/// anti-conservative (`docs/statistics.md` §3, "Bartlett correction": ~1.7–2.6 % at 1 %,
/// ~7.3–9.4 % at 5 %). 5000 replications; rates judged by their Clopper–Pearson interval at
/// confidence 1 − 1e-3.
#[test]
fn bartlett_correction_calibrates_the_lrt_at_p10_n100() {
    let (p, runs, reps) = (10usize, 100usize, 5000u64);
    let id: Vec<f64> = (0..p * p)
        .map(|k| if k / p == k % p { 1.0 } else { 0.0 })
        .collect();
    let mut g = rng(0x5eed_0003);
    let (mut corrected, mut raw) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        let x = draw(&mut g, &vec![0.0; p], &id, runs);
        let (_, c) = moments(&x, p);
        corrected.push(cov_lrt(&c, p, runs as f64 - 1.0, true).unwrap().p_value);
        raw.push(cov_lrt(&c, p, runs as f64 - 1.0, false).unwrap().p_value);
    }
    let count = |v: &[f64], a: f64| v.iter().filter(|&&x| x <= a).count() as u64;
    for a in [0.01, 0.05] {
        assert!(
            rate_consistent(count(&corrected, a), reps, a),
            "Bartlett LRT rate at {a}: {}/{reps}",
            count(&corrected, a)
        );
    }
    let (lo, _) = clopper_pearson(count(&raw, 0.05), reps, 1.0 - 1e-3);
    assert!(
        lo > 0.05,
        "uncorrected LRT should be anti-conservative: {}/{reps}",
        count(&raw, 0.05)
    );
    assert!(ks_uniform(&corrected).1 > 1e-3);
    assert!(ks_uniform(&raw).1 < 1e-3);
    println!(
        "p = 10, N = 100: Bartlett {}/{} at 0.01, {}/{} at 0.05; uncorrected {}/{} at 0.01, {}/{} at 0.05",
        count(&corrected, 0.01),
        reps,
        count(&corrected, 0.05),
        reps,
        count(&raw, 0.01),
        reps,
        count(&raw, 0.05),
        reps
    );
}

/// Whole-suite family-wise error on a double integrator (q = 1, T = 1, P0 = 0, μ0 ≠ 0) with
/// checkpoints 1, 2, 5, 10, 20, a joint test over {1, 5, 20} and AD at steps 1 and 2:
/// over 300 seeds at α = 0.01 the rejection rate's interval must reach down to α.
#[test]
fn family_wise_error_of_the_whole_suite_is_at_most_alpha() {
    let phi = [1.0, 1.0, 0.0, 1.0];
    let qd = [1.0 / 3.0, 0.5, 0.5, 1.0];
    let lq = factor(&qd, 2);
    let steps = [1usize, 2, 5, 10, 20];
    let joint = [1usize, 5, 20];
    let (reps, runs, alpha) = (300u64, 1000usize, 0.01);
    // Analytic moments and Φ(k_j, k_i) P_{k_i} for the stack.
    let mut mu = vec![[1.0, 0.5]];
    let mut pk = vec![[0.0; 4]];
    for _ in 0..20 {
        let (m, p) = (*mu.last().unwrap(), *pk.last().unwrap());
        mu.push([m[0] + m[1], m[1]]);
        // Φ P Φᵀ + Qd with Φ = [[1, 1], [0, 1]].
        let a = p[0] + p[1] + p[2] + p[3];
        let b = p[1] + p[3];
        pk.push([a + qd[0], b + qd[1], b + qd[2], p[3] + qd[3]]);
    }
    let phi_pow = |d: usize| [1.0, d as f64, 0.0, 1.0];
    let dim = 2 * joint.len();
    let mut jcov = vec![0.0; dim * dim];
    for (a, &ka) in joint.iter().enumerate() {
        for (b, &kb) in joint.iter().enumerate() {
            // Cov(x(ka), x(kb)) for ka ≥ kb: Φ^{ka−kb} P_kb.
            let (hi, lo, tr) = if ka >= kb {
                (ka, kb, false)
            } else {
                (kb, ka, true)
            };
            let f = phi_pow(hi - lo);
            let p = pk[lo];
            let blk = [
                f[0] * p[0] + f[1] * p[2],
                f[0] * p[1] + f[1] * p[3],
                f[2] * p[0] + f[3] * p[2],
                f[2] * p[1] + f[3] * p[3],
            ];
            for i in 0..2 {
                for j in 0..2 {
                    let v = if tr { blk[j * 2 + i] } else { blk[i * 2 + j] };
                    jcov[(a * 2 + i) * dim + b * 2 + j] = v;
                }
            }
        }
    }
    let jmu: Vec<f64> = joint.iter().flat_map(|&k| mu[k]).collect();
    let mut g = rng(0x5eed_0004);
    let mut rejected = 0u64;
    let mut n_tests = 0;
    for _ in 0..reps {
        let mut per_step: Vec<Vec<f64>> = (0..=20).map(|_| Vec::with_capacity(runs * 2)).collect();
        for _ in 0..runs {
            let mut x = [1.0, 0.5];
            for samples in per_step.iter_mut().skip(1) {
                let w = draw(&mut g, &[0.0, 0.0], &lq, 1);
                x = [phi[0] * x[0] + phi[1] * x[1] + w[0], x[1] + w[1]];
                samples.extend(x);
            }
        }
        let checkpoints = steps
            .iter()
            .map(|&k| {
                let p = pk[k].to_vec();
                checkpoint(k, &mu[k], &p, &per_step[k])
            })
            .collect();
        let mut stacked = Vec::with_capacity(runs * dim);
        for r in 0..runs {
            for &k in &joint {
                stacked.extend_from_slice(&per_step[k][r * 2..r * 2 + 2]);
            }
        }
        let (sm, sc) = moments(&stacked, dim);
        let input = AcceptanceInput {
            states: states(2),
            checkpoints,
            joint: vec![JointMoments {
                steps: joint.to_vec(),
                runs,
                analytic_mean: jmu.clone(),
                analytic_cov: jcov.clone(),
                sample_mean: sm,
                sample_cov: sc,
            }],
            normality: [1usize, 2]
                .iter()
                .map(|&k| NormalitySample {
                    step: k,
                    states: per_step[k].clone(),
                })
                .collect(),
            external: Vec::new(),
            measurements: Vec::new(),
            innovations: Vec::new(),
        };
        let r = evaluate(&input, alpha);
        assert!(r.structural.iter().all(|f| f.passed), "{}", r.table());
        n_tests = r.tests.len();
        if r.verdict == Verdict::Rejected {
            rejected += 1;
        }
    }
    let (lo, hi) = clopper_pearson(rejected, reps, 1.0 - 1e-3);
    println!(
        "FWER: {rejected}/{reps} rejected with {n_tests} tests per run, interval [{lo:.4}, {hi:.4}]"
    );
    assert!(lo <= alpha, "family-wise error above α: {rejected}/{reps}");
}

// ---------------------------------------------------------------------------------------------
// Power: known-wrong ensembles are rejected. Each mutant is a function of (generator, N, α)
// so the quick tests below and the ignored power study share it.

/// M1: variance `ratio` × P₀₀ on state 0 of a correlated 2-state ensemble (correlation kept),
/// one checkpoint. Returns whether a variance test on state 0 is rejected.
fn mutant_variance(g: &mut Xoshiro256PlusPlus, runs: usize, alpha: f64, ratio: f64) -> bool {
    let p = [4.0, 1.0, 1.0, 2.0];
    let mu = [1.0, 2.0];
    let mut wrong = p;
    wrong[0] *= ratio;
    wrong[1] *= ratio.sqrt();
    wrong[2] *= ratio.sqrt();
    let x = draw(g, &mu, &factor(&wrong, 2), runs);
    let r = evaluate(
        &AcceptanceInput {
            states: states(2),
            checkpoints: vec![checkpoint(1, &mu, &p, &x)],
            ..Default::default()
        },
        alpha,
    );
    r.tests
        .iter()
        .any(|t| t.test.starts_with("var_chi2") && t.state == 0 && !t.passed)
}

/// M4: the double integrator (q = 1, T = 1, P0 = 0) at k = 1 with w ~ N(0, diag Qd) instead of
/// N(0, Qd) (Qd correlation 0.866): the per-state variances are exactly right. Returns
/// (verdict rejected, the LRT rejected).
fn mutant_missing_cross_covariance(
    g: &mut Xoshiro256PlusPlus,
    runs: usize,
    alpha: f64,
) -> (bool, bool) {
    let qd = [1.0 / 3.0, 0.5, 0.5, 1.0];
    let diag = [1.0 / 3.0, 0.0, 0.0, 1.0];
    let x = draw(g, &[0.0, 0.0], &factor(&diag, 2), runs);
    let r = evaluate(
        &AcceptanceInput {
            states: states(2),
            checkpoints: vec![checkpoint(1, &[0.0, 0.0], &qd, &x)],
            ..Default::default()
        },
        alpha,
    );
    (!r.accepted(), rejected_by(&r, "cov_lrt_bartlett"))
}

/// M5: the double integrator at k = 1 (P0 = 0) with uniform noise of the correct covariance,
/// x = L u, u_i = √3 U(−1, 1). Returns whether Anderson–Darling rejects.
fn mutant_uniform_noise(g: &mut Xoshiro256PlusPlus, runs: usize, alpha: f64) -> bool {
    let qd = [1.0 / 3.0, 0.5, 0.5, 1.0];
    let l = factor(&qd, 2);
    let mut x = Vec::with_capacity(2 * runs);
    for _ in 0..runs {
        let u: Vec<f64> = (0..2)
            .map(|_| 3f64.sqrt() * (2.0 * g.random::<f64>() - 1.0))
            .collect();
        for i in 0..2 {
            x.push(l[i * 2] * u[0] + l[i * 2 + 1] * u[1]);
        }
    }
    let r = evaluate(
        &AcceptanceInput {
            states: states(2),
            checkpoints: vec![checkpoint(1, &[0.0, 0.0], &qd, &x)],
            normality: vec![NormalitySample { step: 1, states: x }],
            ..Default::default()
        },
        alpha,
    );
    rejected_by(&r, "normality_ad")
}

/// M3: β off by 10 % with P∞ kept (only the correlation changes): scalar GM, τ = 100 s,
/// T = 1 s, P0 = P∞, checkpoints at 0, 100, 200 s plus the joint LRT over them. The stacked
/// ensemble is drawn exactly from the mutant's joint law. Returns whether the joint LRT rejects.
fn mutant_wrong_correlation_time(g: &mut Xoshiro256PlusPlus, runs: usize, alpha: f64) -> bool {
    let p_inf = 2.0;
    let steps = [0usize, 100, 200];
    let stack = |beta: f64| -> Vec<f64> {
        (0..9)
            .map(|k| p_inf * (-beta * steps[k / 3].abs_diff(steps[k % 3]) as f64).exp())
            .collect()
    };
    let truth = stack(0.01);
    let x = draw(g, &[0.0; 3], &factor(&stack(0.011), 3), runs);
    let (m, c) = moments(&x, 3);
    let checkpoints = (0..3)
        .map(|i| CheckpointMoments {
            step: steps[i],
            runs,
            analytic_mean: vec![0.0],
            analytic_cov: vec![p_inf],
            sample_mean: vec![m[i]],
            sample_cov: vec![c[i * 3 + i]],
        })
        .collect();
    let r = evaluate(
        &AcceptanceInput {
            states: states(1),
            checkpoints,
            joint: vec![JointMoments {
                steps: steps.to_vec(),
                runs,
                analytic_mean: vec![0.0; 3],
                analytic_cov: truth,
                sample_mean: m,
                sample_cov: c,
            }],
            ..Default::default()
        },
        alpha,
    );
    rejected_by(&r, "joint_lrt")
}

/// M1 with +10 %, N = 10⁴, α = 1e-3. The exact power of one χ²_N variance test at the
/// Bonferroni level α/8 is 0.998; assert ≥ 18 of 20 seeds (P(fewer) < 1e-3 at that power).
#[test]
fn power_variance_ten_percent_high() {
    let mut g = rng(0x5eed_0005);
    let hits = (0..20)
        .filter(|_| mutant_variance(&mut g, 10_000, 1e-3, 1.1))
        .count();
    println!("variance +10 %, N = 10⁴: rejected {hits}/20");
    assert!(hits >= 18, "variance +10 % detected in {hits}/20");
}

/// M4 at N = 1000, α = 1e-3: the LRT rejects every seed (power ≈ 1).
#[test]
fn power_missing_cross_covariance_via_lrt_at_step_one() {
    let mut g = rng(0x5eed_0006);
    for _ in 0..20 {
        let (verdict, lrt) = mutant_missing_cross_covariance(&mut g, 1000, 1e-3);
        assert!(verdict && lrt);
    }
}

/// M5 at N = 1000, α = 1e-3. The reference study of `docs/statistics.md` §8 measured power
/// 0.995 at α = 0.01; assert ≥ 18 of 20 seeds.
#[test]
fn power_uniform_noise_via_anderson_darling_at_step_one() {
    let mut g = rng(0x5eed_0007);
    let hits = (0..20)
        .filter(|_| mutant_uniform_noise(&mut g, 1000, 1e-3))
        .count();
    println!("uniform noise: AD rejects {hits}/20");
    assert!(hits >= 18, "uniform noise detected in {hits}/20");
}

/// M3 at N = 10⁴, α = 0.01. The reference study of `docs/statistics.md` §8 measured power 0.96
/// (joint LRT only); assert ≥ 15 of 20 seeds (at power 0.96, P(fewer) < 1e-3). The marginals are
/// exactly right: only the joint test can see this mutant.
#[test]
fn power_wrong_correlation_time_via_joint_in_time_lrt() {
    let mut g = rng(0x5eed_0008);
    let hits = (0..20)
        .filter(|_| mutant_wrong_correlation_time(&mut g, 10_000, 0.01))
        .count();
    println!("β +10 % (P∞ kept): joint LRT rejects {hits}/20");
    assert!(hits >= 15, "wrong correlation time detected in {hits}/20");
}

/// The power table of docs/statistics.md: 200 seeds per cell, α = 0.01 (print it with
/// `cargo test --release --test main acceptance::power_study -- --nocapture`). Asserts the
/// claims the table supports: power ≥ 0.9 at the N where its reference study reports ≥ 0.94.
#[test]
fn power_study() {
    let seeds = 200;
    let alpha = 0.01;
    let mut g = rng(0x5eed_0100);
    let rate = |hits: usize| hits as f64 / seeds as f64;
    println!("| mutant | N | power | 95 % interval |");
    println!("| --- | --- | --- | --- |");
    let row = |name: &str, n: usize, hits: usize| {
        let (lo, hi) = clopper_pearson(hits as u64, seeds as u64, 0.95);
        println!("| {name} | {n} | {:.3} | [{lo:.3}, {hi:.3}] |", rate(hits));
        rate(hits)
    };
    let mut m4 = Vec::new();
    for n in [10usize, 30, 100] {
        let hits = (0..seeds)
            .filter(|_| mutant_missing_cross_covariance(&mut g, n, alpha).0)
            .count();
        m4.push(row("M4 missing cross-covariance, k = 1", n, hits));
    }
    let mut m5 = Vec::new();
    for n in [300usize, 1000] {
        let hits = (0..seeds)
            .filter(|_| mutant_uniform_noise(&mut g, n, alpha))
            .count();
        m5.push(row("M5 uniform noise, AD at k = 1", n, hits));
    }
    let mut m3 = Vec::new();
    for n in [1000usize, 3000, 10_000] {
        let hits = (0..seeds)
            .filter(|_| mutant_wrong_correlation_time(&mut g, n, alpha))
            .count();
        m3.push(row("M3 β +10 % (P∞ kept), joint LRT", n, hits));
    }
    let mut m1 = Vec::new();
    for n in [3000usize, 10_000, 20_000] {
        let hits = (0..seeds)
            .filter(|_| mutant_variance(&mut g, n, alpha, 1.05))
            .count();
        m1.push(row("M1 variance +5 %", n, hits));
    }
    assert!(m4[1] >= 0.9, "M4 at N = 30: {}", m4[1]);
    assert!(m5[1] >= 0.9, "M5 at N = 1000: {}", m5[1]);
    assert!(m3[2] >= 0.9, "M3 at N = 10⁴: {}", m3[2]);
    assert!(m1[2] >= 0.9, "M1 at N = 2·10⁴: {}", m1[2]);
}

// ---------------------------------------------------------------------------------------------
// Structural check.

fn with_fixed_state(g: &mut Xoshiro256PlusPlus, fixed_mean: f64, leak: f64) -> AcceptanceInput {
    // States: a (σ = 1e6 m), b (σ = 1e-3 rad), c a zero-variance state with mean `fixed_mean`.
    let p2 = scaled(&[1e6, 1e-3], &[1.0, 0.5, 0.5, 1.0]);
    let l = factor(&p2, 2);
    let mu = [10.0, 0.1];
    let raw = draw(g, &mu, &l, 2000);
    let mut x = Vec::with_capacity(6000);
    for r in 0..2000 {
        x.extend_from_slice(&raw[r * 2..r * 2 + 2]);
        x.push(fixed_mean + leak * normal(g));
    }
    let mut p = vec![0.0; 9];
    for i in 0..2 {
        for j in 0..2 {
            p[i * 3 + j] = p2[i * 2 + j];
        }
    }
    let mu3 = [mu[0], mu[1], fixed_mean];
    AcceptanceInput {
        states: states(3),
        checkpoints: vec![checkpoint(1, &mu3, &p, &x)],
        normality: vec![NormalitySample { step: 1, states: x }],
        ..Default::default()
    }
}

#[test]
fn structural_zero_variance_state_with_rounding_leakage_passes() {
    let mut g = rng(0x5eed_0009);
    // Zero mean, leakage 1e-17 (absolute, in the state's own unit).
    let r = evaluate(&with_fixed_state(&mut g, 0.0, 1e-17), 1e-3);
    assert_eq!(r.verdict, Verdict::Accepted, "{}", r.table());
    let f: Vec<_> = r
        .structural
        .iter()
        .filter(|f| f.check == "zero_variance_state")
        .collect();
    assert_eq!(f.len(), 1);
    assert!(f[0].passed && f[0].state == 2);
    // Nonzero mean with relative rounding 1e-16 of it.
    let r = evaluate(&with_fixed_state(&mut g, 2.5, 2.5e-16), 1e-3);
    assert_eq!(r.verdict, Verdict::Accepted, "{}", r.table());
    // No per-state test runs on the fixed state; the joint tests run on rank 2.
    assert!(r.tests.iter().all(|t| t.state != 2));
    assert!(
        r.tests
            .iter()
            .any(|t| t.test == "mean_chi2" && t.dof == 2.0)
    );
}

#[test]
fn structural_zero_variance_state_with_real_variance_fails_in_its_own_units() {
    let mut g = rng(0x5eed_000a);
    // σ = 1e-6 in the fixed state's unit: tiny next to state a's 1e6, but not rounding.
    let r = evaluate(&with_fixed_state(&mut g, 0.0, 1e-6), 1e-3);
    assert_eq!(r.verdict, Verdict::Rejected);
    let fails: Vec<_> = r.structural_failures().collect();
    assert_eq!(fails.len(), 1, "{}", r.table());
    assert_eq!(fails[0].check, "zero_variance_state");
    assert_eq!(fails[0].state, 2);
    assert!(r.table().contains("structural failures"));
    // A wrong constant value (mean off by 1e-6 relative) fails too.
    let r = evaluate(&with_fixed_state(&mut g, 1.0, 0.0), 1e-3);
    assert!(r.accepted());
    let mut input = with_fixed_state(&mut g, 1.0, 0.0);
    input.checkpoints[0].analytic_mean[2] = 1.0 + 1e-6;
    assert!(!evaluate(&input, 1e-3).accepted());
}

#[test]
fn structural_rank_deficient_covariance_is_tested_on_its_range() {
    // x1 = x0 exactly, x2 independent: P is singular with null direction (1, −1, 0).
    let p = [4.0, 4.0, 0.0, 4.0, 4.0, 0.0, 0.0, 0.0, 1e-4];
    let mu = [1.0, 1.0, -3.0];
    let mut g = rng(0x5eed_000b);
    let mk = |g: &mut Xoshiro256PlusPlus, extra: f64| {
        let mut x = Vec::new();
        for _ in 0..1000 {
            let a = 1.0 + 2.0 * normal(g);
            x.extend([a, a + extra * normal(g), -3.0 + 1e-2 * normal(g)]);
        }
        AcceptanceInput {
            states: states(3),
            checkpoints: vec![checkpoint(2, &mu, &p, &x)],
            normality: vec![NormalitySample { step: 2, states: x }],
            ..Default::default()
        }
    };
    let r = evaluate(&mk(&mut g, 0.0), 1e-3);
    assert!(r.accepted(), "{}", r.table());
    let null: Vec<_> = r
        .structural
        .iter()
        .filter(|f| f.check == "null_space")
        .collect();
    assert_eq!(null.len(), 1);
    assert!(null[0].passed);
    let chi = r.tests.iter().find(|t| t.test == "mean_chi2").unwrap();
    assert_eq!(chi.dof, 2.0);
    let lrt = r
        .tests
        .iter()
        .find(|t| t.test == "cov_lrt_bartlett")
        .unwrap();
    assert_eq!(lrt.dof, 3.0);
    assert_eq!(
        r.tests.iter().filter(|t| t.test == "normality_ad").count(),
        2
    );
    // Per-state tests still run on both copies.
    assert_eq!(r.tests.iter().filter(|t| t.test == "mean_z").count(), 3);
    // If the copies differ (σ = 1e-3 relative), the null direction carries variance: fail.
    let r = evaluate(&mk(&mut g, 2e-3), 1e-3);
    assert!(!r.accepted());
    assert!(r.structural_failures().any(|f| f.check == "null_space"));
}

#[test]
fn structural_joint_stack_of_a_random_constant_is_rank_deficient() {
    // A random constant stacked at two epochs: [[P, P], [P, P]].
    let mut g = rng(0x5eed_000c);
    let mut x = Vec::new();
    for _ in 0..500 {
        let c = 3.0 * normal(&mut g);
        x.extend([c, c]);
    }
    let (m, c) = moments(&x, 2);
    let one = |i: usize| CheckpointMoments {
        step: [1, 9][i],
        runs: 500,
        analytic_mean: vec![0.0],
        analytic_cov: vec![9.0],
        sample_mean: vec![m[i]],
        sample_cov: vec![c[i * 2 + i]],
    };
    let input = AcceptanceInput {
        states: states(1),
        checkpoints: vec![one(0), one(1)],
        joint: vec![JointMoments {
            steps: vec![1, 9],
            runs: 500,
            analytic_mean: vec![0.0, 0.0],
            analytic_cov: vec![9.0; 4],
            sample_mean: m,
            sample_cov: c,
        }],
        ..Default::default()
    };
    let r = evaluate(&input, 1e-3);
    assert!(r.accepted(), "{}", r.table());
    assert_eq!(
        r.tests.iter().find(|t| t.test == "joint_lrt").unwrap().dof,
        1.0
    );
    assert!(
        r.structural
            .iter()
            .any(|f| f.check == "null_space" && f.passed)
    );
}

// ---------------------------------------------------------------------------------------------
// Report, degenerate cases, Holm through the public entry point.

#[test]
fn report_serializes_without_nan_and_flags_non_finite_moments() {
    let (mu, p) = bad_p3();
    let l = factor(&p, 3);
    let mut g = rng(0x5eed_000d);
    let x = draw(&mut g, &mu, &l, 50);
    let mut cp = checkpoint(1, &mu, &p, &x);
    cp.sample_cov[4] = f64::NAN;
    cp.sample_mean[0] = f64::INFINITY;
    let ok = checkpoint(2, &mu, &p, &x);
    let input = AcceptanceInput {
        states: states(3),
        checkpoints: vec![cp, ok],
        ..Default::default()
    };
    let r = evaluate(&input, 0.01);
    assert_eq!(r.verdict, Verdict::Rejected);
    assert!(r.structural_failures().any(|f| f.check == "finite"));
    let json = serde_json::to_string(&r).unwrap();
    // serde_json writes non-finite floats as null.
    for bad in [":null", ",null", "[null"] {
        assert!(!json.contains(bad), "{json}");
    }
    // Round trip (compared as text: serde_json's default float parsing may differ in the
    // last bit).
    let back: AcceptanceReport = serde_json::from_str(&json).unwrap();
    assert_eq!(back.tests.len(), r.tests.len());
    assert_eq!(back.verdict, r.verdict);
    assert_eq!(back.structural, r.structural);
    assert!(json.contains("\"verdict\":\"rejected\""));
    let table = r.table();
    assert!(table.contains("REJECTED") && table.contains("x2") && table.contains("σ analytic"));
}

#[test]
fn degenerate_lrt_is_skipped_not_nan() {
    // N = 3 runs, rank 3: the LRT about the sample mean needs N − 1 > 3.
    let (mu, p) = bad_p3();
    let l = factor(&p, 3);
    let mut g = rng(0x5eed_000e);
    let x = draw(&mut g, &mu, &l, 3);
    let r = evaluate(
        &AcceptanceInput {
            states: states(3),
            checkpoints: vec![checkpoint(1, &mu, &p, &x)],
            ..Default::default()
        },
        0.01,
    );
    assert!(r.skipped.iter().any(|s| s.test == "cov_lrt_bartlett"));
    assert!(
        r.tests
            .iter()
            .all(|t| t.statistic.is_finite() && t.p_value.is_finite())
    );
    // A sample with no variance in a range direction: LRT statistic +∞ → f64::MAX, p = 0.
    let mut cp = checkpoint(1, &mu, &p, &draw(&mut g, &mu, &l, 100));
    for k in 0..9 {
        if k / 3 == 2 || k % 3 == 2 {
            cp.sample_cov[k] = 0.0;
        }
    }
    let r = evaluate(
        &AcceptanceInput {
            states: states(3),
            checkpoints: vec![cp],
            ..Default::default()
        },
        0.01,
    );
    let lrt = r
        .tests
        .iter()
        .find(|t| t.test == "cov_lrt_bartlett")
        .unwrap();
    assert_eq!(lrt.statistic, f64::MAX);
    assert_eq!(lrt.p_value, 0.0);
    assert!(!lrt.passed);
}

#[test]
fn invalid_input_is_an_error_with_a_key() {
    let (mu, p) = bad_p3();
    let mut bad = p.clone();
    bad[1] = -bad[1] * 3.0; // |corr| > 1, not symmetric
    let cp = CheckpointMoments {
        step: 1,
        runs: 10,
        analytic_mean: mu.clone(),
        analytic_cov: bad,
        sample_mean: mu.clone(),
        sample_cov: p.clone(),
    };
    let input = AcceptanceInput {
        states: states(3),
        checkpoints: vec![cp.clone()],
        ..Default::default()
    };
    let e = try_evaluate_with(&input, 0.01, &AcceptanceConfig::default()).unwrap_err();
    assert!(e.key.starts_with("checkpoints[0].analytic_cov"), "{e}");
    // Symmetric but indefinite.
    let mut indefinite = p.clone();
    indefinite[1] = 3.0 * p[1];
    indefinite[3] = 3.0 * p[3];
    let mut cp2 = cp;
    cp2.analytic_cov = indefinite;
    let input = AcceptanceInput {
        states: states(3),
        checkpoints: vec![cp2],
        ..Default::default()
    };
    let e = try_evaluate_with(&input, 0.01, &AcceptanceConfig::default()).unwrap_err();
    assert!(e.reason.contains("positive semi-definite"), "{e}");
    let e = try_evaluate_with(&input, 1.5, &AcceptanceConfig::default()).unwrap_err();
    assert_eq!(e.key, "alpha");
}

#[test]
fn holm_through_evaluate_matches_the_hand_worked_example() {
    // Four external p-values, α = 0.05: adjusted (0.03, 0.06, 0.06, 0.02); tests 0 and 3 rejected.
    let ext = |p: f64| ExternalTest {
        test: "ext".into(),
        state: 0,
        step: 7,
        statistic: 1.0,
        dof: 1.0,
        p_value: p,
    };
    let input = AcceptanceInput {
        states: states(1),
        external: [0.01, 0.04, 0.03, 0.005].into_iter().map(ext).collect(),
        ..Default::default()
    };
    let r = evaluate(&input, 0.05);
    let adj: Vec<f64> = r.tests.iter().map(|t| t.p_adjusted).collect();
    for (a, w) in adj.iter().zip([0.03, 0.06, 0.06, 0.02]) {
        assert!((a - w).abs() < 1e-15, "{adj:?}");
    }
    let passed: Vec<bool> = r.tests.iter().map(|t| t.passed).collect();
    assert_eq!(passed, vec![false, true, true, false]);
    assert_eq!(r.verdict, Verdict::Rejected);
    assert!(r.table().contains("other tests"));
}

// ---------------------------------------------------------------------------------------------
// Anderson–Darling p-values at small and large n.

#[test]
fn anderson_darling_p_values_are_uniform_at_small_and_large_n() {
    let mut g = rng(0x5eed_000f);
    for (n, reps) in [(8usize, 20_000usize), (20, 20_000), (1000, 2000)] {
        let ps: Vec<f64> = (0..reps)
            .map(|_| {
                let z: Vec<f64> = (0..n).map(|_| normal(&mut g)).collect();
                ad_p_value(n, anderson_darling_statistic(&z))
            })
            .collect();
        let (d, p) = ks_uniform(&ps);
        assert!(p > 1e-3, "AD n = {n}: KS D = {d:.4}, p = {p:.2e}");
        // The upper tail, which is what decisions use: rate at 0.01 in its interval.
        let k = ps.iter().filter(|&&x| x <= 0.01).count() as u64;
        println!("AD n = {n}: KS p = {p:.3}, rate at 0.01 = {k}/{reps}");
        assert!(
            rate_consistent(k, reps as u64, 0.01),
            "AD n = {n}: {k}/{reps} at 0.01"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Single long run of a Gauss–Markov process (docs/statistics.md §4).

fn gm_series(g: &mut Xoshiro256PlusPlus, m: &Ar1Model, n: usize, qd: f64) -> Vec<f64> {
    let mut x = Vec::with_capacity(n);
    let mut v = m.p_inf.sqrt() * normal(g);
    for _ in 0..n {
        x.push(v);
        v = m.phi * v + qd.sqrt() * normal(g);
    }
    x
}

/// n = 2·10⁴ samples at βT = 0.01 (200 correlation times), 400 seeds, α = 0.05 per test:
/// each test's rejection-rate interval (confidence 1 − 1e-3) contains 0.05 or lies below it;
/// the exact prewhitened variance and the Ljung–Box p-values pass KS at 1e-3.
#[test]
fn single_run_tests_are_calibrated() {
    let m = Ar1Model::from_gauss_markov(0.01, 3.0, 1.0).unwrap();
    let mut g = rng(0x5eed_0010);
    let reps = 400u64;
    let mut by_test: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    for _ in 0..reps {
        let x = gm_series(&mut g, &m, 20_000, m.qd());
        for t in gauss_markov_series_tests(&x, &m) {
            by_test.entry(t.test).or_default().push(t.p_value);
        }
    }
    assert_eq!(by_test.len(), 7);
    for (test, ps) in &by_test {
        let k = ps.iter().filter(|&&p| p <= 0.05).count() as u64;
        let (lo, _) = clopper_pearson(k, reps, 1.0 - 1e-3);
        println!("{test}: {k}/{reps} at 0.05, KS p = {:.3}", ks_uniform(ps).1);
        assert!(lo <= 0.05, "{test}: rate {k}/{reps} at 0.05");
    }
    for test in ["prewhitened_variance", "ljung_box"] {
        assert!(ks_uniform(&by_test[test]).1 > 1e-3, "{test} not uniform");
    }
}

/// Simulator keeps P∞ but uses β' = 1.1 β (q_d' = P∞(1 − φ'²)): the prewhitened variance test
/// rejects every seed at n = 3·10⁴, α = 1e-3 (`docs/statistics.md` §8: reference power 1.00);
/// the AR(1) test alone has little power there.
#[test]
fn single_run_power_against_wrong_beta() {
    let m = Ar1Model::from_gauss_markov(0.01, 3.0, 1.0).unwrap();
    let wrong = Ar1Model::from_gauss_markov(0.011, 3.0, 1.0).unwrap();
    let mut g = rng(0x5eed_0011);
    for _ in 0..10 {
        let x = gm_series(&mut g, &wrong, 30_000, wrong.qd());
        assert!(prewhitened_variance_test(&x, &m).p_value < 1e-3);
    }
    // A correct series is not rejected by the individual tests at this α either (sanity).
    let x = gm_series(&mut g, &m, 30_000, m.qd());
    for t in [
        ar1_coefficient_test(&x, &m),
        stationary_variance_test(&x, &m),
        autocovariance_test(&x, &m, 100),
        ljung_box_test(&x, &m, 20),
    ] {
        assert!(t.p_value > 1e-3, "{t:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Allan variance (docs/statistics.md §4).

fn white(g: &mut Xoshiro256PlusPlus, n: usize, var: f64) -> Vec<f64> {
    (0..n).map(|_| var.sqrt() * normal(g)).collect()
}

fn random_walk(g: &mut Xoshiro256PlusPlus, n: usize, q: f64) -> Vec<f64> {
    let mut v = 0.0;
    (0..n)
        .map(|_| {
            v += q.sqrt() * normal(g);
            v
        })
        .collect()
}

/// White, random-walk, Gauss–Markov and white + random-walk rate noise, n = 2¹⁴, 300 seeds:
/// (a) the mean of σ̂²(m) over seeds is within 4.5 standard errors of the exact E (α ≈ 7e-6
/// per cluster size); (b) the Holm-combined rejection rate over the octaves at α = 0.05 has an
/// interval (confidence 1 − 1e-3) reaching down to 0.05; (c) the m = 1 p-values pass KS at 1e-3.
#[test]
fn allan_variance_matches_closed_forms_and_is_calibrated() {
    let dt = 0.01;
    let n = 1 << 14;
    let reps = 300;
    let white_noise = AllanNoise::white(0.02, dt).unwrap();
    let rw_noise = AllanNoise::random_walk(0.003, dt).unwrap();
    let gm_noise = AllanNoise::gauss_markov(0.5, 2.0, dt).unwrap();
    let cases: Vec<(&str, Vec<AllanNoise>)> = vec![
        ("white", vec![white_noise]),
        ("random walk", vec![rw_noise]),
        ("gauss-markov", vec![gm_noise]),
        ("white + random walk", vec![white_noise, rw_noise]),
    ];
    let ms = octave_cluster_sizes(n, 16);
    let mut g = rng(0x5eed_0012);
    for (name, noise) in &cases {
        let mut sums = vec![0.0; ms.len()];
        let mut family_rejections = 0u64;
        let mut p_m1 = Vec::new();
        for _ in 0..reps {
            let mut y = vec![0.0; n];
            for comp in noise {
                let part = match *comp {
                    AllanNoise::White { var } => white(&mut g, n, var),
                    AllanNoise::RandomWalk { increment_var } => {
                        random_walk(&mut g, n, increment_var)
                    }
                    AllanNoise::GaussMarkov { var, phi } => {
                        let m = Ar1Model::new(phi, var).unwrap();
                        gm_series(&mut g, &m, n, m.qd())
                    }
                };
                for (a, b) in y.iter_mut().zip(part) {
                    *a += b;
                }
            }
            let tests = allan_tests(&y, noise, &ms);
            for (i, &m) in ms.iter().enumerate() {
                sums[i] += overlapping_avar(&y, m);
            }
            let ps: Vec<f64> = tests.iter().map(|t| t.p_value).collect();
            if holm_family_p(&ps) <= 0.05 {
                family_rejections += 1;
            }
            p_m1.push(ps[0]);
        }
        for (i, &m) in ms.iter().enumerate() {
            let mo = allan_moments(noise, n, m);
            let mean = sums[i] / reps as f64;
            let se = (mo.variance / reps as f64).sqrt();
            assert!(
                ((mean - mo.mean) / se).abs() < 4.5,
                "{name} m = {m}: mean {mean:.6e} vs exact {:.6e} (se {se:.2e})",
                mo.mean
            );
        }
        let (lo, hi) = clopper_pearson(family_rejections, reps as u64, 1.0 - 1e-3);
        println!(
            "{name}: Holm over {} cluster sizes rejects {family_rejections}/{reps} at 0.05 [{lo:.3}, {hi:.3}]",
            ms.len()
        );
        assert!(lo <= 0.05, "{name}: family rate {family_rejections}/{reps}");
        assert!(
            ks_uniform(&p_m1).1 > 1e-3,
            "{name}: m = 1 p-values not uniform"
        );
    }
}

/// White noise, n = 2¹⁴, 2000 seeds: the per-cluster-size rejection rate at 0.05 (two-sided,
/// Satterthwaite χ²_ν) is consistent with 0.05 at every octave m = 1 … 1024 (ν from 10⁴ down
/// to 22), judged by its interval at confidence 1 − 1e-3, and the Holm family rate is ≤ 0.05.
#[test]
fn allan_per_cluster_size_rates_are_calibrated_for_white_noise() {
    let dt = 0.01;
    let n = 1 << 14;
    let noise = [AllanNoise::white(0.02, dt).unwrap()];
    let AllanNoise::White { var } = noise[0] else {
        unreachable!()
    };
    let ms = octave_cluster_sizes(n, 16);
    let mut g = rng(0x5eed_0016);
    let reps = 2000u64;
    let mut rejections = vec![0u64; ms.len()];
    let mut family = 0u64;
    for _ in 0..reps {
        let y = white(&mut g, n, var);
        let ps: Vec<f64> = allan_tests(&y, &noise, &ms)
            .iter()
            .map(|t| t.p_value)
            .collect();
        for (r, p) in rejections.iter_mut().zip(&ps) {
            if *p <= 0.05 {
                *r += 1;
            }
        }
        if holm_family_p(&ps) <= 0.05 {
            family += 1;
        }
    }
    for (m, k) in ms.iter().zip(&rejections) {
        let edf = allan_moments(&noise, n, *m).edf;
        println!("allan white m = {m}: ν = {edf:.1}, {k}/{reps} at 0.05");
        assert!(rate_consistent(*k, reps, 0.05), "m = {m}: {k}/{reps}");
    }
    println!("allan white: Holm family {family}/{reps} at 0.05");
    let (lo, _) = clopper_pearson(family, reps, 1.0 - 1e-3);
    assert!(lo <= 0.05);
}

/// A white-noise coefficient 5 % high (σ² 10.25 % high), n = 2·10⁴: rejected at α = 1e-3
/// (Holm over the octaves) in every one of 10 seeds (`docs/statistics.md` §8: reference power
/// 1.00 at 2·10⁴).
#[test]
fn allan_power_against_a_coefficient_five_percent_high() {
    let dt = 0.01;
    let noise = [AllanNoise::white(0.02, dt).unwrap()];
    let wrong = AllanNoise::white(0.021, dt).unwrap();
    let AllanNoise::White { var } = wrong else {
        unreachable!()
    };
    let ms = octave_cluster_sizes(20_000, 16);
    let mut g = rng(0x5eed_0013);
    for _ in 0..10 {
        let y = white(&mut g, 20_000, var);
        let ps: Vec<f64> = allan_tests(&y, &noise, &ms)
            .iter()
            .map(|t| t.p_value)
            .collect();
        assert!(holm_family_p(&ps) <= 1e-3, "{ps:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Welch PSD against the exact expectation of the sampled process.

/// Sampled Gauss–Markov (βT = 0.05), n = 2¹⁶, L = 1024, 100 seeds: the mean Welch estimate
/// matches the exact expectation per bin to within 4.5 standard errors (every 8th bin,
/// α ≈ 7e-6 per bin), including near Nyquist where the continuous PSD is off by ≈ π²/4
/// (aliasing); the global test is calibrated (rate interval at 0.05 reaches 0.05).
#[test]
fn welch_psd_matches_the_exact_sampled_expectation() {
    let m = Ar1Model::from_gauss_markov(0.05, 1.0, 1.0).unwrap();
    let (n, l, fs) = (1 << 16, 1024usize, 1.0);
    let r: Vec<f64> = (0..l).map(|t| m.autocov(t as i64)).collect();
    let expected = welch_expected(&r, l, fs);
    let mut g = rng(0x5eed_0014);
    let reps = 100;
    let mut mean = vec![0.0; l / 2 + 1];
    let mut global_rej = 0u64;
    let mut segments = 0;
    for _ in 0..reps {
        let x = gm_series(&mut g, &m, n, m.qd());
        let est = welch_psd(&x, l, fs);
        segments = est.segments;
        for (a, b) in mean.iter_mut().zip(&est.psd) {
            *a += b / reps as f64;
        }
        let tests = welch_tests(&x, &r, l, fs, 2, 3);
        let global = tests.last().unwrap();
        assert_eq!(global.test, "welch_global");
        if global.p_value <= 0.05 {
            global_rej += 1;
        }
    }
    let nu = truthsim::acceptance::welch::welch_edf(l, segments);
    for k in (2..l / 2).step_by(8) {
        // Each estimate has variance ≈ 2E²/ν; the mean over seeds has that over reps.
        let se = expected[k] * (2.0 / nu / reps as f64).sqrt();
        assert!(
            ((mean[k] - expected[k]) / se).abs() < 4.5,
            "bin {k}: {} vs {}",
            mean[k],
            expected[k]
        );
    }
    // Near Nyquist the exact sampled expectation differs from the continuous PSD
    // 2·2β P∞/(β² + ω²) (one-sided): aliasing raises it by ≈ π²/4 ≈ 2.47 for βT ≪ 1.
    let f_nyq = fs / 2.0;
    let beta = 0.05;
    let w = std::f64::consts::TAU * f_nyq;
    let continuous = 2.0 * 2.0 * beta * 1.0 / (beta * beta + w * w);
    let ratio = expected[l / 2 - 1] / continuous;
    assert!((2.3..2.6).contains(&ratio), "{ratio}");
    println!("welch_global: {global_rej}/{reps} at 0.05");
    let (lo, _) = clopper_pearson(global_rej, reps as u64, 1.0 - 1e-3);
    assert!(lo <= 0.05, "Welch global rate {global_rej}/{reps}");
}

/// A PSD level 10 % high is caught by the global Welch statistic at α = 1e-3 (5 seeds).
#[test]
fn welch_power_against_a_level_error() {
    let m = Ar1Model::from_gauss_markov(0.05, 1.0, 1.0).unwrap();
    let l = 1024usize;
    let r: Vec<f64> = (0..l).map(|t| m.autocov(t as i64)).collect();
    let mut g = rng(0x5eed_0015);
    for _ in 0..5 {
        let x: Vec<f64> = gm_series(&mut g, &m, 1 << 16, m.qd())
            .into_iter()
            .map(|v| v * 1.1f64.sqrt())
            .collect();
        let tests = welch_tests(&x, &r, l, 1.0, 2, 3);
        assert!(tests.last().unwrap().p_value < 1e-3);
    }
}

// ---------------------------------------------------------------------------------------------
// One-step innovations (`w_` tests): N(0, Qd) samples, a noise-free state among them.

/// Qd of a double integrator over T = 1 (q = 1) with a third, noise-free state: correlation
/// √3/2 between the first two, the third row and column exactly zero.
fn innovation_qd() -> Vec<f64> {
    vec![1.0 / 3.0, 0.5, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0]
}

/// Innovations at step 1, beside a checkpoint there (exact N(0, I) states, 500 runs, seeded)
/// that the report needs to show them.
fn innovation_input(w: Vec<f64>, qd: Vec<f64>) -> AcceptanceInput {
    let identity = vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let x = draw(&mut rng(0x5eed_0001), &[0.0; 3], &identity, 500);
    AcceptanceInput {
        states: states(3),
        checkpoints: vec![checkpoint(1, &[0.0; 3], &identity, &x)],
        innovations: vec![truthsim::acceptance::InnovationSample {
            step: 1,
            qd,
            w,
            scale: vec![10.0, 10.0, 10.0],
        }],
        ..AcceptanceInput::default()
    }
}

/// Under the model every `w_` test's p-value is U(0, 1) (KS at α = 1e-3 over 1000 replications
/// of N = 500), the noise-free component passes the structural check with rounding-level
/// leakage (1e-15 of its scale) and fails it with a real one (1e-6); innovations drawn without
/// the cross-covariance are rejected by the innovation LRT at every one of 20 seeds (α = 1e-3).
#[test]
fn innovation_tests_are_calibrated_structural_and_powerful() {
    let qd = innovation_qd();
    let l = factor(&qd, 3);
    let zero = [0.0; 3];
    let mut by_test: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    let mut g = rng(0x1_77e5);
    for _ in 0..1000 {
        let w = draw(&mut g, &zero, &l, 500);
        let r = evaluate(&innovation_input(w, qd.clone()), 1e-3);
        assert!(r.structural.iter().all(|f| f.passed), "{}", r.table());
        for t in r.tests.iter().filter(|t| t.test.starts_with("w_")) {
            by_test
                .entry(format!("{} {} {}", t.test, t.state, t.component))
                .or_default()
                .push(t.p_value);
        }
    }
    assert!(by_test.keys().any(|k| k.starts_with("w_cov_lrt_bartlett")));
    assert!(by_test.keys().any(|k| k.starts_with("w_normality_ad")));
    for (key, p) in &by_test {
        let (d, ks_p) = ks_uniform(p);
        assert!(
            ks_p > 1e-3 / by_test.len() as f64,
            "{key}: KS D = {d}, p = {ks_p}"
        );
    }

    let mut leak = draw(&mut g, &zero, &l, 500);
    for (r, w) in leak.chunks_exact_mut(3).enumerate() {
        w[2] = if r % 2 == 0 { 1e-14 } else { -1e-14 };
    }
    let r = evaluate(&innovation_input(leak.clone(), qd.clone()), 1e-3);
    assert!(r.accepted(), "rounding-level leakage fails:\n{}", r.table());
    for w in leak.chunks_exact_mut(3) {
        w[2] *= 1e8;
    }
    let r = evaluate(&innovation_input(leak, qd.clone()), 1e-3);
    let f = r
        .structural
        .iter()
        .find(|f| f.check == "w_zero_variance_state")
        .expect("the noise-free component is checked");
    assert!(!f.passed && f.state == 2, "{f:?}");

    let diagonal = vec![1.0 / 3.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0];
    let ld = factor(&diagonal, 3);
    for _ in 0..20 {
        let w = draw(&mut g, &zero, &ld, 500);
        let r = evaluate(&innovation_input(w, qd.clone()), 1e-3);
        assert!(
            rejected_by(&r, "w_cov_lrt_bartlett"),
            "diagonal innovations pass:\n{}",
            r.table()
        );
    }
}
