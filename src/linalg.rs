//! Dense linear algebra for the small matrices of truth models (n ≲ 30): the matrix exponential,
//! the positive-semi-definite sampling factor, and the accuracy metrics used by the tests.
//!
//! Owns [`expm`] (Higham 2005 scaling and squaring with Padé approximants up to degree 13, plus
//! exact balancing and a block refinement of the squaring phase), [`psd_factor`] (L Lᵀ = A for a
//! symmetric positive *semi*-definite A), the diagonal balancing used before series expansions,
//! and the metrics [`normrel`], [`covrel`] and [`zero_abs`] of the reference data. It knows
//! nothing about models, time grids or sampling.
//!
//! The public functions take and return faer matrices. Internally the work is done on a plain
//! row-major `Dense` matrix that owns its buffer: no padding, cheap to clone and index, and the
//! products run through faer's matmul on row-major views of it (plain loops up to 4×4, where
//! they are as fast; see `Dense::matmul_into` for the measurements).

use faer::{Mat, MatRef};

use crate::error::NumericalError;

// ------------------------------------------------------------------------------------------------
// Dense: row-major kernels
// ------------------------------------------------------------------------------------------------

/// Largest dimension for which the plain loops beat faer's matmul dispatch (measured).
const SMALL: usize = 4;

/// A row-major dense matrix with the handful of kernels the discretization needs.
///
/// Crate-internal workhorse; convert with [`Dense::from_mat`] / [`Dense::to_mat`] at the API
/// boundary.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Dense {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

impl std::ops::Index<(usize, usize)> for Dense {
    type Output = f64;
    #[inline]
    fn index(&self, (i, j): (usize, usize)) -> &f64 {
        debug_assert!(i < self.rows && j < self.cols);
        &self.data[i * self.cols + j]
    }
}

impl std::ops::IndexMut<(usize, usize)> for Dense {
    #[inline]
    fn index_mut(&mut self, (i, j): (usize, usize)) -> &mut f64 {
        debug_assert!(i < self.rows && j < self.cols);
        &mut self.data[i * self.cols + j]
    }
}

impl Dense {
    pub(crate) fn zeros(rows: usize, cols: usize) -> Self {
        Dense {
            rows,
            cols,
            data: vec![0.0; rows * cols],
        }
    }

    pub(crate) fn identity(n: usize) -> Self {
        let mut a = Dense::zeros(n, n);
        for i in 0..n {
            a.data[i * n + i] = 1.0;
        }
        a
    }

    pub(crate) fn from_fn(rows: usize, cols: usize, f: impl Fn(usize, usize) -> f64) -> Self {
        let mut data = Vec::with_capacity(rows * cols);
        for i in 0..rows {
            for j in 0..cols {
                data.push(f(i, j));
            }
        }
        Dense { rows, cols, data }
    }

