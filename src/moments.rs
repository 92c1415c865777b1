//! The moments vocabulary every stage shares: the mean and covariance of a set of vectors at one
//! epoch ([`Moments`]) and over a stack of epochs ([`StackedMoments`]).
//!
//! The engine produces them, the log writes and reads them (its `truthsim.Moments` and
//! `truthsim.JointMoments` schemas, `docs/log-format.md`), the acceptance tests consume them.
//! Plain data: no arithmetic beyond reading it.

/// Moments of one epoch: the mean and covariance of `runs` samples — the one type the engine's
/// results, the log (its `truthsim.Moments` schema) and the acceptance input share.
///
/// For a sample, `cov` is the unbiased sample covariance about the sample mean; for the
/// analytic side `runs` is 0 and `mean`, `cov` are the exact μ_k, P_k. `cov` is n·n row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    /// The step k (t_k = k·dt).
    pub step: usize,
    /// Runs in the sample (0: analytic moments).
    pub runs: u64,
    /// Mean, n values.
    pub mean: Vec<f64>,
    /// Covariance, n·n row-major.
    pub cov: Vec<f64>,
}

impl Moments {
    /// The dimension n.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// √diag(cov): the standard deviation of each component.
    pub fn std(&self) -> Vec<f64> {
        (0..self.dim()).map(|i| self.std_of(i)).collect()
    }

    /// The standard deviation of component i, √cov_ii.
    pub fn std_of(&self, i: usize) -> f64 {
        self.cov[i * self.dim() + i].max(0.0).sqrt()
    }
}

/// Moments of the stacked vector [x(k_1); …; x(k_C)] over the acceptance checkpoints.
#[derive(Debug, Clone, PartialEq)]
pub struct StackedMoments {
    /// The checkpoint steps k_1 < … < k_C.
    pub steps: Vec<usize>,
    /// Runs in the sample.
    pub runs: u64,
    /// C·n: `mean[c·n + i]` is component i at `steps[c]`.
    pub mean: Vec<f64>,
    /// (C·n) × (C·n) row-major, unbiased about the sample mean.
    pub cov: Vec<f64>,
}
