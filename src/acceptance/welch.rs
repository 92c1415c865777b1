//! Welch power spectral density of a long run against the *exact* expectation of the sampled
//! process, with per-bin and global χ² tests (`docs/statistics.md` §4, "Welch PSD").
//!
//! Owns a small radix-2 FFT, the Welch estimator (periodic Hann window, 50 % overlap, no
//! detrending, one-sided per-Hz density), its exact expectation for a given autocovariance
//! (window leakage and aliasing included) and the equivalent degrees of freedom. Pure
//! functions, no I/O.
//!
//! # Algorithm
//!
//! Segments of L = `nperseg` samples (a power of two) start every L/2 samples; with window w,
//! U = Σ w², and c_k = 2 except at DC and Nyquist (1), P̂(f_k) = c_k/(f_s U K) Σ_segments |X_k|².
//! Its expectation is E P̂(f_k) = c_k/(f_s U) Σ_{|τ|<L} r(τ) c_w(τ) cos(2πkτ/L), where
//! c_w(τ) = Σ_n w_n w_{n+|τ|}: the sampled process's autocovariance, so aliasing is included,
//! seen through the window, so leakage is included. The continuous PSD is only its limit.
//!
//! Per bin, ν P̂/E is referred to χ²_ν with ν = 2K/(1 + 2 Σ_{l<K} (1 − l/K) ρ_w(l)²),
//! ρ_w(l) = c_w(l L/2)/c_w(0) (Percival & Walden 1993, §6.17); for Hann at 50 %, ρ_w(1) = 1/6
//! and ν ≈ 36K²/(19K − 1). Adjacent bins of a Hann periodogram are correlated, so only every
//! `bin_stride`-th bin is tested; the global statistic Σ ν P̂/E over those bins is referred to
//! χ²_{ν·bins}, two-sided, and is the sensitive one for level errors.
//!
//! # Correctness
//!
//! The FFT is checked against a direct DFT; the expectation formula against the closed form for
//! white noise (flat, equal to 2σ²/f_s) and, in the integration tests, against the mean of
//! Welch estimates of simulated Gauss–Markov series.

use crate::distributions::chi2_two_sided_p;

use super::single_run::SeriesTest;

/// In-place iterative radix-2 FFT (forward, e^{−j2πkn/L}) of `re + j·im`; length a power of 2.
pub fn fft_in_place(re: &mut [f64], im: &mut [f64]) {
    let n = re.len();
    assert_eq!(n, im.len());
    assert!(
        n.is_power_of_two(),
        "fft_in_place: length {n} is not a power of two"
    );
    if n <= 1 {
        return;
    }
    // Bit reversal.
    let bits = n.trailing_zeros();
    for i in 0..n {
        let j = i.reverse_bits() >> (usize::BITS - bits);
        if j > i {
            re.swap(i, j);
            im.swap(i, j);
        }
    }
    let mut len = 2;
    while len <= n {
        let half = len / 2;
        let step = -std::f64::consts::TAU / len as f64;
        for k in 0..half {
            // Twiddles from sin/cos directly (no recurrence) keep the error at O(ε log n).
            let (s, c) = (step * k as f64).sin_cos();
            let mut start = 0;
            while start < n {
                let (a, b) = (start + k, start + k + half);
                let tr = re[b] * c - im[b] * s;
                let ti = re[b] * s + im[b] * c;
                re[b] = re[a] - tr;
                im[b] = im[a] - ti;
                re[a] += tr;
                im[a] += ti;
                start += len;
            }
        }
        len *= 2;
    }
}

/// Periodic Hann window of length L: w_n = ½ (1 − cos(2πn/L)) (as scipy's `get_window`).
pub fn hann_periodic(len: usize) -> Vec<f64> {
    (0..len)
        .map(|i| 0.5 * (1.0 - (std::f64::consts::TAU * i as f64 / len as f64).cos()))
        .collect()
}