    pub(crate) fn from_mat(a: MatRef<'_, f64>) -> Self {
        Dense::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)])
    }

    /// self ← a (same shape), entry by entry, without allocating.
    pub(crate) fn copy_from_mat(&mut self, a: MatRef<'_, f64>) {
        assert!(a.nrows() == self.rows && a.ncols() == self.cols);
        let cols = self.cols;
        for j in 0..cols {
            let col = a.col(j);
            for (i, &v) in col.iter().enumerate() {
                self.data[i * cols + j] = v;
            }
        }
    }

    pub(crate) fn to_mat(&self) -> Mat<f64> {
        Mat::from_fn(self.rows, self.cols, |i, j| self.data[i * self.cols + j])
    }

    pub(crate) fn rows(&self) -> usize {
        self.rows
    }

    pub(crate) fn cols(&self) -> usize {
        self.cols
    }

    pub(crate) fn data(&self) -> &[f64] {
        &self.data
    }

    pub(crate) fn data_mut(&mut self) -> &mut [f64] {
        &mut self.data
    }

    /// The row-major entries.
    pub(crate) fn into_data(self) -> Vec<f64> {
        self.data
    }

    pub(crate) fn is_finite(&self) -> bool {
        self.data.iter().all(|v| v.is_finite())
    }

    /// self ← c·self.
    pub(crate) fn scale(&mut self, c: f64) {
        for v in &mut self.data {
            *v *= c;
        }
    }

    /// self ← self + c·other.
    pub(crate) fn axpy(&mut self, c: f64, other: &Dense) {
        debug_assert!(self.rows == other.rows && self.cols == other.cols);
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a += c * b;
        }
    }

    /// self ← self + c·I.
    pub(crate) fn add_identity(&mut self, c: f64) {
        debug_assert_eq!(self.rows, self.cols);
        let n = self.rows;
        for i in 0..n {
            self.data[i * n + i] += c;
        }
    }

    /// self ← (self + selfᵀ)/2, exactly symmetric afterwards.
    pub(crate) fn symmetrize(&mut self) {
        debug_assert_eq!(self.rows, self.cols);
        let n = self.rows;
        for i in 0..n {
            for j in 0..i {
                let v = 0.5 * (self.data[i * n + j] + self.data[j * n + i]);
                self.data[i * n + j] = v;
                self.data[j * n + i] = v;
            }
        }
    }

    /// Max-column-sum norm ‖A‖₁.
    pub(crate) fn norm1(&self) -> f64 {
        let mut best = 0.0_f64;
        for j in 0..self.cols {
            let mut s = 0.0;
            for i in 0..self.rows {
                s += self.data[i * self.cols + j].abs();
            }
            best = best.max(s);
        }
        best
    }

    /// c ← a·b (c is overwritten; shapes must agree).
    ///
    /// From n = 5 up: faer's matmul on row-major views of the buffers. Its small-size
    /// micro-kernels beat a plain triple loop by 2–10× there (measured, 10×10: ≈0.2 µs vs
    /// ≈0.5 µs; 30×30: ≈2 µs vs ≈25 µs) and the views cost no copies. Up to 4×4 the loop is as
    /// fast or faster (no dispatch). Exact zeros stay exact either way (0·x + 0 = 0, x finite).
    pub(crate) fn matmul_into(c: &mut Dense, a: &Dense, b: &Dense) {
        assert!(a.cols == b.rows && c.rows == a.rows && c.cols == b.cols);
        if a.rows.max(a.cols).max(b.cols) <= SMALL {
            Dense::matmul_loop_into(c, a, b);
            return;
        }
        let av = MatRef::from_row_major_slice(&a.data, a.rows, a.cols);
        let bv = MatRef::from_row_major_slice(&b.data, b.rows, b.cols);
        let cv = faer::MatMut::from_row_major_slice_mut(&mut c.data, c.rows, c.cols);
        faer::linalg::matmul::matmul(cv, faer::Accum::Replace, av, bv, 1.0, faer::Par::Seq);
    }

    /// The plain triple loop (i-k-j order, contiguous inner loop).
    fn matmul_loop_into(c: &mut Dense, a: &Dense, b: &Dense) {
        let (m, k, n) = (a.rows, a.cols, b.cols);
        for i in 0..m {
            let crow = &mut c.data[i * n..(i + 1) * n];
            crow.fill(0.0);
            let arow = &a.data[i * k..(i + 1) * k];
            for (p, &aip) in arow.iter().enumerate() {
                let brow = &b.data[p * n..(p + 1) * n];
                for (cj, &bj) in crow.iter_mut().zip(brow) {
                    *cj += aip * bj;
                }
            }
        }
    }

    pub(crate) fn matmul(a: &Dense, b: &Dense) -> Dense {
        let mut c = Dense::zeros(a.rows, b.cols);
        Dense::matmul_into(&mut c, a, b);
        c
    }

    /// c ← a·bᵀ.
    pub(crate) fn matmul_bt_into(c: &mut Dense, a: &Dense, b: &Dense) {
        assert!(a.cols == b.cols && c.rows == a.rows && c.cols == b.rows);
        if a.rows.max(a.cols).max(b.rows) <= SMALL {
            let (m, k, n) = (a.rows, a.cols, b.rows);
            for i in 0..m {
                let arow = &a.data[i * k..(i + 1) * k];
                for j in 0..n {
                    let brow = &b.data[j * k..(j + 1) * k];
                    c.data[i * n + j] = arow.iter().zip(brow).map(|(x, y)| x * y).sum();
                }
            }
            return;
        }
        let av = MatRef::from_row_major_slice(&a.data, a.rows, a.cols);
        let bv = MatRef::from_row_major_slice(&b.data, b.rows, b.cols).transpose();
        let cv = faer::MatMut::from_row_major_slice_mut(&mut c.data, c.rows, c.cols);
        faer::linalg::matmul::matmul(cv, faer::Accum::Replace, av, bv, 1.0, faer::Par::Seq);
    }

    /// A X Aᵀ for symmetric X, returned exactly symmetric.
    pub(crate) fn sandwich(a: &Dense, x: &Dense) -> Dense {
        let mut ax = Dense::zeros(a.rows, x.cols);
        let mut out = Dense::zeros(a.rows, a.rows);
        Dense::sandwich_into(&mut out, &mut ax, a, x);
        out
    }

    /// out ← A X Aᵀ (exactly symmetric) with `ax` (rows of A × cols of X) as scratch: the same
    /// operations as [`Dense::sandwich`], without allocating.
    pub(crate) fn sandwich_into(out: &mut Dense, ax: &mut Dense, a: &Dense, x: &Dense) {
        Dense::matmul_into(ax, a, x);
        Dense::matmul_bt_into(out, ax, a);
        out.symmetrize();
    }

    /// Solves a·x = b in place of b by Gaussian elimination with partial pivoting.
    /// Returns false when a pivot is exactly zero (a singular).
    pub(crate) fn solve_in_place(mut a: Dense, b: &mut Dense) -> bool {
        let n = a.rows;
        assert!(a.cols == n && b.rows == n);
        let nr = b.cols;
        for col in 0..n {
            let mut piv = col;
            let mut best = a.data[col * n + col].abs();
            for r in col + 1..n {
                let v = a.data[r * n + col].abs();
                if v > best {
                    best = v;
                    piv = r;
                }
            }
            if best == 0.0 || !best.is_finite() {
                return false;
            }
            if piv != col {
                for j in 0..n {
                    a.data.swap(col * n + j, piv * n + j);
                }
                for j in 0..nr {
                    b.data.swap(col * nr + j, piv * nr + j);
                }
            }
            let d = a.data[col * n + col];
            for r in col + 1..n {
                let l = a.data[r * n + col] / d;
                if l == 0.0 {
                    continue;
                }
                a.data[r * n + col] = 0.0;
                for j in col + 1..n {
                    a.data[r * n + j] -= l * a.data[col * n + j];
                }
                for j in 0..nr {
                    b.data[r * nr + j] -= l * b.data[col * nr + j];
                }
            }
        }
        for col in (0..n).rev() {
            let d = a.data[col * n + col];
            for j in 0..nr {
                let mut s = b.data[col * nr + j];
                for p in col + 1..n {
                    s -= a.data[col * n + p] * b.data[p * nr + j];
                }
                b.data[col * nr + j] = s / d;
            }
        }
        true
    }
}

