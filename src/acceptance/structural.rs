//! The structural check of one moment set: what must hold exactly, up to rounding, before any
//! p-value is computed (`docs/statistics.md` §2). Deterministic, outside the α budget: a failed
//! finding rejects the run, no probability involved.
//!
//! Owns the three checks and the whitening the tests then run on:
//! * **finiteness**: NaN or ±∞ in the sample moments (then no test is computed on the set);
//! * **deterministic states**: a state whose analytic σ is below a tenth of its own tolerance
//!   tol_i = `zero_rel_tol` · max(|μ_i|, floor_i) — in its own unit, never borrowed from another
//!   state — must have |x̄_i − μ_i| ≤ tol_i and sample σ ≤ tol_i; it is left out of every test;
//! * **null space**: the other (active) states are correlation-scaled and eigendecomposed
//!   ([`Whitening`]); along each direction with λ ≤ `null_rel` λ_max the sample second moment
//!   about μ must be ≤ `null_moment_factor` · `null_rel` · λ_max.
//!
//! An indefinite analytic covariance is an input error (returned as `Err`), not a finding.
//! Pure functions, no I/O.

use super::design::AcceptanceConfig;
use super::input::View;
use super::report::{StructuralFinding, sanitize};
use super::whiten::Whitening;

/// Result of the structural pass over one view.
pub(super) struct Structure {
    /// Every check made, passed or not.
    pub findings: Vec<StructuralFinding>,
    /// The whitening of the active states' analytic covariance.
    pub whitening: Whitening,
    /// Whether the sample moments are all finite (tests run only then).
    pub finite: bool,
}

/// The structural pass over `v`, its whole-set findings reported at `report_step`;
/// `locate(i)` maps an entry of the view to (step, state index) for the findings. Errors (with
/// a reason) when the analytic covariance is clearly indefinite.
pub(super) fn structural_pass(
    v: &View<'_>,
    config: &AcceptanceConfig,
    report_step: usize,
    locate: &dyn Fn(usize) -> (usize, usize),
) -> Result<Structure, String> {
    let mut findings = Vec::new();
    let finite = finiteness(v, report_step, &mut findings);
    let active = deterministic_states(v, config, finite, locate, &mut findings);
    let whitening = Whitening::new(v.p, v.dim, active, config.null_rel)?;
    if finite {
        null_space(v, config, &whitening, report_step, &mut findings);
    }
    Ok(Structure {
        findings,
        whitening,
        finite,
    })
}

/// Whether the sample moments of `v` are all finite; a failed `"finite"` finding otherwise.
fn finiteness(v: &View<'_>, report_step: usize, findings: &mut Vec<StructuralFinding>) -> bool {
    let non_finite = v.xbar.iter().chain(v.c).filter(|x| !x.is_finite()).count();
    if non_finite == 0 {
        return true;
    }
    findings.push(StructuralFinding {
        check: "finite".into(),
        step: report_step,
        state: -1,
        component: -1,
        value: non_finite as f64,
        tolerance: 0.0,
        passed: false,
        detail: format!("{non_finite} sample mean/covariance entries are NaN or infinite"),
    });
    false
}

/// A `"zero_variance_state"` finding for every deterministic entry of `v` (it passes only when
/// the sample moments are `finite` and within its tolerance); returns the other, active,
/// entries.
fn deterministic_states(
    v: &View<'_>,
    config: &AcceptanceConfig,
    finite: bool,
    locate: &dyn Fn(usize) -> (usize, usize),
    findings: &mut Vec<StructuralFinding>,
) -> Vec<usize> {
    let mut active = Vec::new();
    for i in 0..v.dim {
        let (step, state) = locate(i);
        let floor = config
            .zero_magnitude_floor_per_state
            .get(state)
            .copied()
            .unwrap_or(config.zero_magnitude_floor);
        let tol = config.zero_rel_tol * v.mu[i].abs().max(floor);
        let var = v.p[i * v.dim + i];
        if var.sqrt() > 0.1 * tol {
            active.push(i);
            continue;
        }
        let dev = (v.xbar[i] - v.mu[i]).abs();
        let s = v.c[i * v.dim + i].max(0.0).sqrt();
        let value = dev.max(s);
        let passed = finite && value <= tol;
        findings.push(StructuralFinding {
            check: "zero_variance_state".into(),
            step,
            state: state as i64,
            component: -1,
            value: sanitize(value),
            tolerance: tol,
            passed,
            detail: format!(
                "analytic σ = {:.3e}; |x̄ − μ| = {:.3e}, sample σ = {:.3e}, tolerance {:.3e} \
                 (own unit)",
                var.sqrt(),
                dev,
                s,
                tol
            ),
        });
    }
    active
}

/// A `"null_space"` finding for every null direction of `whitening`: the sample second moment
/// of `v` (finite) about μ along it against its tolerance.
fn null_space(
    v: &View<'_>,
    config: &AcceptanceConfig,
    whitening: &Whitening,
    report_step: usize,
    findings: &mut Vec<StructuralFinding>,
) {
    let nf = v.runs as f64;
    // Second moment about μ: ((N − 1) C + N (x̄ − μ)(x̄ − μ)ᵀ)/N.
    let d: Vec<f64> = v.xbar.iter().zip(v.mu).map(|(a, b)| a - b).collect();
    let m: Vec<f64> = (0..v.dim * v.dim)
        .map(|k| {
            let (i, j) = (k / v.dim, k % v.dim);
            ((nf - 1.0) * v.c[k] + nf * d[i] * d[j]) / nf
        })
        .collect();
    let tol = config.null_moment_factor * config.null_rel * whitening.lambda_max();
    for (j, moment) in whitening.null_moments(&m, v.dim) {
        findings.push(StructuralFinding {
            check: "null_space".into(),
            step: report_step,
            state: -1,
            component: j as i64,
            value: sanitize(moment),
            tolerance: tol,
            passed: moment <= tol,
            detail: format!(
                "correlation-scaled eigenvalue {:.3e} (λ_max {:.3e}); sample second \
                 moment {:.3e}",
                whitening.eigenvalues[j],
                whitening.lambda_max(),
                moment
            ),
        });
    }
}
