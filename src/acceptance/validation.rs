//! Whether an [`AcceptanceInput`] (and the α it is evaluated at) is well-formed, before any
//! check or test runs.
//!
//! Owns [`AcceptanceInput::validate`]: shapes, run counts, distinct steps, the finiteness,
//! non-negative diagonal and symmetry of every analytic covariance, and the references between
//! the parts (a normality sample or an innovation at a checkpoint step), each failure an
//! [`InputError`] naming the offending entry (`checkpoints[2].analytic_cov: not symmetric at
//! (1, 0)`, `docs/statistics.md` §1). Sample moments may be non-finite: that is a structural
//! finding (`docs/statistics.md` §2, finiteness), not an input error. An indefinite analytic
//! covariance is found later, by the whitening of the structural pass. No I/O.

use std::collections::BTreeSet;

use crate::error::InputError;

use super::input::AcceptanceInput;

/// α must be in (0, 1).
pub(super) fn check_alpha(alpha: f64) -> Result<(), InputError> {
    if !(alpha > 0.0 && alpha < 1.0) {
        return Err(InputError::at(
            "alpha",
            format!("must be in (0, 1), got {alpha}"),
        ));
    }
    Ok(())
}

impl AcceptanceInput {
    /// Checks shapes, finiteness of the analytic side, symmetry and the run counts, naming the
    /// offending entry. Sample moments may be non-finite (that is a finding, not an input error).
    pub fn validate(&self) -> Result<(), InputError> {
        let n = self.states.len();
        if n == 0 {
            return Err(InputError::at("states", "at least one state is needed"));
        }
        let steps = self.validate_checkpoints(n)?;
        self.validate_measurements()?;
        self.validate_joint(n)?;
        self.validate_normality(n, &steps)?;
        self.validate_innovations(n, &steps)?;
        self.validate_external()
    }

    /// The checkpoints' moments; returns their (distinct) steps.
    fn validate_checkpoints(&self, n: usize) -> Result<BTreeSet<usize>, InputError> {
        let mut steps = BTreeSet::new();
        for (i, c) in self.checkpoints.iter().enumerate() {
            let key = format!("checkpoints[{i}]");
            check_moments(
                &key,
                n,
                c.runs,
                &c.analytic_mean,
                &c.analytic_cov,
                &c.sample_mean,
                &c.sample_cov,
            )?;
            distinct_step(&mut steps, &key, c.step)?;
        }
        Ok(steps)
    }

    /// The measurement moments: all of the first one's dimension (≥ 1), at distinct steps.
    fn validate_measurements(&self) -> Result<(), InputError> {
        let mut y_steps = BTreeSet::new();
        let m = self
            .measurements
            .first()
            .map_or(0, |y| y.analytic_mean.len());
        for (i, y) in self.measurements.iter().enumerate() {
            let key = format!("measurements[{i}]");
            if m == 0 {
                return Err(InputError::at(
                    format!("{key}.analytic_mean"),
                    "a measurement vector needs at least one component",
                ));
            }
            check_moments(
                &key,
                m,
                y.runs,
                &y.analytic_mean,
                &y.analytic_cov,
                &y.sample_mean,
                &y.sample_cov,
            )?;
            distinct_step(&mut y_steps, &key, y.step)?;
        }
        Ok(())
    }

    /// The joint stacks: at least two distinct steps, moments of dimension n · steps.
    fn validate_joint(&self, n: usize) -> Result<(), InputError> {
        for (i, j) in self.joint.iter().enumerate() {
            let key = format!("joint[{i}]");
            let m = j.steps.len();
            let mut distinct = j.steps.clone();
            distinct.sort_unstable();
            distinct.dedup();
            if m < 2 || distinct.len() != m {
                return Err(InputError::at(
                    format!("{key}.steps"),
                    format!("needs at least two distinct steps, got {:?}", j.steps),
                ));
            }
            check_moments(
                &key,
                n * m,
                j.runs,
                &j.analytic_mean,
                &j.analytic_cov,
                &j.sample_mean,
                &j.sample_cov,
            )?;
        }
        Ok(())
    }

    /// The normality samples: each at a checkpoint step, a table of n-vectors.
    fn validate_normality(&self, n: usize, steps: &BTreeSet<usize>) -> Result<(), InputError> {
        for (i, s) in self.normality.iter().enumerate() {
            let key = format!("normality[{i}]");
            at_checkpoint(steps, &key, s.step)?;
            rows_of(&format!("{key}.states"), &s.states, n)?;
        }
        Ok(())
    }