// ------------------------------------------------------------------------------------------------
// Matrix exponential
// ------------------------------------------------------------------------------------------------

/// θ_m of Higham (2005), Table 2.3 (printed there to 16 digits; kept as printed): the largest ‖A‖₁ for which the [m/m] Padé approximant has
/// backward error ≤ 2⁻⁵³ (unit roundoff), m = 3, 5, 7, 9, 13.
#[allow(clippy::excessive_precision)]
const THETA: [(usize, f64); 5] = [
    (3, 1.495_585_217_958_292e-2),
    (5, 2.539_398_330_063_230e-1),
    (7, 9.504_178_996_162_932e-1),
    (9, 2.097_847_961_257_068e0),
    (13, 5.371_920_351_148_152e0),
];

/// Coefficients b_j of the [m/m] Padé numerator p_m(x) = Σ b_j x^j (the denominator is p_m(−x)).
fn pade_coefficients(m: usize) -> &'static [f64] {
    match m {
        3 => &[120.0, 60.0, 12.0, 1.0],
        5 => &[30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0],
        7 => &[
            17_297_280.0,
            8_648_640.0,
            1_995_840.0,
            277_200.0,
            25_200.0,
            1512.0,
            56.0,
            1.0,
        ],
        9 => &[
            17_643_225_600.0,
            8_821_612_800.0,
            2_075_673_600.0,
            302_702_400.0,
            30_270_240.0,
            2_162_160.0,
            110_880.0,
            3960.0,
            90.0,
            1.0,
        ],
        13 => &[
            64_764_752_532_480_000.0,
            32_382_376_266_240_000.0,
            7_771_770_303_897_600.0,
            1_187_353_796_428_800.0,
            129_060_195_264_000.0,
            10_559_470_521_600.0,
            670_442_572_800.0,
            33_522_128_640.0,
            1_323_241_920.0,
            40_840_800.0,
            960_960.0,
            16_380.0,
            182.0,
            1.0,
        ],
        _ => unreachable!("no Padé table for m = {m}"),
    }
}

/// e^A for a square matrix (see [`expm`]). Non-finite input gives a matrix of NaN.
pub(crate) fn expm_dense(a: &Dense) -> Dense {
    let n = a.rows;
    assert_eq!(n, a.cols, "expm needs a square matrix");
    if n == 0 {
        return Dense::zeros(0, 0);
    }
    let norm = a.norm1();
    if !norm.is_finite() {
        return Dense::from_fn(n, n, |_, _| f64::NAN);
    }
    if n == 1 {
        return Dense::from_fn(1, 1, |_, _| a.data[0].exp());
    }
    // Balance by powers of two when that lowers the norm (exact; fewer squarings).
    let d = balance(a);
    let b = Dense::from_fn(n, n, |i, j| a[(i, j)] * d[j] / d[i]);
    if b.norm1() < norm {
        let e = expm_core(&b);
        Dense::from_fn(n, n, |i, j| e[(i, j)] * d[i] / d[j])
    } else {
        expm_core(a)
    }
}

/// Higham 2005 Algorithm 2.3, with the block refinement described at [`Blocks`].
fn expm_core(a: &Dense) -> Dense {
    let n = a.rows;
    let norm = a.norm1();
    if norm == 0.0 {
        return Dense::identity(n);
    }
    // Without squarings the Padé approximant is already accurate to the unit roundoff; the
    // refinement only pays off in the squaring phase.
    for &(m, theta) in &THETA[..4] {
        if norm <= theta {
            return pade_low(a, m);
        }
    }
    let blocks = Blocks::of(a);
    // Smallest s ≥ 0 with ‖A/2^s‖₁ ≤ θ₁₃; dividing by a power of two is exact.
    let theta13 = THETA[4].1;
    let s = (norm / theta13).log2().ceil().max(0.0) as i32;
    let mut scaled = a.clone();
    scaled.scale(2f64.powi(-s));
    let mut r = pade13(&scaled);
    if let Some(b) = &blocks {
        b.refine(&mut r, a, -s);
    }
    let mut tmp = Dense::zeros(n, n);
    for j in (0..s).rev() {
        Dense::matmul_into(&mut tmp, &r, &r);
        std::mem::swap(&mut r, &mut tmp);
        if let Some(b) = &blocks {
            b.refine(&mut r, a, -j);
        }
    }
    r
}

/// The strongly connected components of a reducible matrix, in an order that makes it block
/// upper-triangular, for the squaring-phase refinement.
///
/// # Algorithm
/// Al-Mohy & Higham (SIAM J. Matrix Anal. Appl. 31(3), 2009, Code Fragment 2.1) recompute the
/// diagonal and first superdiagonal of a triangular matrix's exponential exactly after every
/// squaring. This generalizes it to the block-triangular structure truth models have (sensor
/// error blocks feed the navigation block, never the reverse; state augmentation 4.70–4.78):
/// after the Padé step and after every squaring, each diagonal block of e^{2^k A} is replaced by
/// the exponential of its own block, computed with its own (much smaller) scaling — exact as
/// exp(2^k a_ii) for 1×1 blocks — and the coupling entry between two consecutive 1×1 blocks by
/// 2^k a_pq · e^{2^k (a_pp + a_qq)/2} · sinch(2^k (a_qq − a_pp)/2) (no path between them passes
/// through a third state). A fast Gauss–Markov state then no longer forces its many squarings on
/// a slow Schuler block (measured against a double-double reference: Φ of an INS with
/// τ = 0.01 s and 0.05 s sensor states at T = 5000 s went from 1.6e-9 to 1.2e-13; Qd from 5e-12
/// to 6e-16).
///
/// The blocks come from the exact zero pattern of A (the same reachability as
/// `discrete::Structure`), ordered by the size of what they reach: if block X reaches block Y ≠ X,
/// everything Y reaches X reaches too, plus Y's states, so Y comes first.
struct Blocks {
    /// State indices of each block, blocks in block-upper-triangular order.
    blocks: Vec<Vec<usize>>,
}

