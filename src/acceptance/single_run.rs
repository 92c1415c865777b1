//! Tests on one long run of a stationary first-order Gauss–Markov state (`docs/statistics.md`
//! §4, "Gauss–Markov series"): the sampled process is AR(1), x_{k+1} = φ x_k + e_k with
//! φ = e^{−βT}, e_k ~ N(0, q_d), q_d = P∞ (1 − φ²).
//!
//! Owns the series statistics and their null laws; each function returns a [`SeriesTest`] that
//! can join the acceptance family through [`SeriesTest::external`]. The series is the
//! deviation from the known mean (mean 0) and starts in the stationary law x₀ ~ N(0, P∞)
//! (the prewhitened tests do not need that; the variance and autocovariance tests do).
//! Pure functions, no I/O.
//!
//! # Correctness
//!
//! The prewhitened residuals of the exact AR(1) are iid N(0, q_d), so the prewhitened variance
//! χ²_{n−1} law is exact and Ljung–Box is χ²_H asymptotically. The stationary-variance and
//! autocovariance tests use the *exact* finite-n variance of the estimator (Isserlis'
//! theorem), then a normal approximation that holds once the run spans many correlation times.

use crate::error::InputError;

use super::ExternalTest;
use crate::distributions::{chi2_sf, chi2_two_sided_p, normal_two_sided_p};

/// The result of one series test.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesTest {
    /// Test name as it appears in reports, e.g. `ar1_coefficient`, `autocov_lag50`,
    /// `allan_m4`, `welch_global`.
    pub test: String,
    /// Value of the test statistic (a z-score for N(0, 1) laws, the χ² value otherwise).
    pub statistic: f64,
    /// Degrees of freedom of the null law (0 for N(0, 1)).
    pub dof: f64,
    /// p-value under the null law, with the tail (two-sided or upper) the test documents.
    pub p_value: f64,
}

impl SeriesTest {
    /// This test as a member of the acceptance family, labelled with a state and a step.
    pub fn external(&self, state: i64, step: usize) -> ExternalTest {
        ExternalTest {
            test: self.test.clone(),
            state,
            step,
            statistic: self.statistic.clamp(-f64::MAX, f64::MAX),
            dof: self.dof,
            p_value: self.p_value,
        }
    }
}

/// The sampled Gauss–Markov (AR(1)) model of a series.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ar1Model {
    /// φ = e^{−βT}, |φ| < 1.
    pub phi: f64,
    /// Stationary variance P∞ > 0.
    pub p_inf: f64,
}

impl Ar1Model {
    /// The AR(1) model with coefficient `phi` (|φ| < 1) and stationary variance `p_inf`
    /// (> 0, finite, in the series' unit squared); an [`InputError`] names the bad argument.
    pub fn new(phi: f64, p_inf: f64) -> Result<Self, InputError> {
        if phi.is_nan() || phi.abs() >= 1.0 {
            return Err(InputError::at(
                "phi",
                format!("must satisfy |φ| < 1, got {phi}"),
            ));
        }
        if !(p_inf > 0.0 && p_inf.is_finite()) {
            return Err(InputError::at("p_inf", format!("must be > 0, got {p_inf}")));
        }
        Ok(Ar1Model { phi, p_inf })
    }

    /// From the continuous model ẋ = −βx + w with stationary variance `p_inf`, sampled at `dt_s`.
    pub fn from_gauss_markov(beta_per_s: f64, p_inf: f64, dt_s: f64) -> Result<Self, InputError> {
        if !(beta_per_s > 0.0 && beta_per_s.is_finite()) {
            return Err(InputError::at(
                "beta_per_s",
                format!("must be > 0, got {beta_per_s}"),
            ));
        }
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return Err(InputError::at("dt_s", format!("must be > 0, got {dt_s}")));
        }
        Ar1Model::new((-beta_per_s * dt_s).exp(), p_inf)
    }

    /// Innovation variance q_d = P∞ (1 − φ²).
    pub fn qd(&self) -> f64 {
        self.p_inf * (1.0 - self.phi * self.phi)
    }

    /// R(l) = P∞ φ^|l|.
    pub fn autocov(&self, lag: i64) -> f64 {
        self.p_inf
            * self
                .phi
                .powi(lag.unsigned_abs().min(i32::MAX as u64) as i32)
    }

    /// Correlation time in samples, 1/(βT) = −1/ln φ (for φ > 0).
    pub fn correlation_time_samples(&self) -> f64 {
        -1.0 / self.phi.abs().ln()
    }
}

