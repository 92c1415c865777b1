//! The covariance walk's linear maps as sparse rows (`docs/filters.md` §3).
//!
//! Owns one thing: applying a small, mostly zero matrix A — the step's Φ̂, or the augmented
//! [[Φ, 0], [D, Φ̂]] of [x; e], whose D = TΦ − Φ̂T is zero but for the truth states the design
//! leaves out — to a mean (A z), to the columns of a cross-epoch covariance (A X) and to a
//! covariance (A C Aᵀ), in that many multiply-adds per nonzero. The order of the sums is fixed
//! (row entries in column order), so two covariances walked by the same map with the same
//! numbers get the same bits: the matched filter's P_e and P̂ do.

use crate::linalg::Dense;

/// A rows × cols matrix by rows: row i holds entries `off[i]..off[i + 1]` of `col`, `val`
/// (its exact zeros left out).
#[derive(Debug, Clone, Default)]
pub(crate) struct RowMap {
    cols: usize,
    off: Vec<usize>,
    col: Vec<usize>,
    val: Vec<f64>,
}

impl RowMap {
    /// Starts a new matrix of `cols` columns (no rows yet), reusing the buffers.
    pub(crate) fn start(&mut self, cols: usize) {
        self.cols = cols;
        self.off.clear();
        self.off.push(0);
        self.col.clear();
        self.val.clear();
    }

    /// Appends `row` (dense, `row.len()` entries) at columns `at..`, to the row being built.
    pub(crate) fn put(&mut self, at: usize, row: &[f64]) {
        debug_assert!(at + row.len() <= self.cols);
        for (j, &v) in row.iter().enumerate() {
            if v != 0.0 {
                self.col.push(at + j);
                self.val.push(v);
            }
        }
    }

    /// Ends the row being built.
    pub(crate) fn end_row(&mut self) {
        self.off.push(self.col.len());
    }

    /// The map of the dense `a`.
    pub(crate) fn fill(&mut self, a: &Dense) {
        self.start(a.cols());
        let w = a.cols();
        for i in 0..a.rows() {
            self.put(0, &a.data()[i * w..(i + 1) * w]);
            self.end_row();
        }
    }

    pub(crate) fn rows(&self) -> usize {
        self.off.len() - 1
    }

    /// A z.
    pub(crate) fn apply(&self, z: &[f64]) -> Vec<f64> {
        debug_assert_eq!(z.len(), self.cols);
        (0..self.rows())
            .map(|i| {
                let mut s = 0.0;
                for e in self.off[i]..self.off[i + 1] {
                    s += self.val[e] * z[self.col[e]];
                }
                s
            })
            .collect()
    }

    /// out = A X (X: cols × w).
    pub(crate) fn left(&self, x: &Dense, out: &mut Dense) {
        assert_eq!(x.rows(), self.cols, "RowMap::left: inner dimensions differ");
        let w = x.cols();
        if out.rows() != self.rows() || out.cols() != w {
            *out = Dense::zeros(self.rows(), w);
        }
        let xd = x.data();
        let od = out.data_mut();
        for i in 0..self.off.len() - 1 {
            let row = &mut od[i * w..(i + 1) * w];
            row.fill(0.0);
            for e in self.off[i]..self.off[i + 1] {
                let (c, v) = (self.col[e], self.val[e]);
                let src = &xd[c * w..(c + 1) * w];
                for (o, s) in row.iter_mut().zip(src) {
                    *o += v * s;
                }
            }
        }
    }

    /// out = A C Aᵀ (C: cols × cols, symmetric), exactly symmetric; `ac` is scratch for A C.
    pub(crate) fn congruence(&self, c: &Dense, ac: &mut Dense, out: &mut Dense) {
        self.left(c, ac);
        let r = self.rows();
        if out.rows() != r || out.cols() != r {
            *out = Dense::zeros(r, r);
        }
        let w = ac.cols();
        let bd = ac.data();
        let od = out.data_mut();
        for i in 0..r {
            let brow = &bd[i * w..(i + 1) * w];
            for l in i..r {
                let mut s = 0.0;
                for e in self.off[l]..self.off[l + 1] {
                    s += brow[self.col[e]] * self.val[e];
                }
                od[i * r + l] = s;
                od[l * r + i] = s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dense_congruence(a: &Dense, c: &Dense) -> Dense {
        let ac = Dense::matmul(a, c);
        Dense::from_fn(a.rows(), a.rows(), |i, l| {
            (0..a.cols()).map(|j| ac[(i, j)] * a[(l, j)]).sum()
        })
    }

    #[test]
    fn maps_agree_with_dense_products() {
        let a = Dense::from_fn(4, 3, |i, j| {
            if (i + j) % 3 == 0 {
                0.0
            } else {
                1.0 + i as f64 - 0.5 * j as f64
            }
        });
        let c = Dense::from_fn(3, 3, |i, j| if i == j { 2.0 + i as f64 } else { 0.25 });
        let mut m = RowMap::default();
        m.fill(&a);
        let (mut ac, mut out) = (Dense::zeros(0, 0), Dense::zeros(0, 0));
        m.congruence(&c, &mut ac, &mut out);
        let want = dense_congruence(&a, &c);
        for i in 0..4 {
            for l in 0..4 {
                assert!((out[(i, l)] - want[(i, l)]).abs() <= 1e-14 * want[(i, l)].abs().max(1.0));
                assert_eq!(out[(i, l)], out[(l, i)]);
            }
        }
        let z = [1.0, -2.0, 0.5];
        let az = m.apply(&z);
        for (i, v) in az.iter().enumerate() {
            let w: f64 = (0..3).map(|j| a[(i, j)] * z[j]).sum();
            assert!((v - w).abs() <= 1e-15 * w.abs().max(1.0));
        }
        // Rows built in pieces: [I | a-row] over 3 + 2 columns.
        let mut p = RowMap::default();
        p.start(5);
        p.put(0, &[1.0, 0.0, 0.0]);
        p.put(3, &[0.0, 2.0]);
        p.end_row();
        assert_eq!(p.rows(), 1);
        assert_eq!(p.apply(&[3.0, 9.0, 9.0, 9.0, 4.0]), vec![11.0]);
    }
}