impl Blocks {
    /// None for an irreducible matrix (one block): nothing to refine.
    fn of(a: &Dense) -> Option<Blocks> {
        let n = a.rows;
        if n < 2 {
            return None;
        }
        // reach[i·n + k]: k reaches i (reflexive–transitive closure of a_ik ≠ 0).
        let mut reach: Vec<bool> = (0..n * n)
            .map(|idx| idx / n == idx % n || a.data[idx] != 0.0)
            .collect();
        for m in 0..n {
            for i in 0..n {
                if reach[i * n + m] {
                    for k in 0..n {
                        if reach[m * n + k] {
                            reach[i * n + k] = true;
                        }
                    }
                }
            }
        }
        let mut assigned = vec![false; n];
        let mut blocks: Vec<(usize, Vec<usize>)> = Vec::new();
        for k in 0..n {
            if assigned[k] {
                continue;
            }
            let members: Vec<usize> = (k..n)
                .filter(|&i| reach[i * n + k] && reach[k * n + i])
                .collect();
            for &i in &members {
                assigned[i] = true;
            }
            let reached = (0..n).filter(|&i| reach[i * n + k]).count();
            blocks.push((reached, members));
        }
        if blocks.len() == 1 {
            return None;
        }
        blocks.sort_by_key(|(reached, members)| (*reached, members[0]));
        Some(Blocks {
            blocks: blocks.into_iter().map(|(_, m)| m).collect(),
        })
    }

    /// Overwrites the diagonal blocks (and 1×1–1×1 couplings) of r with those of e^{2^k A}.
    fn refine(&self, r: &mut Dense, a: &Dense, k: i32) {
        let c = 2f64.powi(k);
        for b in &self.blocks {
            if let [i] = b[..] {
                r[(i, i)] = (c * a[(i, i)]).exp();
            } else {
                let sub = Dense::from_fn(b.len(), b.len(), |p, q| c * a[(b[p], b[q])]);
                let e = expm_dense(&sub);
                for (p, &i) in b.iter().enumerate() {
                    for (q, &j) in b.iter().enumerate() {
                        r[(i, j)] = e[(p, q)];
                    }
                }
            }
        }
        for pair in self.blocks.windows(2) {
            if let ([p], [q]) = (&pair[0][..], &pair[1][..]) {
                let (p, q) = (*p, *q);
                let (lp, lq) = (c * a[(p, p)], c * a[(q, q)]);
                let v = c * a[(p, q)] * (0.5 * (lp + lq)).exp() * sinch(0.5 * (lq - lp));
                if v.is_finite() {
                    r[(p, q)] = v;
                }
            }
        }
    }
}

/// sinh(x)/x, accurate near 0.
fn sinch(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        1.0 + x * x / 6.0
    } else {
        x.sinh() / x
    }
}

/// r_m(A) = q_m(A)⁻¹ p_m(A) for m ∈ {3, 5, 7, 9} with U (odd part) and V (even part).
fn pade_low(a: &Dense, m: usize) -> Dense {
    let n = a.rows;
    let b = pade_coefficients(m);
    let a2 = Dense::matmul(a, a);
    // Even powers A^0, A^2, …, A^(m−1).
    let mut powers = vec![Dense::identity(n), a2];
    while 2 * (powers.len() - 1) < m - 1 {
        let next = Dense::matmul(powers.last().unwrap(), &powers[1]);
        powers.push(next);
    }
    let mut u_inner = Dense::zeros(n, n);
    let mut v = Dense::zeros(n, n);
    for (k, p) in powers.iter().enumerate() {
        u_inner.axpy(b[2 * k + 1], p);
        v.axpy(b[2 * k], p);
    }
    let u = Dense::matmul(a, &u_inner);
    pade_solve(u, v)
}

/// r_13(A) with Higham's evaluation scheme (6 matrix products).
fn pade13(a: &Dense) -> Dense {
    let n = a.rows;
    let b = pade_coefficients(13);
    let a2 = Dense::matmul(a, a);
    let a4 = Dense::matmul(&a2, &a2);
    let a6 = Dense::matmul(&a4, &a2);
    let mut w1 = Dense::zeros(n, n);
    w1.axpy(b[13], &a6);
    w1.axpy(b[11], &a4);
    w1.axpy(b[9], &a2);
    let mut u_inner = Dense::matmul(&a6, &w1);
    u_inner.axpy(b[7], &a6);
    u_inner.axpy(b[5], &a4);
    u_inner.axpy(b[3], &a2);
    u_inner.add_identity(b[1]);
    let u = Dense::matmul(a, &u_inner);
    let mut z1 = Dense::zeros(n, n);
    z1.axpy(b[12], &a6);
    z1.axpy(b[10], &a4);
    z1.axpy(b[8], &a2);
    let mut v = Dense::matmul(&a6, &z1);
    v.axpy(b[6], &a6);
    v.axpy(b[4], &a4);
    v.axpy(b[2], &a2);
    v.add_identity(b[0]);
    pade_solve(u, v)
}