fn check_len(x: &[f64], min: usize, what: &str) {
    assert!(
        x.len() >= min,
        "{what}: series of {} samples is too short (need {min})",
        x.len()
    );
}

/// AR(1) coefficient: φ̂ = Σ x_{k+1} x_k / Σ x_k² over the n − 1 pairs;
/// z = √(n − 1) (φ̂ − φ)/√(1 − φ²) ~ N(0, 1), two-sided.
pub fn ar1_coefficient_test(x: &[f64], m: &Ar1Model) -> SeriesTest {
    check_len(x, 3, "ar1_coefficient_test");
    let (mut num, mut den) = (0.0, 0.0);
    for k in 0..x.len() - 1 {
        num += x[k + 1] * x[k];
        den += x[k] * x[k];
    }
    let pairs = (x.len() - 1) as f64;
    let z = pairs.sqrt() * (num / den - m.phi) / (1.0 - m.phi * m.phi).sqrt();
    SeriesTest {
        test: "ar1_coefficient".into(),
        statistic: z,
        dof: 0.0,
        p_value: normal_two_sided_p(z),
    }
}

/// Prewhitened residuals e_k = x_{k+1} − φ x_k, k = 0 … n − 2.
pub fn prewhiten(x: &[f64], m: &Ar1Model) -> Vec<f64> {
    x.windows(2).map(|w| w[1] - m.phi * w[0]).collect()
}

/// Prewhitened variance: Σ e²/q_d ~ χ²_{n−1}, two-sided (exact for the AR(1)).
pub fn prewhitened_variance_test(x: &[f64], m: &Ar1Model) -> SeriesTest {
    check_len(x, 2, "prewhitened_variance_test");
    let e = prewhiten(x, m);
    let t: f64 = e.iter().map(|v| v * v).sum::<f64>() / m.qd();
    let dof = e.len() as f64;
    SeriesTest {
        test: "prewhitened_variance".into(),
        statistic: t,
        dof,
        p_value: chi2_two_sided_p(dof, t),
    }
}

/// Σ_{|h|<len} (len − |h|) ρ(h) for a symmetric ρ given as a function of h ≥ 0.
fn weighted_lag_sum(len: usize, rho: impl Fn(usize) -> f64) -> f64 {
    let mut s = len as f64 * rho(0);
    for h in 1..len {
        let v = rho(h);
        if v == 0.0 {
            // Geometric autocovariances underflow long before h reaches len.
            break;
        }
        s += 2.0 * (len - h) as f64 * v;
    }
    s
}

/// Stationary variance: mean of x² against P∞, z = (mean x² − P∞)/sd ~ N(0, 1), two-sided,
/// with the exact sd² = (2/n²) Σ_{|h|<n} (n − |h|) R(h)² of a stationary Gaussian series.
pub fn stationary_variance_test(x: &[f64], m: &Ar1Model) -> SeriesTest {
    check_len(x, 2, "stationary_variance_test");
    let n = x.len();
    let nf = n as f64;
    let mean_sq = x.iter().map(|v| v * v).sum::<f64>() / nf;
    let phi2 = m.phi * m.phi;
    let var = 2.0 * m.p_inf * m.p_inf / (nf * nf) * weighted_lag_sum(n, |h| phi2.powi(h as i32));
    let z = (mean_sq - m.p_inf) / var.sqrt();
    SeriesTest {
        test: "stationary_variance".into(),
        statistic: z,
        dof: 0.0,
        p_value: normal_two_sided_p(z),
    }
}

