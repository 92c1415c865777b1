//! Tools of the calibration protocol (`docs/statistics.md` §7): exact binomial confidence
//! intervals for measured rejection rates and the Kolmogorov–Smirnov test of p-value uniformity.
//!
//! Owns nothing but these two functions; the calibration runs themselves (≥ 500 seeds of the
//! engine) live with whoever runs them. No sampling, no I/O.

use crate::distributions::{beta_quantile, kolmogorov_sf};

/// Clopper–Pearson (exact) two-sided confidence interval for a binomial proportion after `k`
/// successes in `n` trials, at confidence `conf` (e.g. 0.95).
///
/// # Algorithm
///
/// With γ = 1 − conf: lower = Beta⁻¹(γ/2; k, n − k + 1) (0 when k = 0), upper =
/// Beta⁻¹(1 − γ/2; k + 1, n − k) (1 when k = n). These are the p at which
/// P(X ≥ k | p) = γ/2 and P(X ≤ k | p) = γ/2 respectively (Clopper & Pearson 1934).
pub fn clopper_pearson(k: u64, n: u64, conf: f64) -> (f64, f64) {
    assert!(n > 0 && k <= n, "clopper_pearson: need 0 ≤ k ≤ n, n > 0");
    assert!(conf > 0.0 && conf < 1.0, "clopper_pearson: conf in (0, 1)");
    let g = 1.0 - conf;
    let (kf, nf) = (k as f64, n as f64);
    let lower = if k == 0 {
        0.0
    } else {
        beta_quantile(kf, nf - kf + 1.0, g / 2.0)
    };
    let upper = if k == n {
        1.0
    } else {
        beta_quantile(kf + 1.0, nf - kf, 1.0 - g / 2.0)
    };
    (lower, upper)
}

/// One-sample Kolmogorov–Smirnov test of `values` against U(0, 1). Returns (D, p).
///
/// # Algorithm
///
/// D = max_i max(i/n − u₍ᵢ₎, u₍ᵢ₎ − (i − 1)/n); p = Q_K((√n + 0.12 + 0.11/√n) D), Stephens'
/// (1970) finite-n modification of the Kolmogorov limit law, accurate to a few 1e-3 in p for
/// n ≥ 5 and better in the tail that matters.
pub fn ks_uniform(values: &[f64]) -> (f64, f64) {
    assert!(!values.is_empty(), "ks_uniform: no values");
    let mut u: Vec<f64> = values.to_vec();
    for &x in &u {
        assert!(x.is_finite(), "ks_uniform: non-finite value");
    }
    u.sort_by(f64::total_cmp);
    let n = u.len() as f64;
    let mut d: f64 = 0.0;
    for (i, &x) in u.iter().enumerate() {
        let x = x.clamp(0.0, 1.0);
        let i = i as f64;
        d = d.max((i + 1.0) / n - x).max(x - i / n);
    }
    let sn = n.sqrt();
    (d, kolmogorov_sf((sn + 0.12 + 0.11 / sn) * d))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn binom_tail_ge(k: u64, n: u64, p: f64) -> f64 {
        // Direct summation in log space: P(X ≥ k).
        let mut s = 0.0;
        for j in k..=n {
            let lc = statrs::function::factorial::ln_binomial(n, j);
            s += (lc + j as f64 * p.ln() + (n - j) as f64 * (-p).ln_1p()).exp();
        }
        s
    }

    #[test]
    fn clopper_pearson_defining_equations() {
        // 5 rejections in 500 seeds: the acceptable range docs/statistics.md §7 quotes at 0.01 is
        // [0.003, 0.023].
        let (lo, hi) = clopper_pearson(5, 500, 0.95);
        assert!(
            (lo - 0.00325).abs() < 5e-5 && (hi - 0.0232).abs() < 1e-4,
            "{lo} {hi}"
        );
        // The bounds solve P(X ≥ k | lo) = 0.025 and P(X ≤ k | hi) = 0.025.
        assert!((binom_tail_ge(5, 500, lo) - 0.025).abs() < 1e-9);
        assert!(((1.0 - binom_tail_ge(6, 500, hi)) - 0.025).abs() < 1e-9);
        let (lo0, hi0) = clopper_pearson(0, 100, 0.95);
        assert_eq!(lo0, 0.0);
        // k = 0: upper = 1 − (γ/2)^{1/n}.
        assert!((hi0 - (1.0 - 0.025f64.powf(0.01))).abs() < 1e-12);
        assert_eq!(clopper_pearson(100, 100, 0.95).1, 1.0);
    }

    #[test]
    fn ks_uniform_on_grids() {
        // A perfect midpoint grid has D = 1/(2n) and a p-value near 1.
        let n = 1000;
        let grid: Vec<f64> = (0..n).map(|i| (i as f64 + 0.5) / n as f64).collect();
        let (d, p) = ks_uniform(&grid);
        assert!((d - 0.5 / n as f64).abs() < 1e-15 && p > 0.999);
        // All values squeezed into [0, 0.5]: D = 0.5, p ≈ 0.
        let squeezed: Vec<f64> = grid.iter().map(|x| x / 2.0).collect();
        let (d, p) = ks_uniform(&squeezed);
        assert!((d - 0.5).abs() < 1e-3 && p < 1e-100);
    }
}
