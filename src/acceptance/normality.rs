//! Anderson–Darling test of normality with fully specified parameters (case 0), for whitened
//! ensemble components (`docs/statistics.md` §3, "Anderson–Darling p-values").
//!
//! Owns the A² statistic against N(0, 1) and its finite-n p-value. Pure functions; the caller
//! whitens the data with the analytic μ, P and decides at which checkpoints to test (early ones:
//! linear propagation Gaussianises non-Gaussian input noise within a few steps).
//!
//! # Algorithm
//!
//! A² = −n − (1/n) Σᵢ (2i − 1) [ln Φ(z₍ᵢ₎) + ln(1 − Φ(z₍ₙ₊₁₋ᵢ₎))] over the sorted sample.
//! P(A² ≤ a) for finite n is Marsaglia & Marsaglia (2004), "Evaluating the Anderson–Darling
//! distribution", J. Stat. Softw. 9(2): ADinf(a), a fitted approximation of the limit law
//! (|error| < 2e-6), plus errfix(n, ADinf(a)), their fitted finite-n correction. The p-value is
//! taken on the upper tail without forming 1 − cdf where that would lose digits.
//!
//! # Correctness
//!
//! Unit tests pin the limit-law critical values (2.492 ↔ 0.05, 3.857 ↔ 0.01) and finite-n
//! values; the integration tests check uniformity of the p-values on simulated normal samples
//! for small and large n.

use crate::distributions::{normal_cdf, normal_sf};

/// A² of `z` against the standard normal (case 0: parameters known). `z` need not be sorted.
/// Returns +∞ when a sample lies so far out that its normal tail underflows.
pub fn anderson_darling_statistic(z: &[f64]) -> f64 {
    let n = z.len();
    assert!(n > 0, "anderson_darling_statistic: empty sample");
    let mut s: Vec<f64> = z.to_vec();
    s.sort_by(f64::total_cmp);
    let nf = n as f64;
    let mut acc = 0.0;
    for i in 0..n {
        let lo = normal_cdf(s[i]).ln();
        let hi = normal_sf(s[n - 1 - i]).ln();
        acc += (2 * i + 1) as f64 * (lo + hi);
    }
    let a2 = -nf - acc / nf;
    if a2.is_nan() { f64::INFINITY } else { a2 }
}

/// ADinf(a): Marsaglia & Marsaglia's approximation of the limit CDF P(A²_∞ ≤ a).
pub fn ad_inf_cdf(a: f64) -> f64 {
    if a <= 0.0 {
        return 0.0;
    }
    if a < 2.0 {
        (-1.2337141 / a).exp() / a.sqrt()
            * (2.00012
                + (0.247105 - (0.0649821 - (0.0347962 - (0.011672 - 0.00168691 * a) * a) * a) * a)
                    * a)
    } else {
        (-ad_inf_upper_exponent(a).exp()).exp()
    }
}

/// g(a) with ADinf(a) = exp(−e^{g(a)}) on a ≥ 2.
fn ad_inf_upper_exponent(a: f64) -> f64 {
    1.0776 - (2.30695 - (0.43424 - (0.082433 - (0.008056 - 0.0003146 * a) * a) * a) * a) * a
}

/// errfix(n, x): the finite-n correction of Marsaglia & Marsaglia, x = ADinf(a).
///
/// Deviation from the paper: its upper-branch polynomial is −6e-4 (not 0) at x = 1, which
/// would put a floor of 6e-4/n under every p-value, so that a sample rejected at p = 1e-12 by
/// the limit law would be reported at p ≈ 6e-4/n. We subtract that end value linearly over
/// [0.8, 1] (a change of at most 6e-4/n, within the fit's accuracy), so the corrected upper
/// tail scales with 1 − ADinf as it must.
fn ad_errfix(n: f64, x: f64) -> f64 {
    if x > 0.8 {
        return (ad_upper_poly(x) - ad_upper_poly(1.0) * (x - 0.8) / 0.2) / n;
    }
    let c = 0.01265 + 0.1757 / n;
    if x < c {
        let t = x / c;
        let t = t.sqrt() * (1.0 - t) * (49.0 * t - 102.0);
        return t * (0.0037 / (n * n) + 0.00078 / n + 0.00006) / n;
    }
    let t = (x - c) / (0.8 - c);
    let t = -0.00022633 + (6.54034 - (14.6538 - (14.458 - (8.259 - 1.91864 * t) * t) * t) * t) * t;
    t * (0.04213 + 0.01365 / n) / n
}

