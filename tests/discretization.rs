//! Discretization (Φ, Qd, Γ, structural zeros, time-varying chaining) against the golden data, closed forms and double-double references.

use faer::Mat;
use faer::linalg::solvers::DenseSolveCore;
use serde::Deserialize;
use truthsim::discrete::{
    DiscreteModel, ExactChoice, ExactPath, QdMethod, Structure, exact_qd, first_order_qd,
    input_gamma, taylor_qd, van_loan_qd,
};
use truthsim::linalg::{covrel, expm, normrel, psd_factor, zero_abs};
use truthsim::model::{
    Evaluate, KnownInput, LinearModel, ModelParts, Profile, StateInfo, TimeGrid, VaryingEntry,
};

// ------------------------------------------------------------------------------------------------
// Double-double reference (independent of the crate's algorithms)
// ------------------------------------------------------------------------------------------------

/// Double-double arithmetic (~32 significant digits) and a reference discretization by
/// composite Gauss–Legendre quadrature of the defining integral (4.110). It shares no code and
/// no algorithm with the crate: e^{Fs} comes from a Taylor series with scaling and squaring,
/// the integral from quadrature over 2^k sub-intervals accumulated in sequence.
pub mod dd {
    use std::ops::{Add, Mul, Neg, Sub};

    #[derive(Clone, Copy, Debug, PartialEq)]
    pub struct Dd {
        pub hi: f64,
        pub lo: f64,
    }

    fn two_sum(a: f64, b: f64) -> (f64, f64) {
        let s = a + b;
        let bb = s - a;
        (s, (a - (s - bb)) + (b - bb))
    }

    fn quick_two_sum(a: f64, b: f64) -> (f64, f64) {
        let s = a + b;
        (s, b - (s - a))
    }

    impl Dd {
        pub const ZERO: Dd = Dd { hi: 0.0, lo: 0.0 };
        pub const ONE: Dd = Dd { hi: 1.0, lo: 0.0 };
        pub fn new(x: f64) -> Dd {
            Dd { hi: x, lo: 0.0 }
        }
        pub fn to_f64(self) -> f64 {
            self.hi + self.lo
        }
        pub fn div(self, b: Dd) -> Dd {
            let q1 = self.hi / b.hi;
            let r = self - b * Dd::new(q1);
            let q2 = r.hi / b.hi;
            let r = r - b * Dd::new(q2);
            let q3 = r.hi / b.hi;
            let (s, e) = quick_two_sum(q1, q2);
            Dd { hi: s, lo: e } + Dd::new(q3)
        }
    }

    impl Add for Dd {
        type Output = Dd;
        fn add(self, b: Dd) -> Dd {
            let (s, e) = two_sum(self.hi, b.hi);
            let (t, f) = two_sum(self.lo, b.lo);
            let e = e + t;
            let (s, e) = quick_two_sum(s, e);
            let e = e + f;
            let (hi, lo) = quick_two_sum(s, e);
            Dd { hi, lo }
        }
    }
    impl Neg for Dd {
        type Output = Dd;
        fn neg(self) -> Dd {
            Dd {
                hi: -self.hi,
                lo: -self.lo,
            }
        }
    }
    impl Sub for Dd {
        type Output = Dd;
        fn sub(self, b: Dd) -> Dd {
            self + (-b)
        }
    }
    impl Mul for Dd {
        type Output = Dd;
        fn mul(self, b: Dd) -> Dd {
            let p = self.hi * b.hi;
            let e = self.hi.mul_add(b.hi, -p);
            let e = e + (self.hi * b.lo + self.lo * b.hi);
            let (hi, lo) = quick_two_sum(p, e);
            Dd { hi, lo }
        }
    }

    /// Row-major n×n double-double matrix.
    #[derive(Clone, Debug)]
    pub struct M {
        pub n: usize,
        pub a: Vec<Dd>,
    }

    impl M {
        pub fn zeros(n: usize) -> M {
            M {
                n,
                a: vec![Dd::ZERO; n * n],
            }
        }
        pub fn eye(n: usize) -> M {
            let mut m = M::zeros(n);
            for i in 0..n {
                m.a[i * n + i] = Dd::ONE;
            }
            m
        }
        pub fn from_f64(n: usize, v: &[f64]) -> M {
            M {
                n,
                a: v.iter().map(|&x| Dd::new(x)).collect(),
            }
        }
        pub fn to_f64(&self) -> Vec<f64> {
            self.a.iter().map(|x| x.to_f64()).collect()
        }
        pub fn mul(&self, b: &M) -> M {
            let n = self.n;
            let mut c = M::zeros(n);
            for i in 0..n {
                for k in 0..n {
                    let x = self.a[i * n + k];
                    if x.hi == 0.0 {
                        continue;
                    }
                    for j in 0..n {
                        c.a[i * n + j] = c.a[i * n + j] + x * b.a[k * n + j];
                    }
                }
            }
            c
        }
        pub fn t(&self) -> M {
            let n = self.n;
            let mut c = M::zeros(n);
            for i in 0..n {
                for j in 0..n {
                    c.a[j * n + i] = self.a[i * n + j];
                }
            }
            c
        }
        pub fn add(&self, b: &M) -> M {
            M {
                n: self.n,
                a: self.a.iter().zip(&b.a).map(|(&x, &y)| x + y).collect(),
            }
        }
        pub fn scale(&self, c: Dd) -> M {
            M {
                n: self.n,
                a: self.a.iter().map(|&x| x * c).collect(),
            }
        }
        pub fn norm1(&self) -> f64 {
            let n = self.n;
            (0..n)
                .map(|j| {
                    (0..n)
                        .map(|i| self.a[i * n + j].to_f64().abs())
                        .sum::<f64>()
                })
                .fold(0.0, f64::max)
        }
    }

    /// e^A by Taylor series on A/2^j (‖A/2^j‖₁ ≤ 1/8) and j squarings.
    pub fn expm(a: &M) -> M {
        let n = a.n;
        let norm = a.norm1();
        let mut j = 0;
        while norm / 2f64.powi(j) > 0.125 {
            j += 1;
        }
        let s = a.scale(Dd::new(2f64.powi(-j)));
        let mut sum = M::eye(n);
        let mut term = M::eye(n);
        for k in 1..60 {
            term = term.mul(&s).scale(Dd::ONE.div(Dd::new(k as f64)));
            sum = sum.add(&term);
            if term.norm1() < 1e-40 * sum.norm1() {
                break;
            }
        }
        for _ in 0..j {
            sum = sum.mul(&sum);
        }
        sum
    }

    /// Gauss–Legendre nodes and weights on [−1, 1] in double-double (Newton on P_q).
    pub fn gauss_legendre(q: usize) -> Vec<(Dd, Dd)> {
        let mut out = Vec::with_capacity(q);
        for i in 0..q {
            let guess = (std::f64::consts::PI * (i as f64 + 0.75) / (q as f64 + 0.5)).cos();
            let mut x = Dd::new(guess);
            let mut deriv = Dd::ONE;
            for _ in 0..8 {
                // P_q(x) and P_{q-1}(x) by the three-term recurrence.
                let mut p0 = Dd::ONE;
                let mut p1 = x;
                for k in 2..=q {
                    let kk = Dd::new(k as f64);
                    let p2 = (Dd::new(2.0 * k as f64 - 1.0) * x * p1
                        - Dd::new(k as f64 - 1.0) * p0)
                        .div(kk);
                    p0 = p1;
                    p1 = p2;
                }
                // P'_q = q (x P_q − P_{q−1}) / (x² − 1)
                deriv = (Dd::new(q as f64) * (x * p1 - p0)).div(x * x - Dd::ONE);
                x = x - p1.div(deriv);
            }
            let w = Dd::new(2.0).div((Dd::ONE - x * x) * deriv * deriv);
            out.push((x, w));
        }
        out
    }

    /// Reference (Φ, Qd) for constant F, W = GQGᵀ (row-major n×n f64, taken as exact) over T.
    pub fn discretize(n: usize, f: &[f64], w: &[f64], t: f64) -> (Vec<f64>, Vec<f64>) {
        let fm = M::from_f64(n, f);
        let wm = M::from_f64(n, w);
        let mut subs = 1usize;
        while fm.norm1() * t / subs as f64 > 0.5 {
            subs *= 2;
        }
        let h = t / subs as f64; // exact: division by a power of two
        let nodes = gauss_legendre(16);
        let half_h = Dd::new(h * 0.5);
        let mut qd_h = M::zeros(n);
        for &(x, wq) in &nodes {
            let s = half_h * (Dd::ONE + x);
            let e = expm(&fm.scale(s));
            let term = e.mul(&wm).mul(&e.t());
            qd_h = qd_h.add(&term.scale(wq * half_h));
        }
        let e_h = expm(&fm.scale(Dd::new(h)));
        let mut e_j = M::eye(n);
        let mut qd = M::zeros(n);
        for _ in 0..subs {
            qd = qd.add(&e_j.mul(&qd_h).mul(&e_j.t()));
            e_j = e_j.mul(&e_h);
        }
        (e_j.to_f64(), qd.to_f64())
    }
}

