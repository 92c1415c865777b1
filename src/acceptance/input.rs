//! What the acceptance tests look at: [`AcceptanceInput`] and its parts, as plain data.
//!
//! Owns the input vocabulary — the moments at each checkpoint ([`CheckpointMoments`], also used
//! for the measurement moments), the stacked joint-in-time moments ([`JointMoments`]), the raw
//! states for the normality test ([`NormalitySample`]), the one-step innovations
//! ([`InnovationSample`]) and the p-values computed elsewhere ([`ExternalTest`]) — and the two
//! helpers that cut an engine's or a log's layout into it ([`select_stack`],
//! [`split_checkpoint_sample`]). Whether an input is well-formed is `validation`'s business; what
//! is done with it is `evaluation`'s. See `docs/statistics.md` §1 (using it) and §3 (what each
//! part is tested for); the stacked covariance is that of `docs/models.md` §7 (cross-epoch
//! covariance). Pure data, no I/O.

use serde::{Deserialize, Serialize};

use crate::model::StateInfo;

/// Ensemble and analytic moments of the n states at one checkpoint step.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointMoments {
    /// The checkpoint step k.
    pub step: usize,
    /// N, the number of runs the sample moments are over (≥ 2).
    pub runs: usize,
    /// μ_k (n).
    pub analytic_mean: Vec<f64>,
    /// P_k (n·n, row-major).
    pub analytic_cov: Vec<f64>,
    /// x̄_k (n).
    pub sample_mean: Vec<f64>,
    /// Unbiased sample covariance about x̄_k (n·n, row-major, divisor N − 1).
    pub sample_cov: Vec<f64>,
}

/// Moments of the states stacked over 2–3 checkpoints, [x(k₁); x(k₂); …] (dimension n·m), for
/// the joint-in-time test. The caller builds the analytic covariance: diagonal blocks P_{kᵢ},
/// block (j, i) for kⱼ > kᵢ equal to Φ(kⱼ, kᵢ) P_{kᵢ}.
#[derive(Debug, Clone, PartialEq)]
pub struct JointMoments {
    /// The stacked steps k₁, k₂, … (m ≥ 2, distinct), in stacking order.
    pub steps: Vec<usize>,
    /// N, the number of runs the sample moments are over (≥ 2).
    pub runs: usize,
    /// The stacked analytic mean [μ_{k₁}; μ_{k₂}; …] (n·m).
    pub analytic_mean: Vec<f64>,
    /// The stacked analytic covariance ((n·m)², row-major).
    pub analytic_cov: Vec<f64>,
    /// The stacked sample mean (n·m).
    pub sample_mean: Vec<f64>,
    /// Unbiased sample covariance of the stack ((n·m)², row-major, divisor N − 1).
    pub sample_cov: Vec<f64>,
}

/// Raw states of the first runs (at most 10 000) at one checkpoint, for the normality test.
/// The analytic μ, P are those of the checkpoint with the same step.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalitySample {
    /// The checkpoint step the states were taken at.
    pub step: usize,
    /// Row-major: run r's state is `states[r·n .. (r+1)·n]`.
    pub states: Vec<f64>,
}

/// One-step innovations of the sampled runs over step k → k+1: w = x_{k+1} − Φ_k x_k − Γ_k u_k
/// with the exact Φ_k. Under the model w ~ N(0, Qd_k), independent of x_k whatever P_k is, so
/// the tests on w see a wrong Qd (its scale, its cross-covariances, its distribution) that the
/// moments of x_k hide under a large P_k.
#[derive(Debug, Clone, PartialEq)]
pub struct InnovationSample {
    /// k: the innovation is over the step k → k+1.
    pub step: usize,
    /// Qd_k (n·n, row-major).
    pub qd: Vec<f64>,
    /// Row-major: run r's innovation is `w[r·n .. (r+1)·n]`.
    pub w: Vec<f64>,
    /// Per state, the size of the terms whose difference w_i is, |x_{k+1,i}| + Σ_j |Φ_ij x_{k,j}|
    /// (e.g. with |μ| + σ for |x|): the scale of the rounding error in w, which sets the
    /// tolerance of the exact-zero check of a state whose Qd variance is zero.
    pub scale: Vec<f64>,
}

impl InnovationSample {
    /// Number of runs in the sample.
    pub fn runs(&self, n: usize) -> usize {
        self.w.len() / n.max(1)
    }
}

/// A p-value computed elsewhere (a single-run test, a measurement test) that joins the Holm
/// family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExternalTest {
    /// The test's name, as reported.
    pub test: String,
    /// State index, or −1 when the test is not about one state.
    pub state: i64,
    /// The step the test is reported at.
    pub step: usize,
    /// The statistic (finite).
    pub statistic: f64,
    /// Degrees of freedom of its null law (finite).
    pub dof: f64,
    /// The raw p-value, in [0, 1].
    pub p_value: f64,
}

/// Everything the acceptance tests look at. Plain data: fill it from the engine or from a log.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AcceptanceInput {
    /// Names and units of the n states (at least one).
    pub states: Vec<StateInfo>,
    /// The moments at each checkpoint, one per distinct step.
    pub checkpoints: Vec<CheckpointMoments>,
    /// Stacked joint-in-time moment sets (may be empty).
    pub joint: Vec<JointMoments>,
    /// Raw states for the normality test, each at the step of a checkpoint.
    pub normality: Vec<NormalitySample>,
    /// p-values computed elsewhere that join the Holm family.
    pub external: Vec<ExternalTest>,
    /// Moments of the measurements y_k = H x_k + v_k at measurement epochs (analytic side:
    /// H μ_k and H P_k Hᵀ + R), tested like a checkpoint with the per-component and whole-vector
    /// tests, named with a `y_` prefix (`state` is then the measurement component). Empty
    /// without a measurement model.
    pub measurements: Vec<CheckpointMoments>,
    /// One-step innovations at the steps where the sample holds both k and k+1, tested against
    /// N(0, Qd_k) with the per-component and whole-vector tests and Anderson–Darling, named
    /// with a `w_` prefix ([`INNOVATION_PREFIX`](super::INNOVATION_PREFIX); `state` is the
    /// state component of w).
    pub innovations: Vec<InnovationSample>,
}

