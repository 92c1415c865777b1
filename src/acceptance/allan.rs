//! Allan variance of a simulated sensor error against its closed forms, with a χ² test per
//! cluster size whose degrees of freedom come from the estimator's exact moments
//! (`docs/statistics.md` §4, "Allan variance").
//!
//! Owns the overlapping estimator, the continuous and exactly-sampled closed forms (white
//! noise, random walk, first-order Gauss–Markov) and the exact mean/variance of the estimator
//! for a sum of those noises. Pure functions, no I/O.
//!
//! # Algorithm
//!
//! Overlapping estimator at cluster size m (τ = m·dt): with block means ȳⱼ of m samples,
//! σ̂²(m) = (1/2M) Σ_{j<M} (ȳ_{j+m} − ȳⱼ)², M = n − 2m + 1 (identical to `allantools.oadev`).
//!
//! Exact moments: each difference dⱼ = ȳ_{j+m} − ȳⱼ is a fixed linear filter of the series, so
//! the dⱼ form a stationary Gaussian sequence with autocovariance ρ_d(h) (closed forms per
//! noise below, summed over independent noises). Then E σ̂² = ρ_d(0)/2 and
//! Var σ̂² = (1/2M²) Σ_{|h|<M} (M − |h|) ρ_d(h)² (Isserlis). The test refers ν σ̂²/E to χ²_ν
//! with the Satterthwaite EDF ν = 2E²/Var, two-sided.
//!
//! ρ_d for each noise (a = the ±1 difference filter of length 2m, A(h) its autocorrelation,
//! A(h) = 2m − 3h for h ≤ m, h − 2m for m ≤ h < 2m):
//! * white samples of variance s²: ρ_d(h) = s² A(h)/m²;
//! * point samples of a random walk with increment variance q: dⱼ = (1/m) Σ c_l w_{j+l} with the
//!   triangular filter c = (1, 2, …, m, …, 2, 1), so ρ_d(h) = q T(h)/m², T the autocorrelation
//!   of c (a fourfold box convolution, computed exactly in integers);
//! * a stationary sampled Gauss–Markov r(l) = s² φ^|l|: ρ_d = (A ⋆ r)/m², computed for all h by
//!   one forward and one backward first-order recursion.
//!
//! # Correctness
//!
//! The unit tests check ρ_d(0)/2 against the closed forms σ²/m (white), K²τ/3 + K²dt/(6m)
//! (sampled random walk) and (4V(m) − V(2m))/(2m²) (sampled Gauss–Markov); the integration
//! tests check the estimator's mean and the test's rejection rate on simulated series.

use crate::distributions::{chi2_quantile, chi2_two_sided_p};
use crate::error::InputError;

use super::single_run::SeriesTest;

/// One independent noise in a rate series y_k sampled at dt.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AllanNoise {
    /// iid samples of variance `var` (white rate noise with two-sided PSD N²: var = N²/dt).
    White {
        /// Variance of one sample, (unit of y)².
        var: f64,
    },
    /// Point samples of a random walk whose increment per sample has variance `increment_var`
    /// (rate random walk with PSD K²: increment_var = K² dt).
    RandomWalk {
        /// Variance of the walk's increment over one sample interval, (unit of y)².
        increment_var: f64,
    },
    /// Stationary sampled first-order Gauss–Markov, r(l) = var · φ^|l| (φ = e^{−dt/Tc}).
    GaussMarkov {
        /// Stationary variance σ² of the process, (unit of y)².
        var: f64,
        /// Lag-one autocorrelation φ = e^{−dt/Tc} of the samples (dimensionless, in (0, 1)).
        phi: f64,
    },
}