/// Autocovariance at `lag` samples: R̂(j) = (1/M) Σ x_k x_{k+j}, M = n − j, against P∞ φ^j,
/// z ~ N(0, 1), two-sided, with the exact (Bartlett/Isserlis) variance
/// Var R̂(j) = (1/M²) Σ_{|h|<M} (M − |h|) [R(h)² + R(h + j) R(h − j)].
pub fn autocovariance_test(x: &[f64], m: &Ar1Model, lag: usize) -> SeriesTest {
    check_len(x, lag + 2, "autocovariance_test");
    let mm = x.len() - lag;
    let r_hat = (0..mm).map(|k| x[k] * x[k + lag]).sum::<f64>() / mm as f64;
    let j = lag as i64;
    let var = weighted_lag_sum(mm, |h| {
        let h = h as i64;
        let a = m.autocov(h);
        a * a + m.autocov(h + j) * m.autocov(h - j)
    }) / (mm as f64 * mm as f64);
    let z = (r_hat - m.autocov(j)) / var.sqrt();
    SeriesTest {
        test: format!("autocov_lag{lag}"),
        statistic: z,
        dof: 0.0,
        p_value: normal_two_sided_p(z),
    }
}

/// Ljung–Box on the prewhitened residuals (mean known 0):
/// Q = m(m + 2) Σ_{h=1}^{H} r̂(h)²/(m − h) ~ χ²_H, upper tail, with m residuals and
/// r̂(h) = Σ e_k e_{k+h} / Σ e_k². No parameter is estimated, so the dof stays H.
pub fn ljung_box_test(x: &[f64], m: &Ar1Model, max_lag: usize) -> SeriesTest {
    let e = prewhiten(x, m);
    assert!(
        max_lag >= 1 && e.len() > max_lag + 1,
        "ljung_box_test: need 1 ≤ H < number of residuals − 1"
    );
    let len = e.len();
    let c0: f64 = e.iter().map(|v| v * v).sum();
    let mut q = 0.0;
    for h in 1..=max_lag {
        let ch: f64 = (0..len - h).map(|k| e[k] * e[k + h]).sum();
        let r = ch / c0;
        q += r * r / (len - h) as f64;
    }
    q *= len as f64 * (len as f64 + 2.0);
    SeriesTest {
        test: "ljung_box".into(),
        statistic: q,
        dof: max_lag as f64,
        p_value: chi2_sf(max_lag as f64, q),
    }
}

/// Lags (in samples) at the given multiples of the correlation time, rounded, ≥ 1, distinct.
pub fn lags_at_correlation_times(m: &Ar1Model, multiples: &[f64]) -> Vec<usize> {
    let tau = m.correlation_time_samples();
    let mut lags: Vec<usize> = multiples
        .iter()
        .map(|&c| ((c * tau).round() as usize).max(1))
        .collect();
    lags.sort_unstable();
    lags.dedup();
    lags
}

/// The default single-run suite: AR(1) coefficient, prewhitened variance, stationary variance,
/// autocovariance at 0.5, 1 and 2 correlation times, Ljung–Box with H = 20.
pub fn gauss_markov_series_tests(x: &[f64], m: &Ar1Model) -> Vec<SeriesTest> {
    let mut out = vec![
        ar1_coefficient_test(x, m),
        prewhitened_variance_test(x, m),
        stationary_variance_test(x, m),
    ];
    for lag in lags_at_correlation_times(m, &[0.5, 1.0, 2.0]) {
        if lag + 2 <= x.len() {
            out.push(autocovariance_test(x, m, lag));
        }
    }
    out.push(ljung_box_test(x, m, 20));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_variance_sums_match_closed_forms() {
        // Σ_{|h|<n}(n − |h|) a^{|h|} = n + 2a(n(1 − a) − (1 − aⁿ))/(1 − a)².
        let (n, a) = (50usize, 0.7f64);
        let direct = weighted_lag_sum(n, |h| a.powi(h as i32));
        let closed = n as f64
            + 2.0 * a * (n as f64 * (1.0 - a) - (1.0 - a.powi(n as i32))) / (1.0 - a).powi(2);
        assert!((direct / closed - 1.0).abs() < 1e-13);
    }

    #[test]
    fn model_construction() {
        let m = Ar1Model::from_gauss_markov(0.01, 2.0, 1.0).unwrap();
        assert!((m.phi - (-0.01f64).exp()).abs() < 1e-15);
        assert!((m.correlation_time_samples() - 100.0).abs() < 1e-9);
        assert_eq!(
            lags_at_correlation_times(&m, &[0.5, 1.0, 2.0]),
            vec![50, 100, 200]
        );
        assert!(Ar1Model::new(1.0, 1.0).is_err());
        assert!(Ar1Model::new(0.5, 0.0).is_err());
    }
}
