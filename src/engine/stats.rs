//! Streaming, mergeable moments and the result types of an ensemble.
//!
//! Owns the statistics contract: sample means and unbiased covariances computed exactly the
//! same way whatever the thread count — a two-pass mean/scatter over one *reduction block* of
//! runs (lanes summed in a fixed order), then Chan's merge of block moments in block order.
//! It knows nothing about threads, models or random numbers.
//!
//! # Algorithm
//!
//! Within a block of b runs (the lanes of the simulation kernel): mean x̄ = Σx/b, then the
//! scatter M2 = Σ (x − x̄)(x − x̄)ᵀ from the centred values (two passes over data that is in
//! cache, so no cancellation even when |x̄| ≫ σ). Lane l is summed into accumulator l mod 32 and
//! the 32 accumulators are added in a fixed pairwise tree. Blocks are merged with Chan, Golub &
//! LeVeque (1979): n = n_a + n_b, δ = x̄_b − x̄_a, x̄ = x̄_a + δ·n_b/n, M2 = M2_a + M2_b +
//! δδᵀ·n_a n_b/n; Welford's one-at-a-time update is the special case n_b = 1. The covariance is
//! M2/(n − 1).
//!
//! # Correctness
//!
//! Unit tests: merging any split equals the whole within rounding, the merge order is the only
//! thing that changes bits, the block kernel equals a naive two-pass computation.

// Lane loops index several same-length arrays at once; an index is the clearest form.
#![allow(clippy::needless_range_loop)]

use super::simd::{self, SimdPath};
pub use crate::moments::{Moments, StackedMoments};

/// Runs per reduction block: a constant of the statistics contract (`docs/reproducibility.md`), not a
/// scheduling knob. Changing it changes the bits of every statistic (not their meaning).
pub const REDUCTION_BLOCK_RUNS: usize = 256;

/// Lanes of the fixed-order lane sum (a multiple of the generator width).
pub(crate) const SUM_LANES: usize = simd::DOT_LANES;

/// Index of (i, j), j ≤ i, in a packed lower triangle.
#[inline(always)]
pub(crate) fn tri(i: usize, j: usize) -> usize {
    i * (i + 1) / 2 + j
}

/// The first `runs` runs' states at the checkpoints.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointSample {
    /// Runs in the sample (runs 0 … runs − 1).
    pub runs: usize,
    /// `[run][checkpoint][state]`, runs·C·n values.
    pub states: Vec<f64>,
}

/// A mergeable accumulator of count, mean and scatter of `dim`-vectors (Welford/Chan).
#[derive(Debug, Clone, PartialEq)]
pub struct MomentAccumulator {
    dim: usize,
    count: u64,
    mean: Vec<f64>,
    /// Packed lower triangle of M2 = Σ (x − x̄)(x − x̄)ᵀ.
    m2: Vec<f64>,
}

impl MomentAccumulator {
    /// An empty accumulator of `dim`-vectors.
    pub fn new(dim: usize) -> Self {
        MomentAccumulator {
            dim,
            count: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim * (dim + 1) / 2],
        }
    }
    /// Moments of a set given by its count, mean and packed-lower scatter.
    pub fn from_parts(count: u64, mean: Vec<f64>, m2_packed: Vec<f64>) -> Self {
        let dim = mean.len();
        assert_eq!(m2_packed.len(), dim * (dim + 1) / 2);
        MomentAccumulator {
            dim,
            count,
            mean,
            m2: m2_packed,
        }
    }
    /// The dimension of the vectors.
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// The number of samples accumulated.
    pub fn count(&self) -> u64 {
        self.count
    }
    /// The running mean.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }
    /// The packed lower triangle of the scatter matrix.
    pub fn scatter_packed(&self) -> &[f64] {
        &self.m2
    }

    /// Welford's update with one sample.
    pub fn push(&mut self, x: &[f64]) {
        assert_eq!(x.len(), self.dim);
        let n1 = self.count as f64;
        self.count += 1;
        let n = self.count as f64;
        let delta: Vec<f64> = x.iter().zip(&self.mean).map(|(a, m)| a - m).collect();
        for (m, d) in self.mean.iter_mut().zip(&delta) {
            *m += d / n;
        }
        let f = n1 / n;
        for i in 0..self.dim {
            for j in 0..=i {
                self.m2[tri(i, j)] += f * delta[i] * delta[j];
            }
        }
    }

    /// Chan's merge of `other` into `self` (`self` holds the earlier samples).
    pub fn merge(&mut self, other: &MomentAccumulator) {
        self.merge_parts(other.count, &other.mean, &other.m2);
    }

    /// Chan's merge of a set given by count, mean and packed scatter.
    pub fn merge_parts(&mut self, count: u64, mean: &[f64], m2: &[f64]) {
        assert_eq!(mean.len(), self.dim);
        assert_eq!(m2.len(), self.m2.len());
        if count == 0 {
            return;
        }
        if self.count == 0 {
            self.count = count;
            self.mean.copy_from_slice(mean);
            self.m2.copy_from_slice(m2);
            return;
        }
        let (na, nb) = (self.count as f64, count as f64);
        let n = na + nb;
        let wb = nb / n;
        let f = na * nb / n;
        let dim = self.dim;
        // δ is needed before the mean moves; dims are small, a short stack-free loop is fine.
        for i in 0..dim {
            let di = mean[i] - self.mean[i];
            let row = tri(i, 0);
            for j in 0..=i {
                let dj = mean[j] - self.mean[j];
                self.m2[row + j] += m2[row + j] + f * di * dj;
            }
        }
        for (a, &b) in self.mean.iter_mut().zip(mean) {
            *a += (b - *a) * wb;
        }
        self.count += count;
    }

    /// Unbiased covariance M2/(n − 1), full n·n row-major (zeros when n < 2).
    pub fn covariance(&self) -> Vec<f64> {
        let d = self.dim;
        let mut c = vec![0.0; d * d];
        if self.count < 2 {
            return c;
        }
        let s = 1.0 / (self.count as f64 - 1.0);
        for i in 0..d {
            for j in 0..=i {
                let v = self.m2[tri(i, j)] * s;
                c[i * d + j] = v;
                c[j * d + i] = v;
            }
        }
        c
    }

    /// The finished [`Moments`] at `step`: the mean and the unbiased covariance.
    pub fn moments_at(&self, step: usize) -> Moments {
        Moments {
            step,
            runs: self.count,
            mean: self.mean.clone(),
            cov: self.covariance(),
        }
    }
}

