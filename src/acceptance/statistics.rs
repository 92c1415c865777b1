//! The test statistics of the ensemble suite and their null distributions, as pure functions
//! of sample moments (`docs/statistics.md` §3).
//!
//! Owns the formulas only: each function takes moments that the caller has already restricted
//! (a state's marginal, or whitened range coordinates) and returns the statistic, its degrees of
//! freedom and the p-value. Which tests form the family, and on which data, is decided in
//! `evaluate`. No I/O.
//!
//! # Correctness
//!
//! For N iid Gaussian runs these null laws are exact, except the Bartlett-corrected LRT, whose
//! χ² law holds to O(n⁻²) (Anderson 2003, §10.8): x̄ ~ N(μ, P/N) gives the z and mean-χ² laws;
//! (N−1)C ~ W(N−1, P) and N·S₀ ~ W(N, P) about the known mean give the variance χ² laws.

use crate::distributions::{chi2_sf, chi2_two_sided_p, normal_two_sided_p};

use super::whiten::symmetric_eigenvalues;

/// A statistic with its null distribution's degrees of freedom and its p-value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Statistic {
    /// Value of the statistic (z for a normal law, the χ² value or ρL otherwise); +∞ for the
    /// LRT of a numerically singular sample covariance (p = 0), which reports clamp to `f64::MAX`.
    pub statistic: f64,
    /// Degrees of freedom of the null law (0 for a standard-normal statistic).
    pub dof: f64,
    /// p-value under the null law, in the tail the test uses (two-sided or upper).
    pub p_value: f64,
}

/// Per-state mean test: z = √N (x̄ − μ)/√P_ii ~ N(0, 1), two-sided.
pub fn mean_z(runs: usize, sample_mean: f64, mean: f64, variance: f64) -> Statistic {
    let z = (runs as f64).sqrt() * (sample_mean - mean) / variance.sqrt();
    Statistic {
        statistic: z,
        dof: 0.0,
        p_value: normal_two_sided_p(z),
    }
}

/// Per-state variance test about the known mean: Σ(x − μ)²/P_ii ~ χ²_N, two-sided.
///
/// Computed from the moments: Σ(x − μ)² = (N − 1) C_ii + N (x̄ − μ)².
pub fn var_chi2_known_mean(
    runs: usize,
    sample_mean: f64,
    sample_var: f64,
    mean: f64,
    variance: f64,
) -> Statistic {
    let nf = runs as f64;
    let d = sample_mean - mean;
    let t = ((nf - 1.0) * sample_var.max(0.0) + nf * d * d) / variance;
    Statistic {
        statistic: t,
        dof: nf,
        p_value: chi2_two_sided_p(nf, t),
    }
}

/// Per-state variance test about the sample mean: (N − 1) s²/P_ii ~ χ²_{N−1}, two-sided.
pub fn var_chi2_sample_mean(runs: usize, sample_var: f64, variance: f64) -> Statistic {
    let dof = runs as f64 - 1.0;
    let t = dof * sample_var.max(0.0) / variance;
    Statistic {
        statistic: t,
        dof,
        p_value: chi2_two_sided_p(dof, t),
    }
}

/// Joint mean test on whitened coordinates: N z̄ᵀz̄ ~ χ²_r, upper tail.
pub fn mean_chi2(runs: usize, whitened_mean: &[f64]) -> Statistic {
    let r = whitened_mean.len() as f64;
    let t = runs as f64 * whitened_mean.iter().map(|z| z * z).sum::<f64>();
    Statistic {
        statistic: t,
        dof: r,
        p_value: chi2_sf(r, t),
    }
}

/// Likelihood-ratio test of Σ = I for a whitened p × p second-moment matrix `s` (row-major)
/// with `n` degrees of freedom (n S ~ W_p(n, I) under H0).
///
/// L = n [tr S − ln det S − p]; with `bartlett`, ρL with ρ = 1 − (2p² + 3p − 1)/(6n(p + 1));
/// the result is referred to χ²_f, f = p(p + 1)/2, upper tail. A singular or indefinite S (a
/// range direction with no sample variance, eigenvalues ≤ 1e-12 λ_max) gives L = +∞, p = 0. Returns `None` when the
/// test is degenerate: p = 0 or n ≤ p (S is then singular by construction).
pub fn cov_lrt(s: &[f64], p: usize, n: f64, bartlett: bool) -> Option<Statistic> {
    assert_eq!(s.len(), p * p);
    if p == 0 || n <= p as f64 {
        return None;
    }
    let pf = p as f64;
    let f = pf * (pf + 1.0) / 2.0;
    // Eigenvalues below 1e-12 λ_max are rounding of an exactly singular S (a Wishart sample
    // with n > p never comes near that); treat them as 0 rather than report ln(rounding).
    let nonsingular = |ev: &[f64]| {
        let max = ev.iter().copied().fold(0.0, f64::max);
        max.is_finite() && ev.iter().all(|&l| l > 1e-12 * max)
    };
    let stat = match symmetric_eigenvalues(s, p) {
        Some(ev) if nonsingular(&ev) => {
            // Σ (λ − 1 − ln λ) is tr S − ln det S − p, summed termwise: each term ≥ 0 and
            // computed without cancellation between a large trace and a large log-determinant.
            let l: f64 = ev.iter().map(|&l| (l - 1.0) - l.ln()).sum();
            let rho = if bartlett {
                1.0 - (2.0 * pf * pf + 3.0 * pf - 1.0) / (6.0 * n * (pf + 1.0))
            } else {
                1.0
            };
            rho * n * l.max(0.0)
        }
        _ => f64::INFINITY,
    };
    Some(Statistic {
        statistic: stat,
        dof: f,
        p_value: chi2_sf(f, stat),
    })
}