/// Solves (V − U) R = (V + U).
fn pade_solve(u: Dense, v: Dense) -> Dense {
    let n = u.rows;
    let mut den = v.clone();
    den.axpy(-1.0, &u);
    let mut num = v;
    num.axpy(1.0, &u);
    if !Dense::solve_in_place(den, &mut num) {
        // q_m(A) is nonsingular whenever ‖A‖₁ ≤ θ_m (Higham 2005, §2); reaching this means the
        // input was not finite. Propagate that as NaN rather than panic.
        return Dense::from_fn(n, n, |_, _| f64::NAN);
    }
    num
}

/// The matrix exponential e^A.
///
/// # Algorithm
/// Higham, "The scaling and squaring method for the matrix exponential revisited", SIAM J.
/// Matrix Anal. Appl. 26(4), 2005, Algorithm 2.3: with θ_m from Table 2.3, use the [m/m] Padé
/// approximant for the smallest m ∈ {3, 5, 7, 9} with ‖A‖₁ ≤ θ_m; otherwise scale A by 2⁻ˢ with
/// the smallest s ≥ 0 that brings ‖A‖₁ below θ₁₃, apply the [13/13] approximant and square s
/// times. Before that, A is balanced by powers of two when this lowers ‖A‖₁ (exact; the Schuler
/// F goes from ‖F‖₁ ≈ 10 to ≈ 2.5e-3), and for a reducible A the diagonal blocks are recomputed
/// after every squaring (Al-Mohy & Higham 2009, generalized to blocks; see `Blocks`). A 1×1
/// matrix is `exp` of its entry.
///
/// # Correctness
/// θ_m are chosen so that the backward error of r_m(A/2ˢ)^(2ˢ) is below the unit roundoff in
/// exact arithmetic; the rounding errors of the squaring phase are the remaining error source,
/// which balancing (fewer squarings) and the block refinement (stiff blocks no longer squared
/// into slow ones) reduce. Tested against closed forms (nilpotent, diagonal, block-triangular,
/// rotation), the 60-digit golden values (≤ 4.3e-16 normwise) and double-double references in
/// `tests/discretization.rs` (≤ 1.6e-13 at a 5000 s Schuler step). Known limit: an irreducible,
/// stiff and strongly non-normal A with ‖A‖₁ ≳ 1e3 keeps the squaring-phase error of plain
/// scaling and squaring (`docs/models.md` §9).
///
/// A non-finite input yields a matrix of NaN (callers check finiteness and report).
pub fn expm(a: MatRef<'_, f64>) -> Mat<f64> {
    expm_dense(&Dense::from_mat(a)).to_mat()
}

// ------------------------------------------------------------------------------------------------
// Balancing
// ------------------------------------------------------------------------------------------------

/// Diagonal balancing by powers of two: returns d with D⁻¹ A D having rows and columns of
/// comparable 1-norm (the scaling step of LAPACK `dgebal` / Parlett–Reinsch, no permutation).
///
/// Because every d_i is a power of two, D⁻¹AD and the back-transform are exact in floating
/// point (barring under/overflow): balancing changes no value, only the norms that decide
/// how many doublings or series terms a computation needs. For the Schuler model F (entries g
/// and 1/R) it reduces ‖F‖₁ from ~10 to ~2.5e-3.
pub(crate) fn balance(a: &Dense) -> Vec<f64> {
    let n = a.rows;
    let mut d = vec![1.0_f64; n];
    let mut b = a.clone();
    // Iterate until no row/column pair changes by more than a factor 2 (as in dgebal, with the
    // 0.95 acceptance factor); bounded to keep pathological inputs from looping long.
    for _sweep in 0..100 {
        let mut converged = true;
        for i in 0..n {
            let mut c = 0.0;
            let mut r = 0.0;
            for j in 0..n {
                if j != i {
                    c += b[(j, i)].abs();
                    r += b[(i, j)].abs();
                }
            }
            if c == 0.0 || r == 0.0 {
                continue;
            }
            let s = c + r;
            let mut f = 1.0;
            let mut cc = c;
            let mut rr = r;
            while cc < rr / 2.0 {
                cc *= 2.0;
                rr /= 2.0;
                f *= 2.0;
            }
            while cc >= rr * 2.0 {
                cc /= 2.0;
                rr *= 2.0;
                f /= 2.0;
            }
            if cc + rr < 0.95 * s && d[i] * f > f64::MIN_POSITIVE * 1e10 && d[i] * f < 1e280 {
                converged = false;
                d[i] *= f;
                // Column i scaled by f, row i by 1/f: D⁻¹ B D with D_ii ← f.
                for j in 0..n {
                    b[(j, i)] *= f;
                    b[(i, j)] /= f;
                }
            }
        }
        if converged {
            break;
        }
    }
    d
}

// ------------------------------------------------------------------------------------------------
// PSD factor
// ------------------------------------------------------------------------------------------------

/// Relative tolerance of the PSD decision, on the correlation scale: eigenvalues of the
/// correlation matrix down to −`PSD_TOL`·λ_max are rounding and are clamped to zero; below that
/// the matrix is reported as indefinite. The same bound `LinearModel::new` applies to P0, Q and
/// R, so every covariance a model accepts can be factored.
pub const PSD_TOL: f64 = 1e-10;

