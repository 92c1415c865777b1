//! The design of an acceptance evaluation, fixed before any result is seen: where to look
//! ([`default_checkpoints`], [`default_joint_steps`]) and which tests form the family with
//! which structural tolerances ([`AcceptanceConfig`]).
//!
//! Owns the defaults of `docs/statistics.md` §6 (default checkpoints and joint subset) and the
//! knobs of §2 (structural tolerances) and §3 (the tests). Changing any of them after looking at
//! results invalidates the α. Pure functions, no I/O.

/// Which tests form the family and the structural tolerances. The defaults are the suite of
/// `docs/statistics.md`; changing them after looking at results invalidates the α.
#[derive(Debug, Clone, PartialEq)]
pub struct AcceptanceConfig {
    /// Per-state mean z-test.
    pub mean_z: bool,
    /// Per-state variance χ²_N about the analytic mean.
    pub var_known_mean: bool,
    /// Per-state variance χ²_{N−1} about the sample mean.
    pub var_sample_mean: bool,
    /// Joint mean χ²_r on the whitened range.
    pub mean_chi2: bool,
    /// Bartlett-corrected covariance LRT about the sample mean (n = N − 1).
    pub cov_lrt: bool,
    /// Bartlett-corrected covariance LRT about the analytic mean (n = N). Off by default: it
    /// mixes the mean into the covariance test, and the mean is tested on its own.
    pub cov_lrt_known_mean: bool,
    /// Scale (trace) test (N − 1) tr S_z ~ χ²_{(N−1)r} about the sample mean at each
    /// checkpoint: pools a common variance error over the r whitened directions.
    pub cov_trace: bool,
    /// Joint-in-time LRT on each [`JointMoments`](super::JointMoments).
    pub joint_lrt: bool,
    /// Scale (trace) test on each [`JointMoments`](super::JointMoments) stack: pools a common
    /// variance error over every whitened direction of the stack, i.e. over the increments
    /// between its steps (needs `joint_lrt`, which builds the stack's whitening).
    pub joint_trace: bool,
    /// Anderson–Darling on each whitened component of each
    /// [`NormalitySample`](super::NormalitySample) whose step is ≤ `normality_max_step`, and of
    /// every [`InnovationSample`](super::InnovationSample) (whatever its step: an innovation is
    /// one step of noise, not yet Gaussianised by the propagation).
    pub normality_ad: bool,
    /// The last step at which a [`NormalitySample`](super::NormalitySample) is tested (later
    /// ones are ignored: the propagation has Gaussianised the noise by then).
    pub normality_max_step: usize,
    /// Relative tolerance of the deterministic-state check.
    pub zero_rel_tol: f64,
    /// Magnitude floor (in each state's own unit) below which |μ_i| is not used as the scale
    /// of the deterministic-state tolerance; only matters when μ_i ≈ 0.
    pub zero_magnitude_floor: f64,
    /// Per-state override of `zero_magnitude_floor` (empty: use the default for every state).
    pub zero_magnitude_floor_per_state: Vec<f64>,
    /// Null-space threshold on the correlation-matrix eigenvalues, relative to λ_max.
    pub null_rel: f64,
    /// Allowed sample second moment in a null direction, in units of `null_rel` λ_max.
    pub null_moment_factor: f64,
}

impl Default for AcceptanceConfig {
    fn default() -> Self {
        AcceptanceConfig {
            mean_z: true,
            var_known_mean: true,
            var_sample_mean: true,
            mean_chi2: true,
            cov_lrt: true,
            cov_lrt_known_mean: false,
            cov_trace: true,
            joint_lrt: true,
            joint_trace: true,
            normality_ad: true,
            normality_max_step: 2,
            zero_rel_tol: 1e-9,
            zero_magnitude_floor: 1e-6,
            zero_magnitude_floor_per_state: Vec::new(),
            null_rel: 1e-10,
            null_moment_factor: 100.0,
        }
    }
}

/// Default checkpoint steps for a K-step run: the early steps 1, 2, 5, 10 (those ≤ K), where
/// discretization errors and non-Gaussian noise are most visible, six log-spaced later steps,
/// and the last two steps K − 1 and K (with 1, 2 the pairs whose one-step innovations are
/// tested). Sorted, distinct. Empty for K = 0.
pub fn default_checkpoints(n_steps: usize) -> Vec<usize> {
    let k = n_steps;
    let mut out: Vec<usize> = [1usize, 2, 5, 10].into_iter().filter(|&s| s <= k).collect();
    if k > 10 {
        let (lo, hi) = (10f64.ln(), (k as f64).ln());
        for i in 1..=6 {
            let s = (lo + (hi - lo) * i as f64 / 7.0).exp().round() as usize;
            out.push(s.clamp(11, k));
        }
    }
    if k >= 1 {
        out.push(k);
    }
    if k >= 2 {
        out.push(k - 1);
    }
    out.sort_unstable();
    out.dedup();
    out
}

/// A default joint-in-time subset of `checkpoints`: the first, the one nearest K/10 and the
/// last (K = the last checkpoint), distinct; empty when fewer than two checkpoints exist.
/// The joint test has power against a wrong correlation time only where the stacked epochs
/// are correlated, so scenarios with a known correlation time should choose their own.
pub fn default_joint_steps(checkpoints: &[usize]) -> Vec<usize> {
    let mut c: Vec<usize> = checkpoints.to_vec();
    c.sort_unstable();
    c.dedup();
    if c.len() < 2 {
        return Vec::new();
    }
    let (first, last) = (c[0], c[c.len() - 1]);
    let target = last as f64 / 10.0;
    let mid = c[1..c.len() - 1].iter().copied().min_by(|a, b| {
        ((*a as f64) - target)
            .abs()
            .total_cmp(&((*b as f64) - target).abs())
    });
    let mut out = vec![first];
    out.extend(mid);
    out.push(last);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_checkpoints_cover_early_and_late_steps() {
        assert_eq!(default_checkpoints(0), Vec::<usize>::new());
        assert_eq!(default_checkpoints(1), vec![1]);
        assert_eq!(default_checkpoints(2), vec![1, 2]);
        assert_eq!(default_checkpoints(7), vec![1, 2, 5, 6, 7]);
        assert_eq!(default_checkpoints(10), vec![1, 2, 5, 9, 10]);
        let c = default_checkpoints(100);
        assert_eq!(c, vec![1, 2, 5, 10, 14, 19, 27, 37, 52, 72, 99, 100]);
        let c = default_checkpoints(1_000_000);
        assert_eq!(c.len(), 12);
        assert_eq!(c[c.len() - 2..], [999_999, 1_000_000]);
        assert_eq!(default_checkpoints(12), vec![1, 2, 5, 10, 11, 12]);
    }

    #[test]
    fn default_joint_steps_pick_first_tenth_last() {
        assert_eq!(
            default_joint_steps(&default_checkpoints(100)),
            vec![1, 10, 100]
        );
        assert_eq!(default_joint_steps(&[1, 2]), vec![1, 2]);
        assert!(default_joint_steps(&[3]).is_empty());
    }
}