/// Scale (trace) test of Σ = I for a whitened p × p second-moment matrix `s` (row-major) with
/// `n` degrees of freedom: T = n tr S ~ χ²_{n p} exactly under H0 (n S ~ W_p(n, I), whose
/// trace is a sum of n p squared standard normals), two-sided.
///
/// It answers one question — is the covariance too large or too small overall? — with one
/// degree of freedom of signal, so it pools a common variance error over every whitened
/// direction: against Σ = ρ I its z-score grows like (ρ − 1)√(n p/2), while the LRT spends
/// p(p + 1)/2 degrees of freedom and its power against a pure scale error does not grow with
/// p. Returns `None` for p = 0 or n ≤ 0.
pub fn cov_trace(s: &[f64], p: usize, n: f64) -> Option<Statistic> {
    assert_eq!(s.len(), p * p);
    if p == 0 || n <= 0.0 {
        return None;
    }
    let tr: f64 = (0..p).map(|i| s[i * p + i]).sum();
    let stat = n * tr.max(0.0);
    let dof = n * p as f64;
    Some(Statistic {
        statistic: stat,
        dof,
        p_value: chi2_two_sided_p(dof, stat),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variance_identity_from_moments() {
        // Σ(x − μ)² from moments equals the direct sum.
        let x = [1.0, 2.5, -0.5, 3.0];
        let mu = 0.5;
        let n = x.len();
        let mean = x.iter().sum::<f64>() / n as f64;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n as f64 - 1.0);
        let direct: f64 = x.iter().map(|v| (v - mu) * (v - mu)).sum();
        let s = var_chi2_known_mean(n, mean, var, mu, 2.0);
        assert!((s.statistic - direct / 2.0).abs() < 1e-14);
        assert_eq!(s.dof, 4.0);
    }

    #[test]
    fn lrt_is_zero_at_identity_and_infinite_when_singular() {
        let id = [1.0, 0.0, 0.0, 1.0];
        let s = cov_lrt(&id, 2, 100.0, true).unwrap();
        assert!(s.statistic.abs() < 1e-14 && (s.p_value - 1.0).abs() < 1e-14);
        assert_eq!(s.dof, 3.0);
        let sing = [1.0, 1.0, 1.0, 1.0];
        let s = cov_lrt(&sing, 2, 100.0, true).unwrap();
        assert_eq!(s.statistic, f64::INFINITY);
        assert_eq!(s.p_value, 0.0);
        assert!(cov_lrt(&id, 2, 2.0, true).is_none());
        // S = 2I, p = 1, n = 10: L = 10 (2 − ln 2 − 1); ρ = 1 − 4/120.
        let s = cov_lrt(&[2.0], 1, 10.0, true).unwrap();
        let want = (1.0 - 4.0 / 120.0) * 10.0 * (1.0 - 2f64.ln());
        assert!((s.statistic - want).abs() < 1e-13);
    }

    #[test]
    fn trace_test_law_and_tails() {
        // n tr S for S = I is exactly the χ² mean: p = 1 is the centre, two-sided.
        let s = cov_trace(&[1.0, 0.3, 0.3, 1.0], 2, 999.0).unwrap();
        assert_eq!((s.statistic, s.dof), (1998.0, 1998.0));
        assert!(s.p_value > 0.98);
        // Large dof (10⁴ runs × 50 directions): a 4σ excess, σ = √(2ν), has p ≈ 6.3e-5.
        let nu: f64 = 5.0e5;
        let sd = (2.0 * nu).sqrt();
        let p_hi = chi2_two_sided_p(nu, nu + 4.0 * sd);
        let p_lo = chi2_two_sided_p(nu, nu - 4.0 * sd);
        assert!((p_hi / 6.33e-5 - 1.0).abs() < 0.1, "{p_hi}");
        assert!((p_lo / 6.33e-5 - 1.0).abs() < 0.1, "{p_lo}");
        // Too small and too large are both rejected.
        let small = cov_trace(&[0.9], 1, 1.0e4).unwrap();
        let large = cov_trace(&[1.1], 1, 1.0e4).unwrap();
        assert!(small.p_value < 1e-10 && large.p_value < 1e-10);
        assert!(cov_trace(&[], 0, 10.0).is_none());
    }
}