fn window_autocorr(w: &[f64]) -> Vec<f64> {
    let l = w.len();
    (0..l)
        .map(|t| (0..l - t).map(|i| w[i] * w[i + t]).sum())
        .collect()
}

fn one_sided_factor(k: usize, len: usize) -> f64 {
    if k == 0 || k == len / 2 { 1.0 } else { 2.0 }
}

/// A Welch estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct WelchEstimate {
    /// f_k = k f_s / L, k = 0 … L/2.
    pub freqs_hz: Vec<f64>,
    /// One-sided PSD per Hz at each f_k.
    pub psd: Vec<f64>,
    /// Number of averaged segments K.
    pub segments: usize,
}

/// Welch PSD of `x` (periodic Hann, L = `nperseg` a power of two, hop L/2, no detrending).
pub fn welch_psd(x: &[f64], nperseg: usize, fs_hz: f64) -> WelchEstimate {
    assert!(
        nperseg >= 4 && nperseg.is_power_of_two(),
        "welch_psd: nperseg must be a power of two ≥ 4"
    );
    assert!(
        x.len() >= nperseg,
        "welch_psd: series shorter than one segment"
    );
    let w = hann_periodic(nperseg);
    let u: f64 = w.iter().map(|v| v * v).sum();
    let hop = nperseg / 2;
    let bins = nperseg / 2 + 1;
    let mut acc = vec![0.0; bins];
    let mut segments = 0;
    let (mut re, mut im) = (vec![0.0; nperseg], vec![0.0; nperseg]);
    let mut start = 0;
    while start + nperseg <= x.len() {
        for i in 0..nperseg {
            re[i] = x[start + i] * w[i];
            im[i] = 0.0;
        }
        fft_in_place(&mut re, &mut im);
        for (k, a) in acc.iter_mut().enumerate() {
            *a += re[k] * re[k] + im[k] * im[k];
        }
        segments += 1;
        start += hop;
    }
    let psd = acc
        .iter()
        .enumerate()
        .map(|(k, a)| one_sided_factor(k, nperseg) * a / (fs_hz * u * segments as f64))
        .collect();
    WelchEstimate {
        freqs_hz: (0..bins)
            .map(|k| k as f64 * fs_hz / nperseg as f64)
            .collect(),
        psd,
        segments,
    }
}

/// Exact E P̂(f_k), k = 0 … L/2, for a stationary process with autocovariance `r[τ]`,
/// τ = 0 … L − 1 (the sampled process's own, not the continuous one).
pub fn welch_expected(r: &[f64], nperseg: usize, fs_hz: f64) -> Vec<f64> {
    assert!(nperseg.is_power_of_two() && r.len() >= nperseg);
    let w = hann_periodic(nperseg);
    let cw = window_autocorr(&w);
    let u = cw[0];
    // Fold the symmetric sequence g(τ) = r(τ) c_w(τ), |τ| < L, onto one period of length L:
    // h(0) = g(0), h(τ) = g(τ) + g(L − τ); its DFT is the sum over |τ| < L.
    let l = nperseg;
    let mut re: Vec<f64> = (0..l)
        .map(|t| {
            if t == 0 {
                r[0] * cw[0]
            } else {
                r[t] * cw[t] + r[l - t] * cw[l - t]
            }
        })
        .collect();
    let mut im = vec![0.0; l];
    fft_in_place(&mut re, &mut im);
    (0..=l / 2)
        .map(|k| one_sided_factor(k, l) * re[k] / (fs_hz * u))
        .collect()
}

/// Equivalent degrees of freedom of a Welch bin (periodic Hann, 50 % overlap) for K segments.
pub fn welch_edf(nperseg: usize, segments: usize) -> f64 {
    let w = hann_periodic(nperseg);
    let cw = window_autocorr(&w);
    let hop = nperseg / 2;
    let kf = segments as f64;
    let mut s = 0.0;
    for l in 1..segments {
        if l * hop >= nperseg {
            break;
        }
        let rho = cw[l * hop] / cw[0];
        s += (1.0 - l as f64 / kf) * rho * rho;
    }
    2.0 * kf / (1.0 + 2.0 * s)
}