/// An n × n factor L with L Lᵀ = A for a symmetric positive *semi*-definite A.
///
/// # Algorithm
/// Let S be the states with A_ii > 0 and D = diag(√A_ii) on S. The correlation matrix
/// C = D⁻¹ A_SS D⁻¹ is decomposed as C = U Λ Uᵀ (faer's symmetric eigensolver); eigenvalues in
/// [−`PSD_TOL`·λ_max, 0) are clamped to zero; L_S = D U Λ^½, and the rows of L outside S are
/// exactly zero. Columns belonging to zero eigenvalues are zero, so the number of nonzero columns
/// is the numerical rank.
///
/// # Correctness
/// Working on the correlation scale makes the decision independent of units (a Schuler P spans
/// 1e6 m² to 1e-6 rad²) and makes the reconstruction error relative to √(A_ii A_jj) entrywise.
/// Plain Cholesky fails on singular covariances (random constants, shared noise); a pivoted
/// LDLᵀ would work too, but the eigen route also yields the rank for the reports.
///
/// # Errors
/// A non-square or non-finite input, a negative diagonal entry, a nonzero covariance in a row
/// with zero variance, or a correlation eigenvalue below −`PSD_TOL`·λ_max: the matrix is
/// significantly indefinite and is reported, not repaired.
pub fn psd_factor(a: MatRef<'_, f64>) -> Result<Mat<f64>, NumericalError> {
    psd_factor_dense(&Dense::from_mat(a)).map(|l| l.to_mat())
}

pub(crate) fn psd_factor_dense(a: &Dense) -> Result<Dense, NumericalError> {
    factor_impl(a, true)
}

/// The factor of the positive part of a symmetric matrix that may be indefinite (the audit
/// methods' truncated Qd): rows with a non-positive diagonal are dropped, negative correlation
/// eigenvalues are set to zero. Never fails on finite input (NaN input gives an all-zero factor).
pub(crate) fn psd_part_factor(a: &Dense) -> Dense {
    factor_impl(a, false).unwrap_or_else(|_| Dense::zeros(a.rows(), a.rows()))
}

fn factor_impl(a: &Dense, strict: bool) -> Result<Dense, NumericalError> {
    let ctx = "PSD factor";
    let n = a.rows;
    if a.cols != n {
        return Err(NumericalError::new(
            ctx,
            format!("matrix is {}×{}, not square", a.rows, a.cols),
        ));
    }
    if !a.is_finite() {
        return Err(NumericalError::new(ctx, "matrix has non-finite entries"));
    }
    let mut sym = a.clone();
    sym.symmetrize();
    let mut support = Vec::with_capacity(n);
    for i in 0..n {
        let d = sym[(i, i)];
        if d > 0.0 {
            support.push(i);
            continue;
        }
        if !strict {
            continue;
        }
        if d < 0.0 {
            return Err(NumericalError::new(
                ctx,
                format!("diagonal entry [{i}][{i}] = {d:e} is negative"),
            ));
        }
        if let Some(j) = (0..n).find(|&j| sym[(i, j)] != 0.0) {
            return Err(NumericalError::new(
                ctx,
                format!(
                    "row {i} has zero variance but covariance [{i}][{j}] = {:e}",
                    sym[(i, j)]
                ),
            ));
        }
    }
    let mut l = Dense::zeros(n, n);
    let m = support.len();
    if m == 0 {
        return Ok(l);
    }
    let d: Vec<f64> = support.iter().map(|&i| sym[(i, i)].sqrt()).collect();
    let evd = EVD
        .with_borrow_mut(|w| {
            w.decompose(m, |p, q| {
                if p == q {
                    1.0
                } else {
                    sym[(support[p], support[q])] / (d[p] * d[q])
                }
            })
        })
        .map_err(|e| NumericalError::new(ctx, format!("eigendecomposition failed: {e:?}")))?;
    let u = evd.u.as_ref();
    let s = evd.s.column_vector();
    let lam_max = (0..m).map(|k| s[k]).fold(0.0_f64, f64::max);
    let lam_min = (0..m).map(|k| s[k]).fold(f64::INFINITY, f64::min);
    if strict && lam_min < -PSD_TOL * lam_max {
        return Err(NumericalError::new(
            ctx,
            format!(
                "matrix is indefinite: its correlation matrix has eigenvalue {lam_min:.3e} \
                 (largest {lam_max:.3e}, tolerance {PSD_TOL:e} relative)"
            ),
        ));
    }
    // Columns in decreasing eigenvalue order (faer sorts nondecreasing).
    for (col, k) in (0..m).rev().enumerate() {
        let root = s[k].max(0.0).sqrt();
        if root == 0.0 {
            continue;
        }
        for (p, &i) in support.iter().enumerate() {
            l[(i, col)] = d[p] * u[(p, k)] * root;
        }
    }
    EVD.with_borrow_mut(|w| w.give_back(evd));
    Ok(l)
}

/// U and S of a symmetric eigendecomposition.
struct Evd {
    u: Mat<f64>,
    s: faer::diag::Diag<f64>,
}

/// A thread's reusable storage for faer's symmetric eigensolver: the input matrix, the scratch
/// buffer (allocating these afresh was most of the cost of a 5×5 factor) and the U, S of the
/// last call.
///
/// [`EvdWorkspace::decompose`] runs the very routine `Mat::self_adjoint_eigen` runs
/// (`faer::linalg::evd::self_adjoint_evd` on the lower triangle, with faer's global parallelism
/// and default parameters), on zeroed U and S like the ones it allocates, so the results are
/// the same bits; only the memory is reused.
struct EvdWorkspace {
    a: Mat<f64>,
    req: faer::dyn_stack::StackReq,
    buffer: faer::dyn_stack::MemBuffer,
    spare: Option<Evd>,
}