impl AllanNoise {
    /// White noise with density `n_density` (units/√Hz, σ²(τ) = N²/τ) sampled at `dt_s`.
    pub fn white(n_density: f64, dt_s: f64) -> Result<Self, InputError> {
        positive("n_density", n_density)?;
        positive("dt_s", dt_s)?;
        Ok(AllanNoise::White {
            var: n_density * n_density / dt_s,
        })
    }
    /// Random walk driven by white noise of density `k_density` (σ²(τ) = K²τ/3), at `dt_s`.
    pub fn random_walk(k_density: f64, dt_s: f64) -> Result<Self, InputError> {
        positive("k_density", k_density)?;
        positive("dt_s", dt_s)?;
        Ok(AllanNoise::RandomWalk {
            increment_var: k_density * k_density * dt_s,
        })
    }
    /// First-order Gauss–Markov with stationary variance `sigma2` and correlation time `tc_s`.
    pub fn gauss_markov(sigma2: f64, tc_s: f64, dt_s: f64) -> Result<Self, InputError> {
        positive("sigma2", sigma2)?;
        positive("tc_s", tc_s)?;
        positive("dt_s", dt_s)?;
        Ok(AllanNoise::GaussMarkov {
            var: sigma2,
            phi: (-dt_s / tc_s).exp(),
        })
    }
}

fn positive(key: &str, v: f64) -> Result<(), InputError> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(InputError::at(
            key,
            format!("must be > 0 and finite, got {v}"),
        ))
    }
}

/// Continuous white noise: σ²(τ) = N²/τ (exact for the sampled process at τ = m·dt too).
pub fn avar_white(n_density: f64, tau_s: f64) -> f64 {
    n_density * n_density / tau_s
}

/// Continuous random walk: σ²(τ) = K²τ/3.
pub fn avar_random_walk(k_density: f64, tau_s: f64) -> f64 {
    k_density * k_density * tau_s / 3.0
}

/// Point-sampled random walk at τ = m·dt: σ²(τ) = K²τ/3 + K² dt/(6m).
pub fn avar_random_walk_sampled(k_density: f64, dt_s: f64, m: usize) -> f64 {
    let k2 = k_density * k_density;
    let tau = m as f64 * dt_s;
    k2 * tau / 3.0 + k2 * dt_s / (6.0 * m as f64)
}

/// Continuous first-order Gauss–Markov with R(u) = σ² e^{−|u|/Tc}:
/// σ²(τ) = (2σ²Tc/τ) [1 − (Tc/(2τ)) (3 − 4e^{−τ/Tc} + e^{−2τ/Tc})].
pub fn avar_gauss_markov(sigma2: f64, tc_s: f64, tau_s: f64) -> f64 {
    let x = tau_s / tc_s;
    // bracket = 1 − (3 − 4e^{−x} + e^{−2x})/(2x) cancels to x²/3 + O(x³) for small x: there, use
    // its power series −½ Σ_{k≥3} c_k x^{k−1}/k!, c_k = (−2)^k − 4(−1)^k (relative error ε).
    let bracket = if x < 0.5 {
        let mut s = 0.0;
        let mut xk_over_fact = x / 2.0; // x^{k−1}/k! at k = 2
        for k in 3..40 {
            xk_over_fact *= x / k as f64;
            let c = (-2.0f64).powi(k) - 4.0 * (-1.0f64).powi(k);
            let term = c * xk_over_fact;
            s += term;
            if term.abs() < 1e-18 * s.abs() {
                break;
            }
        }
        -0.5 * s
    } else {
        1.0 - (-4.0 * (-x).exp_m1() + (-2.0 * x).exp_m1()) / (2.0 * x)
    };
    2.0 * sigma2 / x * bracket
}

/// Exact Allan variance of a stationary sampled process at cluster size m:
/// (4V(m) − V(2m))/(2m²), V(k) = Σ_{|l|<k} (k − |l|) r(l).
pub fn avar_stationary_sampled(r: impl Fn(usize) -> f64, m: usize) -> f64 {
    assert!(m >= 1);
    let v = |k: usize| {
        let mut s = k as f64 * r(0);
        for l in 1..k {
            s += 2.0 * (k - l) as f64 * r(l);
        }
        s
    };
    (4.0 * v(m) - v(2 * m)) / (2.0 * (m * m) as f64)
}

