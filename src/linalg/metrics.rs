//! Norms and the accuracy metrics of the reference data: [`norm1`], [`norm_max`], [`normrel`]
//! (Φ), [`covrel`] (Qd, P) and [`zero_abs`] (structural zeros). Every metric is ∞ when its input
//! has a NaN, so a failed computation never passes a bound.

use faer::MatRef;

/// ‖A‖₁, the maximum column sum.
pub fn norm1(a: MatRef<'_, f64>) -> f64 {
    (0..a.ncols())
        .map(|j| (0..a.nrows()).map(|i| a[(i, j)].abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

/// max |A_ij|.
pub fn norm_max(a: MatRef<'_, f64>) -> f64 {
    let mut m = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            m = m.max(a[(i, j)].abs());
        }
    }
    m
}

/// max |A − B| / max |B| (the reference data's metric for Φ). 0 when both are zero; ∞ when A
/// has a NaN (so a failed computation never passes a bound).
pub fn normrel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    assert!(a.nrows() == b.nrows() && a.ncols() == b.ncols());
    let mut num = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            let d = (a[(i, j)] - b[(i, j)]).abs();
            if d.is_nan() {
                return f64::INFINITY;
            }
            num = num.max(d);
        }
    }
    let den = norm_max(b);
    if den == 0.0 {
        if num == 0.0 { 0.0 } else { f64::INFINITY }
    } else {
        num / den
    }
}

/// Covariance-scaled error max |A_ij − B_ij| / √(B_ii B_jj) of A against a reference B (the
/// reference data's metric for Qd and P). Standard deviations are floored at 1e-6 of the largest
/// one, so zero-variance states are judged on the scale of the others. ∞ when A has a NaN.
pub fn covrel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    let n = b.nrows();
    assert!(a.nrows() == n && a.ncols() == n && b.ncols() == n);
    let sd: Vec<f64> = (0..n).map(|i| b[(i, i)].max(0.0).sqrt()).collect();
    let top = sd.iter().cloned().fold(0.0_f64, f64::max);
    if top == 0.0 {
        return if norm_max(a) == 0.0 {
            0.0
        } else {
            f64::INFINITY
        };
    }
    let floor = 1e-6 * top;
    let s: Vec<f64> = sd.iter().map(|&v| v.max(floor)).collect();
    let mut worst = 0.0_f64;
    for i in 0..n {
        for j in 0..n {
            let d = (a[(i, j)] - b[(i, j)]).abs() / (s[i] * s[j]);
            if d.is_nan() {
                return f64::INFINITY;
            }
            worst = worst.max(d);
        }
    }
    worst
}

/// max |A_ij| over the entries where the reference B is exactly zero (0 when there are none).
pub fn zero_abs(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    assert!(a.nrows() == b.nrows() && a.ncols() == b.ncols());
    let mut m = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            if b[(i, j)] == 0.0 {
                if a[(i, j)].is_nan() {
                    return f64::INFINITY;
                }
                m = m.max(a[(i, j)].abs());
            }
        }
    }
    m
}
