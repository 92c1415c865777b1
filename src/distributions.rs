//! Distribution functions used by the acceptance tests: normal, χ², Beta quantiles and the
//! Kolmogorov limit law, as small total functions over `f64`.
//!
//! Owns the p-value conventions (upper tail, two-sided equal-tail) so every test computes them
//! the same way. Everything here is a thin wrapper over `statrs` (regularized incomplete gamma
//! and beta functions, `erfc`) except the Kolmogorov series, which is written out. No sampling,
//! no I/O.
//!
//! # Correctness
//!
//! Tail probabilities are computed on the tail that is small (`erfc` for the normal, the upper
//! regularized gamma function for the χ² survival function), so p-values far below 1e-16 keep
//! their relative accuracy instead of rounding to zero as `1 − cdf` would. The unit tests pin
//! values against 30-digit mpmath references and exact identities. Known limit: statrs 0.19's
//! `erfc` is accurate to ~1e-9 relative only (truncated interval constants, fixed upstream in
//! statrs PR #412), so normal p-values carry that relative error; no decision depends on it.

use statrs::distribution::{Beta, ChiSquared, ContinuousCDF, Normal};
use statrs::function::erf::erfc;

/// Standard normal CDF Φ(x).
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * erfc(-x / std::f64::consts::SQRT_2)
}

/// Standard normal survival function 1 − Φ(x), accurate in the upper tail.
pub fn normal_sf(x: f64) -> f64 {
    0.5 * erfc(x / std::f64::consts::SQRT_2)
}

/// Two-sided p-value of a standard normal statistic: P(|Z| ≥ |z|) = erfc(|z|/√2).
pub fn normal_two_sided_p(z: f64) -> f64 {
    erfc(z.abs() / std::f64::consts::SQRT_2).min(1.0)
}

/// Standard normal quantile Φ⁻¹(p), p ∈ (0, 1).
pub fn normal_quantile(p: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "normal_quantile: p = {p} not in (0, 1)");
    Normal::standard().inverse_cdf(p)
}

fn chi2(dof: f64) -> ChiSquared {
    assert!(
        dof > 0.0 && dof.is_finite(),
        "χ² degrees of freedom must be positive and finite, got {dof}"
    );
    ChiSquared::new(dof).expect("valid χ² dof")
}

/// χ²_dof CDF P(X ≤ x).
pub fn chi2_cdf(dof: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x == f64::INFINITY {
        return 1.0;
    }
    chi2(dof).cdf(x)
}

/// χ²_dof survival function P(X > x), computed on the upper tail.
pub fn chi2_sf(dof: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 1.0;
    }
    if x == f64::INFINITY {
        return 0.0;
    }
    chi2(dof).sf(x)
}

/// Two-sided equal-tail p-value of a χ²_dof statistic: 2 min(F(x), 1 − F(x)), capped at 1.
pub fn chi2_two_sided_p(dof: f64, x: f64) -> f64 {
    let lower = chi2_cdf(dof, x);
    let upper = chi2_sf(dof, x);
    (2.0 * lower.min(upper)).min(1.0)
}

/// χ²_dof quantile F⁻¹(p), p ∈ (0, 1).
pub fn chi2_quantile(dof: f64, p: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "chi2_quantile: p = {p} not in (0, 1)");
    chi2(dof).inverse_cdf(p)
}

/// Beta(a, b) quantile, p ∈ [0, 1].
pub fn beta_quantile(a: f64, b: f64, p: f64) -> f64 {
    assert!(
        (0.0..=1.0).contains(&p),
        "beta_quantile: p = {p} not in [0, 1]"
    );
    Beta::new(a, b).expect("valid Beta shapes").inverse_cdf(p)
}