/// Overlapping Allan variance of `y` at cluster size `m` (needs n ≥ 2m).
pub fn overlapping_avar(y: &[f64], m: usize) -> f64 {
    let n = y.len();
    assert!(m >= 1 && n >= 2 * m, "overlapping_avar: need n ≥ 2m, m ≥ 1");
    // Remove the mean first: the estimator is offset-invariant, the cumulative sum is not.
    let mean = y.iter().sum::<f64>() / n as f64;
    let mut cs = Vec::with_capacity(n + 1);
    cs.push(0.0);
    let mut acc = 0.0;
    for v in y {
        acc += v - mean;
        cs.push(acc);
    }
    let big_m = n - 2 * m + 1;
    let mut s = 0.0;
    for j in 0..big_m {
        let d = (cs[j + 2 * m] - 2.0 * cs[j + m] + cs[j]) / m as f64;
        s += d * d;
    }
    s / (2.0 * big_m as f64)
}

/// Exact mean and variance of the overlapping estimator and its Satterthwaite EDF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AllanMoments {
    /// E σ̂²(m) = ρ_d(0)/2, the expected Allan variance at this cluster size, (unit of y)².
    pub mean: f64,
    /// Var σ̂²(m), the exact variance of the estimator, (unit of y)⁴.
    pub variance: f64,
    /// ν = 2 E²/Var.
    pub edf: f64,
}

/// Autocovariance of the ±1 difference filter, A(h), h ≥ 0.
fn diff_filter_autocorr(m: usize, h: usize) -> f64 {
    let (m, h) = (m as f64, h as f64);
    if h <= m {
        2.0 * m - 3.0 * h
    } else if h < 2.0 * m {
        h - 2.0 * m
    } else {
        0.0
    }
}

/// T(h), h = 0 … 2m − 2: autocorrelation of the triangle (1, …, m, …, 1), exact in integers.
fn triangle_autocorr(m: usize) -> Vec<f64> {
    // Fourfold convolution of a box of length m; T(h) is its value at offset 2m − 2 + h.
    let mut v: Vec<i128> = vec![1; m];
    for _ in 0..3 {
        let len = v.len() + m - 1;
        let mut prefix = Vec::with_capacity(v.len() + 1);
        prefix.push(0i128);
        for &x in &v {
            let last = *prefix.last().expect("non-empty");
            prefix.push(last + x);
        }
        v = (0..len)
            .map(|i| {
                let hi = (i + 1).min(v.len());
                let lo = (i + 1).saturating_sub(m);
                prefix[hi] - prefix[lo]
            })
            .collect();
    }
    (0..2 * m - 1).map(|h| v[2 * m - 2 + h] as f64).collect()
}

/// ρ_d(h) for h = 0 … len − 1 of a sum of independent noises at cluster size m.
fn difference_autocov(noise: &[AllanNoise], m: usize, len: usize) -> Vec<f64> {
    let mut rho = vec![0.0; len];
    let m2 = (m * m) as f64;
    for comp in noise {
        match *comp {
            AllanNoise::White { var } => {
                for (h, r) in rho.iter_mut().enumerate().take(2 * m) {
                    *r += var * diff_filter_autocorr(m, h) / m2;
                }
            }
            AllanNoise::RandomWalk { increment_var } => {
                for (h, t) in triangle_autocorr(m).into_iter().enumerate().take(len) {
                    rho[h] += increment_var * t / m2;
                }
            }
            AllanNoise::GaussMarkov { var, phi } => {
                // (A ⋆ r)(h) = s² [Σ_{k≤h} A(k) φ^{h−k} + Σ_{k>h} A(k) φ^{k−h}], A symmetric
                // with support |k| < 2m.
                let span = 2 * m - 1;
                let a = |k: i64| diff_filter_autocorr(m, k.unsigned_abs() as usize);
                // Backward part B(h) = φ (A(h + 1) + B(h + 1)), B(2m − 1) = 0, for 0 ≤ h < 2m − 1.
                let mut back = vec![0.0; span + 1];
                for h in (0..span).rev() {
                    back[h] = phi * (a(h as i64 + 1) + back[h + 1]);
                }
                // Forward part F(h) = φ F(h − 1) + A(h), from k = −(2m − 1).
                let mut f = 0.0;
                for k in -(span as i64)..0 {
                    f = phi * f + a(k);
                }
                for (h, r) in rho.iter_mut().enumerate() {
                    f = phi * f + a(h as i64);
                    let b = if h < span { back[h] } else { 0.0 };
                    *r += var * (f + b) / m2;
                    if h >= span && f.abs() < 1e-300 {
                        break;
                    }
                }
            }
        }
    }
    rho
}

