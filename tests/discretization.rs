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
        pub fn abs(self) -> Dd {
            if self.hi < 0.0 { -self } else { self }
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
                .map(|j| (0..n).map(|i| self.a[i * n + j].to_f64().abs()).sum::<f64>())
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

#[test]
fn diagnostics_golden_paths() {
    for c in golden() {
        let f = mat(&c.F);
        let w = mat(&c.W);
        let (phi, qd, path) = exact_qd(f.as_ref(), w.as_ref(), c.T, ExactChoice::Auto);
        let (_, qd_vl, _) = exact_qd(f.as_ref(), w.as_ref(), c.T, ExactChoice::VanLoan);
        let phi_ref = mat(&c.Phi);
        let qd_ref = mat(&c.Qd);

        println!(
            "{:32} n={:2} phi {:9.2e} dbl {:9.2e} vl {:9.2e} zero {:e}/{:e} {:?}",
            c.name,
            c.n,
            normrel(phi.as_ref(), phi_ref.as_ref()),
            covrel(qd.as_ref(), qd_ref.as_ref()),
            covrel(qd_vl.as_ref(), qd_ref.as_ref()),
            zero_abs(qd.as_ref(), qd_ref.as_ref()),
            zero_abs(phi.as_ref(), phi_ref.as_ref()),
            path
        );
        let _ = (&c.G, &c.Q);
    }
}

/// Constructed hard cases (name, n, F row-major, W row-major, T).
pub fn hard_cases() -> Vec<(String, usize, Vec<f64>, Vec<f64>, f64)> {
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
        out.push(("stiff_mixed3_T1".to_string(), 3, row_major(&f), row_major(&w), 1.0));
    }
    // Upper-triangular stiff and unstable, strongly non-normal.
    {
        let f = mat(&[
            vec![-50.0, 30.0, 0.0, 10.0],
            vec![0.0, -10.0, 20.0, 0.0],
            vec![0.0, 0.0, -1.0, 5.0],
            vec![0.0, 0.0, 0.0, 0.2],
        ]);
        let g = mat(&[vec![0.0, 1.0], vec![1.0, 0.0], vec![0.0, 0.0], vec![0.3, 0.2]]);
        let w = gqgt(&g, &mat(&[vec![1.0, 0.0], vec![0.0, 0.25]]));
        out.push(("stiff_unstable_tri4_T1".to_string(), 4, row_major(&f), row_major(&w), 1.0));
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
        out.push(("unstable3_T10".to_string(), 3, row_major(&f), row_major(&w), 10.0));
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
        out.push(("schuler_T5000".to_string(), 3, row_major(&f), row_major(&w), 5000.0));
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
        out.push(("rank4_dense10_T2".to_string(), n, row_major(&f), row_major(&w), 2.0));
    }
    out
}

#[test]
fn diagnostics_hard_paths() {
    for (name, n, f, w, t) in hard_cases() {
        let start = std::time::Instant::now();
        let (phi_r, qd_r) = dd::discretize(n, &f, &w, t);
        let el = start.elapsed();
        let (fm, wm) = (mat_rm(n, n, &f), mat_rm(n, n, &w));
        let (phi, qd, path) = exact_qd(fm.as_ref(), wm.as_ref(), t, ExactChoice::Auto);
        let (_, qd_vl, _) = exact_qd(fm.as_ref(), wm.as_ref(), t, ExactChoice::VanLoan);
        let (phi_r, qd_r) = (mat_rm(n, n, &phi_r), mat_rm(n, n, &qd_r));
        println!(
            "{:24} phi {:9.2e} dbl {:9.2e} vl {:9.2e} {:?} ref {:?}",
            name,
            normrel(phi.as_ref(), phi_r.as_ref()),
            covrel(qd.as_ref(), qd_r.as_ref()),
            covrel(qd_vl.as_ref(), qd_r.as_ref()),
            path,
            el
        );
    }
    // The reference against the golden data.
    for c in golden() {
        let (phi_r, qd_r) = dd::discretize(c.n, &row_major(&mat(&c.F)), &row_major(&mat(&c.W)), c.T);
        println!(
            "ref-vs-golden {:28} phi {:9.2e} qd {:9.2e}",
            c.name,
            normrel(mat_rm(c.n, c.n, &phi_r).as_ref(), mat(&c.Phi).as_ref()),
            covrel(mat_rm(c.n, c.n, &qd_r).as_ref(), mat(&c.Qd).as_ref())
        );
    }
}