// ------------------------------------------------------------------------------------------------
// Helpers
// ------------------------------------------------------------------------------------------------

pub fn mat(rows: &[Vec<f64>]) -> Mat<f64> {
    Mat::from_fn(rows.len(), rows.first().map_or(0, |r| r.len()), |i, j| {
        rows[i][j]
    })
}

pub fn mat_rm(n: usize, m: usize, v: &[f64]) -> Mat<f64> {
    Mat::from_fn(n, m, |i, j| v[i * m + j])
}

pub fn row_major(a: &Mat<f64>) -> Vec<f64> {
    let mut v = Vec::with_capacity(a.nrows() * a.ncols());
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            v.push(a[(i, j)]);
        }
    }
    v
}

pub fn gqgt(g: &Mat<f64>, q: &Mat<f64>) -> Mat<f64> {
    let w = g * q * g.transpose();
    Mat::from_fn(w.nrows(), w.ncols(), |i, j| 0.5 * (w[(i, j)] + w[(j, i)]))
}

/// A ModelParts with states s0.., noise w0.., no measurement.
pub fn parts(f: Mat<f64>, g: Mat<f64>, q: Mat<f64>, p0: Mat<f64>) -> ModelParts {
    let n = f.nrows();
    let p = g.ncols();
    ModelParts {
        states: (0..n)
            .map(|i| StateInfo {
                name: format!("s{i}"),
                unit: "1".into(),
            })
            .collect(),
        noise_names: (0..p).map(|i| format!("w{i}")).collect(),
        measurement_names: vec![],
        f,
        f_varying: vec![],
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

/// Deterministic pseudo-random numbers in [-1, 1) (SplitMix64), for constructed test matrices.
pub struct Lcg(u64);
impl Lcg {
    pub fn new(seed: u64) -> Self {
        Lcg(seed)
    }
    pub fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

// ------------------------------------------------------------------------------------------------
// Golden data
// ------------------------------------------------------------------------------------------------

#[derive(Deserialize)]
struct Golden {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
#[allow(non_snake_case)]
struct Case {
    name: String,
    n: usize,
    T: f64,
    F: Vec<Vec<f64>>,
    G: Vec<Vec<f64>>,
    Q: Vec<Vec<f64>>,
    W: Vec<Vec<f64>>,
    Phi: Vec<Vec<f64>>,
    Qd: Vec<Vec<f64>>,
}

fn golden() -> Vec<Case> {
    let text = include_str!("data/discretization.json");
    let g: Golden = serde_json::from_str(text).expect("golden JSON parses");
    assert!(g.cases.len() >= 19);
    g.cases
}

/// A constructed hard case: (name, n, F row-major, W row-major, T).
pub type HardCase = (String, usize, Vec<f64>, Vec<f64>, f64);

/// Constructed hard cases.
pub fn hard_cases() -> Vec<HardCase> {
    let mut out = Vec::new();
    // Stiff non-normal, eigenvalues −50, −0.1, +0.2: F = S Λ S⁻¹ (rounded to double; the
    // reference is computed for the rounded F).
    {
        let s = mat(&[
            vec![1.0, 4.0, -3.0],
            vec![0.5, 1.0, 6.0],
            vec![-2.0, 1.0, 1.0],
        ]);
        let lam = mat(&[
            vec![-50.0, 0.0, 0.0],
            vec![0.0, -0.1, 0.0],
            vec![0.0, 0.0, 0.2],
        ]);
        let sinv = s.partial_piv_lu().inverse();
        let f = &s * &lam * &sinv;
        let g = mat(&[vec![1.0], vec![0.5], vec![-1.0]]);
        let w = gqgt(&g, &mat(&[vec![0.04]]));
        out.push((
            "stiff_mixed3_T1".to_string(),
            3,
            row_major(&f),
            row_major(&w),
            1.0,
        ));
    }
    // Upper-triangular stiff and unstable, strongly non-normal.
    {
        let f = mat(&[
            vec![-50.0, 30.0, 0.0, 10.0],
            vec![0.0, -10.0, 20.0, 0.0],
            vec![0.0, 0.0, -1.0, 5.0],
            vec![0.0, 0.0, 0.0, 0.2],
        ]);
        let g = mat(&[
            vec![0.0, 1.0],
            vec![1.0, 0.0],
            vec![0.0, 0.0],
            vec![0.3, 0.2],
        ]);
        let w = gqgt(&g, &mat(&[vec![1.0, 0.0], vec![0.0, 0.25]]));
        out.push((
            "stiff_unstable_tri4_T1".to_string(),
            4,
            row_major(&f),
            row_major(&w),
            1.0,
        ));
    }
    // Unstable with complex eigenvalues 0.3 ± 1.41i and 0.8, growth e^8 over the step.
    {
        let f = mat(&[
            vec![0.3, 2.0, 0.0],
            vec![-1.0, 0.3, 1.0],
            vec![0.0, 0.0, 0.8],
        ]);
        let g = mat(&[vec![0.0], vec![0.0], vec![1.0]]);
        let w = gqgt(&g, &mat(&[vec![2.0]]));
        out.push((
            "unstable3_T10".to_string(),
            3,
            row_major(&f),
            row_major(&w),
            10.0,
        ));
    }
    // Schuler loop at T = 5000 s (‖FT‖₁ = 4.9e4), MEMS-like noise.
    {
        let (g0, r0) = (9.81, 6.378e6);
        let f = mat(&[
            vec![0.0, 1.0, 0.0],
            vec![0.0, 0.0, -g0],
            vec![0.0, 1.0 / r0, 0.0],
        ]);
        let g = mat(&[vec![0.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]]);
        let w = gqgt(&g, &mat(&[vec![2.5e-5, 0.0], vec![0.0, 8.5e-10]]));
        out.push((
            "schuler_T5000".to_string(),
            3,
            row_major(&f),
            row_major(&w),
            5000.0,
        ));
    }
    // INS with fast Gauss–Markov sensor errors (τ = 0.01 s accelerometer, 0.05 s gyro) at
    // T = 5000 s: stiff (‖FT‖₁ = 1e5) and block-triangular, the sensor blocks feeding a Schuler
    // loop.
    {
        let f = mat(&[
            vec![0.0, 1.0, 0.0, 0.0, 0.0],
            vec![0.0, 0.0, -9.81, 1.0, 0.0],
            vec![0.0, 1.0 / 6.378e6, 0.0, 0.0, 1.0],
            vec![0.0, 0.0, 0.0, -100.0, 0.0],
            vec![0.0, 0.0, 0.0, 0.0, -20.0],
        ]);
        let w = diag(&[0.0, 2.5e-5, 8.5e-10, 200.0 * 1e-6, 40.0 * 1e-10]);
        out.push((
            "ins_fast_gm_T5000".to_string(),
            5,
            row_major(&f),
            row_major(&w),
            5000.0,
        ));
    }
    // Rank-deficient 10×10: a 4-dimensional controllable subspace hidden by a dense similarity
    // (Qd has rank 4 up to rounding, with no structural zeros).
    {
        let mut rng = Lcg::new(7);
        let n = 10;
        let mut a = Mat::<f64>::zeros(n, n);
        for i in 0..n {
            for j in 0..n {
                if !(i >= 4 && j < 4) {
                    a[(i, j)] = 0.6 * rng.next();
                }
            }
            a[(i, i)] -= 1.0;
        }
        let mut s = Mat::<f64>::identity(n, n);
        for i in 0..n {
            for j in 0..n {
                s[(i, j)] += 0.4 * rng.next();
            }
        }
        let sinv = s.partial_piv_lu().inverse();
        let f = &s * &a * &sinv;
        let mut g1 = Mat::<f64>::zeros(n, 2);
        for i in 0..4 {
            g1[(i, 0)] = rng.next();
            g1[(i, 1)] = rng.next();
        }
        let g = &s * &g1;
        let w = gqgt(&g, &Mat::<f64>::identity(2, 2));
        out.push((
            "rank4_dense10_T2".to_string(),
            n,
            row_major(&f),
            row_major(&w),
            2.0,
        ));
    }
    out
}

// ------------------------------------------------------------------------------------------------
// Model builders shared with tests/propagation.rs
// ------------------------------------------------------------------------------------------------

pub fn model(f: Mat<f64>, g: Mat<f64>, q: Mat<f64>, p0: Mat<f64>) -> LinearModel {
    LinearModel::new(parts(f, g, q, p0)).expect("valid test model")
}

pub fn lti_grid(dt_s: f64, steps: usize) -> TimeGrid {
    TimeGrid::new(dt_s, dt_s * steps as f64, Evaluate::Left, 1).expect("valid grid")
}

pub fn diag(v: &[f64]) -> Mat<f64> {
    Mat::from_fn(v.len(), v.len(), |i, j| if i == j { v[i] } else { 0.0 })
}

/// Example 4.18 (`docs/scenario-format.md` §7): [δp, δv, δk, δb_a, ζ] with
/// a(t) = 2 sin(2π t/20) m/s², MEMS-like noise: VRW 0.1 m/s/√hr, bias random walk
/// 1e-4 m/s²/√s, ζ with τ = 60 s, σ = 0.5 m.
pub fn example_4_18() -> LinearModel {
    let beta = 1.0 / 60.0;
    let f = mat(&[
        vec![0.0, 1.0, 0.0, 0.0, 0.0],
        vec![0.0, 0.0, 0.0, 1.0, 0.0],
        vec![0.0; 5],
        vec![0.0; 5],
        vec![0.0, 0.0, 0.0, 0.0, -beta],
    ]);
    let g = mat(&[
        vec![0.0, 0.0, 0.0],
        vec![1.0, 0.0, 0.0],
        vec![0.0, 0.0, 0.0],
        vec![0.0, 1.0, 0.0],
        vec![0.0, 0.0, 1.0],
    ]);
    let q = diag(&[(0.1f64 / 60.0).powi(2), 1e-8, 2.0 * beta * 0.25]);
    let p0 = diag(&[1.0, 0.01, 500e-6f64.powi(2), 0.02f64.powi(2), 0.25]);
    let mut p = parts(f, g, q, p0);
    p.f_varying = vec![VaryingEntry {
        row: 1,
        col: 2,
        scale: 1.0,
        profile: Profile::Sinusoid {
            amplitude: 2.0,
            frequency_hz: 1.0 / 20.0,
            phase_rad: 0.0,
            offset: 0.0,
        },
    }];
    LinearModel::new(p).expect("valid Example 4.18 model")
}

/// The single-channel INS of (4.56): [x, v, φ], g = 9.81, R = 6.378e6.
pub fn schuler_f() -> Mat<f64> {
    mat(&[
        vec![0.0, 1.0, 0.0],
        vec![0.0, 0.0, -9.81],
        vec![0.0, 1.0 / 6.378e6, 0.0],
    ])
}

fn step0(m: &LinearModel, dt: f64, method: QdMethod) -> DiscreteModel {
    DiscreteModel::new(m, &lti_grid(dt, 1), method).expect("discretizes")
}

fn is_exactly_symmetric(a: &Mat<f64>) -> bool {
    (0..a.nrows()).all(|i| (0..i).all(|j| a[(i, j)] == a[(j, i)]))
}

// ------------------------------------------------------------------------------------------------
// Golden data and references
// ------------------------------------------------------------------------------------------------

#[test]
fn golden_cases_meet_reference_accuracy() {
    let mut worst = (0.0_f64, 0.0_f64, 0.0_f64);
    for c in golden() {
        let m = model(mat(&c.F), mat(&c.G), mat(&c.Q), Mat::zeros(c.n, c.n));
        let dm = step0(&m, c.T, QdMethod::Exact);
        assert!(dm.is_constant());
        assert_eq!(dm.report().method, QdMethod::Exact);
        assert!(matches!(
            dm.report().paths[..],
            [ExactPath::Doubling { .. }]
        ));
        let s = dm.step(0);
        let (phi_ref, qd_ref) = (mat(&c.Phi), mat(&c.Qd));
        let e_phi = normrel(s.phi.as_ref(), phi_ref.as_ref());
        let e_qd = covrel(s.qd.as_ref(), qd_ref.as_ref());
        assert!(e_phi <= 1e-14, "{}: Φ normrel {e_phi:e}", c.name);
        assert!(e_qd <= 1e-12, "{}: Qd covrel {e_qd:e}", c.name);
        assert_eq!(
            zero_abs(s.phi.as_ref(), phi_ref.as_ref()),
            0.0,
            "{}: Φ zeros",
            c.name
        );
        assert_eq!(
            zero_abs(s.qd.as_ref(), qd_ref.as_ref()),
            0.0,
            "{}: Qd zeros",
            c.name
        );
        assert!(is_exactly_symmetric(&s.qd), "{}", c.name);
        let llt = &s.factor * s.factor.transpose();
        assert!(
            covrel(llt.as_ref(), qd_ref.as_ref()) <= 1e-12,
            "{}: L Lᵀ",
            c.name
        );
        assert_eq!(
            zero_abs(llt.as_ref(), qd_ref.as_ref()),
            0.0,
            "{}: L zeros",
            c.name
        );
        // The golden W is G Q Gᵀ as the reference computed it; the direct entry points agree.
        let w = mat(&c.W);
        let (phi2, qd2, _) = exact_qd(mat(&c.F).as_ref(), w.as_ref(), c.T, ExactChoice::Auto);
        assert!(normrel(phi2.as_ref(), phi_ref.as_ref()) <= 1e-14);
        assert!(covrel(qd2.as_ref(), qd_ref.as_ref()) <= 1e-12);
        // Van Loan is fine on these non-stiff cases too (it is kept for comparisons).
        let qd_vl = van_loan_qd(mat(&c.F).as_ref(), w.as_ref(), c.T);
        assert!(
            covrel(qd_vl.as_ref(), qd_ref.as_ref()) <= 1e-12,
            "{}: Van Loan",
            c.name
        );
        worst = (
            worst.0.max(e_phi),
            worst.1.max(e_qd),
            worst.2.max(covrel(qd_vl.as_ref(), qd_ref.as_ref())),
        );
    }
    println!(
        "golden: worst Φ normrel {:.2e}, worst Qd covrel {:.2e} (Van Loan {:.2e})",
        worst.0, worst.1, worst.2
    );
}

#[test]
fn double_double_reference_reproduces_golden() {
    for c in golden() {
        let (phi_r, qd_r) =
            dd::discretize(c.n, &row_major(&mat(&c.F)), &row_major(&mat(&c.W)), c.T);
        let e_phi = normrel(mat_rm(c.n, c.n, &phi_r).as_ref(), mat(&c.Phi).as_ref());
        let e_qd = covrel(mat_rm(c.n, c.n, &qd_r).as_ref(), mat(&c.Qd).as_ref());
        // The golden values are correctly rounded: the reference must agree to rounding.
        assert!(
            e_phi <= 4e-16 && e_qd <= 4e-16,
            "{}: {e_phi:e} {e_qd:e}",
            c.name
        );
    }
}

#[test]
fn hard_cases_match_double_double_reference() {
    for (name, n, f, w, t) in hard_cases() {
        let (phi_r, qd_r) = dd::discretize(n, &f, &w, t);
        let (phi_r, qd_r) = (mat_rm(n, n, &phi_r), mat_rm(n, n, &qd_r));
        let (fm, wm) = (mat_rm(n, n, &f), mat_rm(n, n, &w));
        // Through the model: G = I, Q = W.
        let m = model(
            fm.clone(),
            Mat::identity(n, n),
            wm.clone(),
            Mat::zeros(n, n),
        );
        let dm = step0(&m, t, QdMethod::Exact);
        let s = dm.step(0);
        let e_phi = normrel(s.phi.as_ref(), phi_r.as_ref());
        let e_qd = covrel(s.qd.as_ref(), qd_r.as_ref());
        // expm of the badly scaled 5000 s Schuler step is the one place where Padé rounding
        // shows (the reference implementation reports 1.4e-13 there); elsewhere 1e-14.
        let phi_bound = if name.ends_with("T5000") {
            2e-13
        } else {
            1e-14
        };
        assert!(e_phi <= phi_bound, "{name}: Φ normrel {e_phi:e}");
        assert!(e_qd <= 1e-13, "{name}: Qd covrel {e_qd:e}");
        let llt = &s.factor * s.factor.transpose();
        assert!(covrel(llt.as_ref(), qd_r.as_ref()) <= 1e-13, "{name}: L Lᵀ");
        let vl = covrel(
            van_loan_qd(fm.as_ref(), wm.as_ref(), t).as_ref(),
            qd_r.as_ref(),
        );
        println!(
            "{name:24} Φ {e_phi:.2e}  Qd {e_qd:.2e}  (Van Loan Qd {vl:.2e})  {:?}",
            dm.report().paths
        );
    }
}

#[test]
fn van_loan_loses_everything_on_stiff_nonnormal_f() {
    // Why the exact path is the doubling one: e^{−FT} ~ e^{50} enters Φ·Υ₁₂ (docs/models.md §2.2).
    let (name, n, f, w, t) = hard_cases().into_iter().next().unwrap();
    assert_eq!(name, "stiff_mixed3_T1");
    let (_, qd_r) = dd::discretize(n, &f, &w, t);
    let qd_r = mat_rm(n, n, &qd_r);
    let (fm, wm) = (mat_rm(n, n, &f), mat_rm(n, n, &w));
    let vl = van_loan_qd(fm.as_ref(), wm.as_ref(), t);
    let (_, auto, path) = exact_qd(fm.as_ref(), wm.as_ref(), t, ExactChoice::Auto);
    assert!(covrel(vl.as_ref(), qd_r.as_ref()) > 1e-3);
    assert!(covrel(auto.as_ref(), qd_r.as_ref()) < 1e-13);
    assert!(matches!(path, ExactPath::Doubling { levels } if levels > 0));
}

// ------------------------------------------------------------------------------------------------
// Closed forms
// ------------------------------------------------------------------------------------------------

#[test]
fn book_examples_4_21_to_4_23() {
    let f = mat(&[vec![0.0, 1.0], vec![0.0, 0.0]]);
    let g = mat(&[vec![0.0], vec![1.0]]);
    let m = model(f, g, mat(&[vec![0.01]]), Mat::zeros(2, 2));
    let exact = step0(&m, 1.0, QdMethod::Exact);
    let s = exact.step(0);
    assert_eq!(row_major(&s.phi), vec![1.0, 1.0, 0.0, 1.0]);
    let want = mat(&[vec![1.0 / 3.0, 0.5], vec![0.5, 1.0]]) * faer::Scale(1e-2);
    assert!(covrel(s.qd.as_ref(), want.as_ref()) <= 2e-16);
    // The crude form (4.111) is diag(0, 1e-2): it misses the position variance and the
    // correlation entirely.
    let crude = step0(&m, 1.0, QdMethod::FirstOrder);
    assert_eq!(row_major(&crude.step(0).qd), vec![0.0, 0.0, 0.0, 0.01]);
    assert!(covrel(crude.step(0).qd.as_ref(), want.as_ref()) > 0.5);
    assert_eq!(crude.report().method, QdMethod::FirstOrder);
    // The 4th-order Taylor form (4.119) is exact for a chain of two integrators (2c − 1 = 3).
    let taylor = step0(&m, 1.0, QdMethod::Taylor);
    assert!(covrel(taylor.step(0).qd.as_ref(), want.as_ref()) <= 2e-16);
    // The free functions agree.
    let w = mat(&[vec![0.0, 0.0], vec![0.0, 0.01]]);
    assert_eq!(
        row_major(&first_order_qd(w.as_ref(), 1.0)),
        vec![0.0, 0.0, 0.0, 0.01]
    );
    let fm = mat(&[vec![0.0, 1.0], vec![0.0, 0.0]]);
    assert!(
        covrel(
            taylor_qd(fm.as_ref(), w.as_ref(), 1.0).as_ref(),
            want.as_ref()
        ) <= 2e-16
    );
}

#[test]
fn example_4_20_block_triangular_phi() {
    // Position, velocity and a first-order Gauss–Markov acceleration: F = [[0,1,0],[0,0,1],[0,0,−β]]
    // is block upper-triangular and Φ has the closed form (4.105–4.106)
    // Φ = [[1, T, (βT − 1 + e^{−βT})/β²], [0, 1, (1 − e^{−βT})/β], [0, 0, e^{−βT}]].
    for &(beta, t) in &[
        (0.5, 0.1),
        (0.5, 1.0),
        (0.5, 3.0),
        (0.05, 20.0),
        (2.0, 30.0),
    ] {
        let f = mat(&[
            vec![0.0, 1.0, 0.0],
            vec![0.0, 0.0, 1.0],
            vec![0.0, 0.0, -beta],
        ]);
        let e = (-beta * t).exp();
        let want = mat(&[
            vec![1.0, t, (beta * t - 1.0 + e) / (beta * beta)],
            vec![0.0, 1.0, -(-beta * t).exp_m1() / beta],
            vec![0.0, 0.0, e],
        ]);
        let got = expm((&f * faer::Scale(t)).as_ref());
        assert!(
            normrel(got.as_ref(), want.as_ref()) <= 1e-14,
            "β = {beta}, T = {t}"
        );
        assert_eq!(got[(1, 0)], 0.0);
        assert_eq!(got[(2, 0)], 0.0);
        assert_eq!(got[(2, 1)], 0.0);
    }
    // General 2×2 block triangle [[a, c], [0, b]]: Φ₁₂ = c (e^{bT} − e^{aT})/(b − a).
    for &(a, b, c) in &[
        (-1.0, 0.5, 2.0),
        (-50.0, 0.1, 30.0),
        (0.3, 0.3, -1.5),
        (-2.0, -2.0 + 1e-9, 1.0),
    ] {
        let t = 1.0;
        let f = mat(&[vec![a, c], vec![0.0, b]]);
        let phi12 = if a == b {
            c * t * (a * t).exp()
        } else {
            // c e^{(a+b)T/2} · 2 sinh((b−a)T/2)/(b − a), stable for b ≈ a.
            let hd = 0.5 * (b - a) * t;
            c * t * (0.5 * (a + b) * t).exp() * (hd.sinh() / hd)
        };
        let want = mat(&[vec![(a * t).exp(), phi12], vec![0.0, (b * t).exp()]]);
        let got = expm((&f * faer::Scale(t)).as_ref());
        assert!(
            normrel(got.as_ref(), want.as_ref()) <= 1e-15,
            "a = {a}, b = {b}"
        );
    }
}

#[test]
fn building_block_closed_forms() {
    // Random walk: Qd = q T.
    for &t in &[0.01, 1.0, 1e4] {
        let m = model(
            mat(&[vec![0.0]]),
            mat(&[vec![1.0]]),
            mat(&[vec![0.3]]),
            mat(&[vec![0.0]]),
        );
        let s = step0(&m, t, QdMethod::Exact);
        assert_eq!(s.step(0).phi[(0, 0)], 1.0);
        assert!((s.step(0).qd[(0, 0)] / (0.3 * t) - 1.0).abs() <= 2e-16);
    }
    // First-order Gauss–Markov: Qd = Q/(2β)(1 − e^{−2βT}), Φ = e^{−βT}, up to ‖FT‖ = 500.
    for &(tau, t) in &[(60.0, 0.01), (60.0, 1.0), (60.0, 600.0), (2.0, 1000.0)] {
        let beta = 1.0 / tau;
        let q = 2.0 * beta * 0.25;
        let m = model(
            mat(&[vec![-beta]]),
            mat(&[vec![1.0]]),
            mat(&[vec![q]]),
            mat(&[vec![0.0]]),
        );
        let s = step0(&m, t, QdMethod::Exact);
        let want_qd = -q / (2.0 * beta) * (-2.0 * beta * t).exp_m1();
        assert!((s.step(0).phi[(0, 0)] / (-beta * t).exp() - 1.0).abs() <= 2.3e-16);
        assert!(
            (s.step(0).qd[(0, 0)] / want_qd - 1.0).abs() <= 1e-15,
            "τ {tau} T {t}"
        );
    }
    // Double integrator: q [[T³/3, T²/2], [T²/2, T]] from T = 1e-3 to 1e3.
    for &t in &[1e-3, 0.7, 100.0, 1e3] {
        let f = mat(&[vec![0.0, 1.0], vec![0.0, 0.0]]);
        let m = model(
            f,
            mat(&[vec![0.0], vec![1.0]]),
            mat(&[vec![2.0]]),
            Mat::zeros(2, 2),
        );
        let s = step0(&m, t, QdMethod::Exact);
        let want =
            mat(&[vec![t * t * t / 3.0, t * t / 2.0], vec![t * t / 2.0, t]]) * faer::Scale(2.0);
        assert!(
            covrel(s.step(0).qd.as_ref(), want.as_ref()) <= 1e-15,
            "T {t}"
        );
    }
}

#[test]
fn taylor_qd_misses_gyro_to_position_term_of_the_ins_at_60s() {
    // Gyro-dominated navigation grade noise: VRW 0.05 m/s/√hr, ARW 0.3 deg/√hr.
    let q_a = (0.05f64 / 60.0).powi(2);
    let q_g = (0.3f64 / 60.0 * std::f64::consts::PI / 180.0).powi(2);
    let g = mat(&[vec![0.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]]);
    let m = model(schuler_f(), g, diag(&[q_a, q_g]), Mat::zeros(3, 3));
    let t = 60.0;
    let exact = step0(&m, t, QdMethod::Exact);
    let taylor = step0(&m, t, QdMethod::Taylor);
    let xx = exact.step(0).qd[(0, 0)];
    // Leading terms: q_a T³/3 + g² q_g T⁵/20 (Schuler corrections are O(ω²T²) ≈ 6e-3).
    let lead = q_a * t.powi(3) / 3.0 + 9.81f64.powi(2) * q_g * t.powi(5) / 20.0;
    assert!(
        (xx / lead - 1.0).abs() < 0.01,
        "exact {xx:e} vs leading {lead:e}"
    );
    let xx_taylor = taylor.step(0).qd[(0, 0)];
    let rel = (xx_taylor - xx).abs() / xx;
    assert!(rel > 0.99, "Taylor position variance is only {rel:.3} off");
    // A chain of three integrators needs order 2·3 − 1 = 5: the 4th-order form gives 0 for the
    // position variance where the truth is q T⁵/20.
    let f3 = mat(&[
        vec![0.0, 1.0, 0.0],
        vec![0.0, 0.0, 1.0],
        vec![0.0, 0.0, 0.0],
    ]);
    let w3 = diag(&[0.0, 0.0, 1.0]);
    let tq = taylor_qd(f3.as_ref(), w3.as_ref(), 2.0);
    let (_, eq, _) = exact_qd(f3.as_ref(), w3.as_ref(), 2.0, ExactChoice::Auto);
    assert_eq!(tq[(0, 0)], 0.0);
    assert!((eq[(0, 0)] / (32.0 / 20.0) - 1.0).abs() <= 1e-15);
}

#[test]
fn taylor_indefinite_qd_is_reported_and_sampled_from_its_positive_part() {
    // GM with βT = 10: the truncated series 1 − βT + (2/3)(βT)² − (1/3)(βT)³ is negative.
    let m = model(
        mat(&[vec![-10.0]]),
        mat(&[vec![1.0]]),
        mat(&[vec![1.0]]),
        mat(&[vec![0.0]]),
    );
    let dm = step0(&m, 1.0, QdMethod::Taylor);
    assert!(dm.step(0).qd[(0, 0)] < 0.0);
    assert_eq!(dm.step(0).factor[(0, 0)], 0.0);
    assert!(
        dm.report().description.contains("positive part"),
        "{}",
        dm.report().description
    );
}

// ------------------------------------------------------------------------------------------------
// Structural zeros and the PSD factor
// ------------------------------------------------------------------------------------------------

#[test]
fn structural_zeros_are_exact() {
    // Example 4.16: [x, v, φ, b_a] with an undriven accelerometer bias.
    let f = mat(&[
        vec![0.0, 1.0, 0.0, 0.0],
        vec![0.0, 0.0, -9.81, 1.0],
        vec![0.0, 1.0 / 6.378e6, 0.0, 0.0],
        vec![0.0; 4],
    ]);
    let g = mat(&[
        vec![0.0, 0.0],
        vec![1.0, 0.0],
        vec![0.0, 1.0],
        vec![0.0, 0.0],
    ]);
    let m = model(
        f,
        g,
        diag(&[2.5e-5, 8.5e-10]),
        diag(&[1.0, 0.01, 1e-6, 0.0]),
    );
    for &t in &[1.0, 60.0, 600.0] {
        let s = step0(&m, t, QdMethod::Exact);
        let st = s.step(0);
        for j in 0..4 {
            assert_eq!(st.qd[(3, j)], 0.0);
            assert_eq!(st.qd[(j, 3)], 0.0);
            assert_eq!(st.factor[(3, j)], 0.0);
        }
        for j in 0..3 {
            assert_eq!(st.phi[(3, j)], 0.0);
        }
        assert_eq!(st.phi[(3, 3)], 1.0);
        assert!(st.qd[(0, 2)] != 0.0);
    }
    // Dense 10×10 with three undriven random constants (states 7..9) feeding the rest.
    let mut rng = Lcg::new(11);
    let n = 10;
    let mut f = Mat::<f64>::zeros(n, n);
    for i in 0..7 {
        for j in 0..n {
            f[(i, j)] = rng.next();
        }
        f[(i, i)] -= 2.0;
    }
    let mut g = Mat::<f64>::zeros(n, 2);
    for i in 0..7 {
        g[(i, 0)] = rng.next();
        g[(i, 1)] = rng.next();
    }
    let m = model(f.clone(), g, Mat::identity(2, 2), Mat::zeros(n, n));
    let s = step0(&m, 1.5, QdMethod::Exact);
    let st = s.step(0);
    for i in 7..n {
        for j in 0..n {
            assert_eq!(st.qd[(i, j)], 0.0);
            assert_eq!(st.qd[(j, i)], 0.0);
            assert_eq!(st.factor[(i, j)], 0.0);
        }
    }
    for i in 0..7 {
        for j in 0..7 {
            assert!(st.qd[(i, j)] != 0.0);
        }
    }
    // The structure itself: nothing reaches the constants; they reach everything.
    let structure = Structure::of_model(&m);
    assert!(!structure.phi_nonzero(8, 0) && structure.phi_nonzero(0, 8));
    assert!(!structure.qd_nonzero(8, 8) && structure.qd_nonzero(0, 6));
    let pat = structure.covariance_pattern(diag(&[0.0; 10]).as_ref());
    assert!(!pat[8 * n + 8] && pat[0]);
}

#[test]
fn structure_of_an_integrator_chain() {
    // w → s2 → s1 → s0, s3 isolated with P0 ≠ 0.
    let f = mat(&[
        vec![0.0, 1.0, 0.0, 0.0],
        vec![0.0, 0.0, 1.0, 0.0],
        vec![0.0, 0.0, 0.0, 0.0],
        vec![0.0, 0.0, 0.0, -1.0],
    ]);
    let w = diag(&[0.0, 0.0, 1.0, 0.0]);
    let s = Structure::new(4, |i, k| f[(i, k)] != 0.0, w.as_ref());
    assert!(s.phi_nonzero(0, 2) && !s.phi_nonzero(2, 0) && !s.phi_nonzero(0, 3));
    for i in 0..3 {
        for j in 0..3 {
            assert!(s.qd_nonzero(i, j));
        }
        assert!(!s.qd_nonzero(i, 3));
    }
    let p = s.covariance_pattern(diag(&[0.0, 0.0, 0.0, 1.0]).as_ref());
    assert!(p[3 * 4 + 3] && !p[3 * 4] && p[0]);
}

#[test]
fn psd_factor_of_rank_deficient_10x10() {
    let (_, n, f, w, t) = hard_cases()
        .into_iter()
        .find(|c| c.0 == "rank4_dense10_T2")
        .unwrap();
    let (_, qd_r) = dd::discretize(n, &f, &w, t);
    let qd_r = mat_rm(n, n, &qd_r);
    let (_, qd, _) = exact_qd(
        mat_rm(n, n, &f).as_ref(),
        mat_rm(n, n, &w).as_ref(),
        t,
        ExactChoice::Auto,
    );
    let l = psd_factor(qd.as_ref()).expect("semi-definite Qd factors");
    let llt = &l * l.transpose();
    assert!(covrel(llt.as_ref(), qd_r.as_ref()) <= 1e-13);
    // Rank 4: the columns past the fourth carry only rounding (columns are in decreasing
    // eigenvalue order).
    for i in 0..n {
        let tail: f64 = (4..n).map(|j| l[(i, j)] * l[(i, j)]).sum();
        assert!(tail <= 1e-13 * qd[(i, i)], "row {i}: {tail:e}");
    }
    // Plain Cholesky would be the wrong tool here; the indefinite case is an error.
    let mut bad = qd.clone();
    bad[(0, 0)] *= -1.0;
    assert!(psd_factor(bad.as_ref()).is_err());
}

// ------------------------------------------------------------------------------------------------
// Known input
// ------------------------------------------------------------------------------------------------

#[test]
fn input_gamma_closed_forms() {
    let t = 0.5;
    let f = mat(&[vec![0.0, 1.0], vec![0.0, 0.0]]);
    let b = mat(&[vec![0.0], vec![1.0]]);
    let gm = input_gamma(f.as_ref(), b.as_ref(), t);
    assert!((gm[(0, 0)] - t * t / 2.0).abs() <= 1e-17 && (gm[(1, 0)] - t).abs() <= 1e-16);
    // A huge B is scaled exactly.
    let big = input_gamma(f.as_ref(), (&b * faer::Scale(1e12)).as_ref(), t);
    assert!((big[(0, 0)] / (1e12 * t * t / 2.0) - 1.0).abs() <= 2e-16);
    // Gauss–Markov: b (1 − e^{−βT})/β, and e^{Ft} ≠ I only where reachable.
    let beta = 3.0;
    let g1 = input_gamma(mat(&[vec![-beta]]).as_ref(), mat(&[vec![2.0]]).as_ref(), t);
    assert!((g1[(0, 0)] / (-2.0 * (-beta * t).exp_m1() / beta) - 1.0).abs() <= 2e-16);
    let f2 = mat(&[vec![-1.0, 0.0], vec![0.0, -2.0]]);
    let g2 = input_gamma(f2.as_ref(), mat(&[vec![1.0], vec![0.0]]).as_ref(), t);
    assert_eq!(g2[(1, 0)], 0.0);
}

#[test]
fn known_input_is_held_at_the_evaluation_points() {
    let f = mat(&[vec![0.0, 1.0], vec![0.0, -0.2]]);
    let b = mat(&[vec![0.0], vec![1.0]]);
    let u = Profile::Sinusoid {
        amplitude: 1.5,
        frequency_hz: 0.1,
        phase_rad: 0.3,
        offset: 0.2,
    };
    let mut p = parts(
        f.clone(),
        mat(&[vec![0.0], vec![1.0]]),
        mat(&[vec![0.1]]),
        Mat::zeros(2, 2),
    );
    p.input = Some(KnownInput {
        b: b.clone(),
        u: vec![u.clone()],
        names: vec!["a_cmd".into()],
    });
    let m = LinearModel::new(p).unwrap();
    let dt = 0.5;
    for &(eval, subs) in &[
        (Evaluate::Left, 1),
        (Evaluate::Midpoint, 1),
        (Evaluate::Left, 4),
        (Evaluate::Midpoint, 3),
    ] {
        let grid = TimeGrid::new(dt, 5.0, eval, subs).unwrap();
        let dm = DiscreteModel::new(&m, &grid, QdMethod::Exact).unwrap();
        assert!(dm.is_constant());
        let h = dt / subs as f64;
        let off = if eval == Evaluate::Midpoint { 0.5 } else { 0.0 };
        let phi_h = expm((&f * faer::Scale(h)).as_ref());
        let gam_h = input_gamma(f.as_ref(), b.as_ref(), h);
        for k in 0..grid.steps() {
            let mut g = [0.0, 0.0];
            for i in 0..subs {
                let ui = u.eval(grid.time(k) + (i as f64 + off) * h);
                let prev = g;
                for r in 0..2 {
                    g[r] = phi_h[(r, 0)] * prev[0] + phi_h[(r, 1)] * prev[1] + gam_h[(r, 0)] * ui;
                }
            }
            let got = dm.input(k).unwrap();
            for r in 0..2 {
                assert!(
                    (got[r] - g[r]).abs() <= 1e-15 * g[r].abs().max(1e-3),
                    "{eval:?} {subs} k {k}"
                );
            }
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Time-varying F
// ------------------------------------------------------------------------------------------------

#[test]
fn constant_profile_time_varying_path_matches_lti() {
    let f0 = schuler_f();
    let g = mat(&[vec![0.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]]);
    let q = diag(&[2.5e-5, 8.5e-10]);
    let mut p = parts(f0.clone(), g.clone(), q.clone(), Mat::zeros(3, 3));
    p.f_varying = vec![VaryingEntry {
        row: 1,
        col: 2,
        scale: 1.0,
        profile: Profile::Constant(0.0),
    }];
    let tv = LinearModel::new(p).unwrap();
    let lti = model(f0, g, q, Mat::zeros(3, 3));
    let grid = TimeGrid::new(10.0, 30.0, Evaluate::Midpoint, 4).unwrap();
    let a = DiscreteModel::new(&tv, &grid, QdMethod::Exact).unwrap();
    let b = DiscreteModel::new(&lti, &grid, QdMethod::Exact).unwrap();
    assert!(!a.is_constant() && b.is_constant());
    assert!(a.report().description.contains("4 substeps"));
    for k in 0..3 {
        assert!(normrel(a.step(k).phi.as_ref(), b.step(k).phi.as_ref()) <= 1e-14);
        assert!(covrel(a.step(k).qd.as_ref(), b.step(k).qd.as_ref()) <= 1e-13);
    }
}

#[test]
fn time_varying_step_is_the_chain_of_its_substeps() {
    let m = example_4_18();
    let grid = TimeGrid::new(0.5, 2.0, Evaluate::Midpoint, 3).unwrap();
    let dm = DiscreteModel::new(&m, &grid, QdMethod::Exact).unwrap();
    assert_eq!(dm.n_steps(), 4);
    let w = m.gqgt();
    let h = 0.5 / 3.0;
    for k in 0..4 {
        let mut phi = Mat::<f64>::identity(5, 5);
        let mut qd = Mat::<f64>::zeros(5, 5);
        for i in 0..3 {
            let f = m.f_at(grid.time(k) + (i as f64 + 0.5) * h);
            let (p_i, q_i, _) = exact_qd(f.as_ref(), w.as_ref(), h, ExactChoice::Auto);
            qd = &p_i * &qd * p_i.transpose() + q_i;
            phi = &p_i * &phi;
        }
        assert!(normrel(dm.step(k).phi.as_ref(), phi.as_ref()) <= 1e-15);
        assert!(covrel(dm.step(k).qd.as_ref(), qd.as_ref()) <= 1e-14);
        // δk, δb_a are undriven: exact zero rows.
        assert_eq!(dm.step(k).qd[(2, 2)], 0.0);
        assert_eq!(dm.step(k).qd[(1, 2)], 0.0);
    }
}

/// Errors of step k = 3 (t ∈ [3, 4] s, T = 1) with m sub-steps against m = 4096 midpoint
/// sub-steps: (Φ normrel, Qd covrel, P₄ covrel with P₃ = P0).
fn tv_errors(m: &LinearModel, eval: Evaluate, ms: &[usize]) -> Vec<(f64, f64, f64)> {
    let step = |eval, subs| {
        let grid = TimeGrid::new(1.0, 5.0, eval, subs).unwrap();
        let dm = DiscreteModel::new(m, &grid, QdMethod::Exact).unwrap();
        let s = dm.step(3).clone();
        let p = &s.phi * m.p0() * s.phi.transpose() + &s.qd;
        (s, p)
    };
    let (reference, p_ref) = step(Evaluate::Midpoint, 4096);
    ms.iter()
        .map(|&subs| {
            let (s, p) = step(eval, subs);
            (
                normrel(s.phi.as_ref(), reference.phi.as_ref()),
                covrel(s.qd.as_ref(), reference.qd.as_ref()),
                covrel(p.as_ref(), p_ref.as_ref()),
            )
        })
        .collect()
}

/// A damped oscillator with time-varying stiffness ω²(t) = 1 + 0.5 sin(2π t/20)·4: F(t) acts on
/// the driven states, so Qd (not only Φ) depends on the evaluation rule.
fn varying_oscillator() -> LinearModel {
    let f = mat(&[vec![0.0, 1.0], vec![-1.0, -0.4]]);
    let mut p = parts(
        f,
        mat(&[vec![0.0], vec![1.0]]),
        mat(&[vec![0.5]]),
        diag(&[1.0, 0.5]),
    );
    p.f_varying = vec![VaryingEntry {
        row: 1,
        col: 0,
        scale: -0.5,
        profile: Profile::Sinusoid {
            amplitude: 2.0,
            frequency_hz: 1.0 / 20.0,
            phase_rad: 0.0,
            offset: 0.0,
        },
    }];
    LinearModel::new(p).unwrap()
}

#[test]
fn time_varying_convergence_order_left_and_midpoint() {
    // Halving h halves the left-point error (O(h)) and quarters the midpoint error (O(h²)).
    let ms = [4, 8, 16, 32, 64];
    for (eval, order) in [(Evaluate::Left, 2.0), (Evaluate::Midpoint, 4.0)] {
        let ex = tv_errors(&example_4_18(), eval, &ms);
        let osc = tv_errors(&varying_oscillator(), eval, &ms);
        for i in 0..ms.len() - 1 {
            let ratios = [
                ("4.18 Φ", ex[i].0 / ex[i + 1].0),
                ("4.18 P", ex[i].2 / ex[i + 1].2),
                ("osc Φ", osc[i].0 / osc[i + 1].0),
                ("osc Qd", osc[i].1 / osc[i + 1].1),
            ];
            for (what, r) in ratios {
                println!(
                    "{eval:?} m = {} → {}: {what} ratio {r:.3}",
                    ms[i],
                    ms[i + 1]
                );
                assert!((r / order - 1.0).abs() < 0.1, "{eval:?} {what} ratio {r}");
            }
        }
    }
    // In Example 4.18, δk carries no noise, so a(t) does not enter Qd at all: the evaluation
    // rule and the number of sub-steps change Qd only by rounding.
    let m = example_4_18();
    let qd_of = |eval, subs| {
        let grid = TimeGrid::new(1.0, 5.0, eval, subs).unwrap();
        DiscreteModel::new(&m, &grid, QdMethod::Exact)
            .unwrap()
            .step(3)
            .qd
            .clone()
    };
    let (a, b) = (qd_of(Evaluate::Left, 1), qd_of(Evaluate::Midpoint, 64));
    assert!(covrel(a.as_ref(), b.as_ref()) < 1e-14);
}

// ------------------------------------------------------------------------------------------------
// Reports and failures
// ------------------------------------------------------------------------------------------------

#[test]
fn report_names_the_path() {
    let g = mat(&[vec![0.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]]);
    let m = model(schuler_f(), g, diag(&[2.5e-5, 8.5e-10]), Mat::zeros(3, 3));
    let dm = step0(&m, 5000.0, QdMethod::Exact);
    let [ExactPath::Doubling { levels }] = dm.report().paths[..] else {
        panic!("{:?}", dm.report().paths)
    };
    assert!(levels > 0);
    assert!(
        dm.report().description.contains("doublings"),
        "{}",
        dm.report().description
    );
    let small = step0(&m, 0.01, QdMethod::Exact);
    assert_eq!(
        small.report().paths,
        vec![ExactPath::Doubling { levels: 0 }]
    );
    assert!(step0(&m, 1.0, QdMethod::Taylor).report().paths.is_empty());
}

#[test]
fn overflowing_step_is_a_numerical_error() {
    let m = model(
        mat(&[vec![800.0]]),
        mat(&[vec![1.0]]),
        mat(&[vec![1.0]]),
        mat(&[vec![0.0]]),
    );
    let e = DiscreteModel::new(&m, &lti_grid(1.0, 1), QdMethod::Exact).unwrap_err();
    assert!(e.reason.contains("not finite"), "{e}");
}

#[test]
fn golden_example_4_18_steps_through_the_time_varying_path() {
    // The golden ex4_18 cases are steps k = 0, 1 of F(t) with a(t) = 2 sin(2π t/20) held at the
    // left end, T = 1: build the time-varying model and compare its steps.
    let cases: Vec<Case> = golden()
        .into_iter()
        .filter(|c| c.name.starts_with("ex4_18_step"))
        .collect();
    assert_eq!(cases.len(), 2);
    let mut f0 = mat(&cases[0].F);
    f0[(1, 2)] = 0.0;
    let mut p = parts(f0, mat(&cases[0].G), mat(&cases[0].Q), Mat::zeros(5, 5));
    p.f_varying = vec![VaryingEntry {
        row: 1,
        col: 2,
        scale: 1.0,
        profile: Profile::Sinusoid {
            amplitude: 2.0,
            frequency_hz: 1.0 / 20.0,
            phase_rad: 0.0,
            offset: 0.0,
        },
    }];
    let m = LinearModel::new(p).unwrap();
    let grid = TimeGrid::new(1.0, 2.0, Evaluate::Left, 1).unwrap();
    let dm = DiscreteModel::new(&m, &grid, QdMethod::Exact).unwrap();
    assert!(!dm.is_constant());
    for (k, c) in cases.iter().enumerate() {
        assert!(normrel(m.f_at(grid.time(k)).as_ref(), mat(&c.F).as_ref()) <= 2e-16);
        let s = dm.step(k);
        assert!(
            normrel(s.phi.as_ref(), mat(&c.Phi).as_ref()) <= 1e-14,
            "{}",
            c.name
        );
        assert!(
            covrel(s.qd.as_ref(), mat(&c.Qd).as_ref()) <= 1e-12,
            "{}",
            c.name
        );
        assert_eq!(zero_abs(s.qd.as_ref(), mat(&c.Qd).as_ref()), 0.0);
        assert_eq!(zero_abs(s.phi.as_ref(), mat(&c.Phi).as_ref()), 0.0);
    }
}

// ------------------------------------------------------------------------------------------------
// Parallel time-varying discretization: bit for bit the serial one
// ------------------------------------------------------------------------------------------------

/// `DiscreteModel::new` on a rayon pool of `threads` threads.
fn discretize_on(
    threads: usize,
    m: &LinearModel,
    grid: &TimeGrid,
    method: QdMethod,
) -> DiscreteModel {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| DiscreteModel::new(m, grid, method).unwrap())
}

fn assert_bits_equal(a: &Mat<f64>, b: &Mat<f64>, what: &str) {
    assert_eq!((a.nrows(), a.ncols()), (b.nrows(), b.ncols()), "{what}");
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            assert_eq!(
                a[(i, j)].to_bits(),
                b[(i, j)].to_bits(),
                "{what} [{i}][{j}]: {:e} vs {:e}",
                a[(i, j)],
                b[(i, j)]
            );
        }
    }
}

#[test]
fn parallel_time_varying_discretization_is_bit_identical_to_serial() {
    use truthsim::scenario::Scenario;
    let s = Scenario::load("ex4_18_ins_1d").unwrap();
    assert!(s.model.is_time_varying());
    // 3 midpoint sub-steps, 1 500 steps (many rayon tasks), and the scenario's own grid cut short.
    let grids = [
        TimeGrid::new(0.01, 15.0, Evaluate::Midpoint, 3).unwrap(),
        TimeGrid::new(0.01, 10.0, Evaluate::Left, 1).unwrap(),
    ];
    for grid in &grids {
        for method in [QdMethod::Exact, QdMethod::Taylor, QdMethod::FirstOrder] {
            let serial = discretize_on(1, &s.model, grid, method);
            for threads in [2, 4] {
                let par = discretize_on(threads, &s.model, grid, method);
                assert_eq!(
                    par.report(),
                    serial.report(),
                    "{threads} threads, {method:?}"
                );
                assert_eq!(par.n_steps(), serial.n_steps());
                for k in 0..serial.n_steps() {
                    let (a, b) = (par.step(k), serial.step(k));
                    let what = format!("{threads} threads, {method:?}, step {k}");
                    assert_bits_equal(&a.phi, &b.phi, &format!("Φ {what}"));
                    assert_bits_equal(&a.qd, &b.qd, &format!("Qd {what}"));
                    assert_bits_equal(&a.factor, &b.factor, &format!("L {what}"));
                }
            }
        }
    }
}

/// F(t) = ramp: Φ or Qd overflows from some step on; every pool reports the same, first, failing
/// step.
#[test]
fn parallel_time_varying_discretization_reports_the_first_error() {
    let mut p = parts(
        mat(&[vec![0.0, 1.0], vec![0.0, 0.0]]),
        mat(&[vec![0.0], vec![1.0]]),
        diag(&[1.0]),
        Mat::zeros(2, 2),
    );
    p.f_varying = vec![VaryingEntry {
        row: 0,
        col: 0,
        scale: 1.0,
        profile: Profile::Table {
            t_s: vec![0.0, 1000.0],
            value: vec![0.0, 1e4],
        },
    }];
    let m = LinearModel::new(p).unwrap();
    let grid = TimeGrid::new(1.0, 1000.0, Evaluate::Left, 1).unwrap();
    let errors: Vec<String> = [1, 2, 4]
        .iter()
        .map(|&threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| DiscreteModel::new(&m, &grid, QdMethod::Exact))
                .expect_err("Φ overflows")
                .to_string()
        })
        .collect();
    assert!(errors.iter().all(|e| *e == errors[0]), "{errors:?}");
    // It is the first failing step: the grid that stops just before it discretizes.
    let k: usize = errors[0]
        .split("discretization step ")
        .nth(1)
        .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|d| d.parse().ok())
        .unwrap_or_else(|| panic!("no step in {}", errors[0]));
    assert!(k > 1 && k < 1000, "{}", errors[0]);
    let before = TimeGrid::new(1.0, k as f64, Evaluate::Left, 1).unwrap();
    assert!(DiscreteModel::new(&m, &before, QdMethod::Exact).is_ok());
}

// ------------------------------------------------------------------------------------------------
// The short-step path of time-varying models against the dense exact path
// ------------------------------------------------------------------------------------------------

/// A time-varying model's steps (the short-step series in a sparse F, with squarings when
/// ‖F h‖₁ is larger, the dense series + doubling beyond) equal, step by step, the exact
/// discretization of F(t_k) held constant (expm and the balanced series + doubling of the LTI
/// path) to a few units of roundoff, with the same structural zeros — on Example 4.18, the
/// 15-state INS model of bench W3, and a model whose steps need squarings and the fallback.
#[test]
fn short_step_path_equals_the_dense_exact_path() {
    use truthsim::scenario::Scenario;
    let mut cases: Vec<(String, LinearModel, TimeGrid)> = Vec::new();
    let s = Scenario::load("ex4_18_ins_1d").unwrap();
    cases.push((
        "ex4_18".into(),
        s.model.clone(),
        TimeGrid::new(0.01, 3.0, Evaluate::Left, 1).unwrap(),
    ));
    let w3 = Scenario::load(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/benches/scenarios/w3_ins15.toml"
    ))
    .unwrap();
    cases.push((
        "w3".into(),
        w3.model.clone(),
        TimeGrid::new(0.01, 2.0, Evaluate::Left, 1).unwrap(),
    ));
    // F(t) = [[−1, a(t)], [0, −2]] with a(t) sweeping 0 … 40 over h = 0.1: ‖F h‖₁ from 0.2 to
    // 4.2 (squarings), then a step of 1 s (‖F h‖₁ up to 42: the dense fallback).
    let mut p = parts(
        mat(&[vec![-1.0, 0.0], vec![0.0, -2.0]]),
        mat(&[vec![1.0, 0.0], vec![0.3, 1.0]]),
        diag(&[0.5, 2.0]),
        diag(&[1.0, 1.0]),
    );
    p.f_varying = vec![VaryingEntry {
        row: 0,
        col: 1,
        scale: 1.0,
        profile: Profile::Table {
            t_s: vec![0.0, 4.0],
            value: vec![0.0, 40.0],
        },
    }];
    let sweep = LinearModel::new(p).unwrap();
    cases.push((
        "sweep h=0.1".into(),
        sweep.clone(),
        TimeGrid::new(0.1, 4.0, Evaluate::Left, 1).unwrap(),
    ));
    cases.push((
        "sweep h=1".into(),
        sweep,
        TimeGrid::new(1.0, 4.0, Evaluate::Left, 1).unwrap(),
    ));
    for (name, m, grid) in &cases {
        let dm = DiscreteModel::new(m, grid, QdMethod::Exact).unwrap();
        let w = m.gqgt();
        let mut worst = (0.0f64, 0.0f64);
        for k in 0..grid.steps() {
            let f = m.f_at(grid.time(k));
            let (phi, qd, _) = exact_qd(f.as_ref(), w.as_ref(), grid.dt_s(), ExactChoice::Doubling);
            let s = dm.step(k);
            let (e_phi, e_qd) = (
                normrel(s.phi.as_ref(), phi.as_ref()),
                covrel(s.qd.as_ref(), qd.as_ref()),
            );
            worst = (worst.0.max(e_phi), worst.1.max(e_qd));
            assert_eq!(
                zero_abs(s.phi.as_ref(), phi.as_ref()),
                0.0,
                "{name} Φ zeros, step {k}"
            );
            assert_eq!(
                zero_abs(s.qd.as_ref(), qd.as_ref()),
                0.0,
                "{name} Qd zeros, step {k}"
            );
        }
        eprintln!(
            "{name}: worst normrel Φ {:.2e}, covrel Qd {:.2e}",
            worst.0, worst.1
        );
        assert!(worst.0 <= 1e-14 && worst.1 <= 1e-13, "{name}: {worst:?}");
    }
}