/// A design filter's estimation errors e = T x − x̂ (`docs/filters.md` §5), tested like the
/// states — the per-checkpoint tests, the joint-in-time tests, Anderson–Darling — against the
/// covariance analysis (μ_e, P_e), in the same Holm family as the states, every test and check
/// named with `prefix` (`e_<filter>_`). `input` holds the design states, the checkpoints, the
/// joint stacks and the normality samples of e (no measurements, innovations or external
/// tests: e alone is not Markov, so no one-step test applies).
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorSet {
    /// `e_<filter>_`.
    pub prefix: String,
    /// The error's moments, as for the states.
    pub input: AcceptanceInput,
}

/// Rows/columns of a stack over `all_steps` (each block `n` wide) restricted to the steps in
/// `subset`, in `subset` order: returns (mean, cov) of the sub-stack, or `None` when a step of
/// `subset` is not in `all_steps` or the lengths do not match. Use it to cut the joint-in-time
/// subset out of moments stacked over every checkpoint (analytic and sample alike).
pub fn select_stack(
    all_steps: &[usize],
    n: usize,
    mean: &[f64],
    cov: &[f64],
    subset: &[usize],
) -> Option<(Vec<f64>, Vec<f64>)> {
    let dim = all_steps.len() * n;
    if mean.len() != dim || cov.len() != dim * dim {
        return None;
    }
    let mut rows = Vec::with_capacity(subset.len() * n);
    for s in subset {
        let b = all_steps.iter().position(|k| k == s)?;
        rows.extend(b * n..(b + 1) * n);
    }
    let m = rows.iter().map(|&i| mean[i]).collect();
    let c = rows
        .iter()
        .flat_map(|&i| rows.iter().map(move |&j| cov[i * dim + j]))
        .collect();
    Some((m, c))
}

/// Splits states laid out `[run][checkpoint][state]` (runs × steps.len() × n) into one
/// [`NormalitySample`] per checkpoint step.
pub fn split_checkpoint_sample(steps: &[usize], n: usize, states: &[f64]) -> Vec<NormalitySample> {
    let c = steps.len();
    assert!(
        c > 0 && n > 0 && states.len().is_multiple_of(c * n),
        "split_checkpoint_sample: {} values are not runs × {c} × {n}",
        states.len()
    );
    let runs = states.len() / (c * n);
    steps
        .iter()
        .enumerate()
        .map(|(b, &step)| NormalitySample {
            step,
            states: (0..runs)
                .flat_map(|r| states[(r * c + b) * n..(r * c + b + 1) * n].iter().copied())
                .collect(),
        })
        .collect()
}

/// A borrowed view of one moment set (a checkpoint, a measurement epoch, an innovation sample
/// or a joint stack): what the structural pass and the tests read.
pub(super) struct View<'a> {
    /// Dimension of the set (n, m, or n·m for a stack).
    pub dim: usize,
    /// N, the number of runs behind the sample moments.
    pub runs: usize,
    /// Analytic mean.
    pub mu: &'a [f64],
    /// Analytic covariance (dim², row-major).
    pub p: &'a [f64],
    /// Sample mean.
    pub xbar: &'a [f64],
    /// Unbiased sample covariance (dim², row-major).
    pub c: &'a [f64],
}

impl<'a> View<'a> {
    /// The moments of a checkpoint (or of a measurement epoch).
    pub fn of_checkpoint(m: &'a CheckpointMoments) -> Self {
        View {
            dim: m.analytic_mean.len(),
            runs: m.runs,
            mu: &m.analytic_mean,
            p: &m.analytic_cov,
            xbar: &m.sample_mean,
            c: &m.sample_cov,
        }
    }

    /// The moments of a joint-in-time stack.
    pub fn of_joint(j: &'a JointMoments) -> Self {
        View {
            dim: j.analytic_mean.len(),
            runs: j.runs,
            mu: &j.analytic_mean,
            p: &j.analytic_cov,
            xbar: &j.sample_mean,
            c: &j.sample_cov,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stack_selection_and_sample_split() {
        // Two states over steps [1, 5, 9]: entry (i, j) of the stacked cov is 100 i + j.
        let steps = [1usize, 5, 9];
        let dim = 6;
        let mean: Vec<f64> = (0..dim).map(|i| i as f64).collect();
        let cov: Vec<f64> = (0..dim * dim)
            .map(|k| (100 * (k / dim) + k % dim) as f64)
            .collect();
        let (m, c) = select_stack(&steps, 2, &mean, &cov, &[9, 1]).unwrap();
        assert_eq!(m, vec![4.0, 5.0, 0.0, 1.0]);
        assert_eq!(c[0..4], [404.0, 405.0, 400.0, 401.0]);
        assert_eq!(c[8..12], [4.0, 5.0, 0.0, 1.0]);
        assert!(select_stack(&steps, 2, &mean, &cov, &[2]).is_none());
        // [run][checkpoint][state] with 2 runs, 3 checkpoints, 2 states.
        let states: Vec<f64> = (0..12).map(|v| v as f64).collect();
        let s = split_checkpoint_sample(&steps, 2, &states);
        assert_eq!(s[1].step, 5);
        assert_eq!(s[1].states, vec![2.0, 3.0, 8.0, 9.0]);
    }
}