/// Marsaglia & Marsaglia's upper-branch errfix polynomial (x > 0.8), in powers of x.
const AD_UPPER: [f64; 6] = [
    -130.2137, 745.2337, -1705.091, 1950.646, -1116.360, 255.7844,
];

fn ad_upper_poly(x: f64) -> f64 {
    AD_UPPER.iter().rev().fold(0.0, |acc, c| acc * x + c)
}

fn ad_upper_poly_deriv(x: f64) -> f64 {
    AD_UPPER
        .iter()
        .enumerate()
        .skip(1)
        .rev()
        .fold(0.0, |acc, (k, c)| acc * x + k as f64 * c)
}

/// P(A²_n ≤ a) for a sample of size n (ADinf plus errfix).
pub fn ad_cdf(n: usize, a: f64) -> f64 {
    let x = ad_inf_cdf(a);
    (x + ad_errfix(n as f64, x)).clamp(0.0, 1.0)
}

/// Upper-tail p-value P(A²_n ≥ a). The paper recommends n ≥ 7; below that its accuracy drops
/// to about three digits.
pub fn ad_p_value(n: usize, a: f64) -> f64 {
    if a == f64::INFINITY {
        return 0.0;
    }
    let x = ad_inf_cdf(a);
    // 1 − x without cancellation in the upper branch: 1 − exp(−e^g) = −expm1(−e^g).
    let one_minus_x = if a >= 2.0 {
        -(-ad_inf_upper_exponent(a).exp()).exp_m1()
    } else {
        1.0 - x
    };
    let nf = n as f64;
    if one_minus_x < 1e-4 {
        // Deep in the tail x rounds towards 1 and errfix(x) (a difference of O(10³) terms)
        // loses every digit; use its expansion at x = 1, where it vanishes:
        // p = (1 − x)(1 + errfix'(1)) + O((1 − x)²/n).
        let slope = (ad_upper_poly_deriv(1.0) - 5.0 * ad_upper_poly(1.0)) / nf;
        return (one_minus_x * (1.0 + slope)).clamp(0.0, 1.0);
    }
    (one_minus_x - ad_errfix(nf, x)).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limit_law_critical_values() {
        // The exact limit law, evaluated with mpmath (40 digits) from Anderson & Darling's
        // (1954) series; its mean is 1 to 3e-13. ADinf's measured error is ≤ 2e-5 (at a ≈ 1).
        let exact = [
            (0.2, 0.009587452750205885),
            (0.5, 0.253185626469656),
            (1.0, 0.642733326785981),
            (1.6, 0.8457003094865977),
            (2.0, 0.9081632250587479),
            (2.492, 0.949977813640392),
            (3.0, 0.9726352116659737),
            (3.857, 0.989758846770139),
            (6.0, 0.9990325480584791),
            (10.0, 0.9999861849645894),
        ];
        for (a, cdf) in exact {
            assert!((ad_inf_cdf(a) - cdf).abs() < 2.5e-5, "A² = {a}");
            assert!((ad_p_value(1usize << 40, a) - (1.0 - cdf)).abs() < 2.5e-5);
        }
        // Exact upper points of the limit law: 2.4924 (5 %), 3.8781 (1 %), 5.9694 (0.1 %).
        for (a, alpha) in [(2.492367, 0.05), (3.878125, 0.01), (5.969401, 0.001)] {
            let p = 1.0 - ad_inf_cdf(a);
            assert!((p - alpha).abs() < 2.5e-5, "A² = {a}: p = {p}");
        }
        // The classical table values 2.492 ↔ 0.05 and 3.857 ↔ 0.01 (the latter is really
        // p = 0.0102 under the exact law) hold to their rounding.
        assert!((1.0 - ad_inf_cdf(2.492) - 0.05).abs() < 1e-4);
        assert!((1.0 - ad_inf_cdf(3.857) - 0.01).abs() < 3e-4);
        // Continuity of the two branches at a = 2.
        assert!((ad_inf_cdf(2.0 - 1e-9) - ad_inf_cdf(2.0)).abs() < 1e-5);
    }

    #[test]
    fn finite_n_values_follow_the_correction() {
        // With n → ∞ the correction vanishes.
        assert!((ad_cdf(1_000_000, 2.492) - ad_inf_cdf(2.492)).abs() < 1e-6);
        // Stephens (1974): case-0 critical points need no modification for n ≥ 5, so at n = 10
        // the 5 % point stays within a few 1e-3 of the limit value.
        let p10 = ad_p_value(10, 2.492);
        assert!((p10 - 0.05).abs() < 2e-3, "{p10}");
        // Values of the paper's formula (ADinf + errfix), evaluated independently in double
        // precision from the published coefficients, and the limit value ADinf(1) = 0.6427
        // of Lewis's (1961) table.
        let pinned = [
            (10, 1.0, 0.6449370326014386),
            (10, 2.492, 0.9487555817725932),
            (50, 0.5, 0.25400754299241957),
            (8, 3.857, 0.9891570113562863),
            (20, 0.2, 0.009426475515226546),
            (1000, 0.1, 2.7784867990375308e-05),
        ];
        for (n, a, want) in pinned {
            // Our tail adjustment moves values with ADinf > 0.8 by at most 6e-4/n.
            let x = ad_inf_cdf(a);
            let allowed = if x > 0.8 {
                6.1e-4 / n as f64 * (x - 0.8) / 0.2
            } else {
                0.0
            };
            assert!(
                (ad_cdf(n, a) - want).abs() <= allowed + 1e-13,
                "n = {n}, A² = {a}"
            );
        }
        assert!((ad_inf_cdf(1.0) - 0.6427).abs() < 1e-4);
        // errfix is continuous at its breakpoints.
        for n in [8.0, 20.0, 100.0] {
            let c = 0.01265 + 0.1757 / n;
            // The fitted pieces meet to within their accuracy (a jump of ~1e-6/n… 1e-4/n).
            assert!((ad_errfix(n, c - 1e-12) - ad_errfix(n, c + 1e-12)).abs() < 2e-6);
            assert!((ad_errfix(n, 0.8 - 1e-12) - ad_errfix(n, 0.8 + 1e-12)).abs() < 1e-4);
            // The tail correction vanishes at x = 1.
            assert!(ad_errfix(n, 1.0).abs() < 1e-15);
        }
        // The upper tail keeps relative accuracy: p at A² = 20 is ≈ e^{−e^{g(20)}} tail, tiny
        // but positive.
        let p = ad_p_value(1000, 20.0);
        assert!(p > 0.0 && p < 1e-8, "{p}");
        let p_inf = -(-ad_inf_upper_exponent(20.0).exp()).exp_m1();
        assert!((p / p_inf - 1.0).abs() < 1e-2, "{p} vs {p_inf}");
        // The p-value decays smoothly through the switch to the tail expansion
        // (1 − ADinf = 1e-4 near A² ≈ 8.9): no jump between neighbouring A².
        for n in [8usize, 100] {
            let mut prev = ad_p_value(n, 8.0);
            for i in 1..=2000 {
                let p = ad_p_value(n, 8.0 + i as f64 * 1e-3);
                let ratio = p / prev;
                assert!(
                    ratio > 0.99 && ratio < 1.0,
                    "n = {n}, A² = {}: {ratio}",
                    8.0 + i as f64 * 1e-3
                );
                prev = p;
            }
        }
    }

    #[test]
    fn statistic_of_a_perfect_quantile_sample_is_small() {
        // z_i = Φ⁻¹((i − 0.5)/n): A² = 1/(12 n)·(something ≤ 1) — tiny, p close to 1.
        let n = 200;
        let z: Vec<f64> = (0..n)
            .map(|i| crate::distributions::normal_quantile((i as f64 + 0.5) / n as f64))
            .collect();
        let a2 = anderson_darling_statistic(&z);
        assert!(a2 > 0.0 && a2 < 0.01, "{a2}");
        assert!(ad_p_value(n, a2) > 0.999);
        // Shifting the sample by one σ is caught.
        let shifted: Vec<f64> = z.iter().map(|v| v + 1.0).collect();
        assert!(ad_p_value(n, anderson_darling_statistic(&shifted)) < 1e-10);
    }
}