    /// The innovation samples: each at a distinct checkpoint step, a table of n-vectors with n
    /// rounding scales and a valid Qd.
    fn validate_innovations(&self, n: usize, steps: &BTreeSet<usize>) -> Result<(), InputError> {
        let mut w_steps = BTreeSet::new();
        for (i, w) in self.innovations.iter().enumerate() {
            let key = format!("innovations[{i}]");
            at_checkpoint(steps, &key, w.step)?;
            rows_of(&format!("{key}.w"), &w.w, n)?;
            if w.scale.len() != n || w.scale.iter().any(|v| !v.is_finite() || *v < 0.0) {
                return Err(InputError::at(
                    format!("{key}.scale"),
                    format!("expected {n} finite magnitudes ≥ 0"),
                ));
            }
            check_analytic(&key, n, w.runs(n), &vec![0.0; n], &w.qd)?;
            distinct_step(&mut w_steps, &key, w.step)?;
        }
        Ok(())
    }

    /// The external tests: p in [0, 1], finite statistic and dof.
    fn validate_external(&self) -> Result<(), InputError> {
        for (i, e) in self.external.iter().enumerate() {
            let key = format!("external[{i}]");
            if !(0.0..=1.0).contains(&e.p_value) {
                return Err(InputError::at(
                    format!("{key}.p_value"),
                    format!("must be in [0, 1], got {}", e.p_value),
                ));
            }
            if !e.statistic.is_finite() || !e.dof.is_finite() {
                return Err(InputError::at(
                    format!("{key}.statistic"),
                    "statistic and dof must be finite",
                ));
            }
        }
        Ok(())
    }
}

/// The entry `key` is at `step`, which must be one of the checkpoints' `steps`.
fn at_checkpoint(steps: &BTreeSet<usize>, key: &str, step: usize) -> Result<(), InputError> {
    if steps.contains(&step) {
        return Ok(());
    }
    Err(InputError::at(
        format!("{key}.step"),
        format!("no checkpoint at step {step}"),
    ))
}

/// Records `step` for the entry `key`; an error when an earlier entry had it.
fn distinct_step(seen: &mut BTreeSet<usize>, key: &str, step: usize) -> Result<(), InputError> {
    if seen.insert(step) {
        return Ok(());
    }
    Err(InputError::at(
        format!("{key}.step"),
        format!("step {step} appears twice"),
    ))
}

/// `rows` is a non-empty row-major table of `n`-vectors.
fn rows_of(key: &str, rows: &[f64], n: usize) -> Result<(), InputError> {
    if rows.is_empty() || !rows.len().is_multiple_of(n) {
        return Err(InputError::at(
            key,
            format!(
                "length {} is not a positive multiple of {n} states",
                rows.len()
            ),
        ));
    }
    Ok(())
}

/// The sample mean (n) and covariance (n·n) have their lengths, and [`check_analytic`] holds.
fn check_moments(
    key: &str,
    n: usize,
    runs: usize,
    mu: &[f64],
    p: &[f64],
    xbar: &[f64],
    c: &[f64],
) -> Result<(), InputError> {
    for (name, v, len) in [("sample_mean", xbar, n), ("sample_cov", c, n * n)] {
        if v.len() != len {
            return Err(InputError::at(
                format!("{key}.{name}"),
                format!("expected {len} entries, got {}", v.len()),
            ));
        }
    }
    check_analytic(key, n, runs, mu, p)
}

/// At least two runs, and an analytic mean (n) and covariance (n·n) that are finite, with a
/// non-negative diagonal and symmetric.
fn check_analytic(
    key: &str,
    n: usize,
    runs: usize,
    mu: &[f64],
    p: &[f64],
) -> Result<(), InputError> {
    if runs < 2 {
        return Err(InputError::at(
            format!("{key}.runs"),
            format!("at least 2 runs are needed, got {runs}"),
        ));
    }
    for (name, v, len) in [("analytic_mean", mu, n), ("analytic_cov", p, n * n)] {
        if v.len() != len {
            return Err(InputError::at(
                format!("{key}.{name}"),
                format!("expected {len} entries, got {}", v.len()),
            ));
        }
    }
    if let Some(i) = mu.iter().chain(p).position(|v| !v.is_finite()) {
        let what = if i < n {
            "analytic_mean"
        } else {
            "analytic_cov"
        };
        return Err(InputError::at(format!("{key}.{what}"), "must be finite"));
    }
    check_covariance(key, n, p)
}

/// `p` (n·n, finite) has a non-negative diagonal and is symmetric to 1e-9 of its
/// correlation scale.
fn check_covariance(key: &str, n: usize, p: &[f64]) -> Result<(), InputError> {
    for i in 0..n {
        if p[i * n + i] < 0.0 {
            return Err(InputError::at(
                format!("{key}.analytic_cov"),
                format!("variance of entry {i} is negative ({})", p[i * n + i]),
            ));
        }
        for j in 0..i {
            let (a, b) = (p[i * n + j], p[j * n + i]);
            let scale = (p[i * n + i] * p[j * n + j]).sqrt();
            if (a - b).abs() > 1e-9 * scale + f64::MIN_POSITIVE {
                return Err(InputError::at(
                    format!("{key}.analytic_cov"),
                    format!("not symmetric at ({i}, {j}): {a} vs {b}"),
                ));
            }
        }
    }
    Ok(())
}
