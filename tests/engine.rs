//! Engine: seed contract goldens, normal-generator accuracy and distribution, bit-reproducibility across threads/scheduling windows/SIMD paths, replay, and ensemble moments vs closed-form P.

use faer::Mat;
use rand_core::{Rng, SeedableRng};
use statrs::distribution::{ChiSquared, ContinuousCDF, Normal};

use truthsim::discrete::{DiscreteModel, DiscretizationReport, QdMethod, Step};
use truthsim::engine::SimdPath;
use truthsim::engine::normal::{
    LaneNormals, NormalStream, box_muller, ln_kernel, ln_slice, sincos_slice, sincos_turns,
};
use truthsim::engine::seed::{Purpose, StreamId, Xoshiro256pp, derive_state};
use truthsim::engine::{
    EnsembleResult, EnsembleSettings, Execution, Flow, NoiseDistribution, Observer, replay_run,
    run_ensemble,
};
use truthsim::linalg::cholesky_semidefinite as psd_factor;
use truthsim::model::{LinearModel, ModelParts, StateInfo};

// ---------------------------------------------------------------------------------------------
// helpers

fn mat(rows: &[&[f64]]) -> Mat<f64> {
    Mat::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

fn diag(d: &[f64]) -> Mat<f64> {
    Mat::from_fn(d.len(), d.len(), |i, j| if i == j { d[i] } else { 0.0 })
}

fn parts(n: usize, f: Mat<f64>, g: Mat<f64>, q: Mat<f64>, p0: Mat<f64>) -> ModelParts {
    ModelParts {
        states: (0..n)
            .map(|i| StateInfo {
                name: format!("x{i}"),
                unit: "u".into(),
            })
            .collect(),
        noise_names: (0..g.ncols()).map(|i| format!("w{i}")).collect(),
        measurement_names: Vec::new(),
        f,
        f_varying: Vec::new(),
        w_varying: Vec::new(),
        g,
        q,
        h: None,
        r: None,
        p0,
        x0_mean: vec![0.0; n],
        input: None,
    }
}

fn report() -> DiscretizationReport {
    DiscretizationReport {
        method: QdMethod::Exact,
        paths: Vec::new(),
        description: "closed form (test)".into(),
    }
}

fn step(phi: Mat<f64>, qd: Mat<f64>) -> Step {
    let factor = psd_factor(&qd);
    Step { phi, qd, factor }
}

/// Scalar first-order Gauss–Markov: ẋ = −βx + w, PSD q.
fn gauss_markov(beta: f64, q: f64, p0: f64, dt: f64, steps: usize) -> (LinearModel, DiscreteModel) {
    let model = LinearModel::new(parts(
        1,
        mat(&[&[-beta]]),
        mat(&[&[1.0]]),
        mat(&[&[q]]),
        mat(&[&[p0]]),
    ))
    .unwrap();
    let phi = (-beta * dt).exp();
    let qd = q / (2.0 * beta) * (1.0 - phi * phi);
    let dm = DiscreteModel::from_parts(
        steps,
        vec![step(mat(&[&[phi]]), mat(&[&[qd]]))],
        None,
        report(),
    );
    (model, dm)
}

/// Example 4.18 with F frozen at the left end of each step: closed-form Φ_k and Qd_k.
fn example_4_18(dt: f64, steps: usize, accel: impl Fn(f64) -> f64) -> (LinearModel, DiscreteModel) {
    let beta = 0.1;
    let (qv, qb, qz) = (1e-2, 1e-4, 2.0 * beta);
    let mut f = Mat::<f64>::zeros(5, 5);
    f[(0, 1)] = 1.0;
    f[(1, 3)] = 1.0;
    f[(4, 4)] = -beta;
    let model = LinearModel::new(parts(
        5,
        f,
        diag(&[1.0; 5]),
        diag(&[0.0, qv, 0.0, qb, qz]),
        diag(&[1.0, 0.1, 0.01, 0.01, 1.0]),
    ))
    .unwrap();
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
    let steps_v: Vec<Step> = (0..steps)
        .map(|k| {
            let a = accel(k as f64 * dt);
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
    (
        model,
        DiscreteModel::from_parts(steps, steps_v, None, report()),
    )
}

/// P_k by the discrete recursion P ← Φ P Φᵀ + Qd (4.98).
fn analytic_p(dm: &DiscreteModel, p0: &Mat<f64>) -> Vec<Mat<f64>> {
    let mut p = p0.clone();
    let mut out = vec![p.clone()];
    for k in 0..dm.n_steps() {
        let s = dm.step(k);
        p = &s.phi * &p * s.phi.transpose() + &s.qd;
        out.push(p.clone());
    }
    out
}

fn run(dm: &DiscreteModel, model: &LinearModel, cfg: &EnsembleSettings) -> EnsembleResult {
    run_ensemble(dm, model, cfg, &mut ()).unwrap()
}

/// Two-sided χ² band on every positive-variance diagonal element and a z-test on every mean at
/// every checkpoint, Bonferroni-split family-wise α.
fn check_against_analytic(res: &EnsembleResult, p: &[Mat<f64>], alpha: f64) -> Result<(), String> {
    let n = p[0].nrows();
    let count = res.epochs[0].runs as f64;
    let tests: usize = res
        .epochs
        .iter()
        .map(|e| (0..n).filter(|&i| p[e.step][(i, i)] > 0.0).count() * 2)
        .sum();
    let a = alpha / tests as f64;
    let chi = ChiSquared::new(count - 1.0).unwrap();
    let (lo, hi) = (chi.inverse_cdf(a / 2.0), chi.inverse_cdf(1.0 - a / 2.0));
    let zc = Normal::new(0.0, 1.0).unwrap().inverse_cdf(1.0 - a / 2.0);
    for e in &res.epochs {
        for i in 0..n {
            let var = p[e.step][(i, i)];
            let s2 = e.cov[i * n + i];
            if var == 0.0 {
                if s2.abs() >= 1e-20 {
                    return Err(format!(
                        "state {i} step {}: zero analytic variance but {s2}",
                        e.step
                    ));
                }
                continue;
            }
            let stat = (count - 1.0) * s2 / var;
            if !(stat > lo && stat < hi) {
                return Err(format!(
                    "step {} state {i}: χ² {stat} outside [{lo}, {hi}] (s² {s2}, P {var})",
                    e.step
                ));
            }
            let z = e.mean[i] * count.sqrt() / var.sqrt();
            if z.abs() >= zc {
                return Err(format!("step {} state {i}: mean z {z}", e.step));
            }
        }
    }
    Ok(())
}

fn ulp_diff(a: f64, b: f64) -> u64 {
    let key = |x: f64| {
        let i = x.to_bits() as i64;
        if i < 0 { i64::MIN - i } else { i }
    };
    key(a).abs_diff(key(b))
}

// ---------------------------------------------------------------------------------------------
// seed contract

/// Golden raw xoshiro256++ output of derived streams: changing these changes every result
/// recorded under a seed, so it must be a deliberate, documented break.
#[test]
fn golden_raw_streams() {
    let cases: [(u64, u64, Purpose, [u64; 3]); 4] = [
        (0, 0, Purpose::InitialState, GOLDEN[0]),
        (1, 0, Purpose::ProcessNoise, GOLDEN[1]),
        (1, 255, Purpose::MeasurementNoise, GOLDEN[2]),
        (0xDEAD_BEEF, 1_000_000, Purpose::ProcessNoise, GOLDEN[3]),
    ];
    for (seed, run, purpose, want) in cases {
        let mut g = Xoshiro256pp::for_stream(seed, run, StreamId::of(purpose));
        let got = [g.next_u64(), g.next_u64(), g.next_u64()];
        assert_eq!(got, want, "seed {seed} run {run} {purpose:?}");
    }
}

const GOLDEN: [[u64; 3]; 4] = [
    [
        438248789365525568,
        3331698648139679049,
        15275430686945818721,
    ],
    [136785896838866075, 5646822160796830307, 5796503981986072715],
    [
        13353598710112694042,
        1464103581176986965,
        8330682308896553981,
    ],
    [
        13080412495949100757,
        12824626717249245897,
        5054428986023723995,
    ],
];

#[test]
fn derived_streams_are_rand_xoshiro_streams() {
    // The lanes of the vector generator are xoshiro256++ as rand_xoshiro computes it, and the
    // normals are Box–Muller of consecutive pairs.
    let id = StreamId::of(Purpose::ProcessNoise);
    for path in SimdPath::all_available() {
        let mut lanes = LaneNormals::new(99, 1000, 40, 8, id);
        let stride = lanes.stride();
        let mut out = vec![0.0; 6 * stride];
        lanes.fill(path, 6, &mut out);
        for l in 0..40 {
            let s = derive_state(99, 1000 + l as u64, id);
            let mut bytes = [0u8; 32];
            for (i, w) in s.iter().enumerate() {
                bytes[8 * i..8 * i + 8].copy_from_slice(&w.to_le_bytes());
            }
            let mut r = rand_xoshiro::Xoshiro256PlusPlus::from_seed(bytes);
            for p in 0..3 {
                let (z0, z1) = box_muller(r.next_u64(), r.next_u64());
                assert_eq!(out[2 * p * stride + l].to_bits(), z0.to_bits());
                assert_eq!(out[(2 * p + 1) * stride + l].to_bits(), z1.to_bits());
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// normal kernels

fn splitmix_points(n: usize, seed: u64) -> Vec<u64> {
    let mut g = Xoshiro256pp::for_stream(seed, 0, StreamId::of(Purpose::InitialState));
    (0..n).map(|_| g.next_u64()).collect()
}

#[test]
fn ln_kernel_within_one_ulp_of_std() {
    let raw = splitmix_points(2_000_000, 1);
    let mut xs: Vec<f64> = Vec::new();
    // The generator's inputs: (0, 1] on the 2^-52 grid, including the smallest and near 1.
    xs.extend(
        raw.iter()
            .map(|&a| truthsim::engine::normal::uniform_open_closed(a)),
    );
    xs.extend((1..2000u64).map(|k| k as f64 * 2f64.powi(-52)));
    xs.extend((1..2000u64).map(|k| 1.0 - k as f64 * 2f64.powi(-53)));
    xs.extend((1..2000u64).map(|k| 1.0 + k as f64 * 2f64.powi(-52)));
    // The reduction boundaries √½, √2 and powers of two, and the whole normal range.
    for b in [0.5f64.sqrt(), 2f64.sqrt(), 1.0, 2.0, 0.5] {
        let mut v = b;
        for _ in 0..500 {
            xs.push(v);
            v = v.next_up();
        }
        let mut v = b;
        for _ in 0..500 {
            v = v.next_down();
            xs.push(v);
        }
    }
    xs.extend(raw.iter().map(|&a| {
        let e = (a >> 53) as i32 % 2040 - 1020;
        (1.0 + (a & ((1 << 52) - 1)) as f64 * 2f64.powi(-52)) * 2f64.powi(e)
    }));
    let mut max_ulp = 0;
    for &x in &xs {
        let d = ulp_diff(ln_kernel(x), x.ln());
        max_ulp = max_ulp.max(d);
    }
    assert!(max_ulp <= 1, "max ulp error of ln {max_ulp}");
    // Every path gives the scalar kernel's bits.
    let scalar: Vec<f64> = xs.iter().map(|&x| ln_kernel(x)).collect();
    for path in SimdPath::all_available() {
        let mut out = vec![0.0; xs.len()];
        ln_slice(path, &xs, &mut out);
        assert!(
            out.iter()
                .zip(&scalar)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "path {path:?} differs"
        );
    }
}

/// Double-double arithmetic for the sin/cos reference (error ~1e-30 relative).
#[derive(Clone, Copy)]
struct Dd(f64, f64);

impl Dd {
    fn add(self, o: Dd) -> Dd {
        let s = self.0 + o.0;
        let bb = s - self.0;
        let e = (self.0 - (s - bb)) + (o.0 - bb) + self.1 + o.1;
        let h = s + e;
        Dd(h, e - (h - s))
    }
    fn mul(self, o: Dd) -> Dd {
        let p = self.0 * o.0;
        let e = self.0.mul_add(o.0, -p) + (self.0 * o.1 + self.1 * o.0);
        let h = p + e;
        Dd(h, e - (h - p))
    }
    fn div_f(self, d: f64) -> Dd {
        let h = self.0 / d;
        let r = (-h).mul_add(d, self.0) + self.1;
        let l = r / d;
        let s = h + l;
        Dd(s, l - (s - h))
    }
    fn neg(self) -> Dd {
        Dd(-self.0, -self.1)
    }
}

/// sin and cos of θ = 2π·w·2⁻⁵³ (w = b >> 11) in double-double: θ = (π/2)(q + f), Taylor series of
/// x = (π/2)f to 30 terms.
fn sincos_reference(b: u64) -> (Dd, Dd) {
    let w = b >> 11;
    let q = (w + (1 << 50)) >> 51;
    let f = (w as i64 - (q << 51) as i64) as f64 * 2f64.powi(-51);
    let pio2 = Dd(std::f64::consts::FRAC_PI_2, 6.123233995736766e-17);
    let x = pio2.mul(Dd(f, 0.0));
    let x2 = x.mul(x);
    let (mut s, mut ts) = (x, x);
    let (mut c, mut tc) = (Dd(1.0, 0.0), Dd(1.0, 0.0));
    for k in 1..30 {
        let k = k as f64;
        ts = ts.mul(x2).div_f(2.0 * k * (2.0 * k + 1.0)).neg();
        s = s.add(ts);
        tc = tc.mul(x2).div_f((2.0 * k - 1.0) * 2.0 * k).neg();
        c = c.add(tc);
    }
    match q & 3 {
        0 => (s, c),
        1 => (c, s.neg()),
        2 => (s.neg(), c.neg()),
        _ => (c.neg(), s),
    }
}

/// |v − r| in units of the last place of r (fractional).
fn ulp_error(v: f64, r: Dd) -> f64 {
    let ulp = if r.0 == 0.0 {
        f64::MIN_POSITIVE
    } else {
        r.0.abs().next_up() - r.0.abs()
    };
    ((v - r.0) - r.1).abs() / ulp
}

#[test]
fn sincos_kernel_within_one_ulp_of_reference() {
    let mut bs = splitmix_points(2_000_000, 2);
    // Quadrant boundaries, the ends of [0, 2π) and the ends of the reduced range (|f| = ½).
    for q in 0..=4u64 {
        for d in 0..300u64 {
            let w = (q << 51).wrapping_add(d).min((1 << 53) - 1);
            bs.push(w << 11);
            let w = (q << 51).wrapping_sub(d + 1) & ((1 << 53) - 1);
            bs.push(w << 11);
            let w = ((q << 51) + (1 << 50)).wrapping_sub(d) & ((1 << 53) - 1);
            bs.push(w << 11);
        }
    }
    let mut max_s: f64 = 0.0;
    let mut max_c: f64 = 0.0;
    for &b in &bs {
        let (s, c) = sincos_turns(b);
        let (rs, rc) = sincos_reference(b);
        max_s = max_s.max(ulp_error(s, rs));
        max_c = max_c.max(ulp_error(c, rc));
    }
    eprintln!("sincos max error: sin {max_s:.3} ulp, cos {max_c:.3} ulp");
    assert!(
        max_s < 1.0 && max_c < 1.0,
        "max ulp: sin {max_s}, cos {max_c}"
    );
    let n = bs.len();
    let (mut s0, mut c0) = (vec![0.0; n], vec![0.0; n]);
    sincos_slice(SimdPath::portable(), &bs, &mut s0, &mut c0);
    for path in SimdPath::all_available() {
        let (mut s1, mut c1) = (vec![0.0; n], vec![0.0; n]);
        sincos_slice(path, &bs, &mut s1, &mut c1);
        assert!(s0.iter().zip(&s1).all(|(a, b)| a.to_bits() == b.to_bits()));
        assert!(c0.iter().zip(&c1).all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}

#[test]
fn box_muller_handles_u_equal_zero_and_extremes() {
    // a = 0 → u1 = 1 → r = 0; a = all ones → u1 = 2^-52 → the largest radius.
    let (z0, z1) = box_muller(0, 12345 << 11);
    assert_eq!((z0, z1), (0.0, 0.0));
    let (z0, z1) = box_muller(u64::MAX, 0);
    let rmax = (-2.0 * 2f64.powi(-52).ln()).sqrt();
    assert!((z0 - rmax).abs() < 1e-14 && z1 == 0.0, "{z0} {z1}");
    assert!(rmax > 8.4 && rmax < 8.5);
}

/// N(0,1) to within rounding: moments, tails and KS on large seeded samples, α = 1e-3 family-wise
/// per group (Bonferroni).
#[test]
fn normal_generator_moments_tails_and_ks() {
    let path = SimdPath::detect();
    let lanes_n = 1024;
    let per_lane = 100_000; // 1.024e8 normals
    let mut lanes = LaneNormals::new(2024, 0, lanes_n, 8, StreamId::of(Purpose::ProcessNoise));
    let stride = lanes.stride();
    let rows = 100;
    let mut buf = vec![0.0; rows * stride];
    let (mut s1, mut s2, mut s3, mut s4) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut t4, mut t5) = (0u64, 0u64);
    let mut ks_sample = Vec::with_capacity(1_000_000);
    for _ in 0..per_lane / rows {
        lanes.fill(path, rows, &mut buf);
        for &z in &buf {
            s1 += z;
            let z2 = z * z;
            s2 += z2;
            s3 += z2 * z;
            s4 += z2 * z2;
            t4 += (z.abs() > 4.0) as u64;
            t5 += (z.abs() > 5.0) as u64;
        }
        if ks_sample.len() < 1_000_000 {
            ks_sample.extend_from_slice(&buf[..10_000]);
        }
    }
    let n = (lanes_n * per_lane) as f64;
    let std_n = Normal::new(0.0, 1.0).unwrap();
    let zc = std_n.inverse_cdf(1.0 - 1e-3 / 2.0 / 6.0);
    let mean = s1 / n;
    let m2 = s2 / n;
    let m3 = s3 / n;
    let m4 = s4 / n;
    // Raw moments about 0 (the true mean): E z = 0, E z² = 1 (var 2), E z³ = 0 (var 15),
    // E z⁴ = 3 (var 96).
    let zs = [
        mean * n.sqrt(),
        (m2 - 1.0) / (2.0 / n).sqrt(),
        m3 / (15.0 / n).sqrt(),
        (m4 - 3.0) / (96.0 / n).sqrt(),
    ];
    for (name, z) in ["mean", "var", "skew", "kurt"].iter().zip(zs) {
        assert!(z.abs() < zc, "{name}: z = {z}");
    }
    // Tails: counts ~ Binomial(n, p) ≈ normal for these expectations (≈ 6500 and ≈ 59).
    for (count, thr) in [(t4, 4.0), (t5, 5.0)] {
        let p = 2.0 * std_n.cdf(-thr);
        let z = (count as f64 - n * p) / (n * p * (1.0 - p)).sqrt();
        assert!(z.abs() < zc, "P(|z|>{thr}): {count} vs {} (z {z})", n * p);
    }
    // Kolmogorov–Smirnov on 10^6 values, α = 1e-3: D·√n < 1.9495.
    ks_sample.sort_by(f64::total_cmp);
    let m = ks_sample.len() as f64;
    let mut d: f64 = 0.0;
    for (i, &x) in ks_sample.iter().enumerate() {
        let c = std_n.cdf(x);
        d = d.max(c - i as f64 / m).max((i + 1) as f64 / m - c);
    }
    assert!(d * m.sqrt() < 1.9495, "KS D√n = {}", d * m.sqrt());
}

#[test]
fn generator_power_check_detects_a_wrong_variance() {
    // The moment test above must be able to fail: 1% too wide normals are rejected.
    let mut s = NormalStream::new(5, 0, StreamId::of(Purpose::ProcessNoise));
    let n = 4_000_000;
    let mut s2 = 0.0;
    for _ in 0..n {
        let z = 1.01 * s.next_normal();
        s2 += z * z;
    }
    let z = (s2 / n as f64 - 1.0) / (2.0 / n as f64).sqrt();
    assert!(z > 4.0, "a 2% variance error must be detected, z = {z}");
}

// ---------------------------------------------------------------------------------------------
// reproducibility

fn small_cfg(runs: u64) -> EnsembleSettings {
    let mut cfg = EnsembleSettings::new(runs, 77);
    cfg.record_every = 7;
    cfg.checkpoints = vec![1, 2, 5, 30];
    cfg.keep_runs = 3;
    cfg.sample_cap = 600;
    cfg
}

#[test]
fn bit_identical_across_threads_windows_and_simd_paths() {
    let (model, dm) = example_4_18(0.05, 60, |t| (0.3 * t).sin());
    let base = {
        let mut c = small_cfg(1100);
        c.execution = Execution::Serial;
        run(&dm, &model, &c)
    };
    assert_eq!(base.runs_completed, 1100);
    assert_eq!(base.sample.runs, 600);
    for threads in [1, 2, 4] {
        for window in [1, 3, 0] {
            let mut c = small_cfg(1100);
            c.execution = Execution::Parallel { threads };
            c.window_blocks = window;
            let r = run(&dm, &model, &c);
            assert_eq!(r, base, "threads {threads}, window {window}");
        }
    }
    for path in SimdPath::all_available() {
        let mut c = small_cfg(1100);
        c.simd = Some(path);
        let mut r = run(&dm, &model, &c);
        assert_eq!(r.simd, path);
        r.simd = base.simd;
        assert_eq!(r, base, "path {path:?}");
    }
}

#[test]
fn replay_equals_the_ensemble_run() {
    let (mut model, dm) = example_4_18(0.05, 40, |t| (0.3 * t).sin());
    model = model
        .with_parts(|p| {
            p.h = Some(mat(&[
                &[1.0, 0.0, 0.0, 0.0, 1.0],
                &[0.0, 1.0, 0.0, 0.0, 0.0],
            ]));
            p.r = Some(mat(&[&[1.0, 0.2], &[0.2, 0.5]]));
            p.measurement_names = vec!["pos".into(), "vel".into()];
            p.x0_mean = vec![1.0, -2.0, 0.0, 0.5, 0.0];
        })
        .unwrap();
    let mut cfg = EnsembleSettings::new(700, 3);
    cfg.keep_runs = 700;
    cfg.measurement_every = 4;
    cfg.record_every = 10;
    let res = run(&dm, &model, &cfg);
    assert_eq!(res.kept.len(), 700);
    for i in [0u64, 1, 7, 31, 32, 255, 256, 300, 511, 512, 699] {
        let r = replay_run(&dm, &model, &cfg, i).unwrap();
        assert_eq!(r, res.kept[i as usize], "run {i}");
        assert_eq!(r.y.len(), 11);
        assert_eq!(r.y[1].0, 4);
    }
    // Without kept runs, unrecorded measurement epochs only advance the measurement stream
    // (skip instead of fill): the recorded statistics must not move by a bit.
    let mut none_kept = cfg.clone();
    none_kept.keep_runs = 0;
    let r0 = run(&dm, &model, &none_kept);
    assert_eq!(r0.measurement_epochs, res.measurement_epochs);
    assert_eq!(r0.epochs, res.epochs);
    // Measurement moments exist at recorded measurement epochs (0, 20, 40).
    let steps: Vec<usize> = res.measurement_epochs.iter().map(|e| e.step).collect();
    assert_eq!(steps, vec![0, 20, 40]);
}

#[test]
fn purposes_are_independent_streams() {
    let (model_a, dm) = gauss_markov(0.5, 1.0, 1.0, 0.1, 50);
    let model_b = model_a
        .with_parts(|p| {
            p.p0 = mat(&[&[25.0]]);
        })
        .unwrap();
    let mut cfg = EnsembleSettings::new(300, 9);
    cfg.keep_runs = 300;
    let ra = run(&dm, &model_a, &cfg);
    let rb = run(&dm, &model_b, &cfg);
    let phi = dm.step(0).phi[(0, 0)];
    for (a, b) in ra.kept.iter().zip(&rb.kept) {
        assert_ne!(a.x[0], b.x[0]);
        assert_eq!(
            a.x[0] * 5.0,
            b.x[0],
            "same initial normal, scaled by the P0 factor"
        );
        for k in 0..=50 {
            let pk = phi.powi(k as i32);
            let da = a.x[k] - pk * a.x[0];
            let db = b.x[k] - pk * b.x[0];
            assert!(
                (da - db).abs() < 1e-12 * (1.0 + b.x[0].abs()),
                "run {} k {k}",
                a.run
            );
        }
    }
    // Adding a measurement model does not move the states at all.
    let model_c = model_a
        .with_parts(|p| {
            p.h = Some(mat(&[&[1.0]]));
            p.r = Some(mat(&[&[4.0]]));
            p.measurement_names = vec!["y".into()];
        })
        .unwrap();
    let rc = run(&dm, &model_c, &cfg);
    for (a, c) in ra.kept.iter().zip(&rc.kept) {
        assert_eq!(a.x, c.x);
    }
}

#[test]
fn interruption_returns_whole_block_prefix() {
    let (model, dm) = gauss_markov(0.1, 0.2, 1.0, 0.01, 2000);
    struct StopAfter(u64);
    impl Observer for StopAfter {
        fn on_progress(&mut self, done: u64, _total: u64) -> Flow {
            if done >= self.0 {
                Flow::Stop
            } else {
                Flow::Continue
            }
        }
    }
    let mut cfg = EnsembleSettings::new(5000, 1);
    cfg.execution = Execution::Serial;
    cfg.record_every = 500;
    let mut obs = StopAfter(512);
    let r = run_ensemble(&dm, &model, &cfg, &mut obs).unwrap();
    assert!(r.interrupted);
    assert_eq!(r.runs_completed, 512);
    let mut small = cfg.clone();
    small.runs = 512;
    let full = run(&dm, &model, &small);
    assert_eq!(r.epochs, full.epochs);
    // In parallel, too: whatever finished after the stop is dropped, the result is the
    // whole-block prefix, bit-identical to the smaller ensemble.
    let mut pcfg = cfg.clone();
    pcfg.execution = Execution::Parallel { threads: 2 };
    pcfg.window_blocks = 3;
    let mut obs = StopAfter(1024);
    let r = run_ensemble(&dm, &model, &pcfg, &mut obs).unwrap();
    assert!(r.interrupted);
    assert!(
        r.runs_completed >= 1024 && r.runs_completed.is_multiple_of(256) && r.runs_completed < 5000
    );
    let mut small = cfg.clone();
    small.runs = r.runs_completed;
    assert_eq!(r.epochs, run(&dm, &model, &small).epochs);
    // A stop when nothing is in flight (a window of one block: the block that raised it was the
    // only one running) ends the run too, instead of waiting for a block never spawned.
    let mut wcfg = pcfg.clone();
    wcfg.window_blocks = 1;
    let mut obs = StopAfter(256);
    let r = run_ensemble(&dm, &model, &wcfg, &mut obs).unwrap();
    assert!(r.interrupted);
    assert_eq!(r.runs_completed, 256);
    let mut small = cfg.clone();
    small.runs = 256;
    assert_eq!(r.epochs, run(&dm, &model, &small).epochs);
    // A stop before the first block gives an empty, interrupted result.
    struct StopAtOnce;
    impl Observer for StopAtOnce {
        fn on_start(&mut self, _total: u64) -> Flow {
            Flow::Stop
        }
    }
    let r = run_ensemble(&dm, &model, &cfg, &mut StopAtOnce).unwrap();
    assert!(r.interrupted && r.runs_completed == 0 && r.epochs.is_empty());
}

/// Stops once the observer has seen `0` run equivalents of progress.
struct StopAtProgress(u64);
impl Observer for StopAtProgress {
    fn on_progress(&mut self, done: u64, _total: u64) -> Flow {
        if done >= self.0 {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

#[test]
fn a_stop_after_whole_waves_keeps_those_waves_over_every_step() {
    // 20 blocks in waves of 2, 10 segments each: a stop part-way keeps the finished waves,
    // bit-identical to the ensemble of that many runs (docs/reproducibility.md).
    let (model, dm) = gauss_markov(0.1, 0.2, 1.0, 0.01, 2000);
    let mut cfg = EnsembleSettings::new(5000, 4);
    cfg.execution = Execution::Serial;
    cfg.record_every = 250;
    cfg.checkpoints = vec![700, 2000];
    cfg.segment_steps = 200;
    cfg.wave_blocks = 2;
    let r = run_ensemble(&dm, &model, &cfg, &mut StopAtProgress(1300)).unwrap();
    assert!(r.interrupted);
    assert_eq!(r.steps_completed, 2000);
    assert!(
        r.runs_completed >= 1024 && r.runs_completed.is_multiple_of(512) && r.runs_completed < 5000,
        "whole waves of 512 runs, got {}",
        r.runs_completed
    );
    let mut small = cfg.clone();
    small.runs = r.runs_completed;
    let full = run(&dm, &model, &small);
    assert_eq!(r.epochs, full.epochs);
    assert_eq!(r.joint, full.joint);
    assert_eq!(r.sample, full.sample);
}

#[test]
fn a_stop_in_the_first_wave_keeps_a_time_prefix() {
    // One wave over 20 segments: a stop part-way through time keeps every run through the last
    // finished segment, bit-identical to the same ensemble over that shorter duration.
    let (model, dm) = gauss_markov(0.1, 0.2, 1.0, 0.01, 2000);
    let mut cfg = EnsembleSettings::new(3000, 5);
    cfg.execution = Execution::Serial;
    cfg.record_every = 100;
    cfg.keep_runs = 3;
    cfg.segment_steps = 100;
    let r = run_ensemble(&dm, &model, &cfg, &mut StopAtProgress(1000)).unwrap();
    assert!(r.interrupted);
    assert_eq!(r.runs_completed, 3000);
    let through = r.steps_completed;
    assert!(
        through > 0 && through < 2000 && through.is_multiple_of(100),
        "a whole number of segments, got {through}"
    );
    let (short_model, short_dm) = gauss_markov(0.1, 0.2, 1.0, 0.01, through);
    let short = run(&short_dm, &short_model, &cfg);
    assert_eq!(r.epochs, short.epochs);
    assert_eq!(r.kept, short.kept);
    // A stop before any segment finished keeps nothing.
    let r = run_ensemble(&dm, &model, &cfg, &mut StopAtProgress(0)).unwrap();
    assert!(r.interrupted && r.runs_completed == 0 && r.epochs.is_empty());
}

#[test]
fn bad_settings_are_input_errors() {
    let (model, dm) = gauss_markov(0.1, 0.2, 1.0, 0.01, 10);
    let e = run_ensemble(&dm, &model, &EnsembleSettings::new(1, 0), &mut ()).unwrap_err();
    assert_eq!(e.exit_code(), 2);
    assert!(e.to_string().contains("ensemble.runs"), "{e}");
    let mut c = EnsembleSettings::new(10, 0);
    c.checkpoints = vec![3, 11];
    let e = run_ensemble(&dm, &model, &c, &mut ()).unwrap_err();
    assert!(e.to_string().contains("ensemble.checkpoints[1]"), "{e}");
    let mut c = EnsembleSettings::new(10, 0);
    c.record_every = 0;
    assert!(run_ensemble(&dm, &model, &c, &mut ()).is_err());
}

// ---------------------------------------------------------------------------------------------
// ensemble statistics against closed forms (family-wise α = 1e-3 per test, Bonferroni)

#[test]
fn gauss_markov_and_random_walk_match_closed_forms() {
    // Non-stationary first-order GM: P(t) = Q/2β + (P0 − Q/2β) e^{−2βt}.
    let (beta, q, p0, dt, k) = (0.5, 0.3, 2.0, 0.1, 100);
    let (model, dm) = gauss_markov(beta, q, p0, dt, k);
    let mut cfg = EnsembleSettings::new(5000, 11);
    cfg.record_every = 20;
    let res = run(&dm, &model, &cfg);
    let p: Vec<Mat<f64>> = (0..=k)
        .map(|i| {
            let t = i as f64 * dt;
            let pinf = q / (2.0 * beta);
            mat(&[&[pinf + (p0 - pinf) * (-2.0 * beta * t).exp()]])
        })
        .collect();
    check_against_analytic(&res, &p, 1e-3).unwrap();
    // Random walk: P = P0 + σ² t.
    let sigma2 = 0.04;
    let model = LinearModel::new(parts(
        1,
        mat(&[&[0.0]]),
        mat(&[&[1.0]]),
        mat(&[&[sigma2]]),
        mat(&[&[0.5]]),
    ))
    .unwrap();
    let dm = DiscreteModel::from_parts(
        k,
        vec![step(mat(&[&[1.0]]), mat(&[&[sigma2 * dt]]))],
        None,
        report(),
    );
    let res = run(&dm, &model, &cfg);
    let p: Vec<Mat<f64>> = (0..=k)
        .map(|i| mat(&[&[0.5 + sigma2 * i as f64 * dt]]))
        .collect();
    check_against_analytic(&res, &p, 1e-3).unwrap();
}

#[test]
fn double_integrator_matches_closed_form() {
    // Examples 4.21–4.23: Φ = [[1,T],[0,1]], Qd = q[[T³/3, T²/2],[T²/2, T]].
    let (q, t, k) = (0.01, 1.0, 20);
    let model = LinearModel::new(parts(
        2,
        mat(&[&[0.0, 1.0], &[0.0, 0.0]]),
        mat(&[&[0.0], &[1.0]]),
        mat(&[&[q]]),
        diag(&[0.0, 0.0]),
    ))
    .unwrap();
    let qd = mat(&[
        &[q * t * t * t / 3.0, q * t * t / 2.0],
        &[q * t * t / 2.0, q * t],
    ]);
    let dm = DiscreteModel::from_parts(
        k,
        vec![step(mat(&[&[1.0, t], &[0.0, 1.0]]), qd)],
        None,
        report(),
    );
    let mut cfg = EnsembleSettings::new(6000, 5);
    cfg.record_every = 5;
    let res = run(&dm, &model, &cfg);
    let p = analytic_p(&dm, model.p0());
    check_against_analytic(&res, &p, 1e-3).unwrap();
    // Closed form P_k = q[[t³/3, t²/2],[t²/2, t]] at t = kT (continuous double integrator).
    let tk = k as f64 * t;
    assert!((p[k][(0, 0)] - q * tk.powi(3) / 3.0).abs() < 1e-12);
    // Zero P0: epoch 0 has exactly zero sample variance.
    assert_eq!(res.epochs[0].cov, vec![0.0; 4]);
    // Cross-covariance too: the off-diagonal correlation is in its band (Fisher z, α = 1e-3).
    let e = res.epochs.last().unwrap();
    let rho_s = e.cov[1] / (e.cov[0] * e.cov[3]).sqrt();
    let rho = p[k][(0, 1)] / (p[k][(0, 0)] * p[k][(1, 1)]).sqrt();
    let z = (rho_s.atanh() - rho.atanh()) * (e.runs as f64 - 3.0).sqrt();
    assert!(z.abs() < 3.29, "correlation z {z}");
}

#[test]
fn time_varying_five_state_matches_recursion() {
    let (model, dm) = example_4_18(0.1, 200, |t| (0.5 * t).sin());
    let mut cfg = EnsembleSettings::new(4096, 21);
    cfg.record_every = 25;
    cfg.checkpoints = vec![1, 2, 5, 10];
    let res = run(&dm, &model, &cfg);
    let p = analytic_p(&dm, model.p0());
    check_against_analytic(&res, &p, 1e-3).unwrap();
    // The joint stack holds the epoch moments on its diagonal blocks.
    let cn = 4 * 5;
    let e1 = res.epochs.iter().find(|e| e.step == 1).unwrap();
    for i in 0..5 {
        for j in 0..5 {
            let a = res.joint.cov[i * cn + j];
            let b = e1.cov[i * 5 + j];
            assert!((a - b).abs() <= 1e-12 * (1.0 + b.abs()));
        }
    }
    assert_eq!(res.sample.runs, 4096);
    assert_eq!(res.sample.states.len(), 4096 * cn);
}

#[test]
fn ensemble_moments_test_has_power() {
    // Simulating with the crude Qd ≈ GQGᵀT on a stiff step (βT = 2) is rejected.
    let (beta, q, dt, k) = (2.0, 1.0, 1.0, 10);
    let (model, good) = gauss_markov(beta, q, q / (2.0 * beta), dt, k);
    let phi = (-beta * dt).exp();
    let bad = DiscreteModel::from_parts(
        k,
        vec![step(mat(&[&[phi]]), mat(&[&[q * dt]]))],
        None,
        report(),
    );
    let cfg = EnsembleSettings::new(2000, 8);
    let p: Vec<Mat<f64>> = (0..=k).map(|_| mat(&[&[q / (2.0 * beta)]])).collect();
    check_against_analytic(&run(&good, &model, &cfg), &p, 1e-3).unwrap();
    let r = check_against_analytic(&run(&bad, &model, &cfg), &p, 1e-3);
    assert!(r.is_err(), "a too large Qd must be rejected");
}

#[test]
fn ensemble_on_exact_discretization_matches_closed_form() {
    // The engine on DiscreteModel::new (not a hand-built Φ/Qd): the non-stationary
    // Gauss–Markov closed form P(t) = Q/2β + (P0 − Q/2β) e^{−2βt} and the time-varying
    // Example 4.18 against the discrete recursion of the same Φ_k, Qd_k.
    use truthsim::model::{Evaluate, Profile, TimeGrid, VaryingEntry};
    let (beta, q, p0) = (0.5, 0.3, 2.0);
    let model = LinearModel::new(parts(
        1,
        mat(&[&[-beta]]),
        mat(&[&[1.0]]),
        mat(&[&[q]]),
        mat(&[&[p0]]),
    ))
    .unwrap();
    let grid = TimeGrid::new(0.1, 10.0, Evaluate::Left, 1).unwrap();
    let dm = DiscreteModel::new(&model, &grid, QdMethod::Exact).unwrap();
    let mut cfg = EnsembleSettings::new(5000, 31);
    cfg.record_every = 25;
    let res = run(&dm, &model, &cfg);
    let pinf = q / (2.0 * beta);
    let p: Vec<Mat<f64>> = (0..=grid.steps())
        .map(|k| mat(&[&[pinf + (p0 - pinf) * (-2.0 * beta * grid.time(k)).exp()]]))
        .collect();
    check_against_analytic(&res, &p, 1e-3).unwrap();

    let (closed_model, _) = example_4_18(0.1, 1, |_| 0.0);
    let model = closed_model
        .with_parts(|p| {
            p.f_varying = vec![VaryingEntry {
                row: 1,
                col: 2,
                scale: 1.0,
                profile: Profile::Sinusoid {
                    amplitude: 1.0,
                    frequency_hz: 0.5 / std::f64::consts::TAU,
                    phase_rad: 0.0,
                    offset: 0.0,
                },
            }];
        })
        .unwrap();
    let grid = TimeGrid::new(0.1, 20.0, Evaluate::Left, 1).unwrap();
    let dm = DiscreteModel::new(&model, &grid, QdMethod::Exact).unwrap();
    let mut cfg = EnsembleSettings::new(4096, 32);
    cfg.record_every = 40;
    let res = run(&dm, &model, &cfg);
    check_against_analytic(&res, &analytic_p(&dm, model.p0()), 1e-3).unwrap();
}

#[test]
fn dense_models_use_the_blocked_kernel_consistently() {
    // A dense 6-state model (every Φ and L entry nonzero) goes through the register-blocked
    // kernel: serial == parallel == every SIMD path, replay == ensemble, and the moments match
    // the recursion.
    let n = 6;
    let u = |s: u64, i: usize| {
        let mut g = Xoshiro256pp::for_stream(s, i as u64, StreamId::of(Purpose::InitialState));
        (g.next_u64() >> 11) as f64 * 2f64.powi(-53) * 2.0 - 1.0
    };
    let phi = Mat::from_fn(
        n,
        n,
        |i, j| if i == j { 0.9 } else { 0.0 } + 0.05 * u(1, i * n + j),
    );
    let a = Mat::from_fn(n, n, |i, j| u(2, i * n + j));
    let qd = Mat::from_fn(n, n, |i, j| {
        0.01 * (0..n).map(|k| a[(i, k)] * a[(j, k)]).sum::<f64>() + if i == j { 1e-3 } else { 0.0 }
    });
    let model = LinearModel::new(parts(
        n,
        Mat::zeros(n, n),
        Mat::identity(n, n),
        Mat::identity(n, n),
        Mat::from_fn(n, n, |i, j| if i == j { 1.0 } else { 0.3 }),
    ))
    .unwrap();
    let dm = DiscreteModel::from_parts(40, vec![step(phi, qd)], None, report());
    let mut cfg = EnsembleSettings::new(3000, 4);
    cfg.record_every = 8;
    cfg.checkpoints = vec![1, 3];
    cfg.keep_runs = 2;
    cfg.execution = Execution::Serial;
    let base = run(&dm, &model, &cfg);
    check_against_analytic(&base, &analytic_p(&dm, model.p0()), 1e-3).unwrap();
    cfg.execution = Execution::Parallel { threads: 2 };
    assert_eq!(run(&dm, &model, &cfg), base);
    for path in SimdPath::all_available() {
        cfg.simd = Some(path);
        let mut r = run(&dm, &model, &cfg);
        r.simd = base.simd;
        assert_eq!(r, base, "path {path:?}");
        assert_eq!(replay_run(&dm, &model, &cfg, 1).unwrap(), base.kept[1]);
    }
}

#[test]
fn known_input_moves_the_mean_only() {
    // Random walk with Γ_k u_k = 0.1·sin(k/5) and μ0 = 1: mean μ_k = 1 + Σ_{i<k} Γu_i,
    // variance unchanged (same streams as without the input, bit for bit in the deviations).
    let (sigma2, dt, k) = (0.04, 0.1, 60);
    let mut p = parts(
        1,
        mat(&[&[0.0]]),
        mat(&[&[1.0]]),
        mat(&[&[sigma2]]),
        mat(&[&[0.5]]),
    );
    p.x0_mean = vec![1.0];
    let model = LinearModel::new(p).unwrap();
    let u: Vec<Vec<f64>> = (0..k).map(|i| vec![0.1 * (i as f64 / 5.0).sin()]).collect();
    let st = || vec![step(mat(&[&[1.0]]), mat(&[&[sigma2 * dt]]))];
    let with = DiscreteModel::from_parts(k, st(), Some(u.clone()), report());
    let without = DiscreteModel::from_parts(k, st(), None, report());
    let mut cfg = EnsembleSettings::new(4000, 12);
    cfg.record_every = 10;
    cfg.keep_runs = 5;
    let a = run(&with, &model, &cfg);
    let b = run(&without, &model, &cfg);
    let zc = 3.9; // two-sided α ≈ 1e-4 per epoch, 7 epochs
    let mut mu = 1.0;
    let mut means = vec![mu];
    for ui in &u {
        mu += ui[0];
        means.push(mu);
    }
    for e in &a.epochs {
        let var = 0.5 + sigma2 * dt * e.step as f64;
        let z = (e.mean[0] - means[e.step]) / (var / e.runs as f64).sqrt();
        assert!(z.abs() < zc, "step {}: mean z {z}", e.step);
    }
    for (ka, kb) in a.kept.iter().zip(&b.kept) {
        for ((xa, xb), m) in ka.x.iter().zip(&kb.x).zip(&means) {
            assert!((xa - xb - (m - 1.0)).abs() < 1e-12);
        }
    }
}

/// The uniform process-noise mutant (M5): the increments of a random walk from x(0) = 0 are
/// √Qd·u with u uniform on [−√3, √3] — inside the bound, variance Qd, uniform by KS at
/// α = 1e-3 and not normal by KS — the Gaussian draws' streams are the ones transformed
/// (one uniform per normal, so x_k's Gaussian twin is the same quantile), and replay and the
/// thread count give the same bits.
#[test]
fn uniform_process_noise_mutant_is_uniform_with_the_right_variance() {
    let (model, dm) = gauss_markov(1e-12, 1.0, 0.0, 0.01, 3);
    let qd = dm.step(0).qd[(0, 0)];
    let runs = 4000u64;
    let mut cfg = EnsembleSettings::new(runs, 77);
    cfg.keep_runs = runs as usize;
    cfg.process_noise = NoiseDistribution::Uniform;
    let res = run(&dm, &model, &cfg);
    let mut gauss = cfg.clone();
    gauss.process_noise = NoiseDistribution::Normal;
    let g = run(&dm, &model, &gauss);
    let bound = 3f64.sqrt() * qd.sqrt();
    let mut u: Vec<f64> = Vec::new();
    for (kept, twin) in res.kept.iter().zip(&g.kept) {
        let (x1, z1) = (kept.x[1], twin.x[1]);
        assert!(x1.abs() <= bound, "x1 = {x1} beyond ±√(3 Qd)");
        // Same quantile of the same normal draw: the transform is monotone.
        let want = 3f64.sqrt() * statrs::function::erf::erf(z1 / qd.sqrt() / 2f64.sqrt());
        assert!((x1 / qd.sqrt() - want).abs() <= 1e-12, "{x1} vs {want}");
        u.push(x1 / bound);
    }
    // Variance: N s0²/Qd ~ χ²_N under H0 for a unit-variance noise (not only for Gaussian noise
    // at this N: the uniform's kurtosis widens the band by a factor ≈ 0.63, so the test is
    // conservative). Two-sided at α = 1e-3.
    let s0: f64 = res.kept.iter().map(|k| k.x[1] * k.x[1]).sum::<f64>();
    let chi = ChiSquared::new(runs as f64).unwrap();
    let p = chi.cdf(s0 / qd);
    assert!(p > 5e-4 && p < 1.0 - 5e-4, "variance: p = {p}");
    // KS against U(−1, 1).
    u.sort_by(f64::total_cmp);
    let n = u.len() as f64;
    let d = u
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let f = 0.5 * (v + 1.0);
            (f - i as f64 / n).abs().max(((i + 1) as f64 / n - f).abs())
        })
        .fold(0.0, f64::max);
    // Kolmogorov's 1e-3 critical value 1.949/√N.
    assert!(d < 1.949 / n.sqrt(), "KS vs uniform: D = {d}");
    // And far from Gaussian: KS against N(0, 1/3) (the same variance).
    let normal = Normal::new(0.0, (1.0f64 / 3.0).sqrt()).unwrap();
    let dn = u
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let f = normal.cdf(v);
            (f - i as f64 / n).abs().max(((i + 1) as f64 / n - f).abs())
        })
        .fold(0.0, f64::max);
    assert!(
        dn > 1.949 / n.sqrt(),
        "uniform draws look Gaussian: D = {dn}"
    );
    for i in [0u64, 255, 256, 3999] {
        assert_eq!(
            replay_run(&dm, &model, &cfg, i).unwrap(),
            res.kept[i as usize]
        );
    }
    let mut serial = cfg.clone();
    serial.execution = Execution::Serial;
    assert_eq!(run(&dm, &model, &serial).epochs, res.epochs);
}

// ---------------------------------------------------------------------------------------------
// streaming in time: segments and waves never change a bit

/// Every cut of the same ensemble in time (segment length) and in blocks (wave size, window,
/// threads) gives the same result, bit for bit: an LTI model with measurements and a known input
/// and a time-varying one with measurements, each against its run in one segment and one wave.
#[test]
fn streaming_is_bit_identical_across_segment_and_wave_sizes() {
    let (tv_model, tv_dm) = example_4_18(0.05, 130, |t| (0.3 * t).sin());
    let with_h = |m: &LinearModel| {
        m.with_parts(|p| {
            p.h = Some(mat(&[
                &[1.0, 0.0, 0.0, 0.0, 1.0],
                &[0.0, 1.0, 0.0, 0.0, 0.0],
            ]));
            p.r = Some(mat(&[&[1.0, 0.2], &[0.2, 0.5]]));
            p.measurement_names = vec!["pos".into(), "vel".into()];
        })
        .unwrap()
    };
    let tv_model = with_h(&tv_model);
    // LTI with a known input: the same model frozen at a = 0.4, u(t) through B on the velocity.
    let lti_model = tv_model
        .with_parts(|p| {
            p.f_varying.clear();
            p.f[(1, 2)] = 0.4;
            p.input = Some(truthsim::model::KnownInput {
                b: mat(&[&[0.0], &[1.0], &[0.0], &[0.0], &[0.0]]),
                u: vec![truthsim::model::Profile::Sinusoid {
                    amplitude: 0.5,
                    frequency_hz: 0.1,
                    phase_rad: 0.0,
                    offset: 0.2,
                }],
                names: vec!["u".into()],
            });
        })
        .unwrap();
    let grid =
        truthsim::model::TimeGrid::new(0.05, 6.5, truthsim::model::Evaluate::Left, 1).unwrap();
    let lti_dm = DiscreteModel::new(&lti_model, &grid, QdMethod::Exact).unwrap();
    for (what, model, dm) in [
        ("time-varying", &tv_model, &tv_dm),
        ("LTI", &lti_model, &lti_dm),
    ] {
        let cfg = |segment: usize, wave: usize, threads: usize, window: usize| {
            let mut c = small_cfg(1500);
            c.measurement_every = 3;
            c.checkpoints = vec![1, 2, 5, 64, 65, 129];
            c.segment_steps = segment;
            c.wave_blocks = wave;
            c.window_blocks = window;
            c.execution = if threads == 0 {
                Execution::Serial
            } else {
                Execution::Parallel { threads }
            };
            c
        };
        let base = run(dm, model, &cfg(dm.n_steps(), 6, 0, 0));
        assert_eq!(base.runs_completed, 1500, "{what}");
        assert!(
            !base.measurement_epochs.is_empty() && base.kept.len() == 3,
            "{what}"
        );
        for (segment, wave, threads, window) in [
            (1, 6, 0, 0),
            (17, 6, 2, 0),
            (64, 1, 2, 1),
            (64, 4, 2, 3),
            (129, 2, 4, 0),
            (0, 0, 2, 0),
        ] {
            let r = run(dm, model, &cfg(segment, wave, threads, window));
            assert_eq!(
                r, base,
                "{what}: segment {segment}, wave {wave}, {threads} threads, window {window}"
            );
        }
    }
}

/// The streamed pipeline (segments discretized on demand by the Discretizer, the analytic side
/// on the way) simulates exactly what the engine does on the whole discrete model in memory.
#[test]
fn the_streamed_pipeline_equals_the_engine_on_the_whole_model() {
    use truthsim::pipeline::{Design, Prepared};
    use truthsim::scenario::Scenario;
    for name in ["ex4_18_ins_1d", "known_input", "gauss_markov2"] {
        let mut s = Scenario::load(name).unwrap();
        s.ensemble.runs = 700;
        s.ensemble.keep_runs = 2;
        let p = Prepared::new(s).unwrap();
        let design = Design::of(&p.scenario);
        let (streamed, side) = p
            .simulate(&design, Execution::Parallel { threads: 2 }, &mut ())
            .unwrap();
        let cfg = p.ensemble_settings(&design.checkpoints, Execution::Serial);
        let whole = run(p.simulated(), &p.scenario.model, &cfg);
        assert_eq!(streamed, whole, "{name}");
        // The streamed analytic side is the analytic side held in memory.
        let an = p.analytic();
        for (&k, (mean, cov)) in &side.checkpoints {
            assert_eq!(mean, &an.mean[k], "{name} μ at {k}");
            let p_k: Vec<f64> = (0..p.n() * p.n())
                .map(|i| an.cov[k][(i / p.n(), i % p.n())])
                .collect();
            assert_eq!(cov, &p_k, "{name} P at {k}");
        }
    }
}