/// Fixed pairwise tree over the 32 lane accumulators.
#[inline(always)]
pub(crate) fn tree32(a: &[f64; SUM_LANES]) -> f64 {
    let mut v = *a;
    let mut w = SUM_LANES;
    while w > 1 {
        w /= 2;
        for i in 0..w {
            v[i] += v[i + w];
        }
    }
    v[0]
}

/// Σ_l a[l]·b[l] over a row of `stride` lanes (a multiple of [`SUM_LANES`]), fixed order:
/// lane l goes to accumulator l mod 32 (a fused multiply-add per chunk of 32 lanes, chunks in
/// order, [`simd::dot32`]), then [`tree32`]. Every path computes exactly these operations.
#[inline(always)]
pub(crate) fn dot_lanes(path: SimdPath, a: &[f64], b: &[f64]) -> f64 {
    assert!(a.len() == b.len() && a.len().is_multiple_of(SUM_LANES));
    tree32(&simd::dot32(path, a, b))
}

/// Two-pass block moments of `rows` vectors laid out row-major over `stride` lanes
/// (`x[i·stride + l]` = component i of lane l), counting lanes where `mask` is 1.
/// Writes the mean (rows) and packed scatter; `dev` is scratch of rows·stride. With `first`,
/// row i's scatter is computed against rows `first[i]..=i` only (its diagonal block: the
/// entries across blocks are written 0, nothing asks for them).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn block_moments(
    x: &[f64],
    rows: usize,
    stride: usize,
    mask: &[f64],
    active: usize,
    mean: &mut [f64],
    m2: &mut [f64],
    dev: &mut [f64],
    path: SimdPath,
    first: Option<&[usize]>,
) {
    debug_assert!(stride.is_multiple_of(SUM_LANES));
    let inv = 1.0 / active as f64;
    for i in 0..rows {
        let xi = &x[i * stride..(i + 1) * stride];
        let mu = dot_lanes(path, xi, mask) * inv;
        mean[i] = mu;
        let di = &mut dev[i * stride..(i + 1) * stride];
        for l in 0..stride {
            di[l] = (xi[l] - mu) * mask[l];
        }
    }
    for i in 0..rows {
        let di = &dev[i * stride..(i + 1) * stride];
        let j0 = first.map_or(0, |f| f[i]);
        for j in 0..j0 {
            m2[tri(i, j)] = 0.0;
        }
        for j in j0..=i {
            let dj = &dev[j * stride..(j + 1) * stride];
            m2[tri(i, j)] = dot_lanes(path, di, dj);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize, dim: usize) -> Vec<Vec<f64>> {
        let mut s = 12345u64;
        (0..n)
            .map(|_| {
                (0..dim)
                    .map(|d| {
                        s = crate::engine::seed::mix64(s.wrapping_add(0x9E37_79B9_7F4A_7C15));
                        (s >> 11) as f64 * 2f64.powi(-53) * (1.0 + d as f64) + 10.0 * d as f64
                    })
                    .collect()
            })
            .collect()
    }

    fn naive(xs: &[Vec<f64>]) -> (Vec<f64>, Vec<f64>) {
        let n = xs.len() as f64;
        let d = xs[0].len();
        let mean: Vec<f64> = (0..d)
            .map(|i| xs.iter().map(|x| x[i]).sum::<f64>() / n)
            .collect();
        let mut cov = vec![0.0; d * d];
        for x in xs {
            for i in 0..d {
                for j in 0..d {
                    cov[i * d + j] += (x[i] - mean[i]) * (x[j] - mean[j]) / (n - 1.0);
                }
            }
        }
        (mean, cov)
    }

    fn close(a: &[f64], b: &[f64], tol: f64) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{x} vs {y}");
        }
    }

    #[test]
    fn welford_and_merged_splits_equal_whole() {
        let xs = data(1000, 3);
        let (mean, cov) = naive(&xs);
        let mut whole = MomentAccumulator::new(3);
        for x in &xs {
            whole.push(x);
        }
        close(whole.mean(), &mean, 1e-13);
        close(&whole.covariance(), &cov, 1e-12);
        for cuts in [
            vec![1usize, 999],
            vec![256, 512, 768],
            vec![3, 10, 500, 997],
        ] {
            let mut parts = Vec::new();
            let mut start = 0;
            for &c in cuts.iter().chain(std::iter::once(&1000)) {
                let mut m = MomentAccumulator::new(3);
                for x in &xs[start..c] {
                    m.push(x);
                }
                parts.push(m);
                start = c;
            }
            let mut merged = MomentAccumulator::new(3);
            for p in &parts {
                merged.merge(p);
            }
            assert_eq!(merged.count(), 1000);
            close(merged.mean(), &mean, 1e-13);
            close(&merged.covariance(), &cov, 1e-12);
            // Same order ⇒ same bits.
            let mut again = MomentAccumulator::new(3);
            for p in &parts {
                again.merge(p);
            }
            assert_eq!(merged, again);
        }
    }

    /// `xs` laid out over `stride` lanes (the kernel's layout) and the mask of its first
    /// `active` lanes.
    fn lanes(xs: &[Vec<f64>], dim: usize, stride: usize, active: usize) -> (Vec<f64>, Vec<f64>) {
        let mut x = vec![0.0; dim * stride];
        for (l, v) in xs.iter().enumerate() {
            for i in 0..dim {
                x[i * stride + l] = v[i];
            }
        }
        let mask = (0..stride)
            .map(|l| if l < active { 1.0 } else { 0.0 })
            .collect();
        (x, mask)
    }

    /// [`block_moments`] of those lanes (`m2` starts as garbage, 7.0: every entry is written).
    fn moments_of(
        x: &[f64],
        mask: &[f64],
        dim: usize,
        active: usize,
        first: Option<&[usize]>,
    ) -> (Vec<f64>, Vec<f64>) {
        let stride = mask.len();
        let mut mean = vec![0.0; dim];
        let mut m2 = vec![7.0; dim * (dim + 1) / 2];
        let mut dev = vec![0.0; dim * stride];
        block_moments(
            x,
            dim,
            stride,
            mask,
            active,
            &mut mean,
            &mut m2,
            &mut dev,
            SimdPath::detect(),
            first,
        );
        (mean, m2)
    }

    #[test]
    fn block_kernel_matches_naive_with_mask() {
        let (dim, stride, active) = (4, 64, 37);
        let xs = data(stride, dim);
        let (x, mask) = lanes(&xs, dim, stride, active);
        let (mean, m2) = moments_of(&x, &mask, dim, active, None);
        let (nm, nc) = naive(&xs[..active]);
        close(&mean, &nm, 1e-13);
        let m = MomentAccumulator::from_parts(active as u64, mean, m2);
        close(&m.covariance(), &nc, 1e-12);
    }

    #[test]
    fn block_limited_moments_are_the_full_ones_within_blocks_and_zero_across() {
        let (dim, stride, active) = (5, 2 * SUM_LANES, 2 * SUM_LANES - 3);
        let xs = data(stride, dim);
        let (x, mask) = lanes(&xs, dim, stride, active);
        let (mean, full) = moments_of(&x, &mask, dim, active, None);
        // Blocks {0, 1}, {2, 3, 4}.
        let first = [0, 0, 2, 2, 2];
        let (mean_b, part) = moments_of(&x, &mask, dim, active, Some(&first));
        assert_eq!(mean, mean_b);
        for i in 0..dim {
            for j in 0..=i {
                let want = if j >= first[i] { full[tri(i, j)] } else { 0.0 };
                assert_eq!(part[tri(i, j)], want, "entry ({i}, {j})");
            }
        }
    }

    #[test]
    fn covariance_of_fewer_than_two_is_zero() {
        let mut m = MomentAccumulator::new(2);
        m.push(&[1.0, 2.0]);
        assert_eq!(m.covariance(), vec![0.0; 4]);
    }
}
