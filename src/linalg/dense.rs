//! The row-major dense matrix the numerics work on, and the public small-matrix helpers.
//!
//! Owns `Dense` (crate-internal: no padding, cheap to clone and index; its products run through
//! faer's matmul on row-major views, or plain loops up to 4×4 where those are as fast) and the
//! faer-facing [`symmetrize`], [`sandwich`], [`matmul`]. No model knowledge.

use faer::{Mat, MatRef};

/// Largest dimension for which the plain loops beat faer's matmul dispatch (measured).
const SMALL: usize = 4;

/// A row-major dense matrix with the handful of kernels the discretization needs.
///
/// Crate-internal workhorse; convert with [`Dense::from_mat`] / [`Dense::to_mat`] at the API
/// boundary.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Dense {
    pub(super) rows: usize,
    pub(super) cols: usize,
    pub(super) data: Vec<f64>,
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