/// Exact moments of the overlapping estimator at cluster size `m` for a series of length `n`.
pub fn allan_moments(noise: &[AllanNoise], n: usize, m: usize) -> AllanMoments {
    assert!(m >= 1 && n >= 2 * m, "allan_moments: need n ≥ 2m, m ≥ 1");
    assert!(!noise.is_empty(), "allan_moments: no noise component");
    let big_m = n - 2 * m + 1;
    let rho = difference_autocov(noise, m, big_m);
    let mean = rho[0] / 2.0;
    let mut s = big_m as f64 * rho[0] * rho[0];
    for (h, r) in rho.iter().enumerate().skip(1) {
        s += 2.0 * (big_m - h) as f64 * r * r;
    }
    let variance = s / (2.0 * (big_m * big_m) as f64);
    AllanMoments {
        mean,
        variance,
        edf: 2.0 * mean * mean / variance,
    }
}

/// Octave cluster sizes m = 1, 2, 4, … with m ≤ n / `min_clusters` (at least 1 value when
/// n ≥ 2).
pub fn octave_cluster_sizes(n: usize, min_clusters: usize) -> Vec<usize> {
    let limit = (n / min_clusters.max(2)).max(1);
    let mut out = Vec::new();
    let mut m = 1usize;
    while m <= limit && 2 * m <= n {
        out.push(m);
        m *= 2;
    }
    out
}

/// One χ² test per cluster size: ν σ̂²/E ~ χ²_ν, two-sided; named `allan_m{m}`.
pub fn allan_tests(y: &[f64], noise: &[AllanNoise], cluster_sizes: &[usize]) -> Vec<SeriesTest> {
    cluster_sizes
        .iter()
        .map(|&m| {
            let avar = overlapping_avar(y, m);
            let mo = allan_moments(noise, y.len(), m);
            let t = mo.edf * avar / mo.mean;
            SeriesTest {
                test: format!("allan_m{m}"),
                statistic: t,
                dof: mo.edf,
                p_value: chi2_two_sided_p(mo.edf, t),
            }
        })
        .collect()
}