thread_local! {
    static EVD: std::cell::RefCell<EvdWorkspace> = std::cell::RefCell::new(EvdWorkspace {
        a: Mat::zeros(0, 0),
        req: faer::dyn_stack::StackReq::EMPTY,
        buffer: faer::dyn_stack::MemBuffer::new(faer::dyn_stack::StackReq::EMPTY),
        spare: None,
    });
}

impl EvdWorkspace {
    /// The decomposition of the symmetric n × n matrix with entries `entry(i, j)`.
    fn decompose(
        &mut self,
        n: usize,
        entry: impl Fn(usize, usize) -> f64,
    ) -> Result<Evd, faer::linalg::evd::EvdError> {
        use faer::linalg::evd;
        if self.a.nrows() != n {
            self.a = Mat::zeros(n, n);
        }
        for j in 0..n {
            for i in 0..n {
                self.a[(i, j)] = entry(i, j);
            }
        }
        let par = faer::get_global_parallelism();
        let req = evd::self_adjoint_evd_scratch::<f64>(
            n,
            evd::ComputeEigenvectors::Yes,
            par,
            Default::default(),
        );
        if req != self.req {
            self.buffer = faer::dyn_stack::MemBuffer::new(req);
            self.req = req;
        }
        let mut out = match self.spare.take() {
            Some(mut e) if e.u.nrows() == n => {
                e.u.fill(0.0);
                e.s.column_vector_mut().fill(0.0);
                e
            }
            _ => Evd {
                u: Mat::zeros(n, n),
                s: faer::diag::Diag::zeros(n),
            },
        };
        evd::self_adjoint_evd(
            self.a.as_ref(),
            out.s.as_mut(),
            Some(out.u.as_mut()),
            par,
            faer::dyn_stack::MemStack::new(&mut self.buffer),
            Default::default(),
        )?;
        Ok(out)
    }

    fn give_back(&mut self, e: Evd) {
        self.spare = Some(e);
    }
}

// ------------------------------------------------------------------------------------------------
// Small helpers and metrics
// ------------------------------------------------------------------------------------------------

/// (A + Aᵀ)/2 in place.
pub fn symmetrize(a: &mut Mat<f64>) {
    let n = a.nrows();
    assert_eq!(n, a.ncols(), "symmetrize needs a square matrix");
    for i in 0..n {
        for j in 0..i {
            let v = 0.5 * (a[(i, j)] + a[(j, i)]);
            a[(i, j)] = v;
            a[(j, i)] = v;
        }
    }
}

/// A X Aᵀ, exactly symmetric (X symmetric).
pub fn sandwich(a: MatRef<'_, f64>, x: MatRef<'_, f64>) -> Mat<f64> {
    Dense::sandwich(&Dense::from_mat(a), &Dense::from_mat(x)).to_mat()
}

/// A·B with the small-matrix kernel (row-major, no dispatch overhead).
pub fn matmul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    assert_eq!(a.ncols(), b.nrows(), "matmul: inner dimensions differ");
    Dense::matmul(&Dense::from_mat(a), &Dense::from_mat(b)).to_mat()
}

/// ‖A‖₁, the maximum column sum.
pub fn norm1(a: MatRef<'_, f64>) -> f64 {
    (0..a.ncols())
        .map(|j| (0..a.nrows()).map(|i| a[(i, j)].abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

/// max |A_ij|.
pub fn norm_max(a: MatRef<'_, f64>) -> f64 {
    let mut m = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            m = m.max(a[(i, j)].abs());
        }
    }
    m
}

/// max |A − B| / max |B| (the reference data's metric for Φ). 0 when both are zero; ∞ when A
/// has a NaN (so a failed computation never passes a bound).
pub fn normrel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    assert!(a.nrows() == b.nrows() && a.ncols() == b.ncols());
    let mut num = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            let d = (a[(i, j)] - b[(i, j)]).abs();
            if d.is_nan() {
                return f64::INFINITY;
            }
            num = num.max(d);
        }
    }
    let den = norm_max(b);
    if den == 0.0 {
        if num == 0.0 { 0.0 } else { f64::INFINITY }
    } else {
        num / den
    }
}

/// Covariance-scaled error max |A_ij − B_ij| / √(B_ii B_jj) of A against a reference B (the
/// reference data's metric for Qd and P). Standard deviations are floored at 1e-6 of the largest
/// one, so zero-variance states are judged on the scale of the others. ∞ when A has a NaN.
pub fn covrel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    let n = b.nrows();
    assert!(a.nrows() == n && a.ncols() == n && b.ncols() == n);
    let sd: Vec<f64> = (0..n).map(|i| b[(i, i)].max(0.0).sqrt()).collect();
    let top = sd.iter().cloned().fold(0.0_f64, f64::max);
    if top == 0.0 {
        return if norm_max(a) == 0.0 {
            0.0
        } else {
            f64::INFINITY
        };
    }
    let floor = 1e-6 * top;
    let s: Vec<f64> = sd.iter().map(|&v| v.max(floor)).collect();
    let mut worst = 0.0_f64;
    for i in 0..n {
        for j in 0..n {
            let d = (a[(i, j)] - b[(i, j)]).abs() / (s[i] * s[j]);
            if d.is_nan() {
                return f64::INFINITY;
            }
            worst = worst.max(d);
        }
    }
    worst
}