/// Survival function of the Kolmogorov distribution, Q(λ) = P(K > λ) with
/// K = sup |B(t)| of a Brownian bridge.
///
/// # Algorithm
///
/// For λ ≥ 1.18 the alternating series Q = 2 Σ_{k≥1} (−1)^{k−1} e^{−2k²λ²}; below it the
/// theta-function form 1 − (√(2π)/λ) Σ_{k≥1} e^{−(2k−1)²π²/(8λ²)}, each of which converges in a
/// handful of terms on its side.
pub fn kolmogorov_sf(lambda: f64) -> f64 {
    if lambda <= 0.0 {
        return 1.0;
    }
    if lambda < 1.18 {
        let mut s = 0.0;
        let c = std::f64::consts::PI * std::f64::consts::PI / (8.0 * lambda * lambda);
        for k in 1..=50 {
            let j = (2 * k - 1) as f64;
            let term = (-j * j * c).exp();
            s += term;
            if term < 1e-18 * s {
                break;
            }
        }
        (1.0 - (std::f64::consts::TAU).sqrt() / lambda * s).clamp(0.0, 1.0)
    } else {
        let mut s = 0.0;
        for k in 1..=100 {
            let kf = k as f64;
            let term = (-2.0 * kf * kf * lambda * lambda).exp();
            s += if k % 2 == 1 { term } else { -term };
            if term < 1e-18 {
                break;
            }
        }
        (2.0 * s).clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_table_values() {
        // References from mpmath at 30 digits. statrs 0.19's erf/erfc carries 1e-10 … 1e-9
        // relative error (its interval constants are truncated to 10 digits; fixed upstream in
        // statrs PR #412), so p-values are good to ~1e-9 relative: ample for any decision.
        let rel = |a: f64, b: f64| (a / b - 1.0).abs();
        assert!(rel(normal_cdf(1.959963984540054), 0.975) < 2e-9);
        assert!(rel(normal_two_sided_p(2.5758293035489004), 0.01) < 2e-9);
        // Far tail keeps relative accuracy: 1 − Φ(10) = 7.619853016486503e-24.
        assert!(rel(normal_sf(10.0), 7.619853016486503e-24) < 2e-9);
        assert!(rel(normal_sf(-3.0), 0.9986501019683699) < 2e-9);
        assert!(rel(normal_cdf(-8.0), 6.22096057427178e-16) < 2e-9);
        assert!((normal_quantile(0.975) - 1.959963984540054).abs() < 1e-8);
    }

    #[test]
    fn chi2_table_values() {
        // Upper 1 % points: χ²_1 6.634896601021214, χ²_10 23.209251158954356.
        assert!((chi2_sf(1.0, 6.634896601021214) - 0.01).abs() < 1e-11);
        assert!((chi2_sf(10.0, 23.209251158954356) - 0.01).abs() < 1e-12);
        // χ²_2 is Exp(1/2): P(X > x) = e^{−x/2}, also deep in the tail.
        assert!((chi2_sf(2.0, 100.0) / (-50.0f64).exp() - 1.0).abs() < 1e-10);
        assert!((chi2_cdf(2.0, 0.001) / (-(-0.0005f64).exp_m1()) - 1.0).abs() < 1e-10);
        // Two-sided: the 0.5 % points of χ²_10 (2.155856481 and 25.18817957) give p = 0.01.
        assert!((chi2_two_sided_p(10.0, 2.155856481) - 0.01).abs() < 1e-8);
        assert!((chi2_two_sided_p(10.0, 25.18817957) - 0.01).abs() < 1e-8);
        assert!((chi2_quantile(10.0, 0.99) - 23.209251158954356).abs() < 1e-8);
    }

    #[test]
    fn chi2_large_dof_matches_normal_limit() {
        // For dof = 2·10⁶ the standardized χ² is normal to O(1/√dof); the median is ≈ dof − 2/3.
        let dof = 2.0e6;
        let p = chi2_cdf(dof, dof - 2.0 / 3.0);
        assert!((p - 0.5).abs() < 1e-6, "median check {p}");
        // Wilson–Hilferty: P(X > dof + 3√(2dof)) ≈ Φ̄(2.99...) to 1e-4 relative at this dof.
        let x = dof + 3.0 * (2.0 * dof).sqrt();
        let wh = {
            let c = 2.0 / (9.0 * dof);
            ((x / dof).cbrt() - (1.0 - c)) / c.sqrt()
        };
        assert!((chi2_sf(dof, x) / normal_sf(wh) - 1.0).abs() < 1e-3);
    }

    #[test]
    fn kolmogorov_table_values() {
        // Asymptotic critical values: Q(1.2238) = 0.10, Q(1.3581) = 0.05, Q(1.6276) = 0.01.
        assert!((kolmogorov_sf(1.2238) - 0.10).abs() < 2e-4);
        assert!((kolmogorov_sf(1.3581) - 0.05).abs() < 2e-4);
        assert!((kolmogorov_sf(1.6276) - 0.01).abs() < 1e-4);
        // Both branches agree at the switch point.
        let a = kolmogorov_sf(1.18 - 1e-12);
        let b = kolmogorov_sf(1.18 + 1e-12);
        assert!((a - b).abs() < 1e-10);
        assert!((kolmogorov_sf(0.5) - 0.9639452436648751).abs() < 1e-9);
    }
}
