//! Holm's step-down adjustment: one family-wise α over every test of a run.
//!
//! Owns the multiple-testing rule of the acceptance suite (`docs/statistics.md` §6). Pure
//! functions over p-values; it knows nothing about which test produced them.
//!
//! # Algorithm
//!
//! Holm (1979): sort the m p-values ascending, p₍₁₎ ≤ … ≤ p₍ₘ₎; the adjusted value of the
//! i-th smallest is max_{j ≤ i} min(1, (m − j + 1) p₍ⱼ₎). Test i is rejected at family-wise
//! level α iff its adjusted p-value is ≤ α, which is the step-down procedure "reject while
//! p₍ᵢ₎ ≤ α/(m − i + 1)".
//!
//! # Correctness
//!
//! Holm controls the family-wise error rate at α under arbitrary dependence between the tests
//! (it is a closed Bonferroni procedure), which matters here: checkpoints of the same runs are
//! strongly positively correlated, and two-sided χ² tests are not PRDS, so Hochberg or Šidák
//! would not be valid. Holm rejects a superset of what Bonferroni rejects.

/// Holm-adjusted p-values, in the order of `p_values`. NaN inputs are a programmer error.
pub fn holm_adjust(p_values: &[f64]) -> Vec<f64> {
    let m = p_values.len();
    for &p in p_values {
        assert!(
            (0.0..=1.0).contains(&p),
            "holm_adjust: p-value {p} not in [0, 1]"
        );
    }
    let mut order: Vec<usize> = (0..m).collect();
    // Stable sort keeps ties in input order, so the result is deterministic.
    order.sort_by(|&a, &b| p_values[a].total_cmp(&p_values[b]));
    let mut adjusted = vec![0.0; m];
    let mut running_max: f64 = 0.0;
    for (rank, &idx) in order.iter().enumerate() {
        let factor = (m - rank) as f64;
        running_max = running_max.max((factor * p_values[idx]).min(1.0));
        adjusted[idx] = running_max;
    }
    adjusted
}

/// The family-wise p-value of a set of tests under Holm: the smallest adjusted p-value (the
/// family is rejected at α iff this is ≤ α). Equal to min(1, m · min p). 1 for an empty set.
pub fn holm_family_p(p_values: &[f64]) -> f64 {
    holm_adjust(p_values).into_iter().fold(1.0, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_worked_example() {
        // m = 4. Sorted: 0.005·4 = 0.02; 0.01·3 = 0.03; 0.03·2 = 0.06; 0.04·1 = 0.04 → max 0.06.
        let adj = holm_adjust(&[0.01, 0.04, 0.03, 0.005]);
        let want = [0.03, 0.06, 0.06, 0.02];
        for (a, w) in adj.iter().zip(want) {
            assert!((a - w).abs() < 1e-15, "{adj:?}");
        }
        assert!((holm_family_p(&[0.01, 0.04, 0.03, 0.005]) - 0.02).abs() < 1e-15);
        assert_eq!(holm_family_p(&[]), 1.0);
        // 0.8·2 caps at 1, and monotonicity carries the 1 to 0.9.
        assert_eq!(holm_adjust(&[0.9, 0.8]), vec![1.0, 1.0]);
        assert_eq!(holm_adjust(&[0.3, 0.1]), vec![0.3, 0.2]);
    }
}