/// max |A_ij| over the entries where the reference B is exactly zero (0 when there are none).
pub fn zero_abs(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    assert!(a.nrows() == b.nrows() && a.ncols() == b.ncols());
    let mut m = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            if b[(i, j)] == 0.0 {
                if a[(i, j)].is_nan() {
                    return f64::INFINITY;
                }
                m = m.max(a[(i, j)].abs());
            }
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mat(rows: &[&[f64]]) -> Mat<f64> {
        Mat::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
    }

    #[test]
    fn expm_of_zero_and_diagonal() {
        let z = Mat::<f64>::zeros(3, 3);
        let e = expm(z.as_ref());
        assert_eq!(
            normrel(e.as_ref(), Mat::<f64>::identity(3, 3).as_ref()),
            0.0
        );
        // One diagonal value per Padé degree / scaling regime.
        for &x in &[1e-3, 0.2, 0.9, 2.0, 5.0, 30.0, -30.0, 300.0] {
            let a = mat(&[&[x, 0.0], &[0.0, -x / 3.0]]);
            let e = expm(a.as_ref());
            let want = mat(&[&[x.exp(), 0.0], &[0.0, (-x / 3.0).exp()]]);
            assert!((e[(0, 0)] / want[(0, 0)] - 1.0).abs() < 1e-14 * x.abs().max(1.0));
            assert!((e[(1, 1)] / want[(1, 1)] - 1.0).abs() < 1e-14 * x.abs().max(1.0));
            assert_eq!(e[(0, 1)], 0.0);
        }
    }

    #[test]
    fn expm_rotation() {
        for &w in &[0.01, 1.0, 7.0, 100.0] {
            let a = mat(&[&[0.0, w], &[-w, 0.0]]);
            let e = expm(a.as_ref());
            let want = mat(&[&[w.cos(), w.sin()], &[-w.sin(), w.cos()]]);
            assert!(
                normrel(e.as_ref(), want.as_ref()) < 1e-14 * w.max(1.0),
                "w = {w}"
            );
        }
    }

    #[test]
    fn solve_matches_inverse() {
        let a = Dense::from_fn(3, 3, |i, j| {
            [[0.0, 2.0, 1.0], [1.0, 1.0, 0.0], [3.0, 0.0, 1.0]][i][j]
        });
        let mut b = Dense::identity(3);
        assert!(Dense::solve_in_place(a.clone(), &mut b));
        let p = Dense::matmul(&a, &b);
        for i in 0..3 {
            for j in 0..3 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((p[(i, j)] - want).abs() < 1e-15);
            }
        }
        assert!(!Dense::solve_in_place(
            Dense::zeros(2, 2),
            &mut Dense::identity(2)
        ));
    }

    #[test]
    fn balance_is_exact_powers_of_two() {
        let f = Dense::from_fn(3, 3, |i, j| {
            [
                [0.0, 1.0, 0.0],
                [0.0, 0.0, -9.81],
                [0.0, 1.0 / 6.378e6, 0.0],
            ][i][j]
        });
        let d = balance(&f);
        for &di in &d {
            assert_eq!(di.log2().fract(), 0.0);
        }
        let b = Dense::from_fn(3, 3, |i, j| f[(i, j)] * d[j] / d[i]);
        assert!(b.norm1() < 0.01, "balanced norm {}", b.norm1());
    }

    #[test]
    fn psd_factor_semidefinite_and_zero_rows() {
        // Rank 1 with a zero-variance state in the middle.
        let a = mat(&[&[4.0, 0.0, 2.0], &[0.0, 0.0, 0.0], &[2.0, 0.0, 1.0]]);
        let l = psd_factor(a.as_ref()).unwrap();
        for j in 0..3 {
            assert_eq!(l[(1, j)], 0.0);
        }
        let r = &l * l.transpose();
        assert!(covrel(r.as_ref(), a.as_ref()) < 1e-15);
        // Two zero columns (rank 1).
        let zero_cols = (0..3).filter(|&j| (0..3).all(|i| l[(i, j)] == 0.0)).count();
        assert_eq!(zero_cols, 2);
    }

    #[test]
    fn psd_factor_rejects_indefinite() {
        let a = mat(&[&[1.0, 2.0], &[2.0, 1.0]]);
        assert!(psd_factor(a.as_ref()).is_err());
        let b = mat(&[&[1.0, 0.0], &[0.0, -1e-30]]);
        assert!(psd_factor(b.as_ref()).is_err());
        let c = mat(&[&[1.0, 1e-20], &[1e-20, 0.0]]);
        assert!(psd_factor(c.as_ref()).is_err());
        // Rounding-level indefiniteness is clamped.
        let e = 1e-14;
        let d = mat(&[&[1.0, 1.0 + e], &[1.0 + e, 1.0]]);
        let l = psd_factor(d.as_ref()).unwrap();
        let r = &l * l.transpose();
        assert!(covrel(r.as_ref(), d.as_ref()) < 1e-13);
    }

    #[test]
    fn metrics_never_pass_nan() {
        let b = mat(&[&[1.0, 0.0], &[0.0, 1.0]]);
        let a = mat(&[&[f64::NAN, 0.0], &[0.0, 1.0]]);
        assert_eq!(normrel(a.as_ref(), b.as_ref()), f64::INFINITY);
        assert_eq!(covrel(a.as_ref(), b.as_ref()), f64::INFINITY);
        let z = mat(&[&[1.0, f64::NAN], &[0.0, 1.0]]);
        assert_eq!(zero_abs(z.as_ref(), b.as_ref()), f64::INFINITY);
    }

    #[test]
    fn psd_factor_badly_scaled() {
        let a = mat(&[&[1e6, 0.5], &[0.5, 1e-6]]);
        let l = psd_factor(a.as_ref()).unwrap();
        let r = &l * l.transpose();
        assert!(covrel(r.as_ref(), a.as_ref()) < 1e-15);
    }
}