/// Per-bin and global Welch tests of `x` against the autocovariance `r` (lags 0 … L − 1):
/// bins k = `first_bin`, `first_bin` + `bin_stride`, … < L/2, each `welch_bin{k}`
/// (ν P̂/E ~ χ²_ν, two-sided), then `welch_global` (Σ ν P̂/E ~ χ²_{ν·bins}, two-sided).
pub fn welch_tests(
    x: &[f64],
    r: &[f64],
    nperseg: usize,
    fs_hz: f64,
    first_bin: usize,
    bin_stride: usize,
) -> Vec<SeriesTest> {
    assert!(first_bin >= 1 && bin_stride >= 1);
    let est = welch_psd(x, nperseg, fs_hz);
    let expected = welch_expected(r, nperseg, fs_hz);
    let nu = welch_edf(nperseg, est.segments);
    let mut out = Vec::new();
    let mut global = 0.0;
    let mut bins = 0usize;
    let mut k = first_bin;
    while k < nperseg / 2 {
        let t = nu * est.psd[k] / expected[k];
        out.push(SeriesTest {
            test: format!("welch_bin{k}"),
            statistic: t,
            dof: nu,
            p_value: chi2_two_sided_p(nu, t),
        });
        global += t;
        bins += 1;
        k += bin_stride;
    }
    if bins > 0 {
        let dof = nu * bins as f64;
        out.push(SeriesTest {
            test: "welch_global".into(),
            statistic: global,
            dof,
            p_value: chi2_two_sided_p(dof, global),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fft_matches_direct_dft() {
        let n = 64;
        let x: Vec<f64> = (0..n).map(|i| ((i * 7 % 13) as f64 - 6.0) * 0.3).collect();
        let y: Vec<f64> = (0..n).map(|i| ((i * 5 % 11) as f64 - 5.0) * 0.2).collect();
        let (mut re, mut im) = (x.clone(), y.clone());
        fft_in_place(&mut re, &mut im);
        for k in 0..n {
            let (mut sr, mut si) = (0.0, 0.0);
            for t in 0..n {
                let a = -std::f64::consts::TAU * (k * t) as f64 / n as f64;
                sr += x[t] * a.cos() - y[t] * a.sin();
                si += x[t] * a.sin() + y[t] * a.cos();
            }
            assert!(
                (re[k] - sr).abs() < 1e-12 && (im[k] - si).abs() < 1e-12,
                "k = {k}"
            );
        }
    }

    #[test]
    fn white_noise_expectation_is_flat() {
        // r = σ² δ: E P̂ = 2σ²/f_s inside, σ²/f_s at DC and Nyquist.
        let l = 256;
        let mut r = vec![0.0; l];
        r[0] = 3.0;
        let e = welch_expected(&r, l, 10.0);
        for (k, v) in e.iter().enumerate() {
            let want = one_sided_factor(k, l) * 3.0 / 10.0;
            assert!((v - want).abs() < 1e-13, "k = {k}");
        }
    }

    #[test]
    fn hann_half_overlap_edf() {
        // ρ_w(1) = 1/6 exactly for the periodic Hann window at 50 %: ν = 2K/(1 + (1 − 1/K)/18).
        let k = 48;
        let nu = welch_edf(4096, k);
        let want = 2.0 * k as f64 / (1.0 + 2.0 * (1.0 - 1.0 / k as f64) / 36.0);
        assert!((nu - want).abs() < 1e-9, "{nu} vs {want}");
        let approx = 36.0 * (k * k) as f64 / (19.0 * k as f64 - 1.0);
        assert!((nu - approx).abs() < 1e-9);
    }
}