/// Equal-tail confidence interval for the Allan *deviation* from an estimate σ̂² with EDF ν:
/// [σ̂ √(ν/χ²_{ν,1−γ/2}), σ̂ √(ν/χ²_{ν,γ/2})], γ = 1 − conf.
pub fn adev_confidence_interval(avar_hat: f64, edf: f64, conf: f64) -> (f64, f64) {
    let g = 1.0 - conf;
    let s = avar_hat.sqrt();
    (
        s * (edf / chi2_quantile(edf, 1.0 - g / 2.0)).sqrt(),
        s * (edf / chi2_quantile(edf, g / 2.0)).sqrt(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_means_match_closed_forms() {
        let dt = 0.01;
        for m in [1usize, 2, 3, 8, 64, 1000] {
            let n = 4 * m + 10;
            // White: σ²/m = N²/τ.
            let w = AllanNoise::white(0.3, dt).unwrap();
            let e = allan_moments(&[w], n, m).mean;
            let want = avar_white(0.3, m as f64 * dt);
            assert!((e / want - 1.0).abs() < 1e-13, "white m = {m}");
            // Random walk: K²τ/3 + K²dt/(6m).
            let rw = AllanNoise::random_walk(0.05, dt).unwrap();
            let e = allan_moments(&[rw], n, m).mean;
            let want = avar_random_walk_sampled(0.05, dt, m);
            assert!((e / want - 1.0).abs() < 1e-13, "rw m = {m}: {e} vs {want}");
            // Gauss–Markov: (4V(m) − V(2m))/(2m²).
            let gm = AllanNoise::gauss_markov(2.0, 0.5, dt).unwrap();
            let AllanNoise::GaussMarkov { var, phi } = gm else {
                unreachable!()
            };
            let e = allan_moments(&[gm], n, m).mean;
            let want = avar_stationary_sampled(|l| var * phi.powi(l as i32), m);
            assert!((e / want - 1.0).abs() < 1e-10, "gm m = {m}: {e} vs {want}");
        }
    }

    #[test]
    fn sampled_gauss_markov_approaches_the_continuous_closed_form() {
        // dt ≪ τ and dt ≪ Tc: the exact discrete value matches the continuous form to ~2e-3.
        let (sigma2, tc, dt): (f64, f64, f64) = (1.5, 10.0, 0.01);
        let phi = (-dt / tc).exp();
        for m in [100usize, 1000, 4000] {
            let tau = m as f64 * dt;
            let discrete = avar_stationary_sampled(|l| sigma2 * phi.powi(l as i32), m);
            let cont = avar_gauss_markov(sigma2, tc, tau);
            assert!((discrete / cont - 1.0).abs() < 2e-3, "m = {m}");
        }
        // Limits: q_c²τ/3 for τ ≪ Tc, 2σ²Tc/τ for τ ≫ Tc.
        let qc2 = 2.0 * sigma2 / tc;
        assert!((avar_gauss_markov(sigma2, tc, 1e-4) / (qc2 * 1e-4 / 3.0) - 1.0).abs() < 1e-4);
        assert!(
            (avar_gauss_markov(sigma2, tc, 1e6) / (2.0 * sigma2 * tc / 1e6) - 1.0).abs() < 1e-4
        );
        // Both branches of the closed form (series below x = 0.5, expm1 form above) against
        // 30-digit evaluations (σ² = Tc = 1).
        for (x, want) in [
            (1e-3, 6.66166899916691e-4),
            (0.01, 6.616899169120748e-3),
            (0.4999, 0.23294212284217332),
            (0.5, 0.23297279071636549),
        ] {
            let v = avar_gauss_markov(1.0, 1.0, x);
            assert!((v / want - 1.0).abs() < 1e-14, "x = {x}: {v}");
        }
    }

    #[test]
    fn white_noise_variance_matches_direct_quadratic_form() {
        // For m = 1 and white noise, dⱼ = y_{j+1} − yⱼ, ρ_d = s²(2, −1, 0, …): Var σ̂² has the
        // closed form (s⁴/(2M²)) (4M + 2(M − 1)).
        let n = 101;
        let mo = allan_moments(&[AllanNoise::White { var: 1.0 }], n, 1);
        let big_m = (n - 1) as f64;
        let want = (4.0 * big_m + 2.0 * (big_m - 1.0)) / (2.0 * big_m * big_m);
        assert!((mo.variance - want).abs() < 1e-15);
        assert!((mo.mean - 1.0).abs() < 1e-15);
    }

    #[test]
    fn triangle_autocorrelation_is_exact() {
        let m = 5;
        let c: Vec<f64> = (0..2 * m - 1)
            .map(|s| (s + 1).min(2 * m - 1 - s) as f64)
            .collect();
        let t = triangle_autocorr(m);
        for h in 0..2 * m - 1 {
            let direct: f64 = (0..c.len() - h).map(|l| c[l] * c[l + h]).sum();
            assert_eq!(t[h], direct);
        }
        // T(0) = m(2m² + 1)/3.
        assert_eq!(t[0], (m * (2 * m * m + 1) / 3) as f64);
    }

    #[test]
    fn estimator_on_a_deterministic_series() {
        // A linear ramp y_k = k: ȳ_{j+m} − ȳⱼ = m for every j, so σ̂² = m²/2.
        let y: Vec<f64> = (0..100).map(|k| k as f64).collect();
        for m in [1usize, 3, 10] {
            assert!((overlapping_avar(&y, m) - (m * m) as f64 / 2.0).abs() < 1e-9);
        }
        assert_eq!(octave_cluster_sizes(1000, 10), vec![1, 2, 4, 8, 16, 32, 64]);
    }
}
