//! The second verdict: is a design filter consistent — is its actual error as large as the
//! covariance it reports? (`docs/filters.md` §5; Bar-Shalom, Li, Kirubarajan 2001 §5.4.)
//!
//! Owns the ensemble NEES and NIS tests and the verdict `consistent`, `optimistic` or
//! `pessimistic`. Over N independent runs of a consistent filter, Σ_r e_rᵀ P̂_k⁻¹ e_r ~
//! χ²(N·m_d) at every step k, and Σ_r ν_rᵀ S_k⁻¹ ν_r ~ χ²(N·c) at a measurement epoch. The
//! sums come from the ensemble's moments, exactly: Σ_r e_r e_rᵀ = (N − 1) C + N ē ēᵀ with C the
//! unbiased sample covariance about the sample mean ē, so Σ ε = tr(P̂⁻¹ ((N − 1) C + N ē ēᵀ)).
//! Each test is two-sided; Holm runs over the NEES tests at α and decides the verdict (a
//! rejected NEES above its mean m_d: optimistic; below: pessimistic; the most significant
//! rejection decides when they disagree); the NIS tests get their own Holm and are reported
//! beside it. The verdict is about the user's filter, not about truthsim: it changes no exit
//! code unless the caller asks.

use faer::Mat;

use super::analysis::spd_inverse;
use crate::acceptance::holm_adjust;
use crate::distributions::chi2_two_sided_p;

/// The moments one NEES or NIS test is computed from.
#[derive(Debug, Clone)]
pub struct ConsistencySet {
    /// The step k.
    pub step: usize,
    /// N runs.
    pub runs: u64,
    /// The sample mean (d).
    pub sample_mean: Vec<f64>,
    /// The unbiased sample covariance (d·d, row-major).
    pub sample_cov: Vec<f64>,
    /// What the filter reports: P̂_k for NEES, S_k for NIS (d × d).
    pub reported: Mat<f64>,
}

/// One NEES or NIS test.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ConsistencyTest {
    /// `nees` or `nis`.
    pub test: String,
    /// The step k.
    pub step: usize,
    /// N runs.
    pub runs: u64,
    /// The mean over the runs (NEES or NIS per run).
    pub mean: f64,
    /// Degrees of freedom per run (m_d or the channels).
    pub dof: usize,
    /// The sum over the runs, against χ²(N·dof).
    pub statistic: f64,
    /// Two-sided p-value.
    pub p_value: f64,
    /// Holm-adjusted over its own kind (NEES or NIS) at the filter.
    pub p_adjusted: f64,
    /// p_adjusted > α.
    pub passed: bool,
}

/// What the verdict says about the filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Consistency {
    /// No NEES test rejects: its errors are as large as it reports.
    Consistent,
    /// Its actual errors are larger than it reports.
    Optimistic,
    /// Its actual errors are smaller than it reports.
    Pessimistic,
}

impl Consistency {
    /// `consistent`, `optimistic` or `pessimistic`.
    pub fn as_str(&self) -> &'static str {
        match self {
            Consistency::Consistent => "consistent",
            Consistency::Optimistic => "optimistic",
            Consistency::Pessimistic => "pessimistic",
        }
    }
}

/// A filter's consistency verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct ConsistencyReport {
    /// The filter's name.
    pub name: String,
    /// Decided by the NEES tests.
    pub verdict: Consistency,
    /// The NEES tests, at the checkpoints.
    pub nees: Vec<ConsistencyTest>,
    /// The NIS tests, at the checkpoints that are measurement epochs.
    pub nis: Vec<ConsistencyTest>,
    /// Steps skipped and why (a reported covariance that is not positive definite).
    pub skipped: Vec<(usize, String)>,
}

/// Σ_r dᵣᵀ A⁻¹ dᵣ from the moments, or None when A is not positive definite.
fn normalized_sum(set: &ConsistencySet) -> Option<f64> {
    let d = set.sample_mean.len();
    let inv = spd_inverse(&set.reported)?;
    let n = set.runs as f64;
    let mut s = 0.0;
    for i in 0..d {
        for j in 0..d {
            let m2 =
                (n - 1.0) * set.sample_cov[i * d + j] + n * set.sample_mean[i] * set.sample_mean[j];
            s += inv[(j, i)] * m2;
        }
    }
    Some(s)
}

fn tests_of(
    kind: &str,
    sets: &[ConsistencySet],
    alpha: f64,
    skipped: &mut Vec<(usize, String)>,
) -> Vec<ConsistencyTest> {
    let mut out = Vec::new();
    for set in sets {
        let d = set.sample_mean.len();
        if d == 0 || set.runs < 2 {
            continue;
        }
        let Some(sum) = normalized_sum(set).filter(|s| s.is_finite()) else {
            skipped.push((
                set.step,
                format!("{kind}: the reported covariance is not positive definite"),
            ));
            continue;
        };
        let dof = set.runs as f64 * d as f64;
        out.push(ConsistencyTest {
            test: kind.to_string(),
            step: set.step,
            runs: set.runs,
            mean: sum / set.runs as f64,
            dof: d,
            statistic: sum,
            p_value: chi2_two_sided_p(dof, sum).clamp(0.0, 1.0),
            p_adjusted: 1.0,
            passed: true,
        });
    }
    let p: Vec<f64> = out.iter().map(|t| t.p_value).collect();
    for (t, a) in out.iter_mut().zip(holm_adjust(&p)) {
        t.p_adjusted = a;
        t.passed = a > alpha;
    }
    out
}

/// The consistency verdict of filter `name` at family-wise level `alpha` from its NEES sets
/// (error moments against P̂ at the checkpoints) and NIS sets (innovation moments against S).
pub fn judge(
    name: &str,
    nees: &[ConsistencySet],
    nis: &[ConsistencySet],
    alpha: f64,
) -> ConsistencyReport {
    let mut skipped = Vec::new();
    let nees = tests_of("nees", nees, alpha, &mut skipped);
    let nis = tests_of("nis", nis, alpha, &mut skipped);
    let verdict = match nees
        .iter()
        .filter(|t| !t.passed)
        .min_by(|a, b| a.p_value.total_cmp(&b.p_value))
    {
        None => Consistency::Consistent,
        Some(t) if t.mean > t.dof as f64 => Consistency::Optimistic,
        Some(_) => Consistency::Pessimistic,
    };
    ConsistencyReport {
        name: name.to_string(),
        verdict,
        nees,
        nis,
        skipped,
    }
}