/// Parallel segments of a time-varying model are bit for bit the same at any thread count and
/// whatever the cut into segments.
#[test]
fn segments_are_bit_identical_across_threads_and_cuts() {
    use truthsim::discrete::Discretizer;
    use truthsim::scenario::Scenario;
    let s = Scenario::load("ex4_18_ins_1d").unwrap();
    let grid = TimeGrid::new(0.01, 12.0, Evaluate::Midpoint, 2).unwrap();
    let d = Discretizer::new(&s.model, &grid, QdMethod::Exact).unwrap();
    let whole = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| d.segment(0, grid.steps()).unwrap().0);
    for threads in [2, 4] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        for cut in [1, 7, 500] {
            let mut k0 = 0;
            while k0 < grid.steps() {
                let k1 = (k0 + cut).min(grid.steps());
                let seg = pool.install(|| d.segment(k0, k1).unwrap().0);
                for k in k0..k1 {
                    let (a, b) = (seg.step(k), whole.step(k));
                    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(a.phi),
                        bits(b.phi),
                        "Φ {k}, {threads} threads, cut {cut}"
                    );
                    assert_eq!(bits(a.qd), bits(b.qd), "Qd {k}");
                    assert_eq!(bits(a.factor), bits(b.factor), "L {k}");
                }
                k0 = k1;
            }
        }
    }
}

