//! Factors of symmetric positive semi-definite matrices: the rank-revealing eigen route
//! [`psd_factor`] (Qd, and the PSD decision with its tolerance [`PSD_TOL`]) and the triangular
//! [`cholesky_semidefinite`] (P0 and R, as the engine's streams are pinned to it).

use faer::{Mat, MatRef};

use super::dense::Dense;
use crate::error::NumericalError;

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

/// A lower-triangular factor L with L Lᵀ = A for a symmetric positive semi-definite A, by
/// Cholesky: the factor the engine draws the initial state and the measurement noise with.
///
/// [`psd_factor`] (the rank-revealing eigen route, used for Qd) and this one are the two
/// factorizations of the crate. Both give L Lᵀ = A; this one is triangular, so a state's draw
/// depends only on the normals of the states before it, and it is the one the streams of the
/// initial state and the measurement noise are pinned to (`docs/reproducibility.md`).
///
/// # Algorithm
///
/// Cholesky–Banachiewicz that tolerates semi-definiteness: a pivot at or below
/// 64·ε·A_jj (or an exactly zero A_jj) makes column j zero instead of failing, so structural
/// zeros (an undriven state, a state with zero initial variance) give exactly zero rows and
/// columns, and a diagonal A gives a diagonal L.
///
/// # Correctness
///
/// For a PSD A the discarded pivots are rounding residue: ‖L Lᵀ − A‖ is at the level of
/// n·ε·max A_jj (tested). A validated `LinearModel` has PSD P0 and R.
pub fn cholesky_semidefinite(a: &Mat<f64>) -> Mat<f64> {
    let n = a.nrows();
    assert_eq!(n, a.ncols());
    let mut l = Dense::zeros(n, n);
    cholesky_semidefinite_into(&Dense::from_mat(a.as_ref()), &mut l);
    l.to_mat()
}

/// [`cholesky_semidefinite`] on row-major matrices: `l` (n × n) receives the factor of `a`.
pub(crate) fn cholesky_semidefinite_into(a: &Dense, l: &mut Dense) {
    let n = a.rows();
    l.data_mut().fill(0.0);
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= l[(j, k)] * l[(j, k)];
        }
        let ajj = a[(j, j)];
        if ajj <= 0.0 || d <= 64.0 * f64::EPSILON * ajj {
            continue; // column j stays zero
        }
        let ljj = d.sqrt();
        l[(j, j)] = ljj;
        for i in j + 1..n {
            let mut s = a[(i, j)];
            for k in 0..j {
                s -= l[(i, k)] * l[(j, k)];
            }
            l[(i, j)] = s / ljj;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;

    #[test]
    fn cholesky_handles_semidefinite_and_structural_zeros() {
        let a = Mat::from_fn(3, 3, |i, j| {
            [[4.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 9.0]][i][j]
        });
        let l = cholesky_semidefinite(&a);
        let back = &l * l.transpose();
        for i in 0..3 {
            for j in 0..3 {
                assert!((back[(i, j)] - a[(i, j)]).abs() < 1e-14);
            }
        }
        // Column 1 is dependent: exactly zero.
        assert!((0..3).all(|i| l[(i, 1)] == 0.0));
        let d = Mat::from_fn(2, 2, |i, j| if i == j { [0.0, 2.0][i] } else { 0.0 });
        let ld = cholesky_semidefinite(&d);
        assert_eq!(ld[(0, 0)], 0.0);
        assert_eq!(ld[(1, 1)], 2f64.sqrt());
        assert_eq!(ld[(1, 0)], 0.0);
    }
}
