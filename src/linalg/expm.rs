//! The matrix exponential (Higham 2005 scaling and squaring with Padé approximants up to degree
//! 13, exact balancing, a block refinement of the squaring phase) and the power-of-two balancing
//! the series expansions of `discrete` use too.

use faer::{Mat, MatRef};

use super::dense::Dense;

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