/// A double integrator with q = 1 split as G Q Gᵀ = 0.25 plus a varying noise entry that adds
/// `extra(t)` at W[1][1] (and, to exercise the mirror, 0 at W[0][1]).
fn varying_noise_model(extra: Profile) -> LinearModel {
    LinearModel::new(ModelParts {
        states: vec![state("p", "m"), state("v", "m/s")],
        noise_names: vec!["a".into()],
        f: Mat::from_fn(2, 2, |i, j| if i == 0 && j == 1 { 1.0 } else { 0.0 }),
        g: Mat::from_fn(2, 1, |i, _| if i == 1 { 1.0 } else { 0.0 }),
        q: Mat::from_fn(1, 1, |_, _| 0.25),
        p0: Mat::identity(2, 2),
        x0_mean: vec![0.0, 0.0],
        w_varying: vec![
            VaryingEntry {
                row: 1,
                col: 1,
                scale: 1.0,
                profile: extra,
            },
            VaryingEntry {
                row: 0,
                col: 1,
                scale: 0.0,
                profile: Profile::Constant(1.0),
            },
        ],
        ..ModelParts::empty()
    })
    .expect("a valid model")
}

#[test]
fn a_varying_noise_input_is_discretized_at_each_step() {
    // A constant varying part: every step equals the LTI model's with the whole q.
    let lti = LinearModel::new(ModelParts {
        states: vec![state("p", "m"), state("v", "m/s")],
        noise_names: vec!["a".into()],
        f: Mat::from_fn(2, 2, |i, j| if i == 0 && j == 1 { 1.0 } else { 0.0 }),
        g: Mat::from_fn(2, 1, |i, _| if i == 1 { 1.0 } else { 0.0 }),
        q: Mat::from_fn(1, 1, |_, _| 1.0),
        p0: Mat::identity(2, 2),
        x0_mean: vec![0.0, 0.0],
        ..ModelParts::empty()
    })
    .unwrap();
    let tv = varying_noise_model(Profile::Constant(0.75));
    assert!(tv.is_time_varying());
    let grid = TimeGrid::new(0.1, 1.0, Evaluate::Left, 1).unwrap();
    let a = DiscreteModel::new(&lti, &grid, QdMethod::Exact).unwrap();
    let b = DiscreteModel::new(&tv, &grid, QdMethod::Exact).unwrap();
    for k in 0..grid.steps() {
        let (sa, sb) = (a.step(k), b.step(k));
        assert!(
            normrel(sa.phi.as_ref(), sb.phi.as_ref()) < 1e-15,
            "step {k}: Φ"
        );
        assert!(
            normrel(sa.qd.as_ref(), sb.qd.as_ref()) < 1e-14,
            "step {k}: Qd"
        );
    }
    // A varying part q(t) = 0.75 (1 + t): with F held per sub-step, each sub-step's Qd is the
    // LTI Qd of W(t_i); the closed form for the double integrator with intensity w over h is
    // w · [[h³/3, h²/2], [h²/2, h]].
    let ramp = varying_noise_model(Profile::Table {
        t_s: vec![0.0, 1.0],
        value: vec![0.75, 1.5],
    });
    let dm = DiscreteModel::new(&ramp, &grid, QdMethod::Exact).unwrap();
    for k in [0usize, 3, 9] {
        let t = grid.time(k);
        let w = 0.25 + 0.75 * (1.0 + t);
        let h = 0.1f64;
        let want = [w * h.powi(3) / 3.0, w * h * h / 2.0, w * h * h / 2.0, w * h];
        let qd = &dm.step(k).qd;
        for (idx, want) in want.iter().enumerate() {
            let got = qd[(idx / 2, idx % 2)];
            assert!(
                (got - want).abs() <= 1e-14 * want.abs(),
                "step {k} Qd[{idx}]: {got} vs {want}"
            );
        }
    }
    // The analytic propagation sees the same W: P_1 − Φ P_0 Φᵀ is step 0's Qd.
    let an = truthsim::propagate::propagate(&ramp, &grid, &dm);
    let phi = &dm.step(0).phi;
    let pred = phi * &an.cov[0] * phi.transpose();
    let q0 = &an.cov[1] - &pred;
    assert!(normrel(q0.as_ref(), dm.step(0).qd.as_ref()) < 1e-12);
}

fn state(name: &str, unit: &str) -> StateInfo {
    StateInfo {
        name: name.into(),
        unit: unit.into(),
    }
}
