//! The evaluation: one [`AcceptanceInput`] in, one [`AcceptanceReport`] out
//! ([`evaluate`], [`evaluate_with`], [`try_evaluate_with`]).
//!
//! Owns the order of the work. After validation, each moment set — every checkpoint,
//! measurement epoch (`y_`), innovation sample (`w_`) and joint stack — goes through the
//! structural pass (`structural`) and, when its sample moments are finite, through its tests on
//! the whitened range; Anderson–Darling runs on the early normality samples and on the
//! innovations; the external p-values join; Holm's adjustment runs over the whole family; the
//! verdict is *rejected* iff a structural check fails or Holm rejects a test. What each battery
//! of tests computes is `family`'s (`docs/statistics.md` §3, the skipped cases §5); the one
//! family and its Holm adjustment are §6. Sets are visited in a fixed order (checkpoints,
//! measurements, innovations, joint stacks, normality samples, external tests), which is the
//! order of the report. Pure functions, no I/O.

use crate::error::InputError;

use super::design::AcceptanceConfig;
use super::family::{Family, checkpoint_tests, joint_tests, normality_tests};
use super::holm::holm_adjust;
use super::input::{AcceptanceInput, CheckpointMoments, ErrorSet, View};
use super::report::{
    AcceptanceReport, CheckpointSummary, INNOVATION_PREFIX, MEASUREMENT_PREFIX, StructuralFinding,
    Verdict, sanitize,
};
use super::statistics::Statistic;
use super::structural::structural_pass;
use super::validation::check_alpha;
use super::whiten::Whitening;

/// Runs the default suite at family-wise level `alpha`. Panics if `input` is invalid (call
/// [`try_evaluate_with`] on untrusted input).
pub fn evaluate(input: &AcceptanceInput, alpha: f64) -> AcceptanceReport {
    evaluate_with(input, alpha, &AcceptanceConfig::default())
}

/// [`evaluate`] with a chosen configuration. Panics if `input` is invalid.
pub fn evaluate_with(
    input: &AcceptanceInput,
    alpha: f64,
    config: &AcceptanceConfig,
) -> AcceptanceReport {
    try_evaluate_with(input, alpha, config)
        .unwrap_or_else(|e| panic!("invalid acceptance input: {e}"))
}

/// [`evaluate_with`] returning an error for invalid input (shapes, non-finite or indefinite
/// analytic covariance, α outside (0, 1)).
pub fn try_evaluate_with(
    input: &AcceptanceInput,
    alpha: f64,
    config: &AcceptanceConfig,
) -> Result<AcceptanceReport, InputError> {
    try_evaluate_family(input, &[], alpha, config)
}

/// [`try_evaluate_with`] with design filters' estimation errors in the same Holm family: each
/// [`ErrorSet`]'s checkpoints, joint stacks and normality samples go through the structural
/// pass and the tests of the states, named with its prefix (after every test of `input`).
///
/// # Errors
/// As [`try_evaluate_with`]; an error set's invalid input names `errors[i]`.
pub fn try_evaluate_family(
    input: &AcceptanceInput,
    errors: &[ErrorSet],
    alpha: f64,
    config: &AcceptanceConfig,
) -> Result<AcceptanceReport, InputError> {
    check_alpha(alpha)?;
    input.validate()?;
    for (i, e) in errors.iter().enumerate() {
        e.input
            .validate()
            .map_err(|err| InputError::at(format!("errors[{i}]"), err.to_string()))?;
    }
    let mut ev = Evaluation {
        input,
        config,
        structural: Vec::new(),
        fam: Family::new(),
    };
    let whitenings = ev.checkpoints()?;
    ev.measurements()?;
    ev.innovations()?;
    let joint_steps = ev.joint()?;
    ev.normality(&whitenings);
    ev.external();
    // The errors' magnitude floors would be in their own units: none apply.
    let e_config = AcceptanceConfig {
        zero_magnitude_floor_per_state: Vec::new(),
        ..config.clone()
    };
    for e in errors {
        let mut sub = Evaluation {
            input: &e.input,
            config: &e_config,
            structural: Vec::new(),
            fam: Family::new(),
        };
        let w = sub.checkpoints()?;
        sub.joint()?;
        sub.normality(&w);
        ev.structural
            .extend(sub.structural.into_iter().map(|mut f| {
                f.check = format!("{}{}", e.prefix, f.check);
                f
            }));
        ev.fam.absorb(sub.fam, &e.prefix);
    }
    Ok(ev.decide(alpha, joint_steps))
}

/// One evaluation under way: the input, the design and what has been found so far.
struct Evaluation<'a> {
    input: &'a AcceptanceInput,
    config: &'a AcceptanceConfig,
    structural: Vec<StructuralFinding>,
    fam: Family,
}

impl Evaluation<'_> {
    /// The number of states.
    fn n(&self) -> usize {
        self.input.states.len()
    }

    /// The structural pass and the tests of every checkpoint. Returns, per checkpoint in
    /// input order, its step and its whitening (`None` when its sample moments are not
    /// finite), for the normality tests.
    fn checkpoints(&mut self) -> Result<Vec<(usize, Option<Whitening>)>, InputError> {
        let mut whitenings = Vec::new();
        for (ci, cp) in self.input.checkpoints.iter().enumerate() {
            let whitening = moment_set_tests(
                &View::of_checkpoint(cp),
                cp.step,
                self.config,
                "",
                &format!("checkpoints[{ci}].analytic_cov"),
                &mut self.structural,
                &mut self.fam,
            )?;
            whitenings.push((cp.step, whitening));
        }
        Ok(whitenings)
    }

    /// The structural pass and the tests of every measurement epoch, named with
    /// [`MEASUREMENT_PREFIX`].
    fn measurements(&mut self) -> Result<(), InputError> {
        // The per-state magnitude floors are in the states' units: none apply to measurements.
        let y_config = AcceptanceConfig {
            zero_magnitude_floor_per_state: Vec::new(),
            ..self.config.clone()
        };
        for (yi, y) in self.input.measurements.iter().enumerate() {
            moment_set_tests(
                &View::of_checkpoint(y),
                y.step,
                &y_config,
                MEASUREMENT_PREFIX,
                &format!("measurements[{yi}].analytic_cov"),
                &mut self.structural,
                &mut self.fam,
            )?;
        }
        Ok(())
    }

    /// The structural pass, the tests and AD of every innovation sample against N(0, Qd_k),
    /// named with [`INNOVATION_PREFIX`].
    fn innovations(&mut self) -> Result<(), InputError> {
        let n = self.n();
        let zero = vec![0.0; n];
        for (wi, inn) in self.input.innovations.iter().enumerate() {
            let (mean, cov) = sample_moments(&inn.w, n);
            let view = View {
                dim: n,
                runs: inn.runs(n),
                mu: &zero,
                p: &inn.qd,
                xbar: &mean,
                c: &cov,
            };
            // A zero-variance component of w is exact up to the rounding of x_{k+1} − Φ x_k,
            // which scales with x, not with Qd.
            let w_config = AcceptanceConfig {
                zero_magnitude_floor_per_state: inn.scale.clone(),
                ..self.config.clone()
            };
            let whitening = moment_set_tests(
                &view,
                inn.step,
                &w_config,
                INNOVATION_PREFIX,
                &format!("innovations[{wi}].qd"),
                &mut self.structural,
                &mut self.fam,
            )?;
            let Some(whitening) = whitening else {
                continue;
            };
            if self.config.normality_ad {
                normality_tests(
                    inn.step,
                    &inn.w,
                    n,
                    &zero,
                    &whitening,
                    INNOVATION_PREFIX,
                    &mut self.fam,
                );
            }
        }
        Ok(())
    }

    /// The structural pass and the joint-in-time tests of every joint stack (none unless
    /// `joint_lrt`). Returns the step sets of the stacks checked.
    fn joint(&mut self) -> Result<Vec<Vec<usize>>, InputError> {
        let mut joint_steps = Vec::new();
        if !self.config.joint_lrt {
            return Ok(joint_steps);
        }
        let n = self.n();
        for (ji, jm) in self.input.joint.iter().enumerate() {
            let view = View::of_joint(jm);
            let last = *jm.steps.iter().max().expect("validated: ≥ 2 steps");
            let steps = jm.steps.clone();
            let st = structural_pass(&view, self.config, last, &|i| (steps[i / n], i % n))
                .map_err(|e| InputError::at(format!("joint[{ji}].analytic_cov"), e))?;
            self.structural.extend(st.findings);
            joint_steps.push(jm.steps.clone());
            if !st.finite {
                self.fam
                    .skip("joint_lrt", -1, last, "non-finite sample moments");
                continue;
            }
            joint_tests(jm, &view, &st.whitening, last, self.config, &mut self.fam);
        }
        Ok(joint_steps)
    }

    /// AD on every normality sample at a step ≤ `normality_max_step`, whitened with its
    /// checkpoint's analytic moments (`whitenings` from [`Evaluation::checkpoints`]).
    fn normality(&mut self, whitenings: &[(usize, Option<Whitening>)]) {
        if !self.config.normality_ad {
            return;
        }
        let n = self.n();
        for s in &self.input.normality {
            if s.step > self.config.normality_max_step {
                continue;
            }
            let (ci, w) = whitenings
                .iter()
                .enumerate()
                .find(|(_, (st, _))| *st == s.step)
                .map(|(i, (_, w))| (i, w))
                .expect("validated: a checkpoint exists at every normality step");
            let Some(w) = w else {
                self.fam
                    .skip("normality_ad", -1, s.step, "non-finite sample moments");
                continue;
            };
            let mu = &self.input.checkpoints[ci].analytic_mean;
            normality_tests(s.step, &s.states, n, mu, w, "", &mut self.fam);
        }
    }

    /// The external p-values join the family.
    fn external(&mut self) {
        for e in &self.input.external {
            self.fam.push(
                &e.test,
                e.state,
                -1,
                e.step,
                Statistic {
                    statistic: e.statistic,
                    dof: e.dof,
                    p_value: e.p_value,
                },
            );
        }
    }

    /// Holm over the family at `alpha`, the verdict and the report.
    fn decide(self, alpha: f64, joint_steps: Vec<Vec<usize>>) -> AcceptanceReport {
        let Evaluation {
            input,
            structural,
            mut fam,
            ..
        } = self;
        let p: Vec<f64> = fam.tests.iter().map(|t| t.p_value).collect();
        let adjusted = holm_adjust(&p);
        for (t, a) in fam.tests.iter_mut().zip(adjusted) {
            t.p_adjusted = a;
            t.passed = a > alpha;
        }
        let rejected = fam.tests.iter().any(|t| !t.passed) || structural.iter().any(|f| !f.passed);
        let n = input.states.len();
        AcceptanceReport {
            alpha,
            verdict: if rejected {
                Verdict::Rejected
            } else if fam.tests.is_empty() {
                Verdict::Untested
            } else {
                Verdict::Accepted
            },
            structural,
            tests: fam.tests,
            skipped: fam.skipped,
            states: input.states.iter().map(|s| s.name.clone()).collect(),
            units: input.states.iter().map(|s| s.unit.clone()).collect(),
            checkpoints: input.checkpoints.iter().map(|c| summary(c, n)).collect(),
            joint_steps,
        }
    }
}

/// Analytic vs sample moments of the `n` states at one checkpoint, non-finite sample values
/// reported as ±`f64::MAX`.
fn summary(cp: &CheckpointMoments, n: usize) -> CheckpointSummary {
    CheckpointSummary {
        step: cp.step,
        runs: cp.runs,
        analytic_mean: cp.analytic_mean.clone(),
        sample_mean: cp.sample_mean.iter().map(|&x| sanitize(x)).collect(),
        analytic_std: (0..n).map(|i| cp.analytic_cov[i * n + i].sqrt()).collect(),
        sample_std: (0..n)
            .map(|i| {
                let v = cp.sample_cov[i * n + i];
                // NaN.max(0) would be 0: keep non-finite visible.
                if v.is_nan() {
                    f64::MAX
                } else {
                    sanitize(v.max(0.0).sqrt())
                }
            })
            .collect(),
    }
}

/// Mean and unbiased covariance (n·n, row-major, divisor N − 1) of row-major samples of
/// dimension n, by the two-pass formula.
fn sample_moments(rows: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let runs = rows.len() / n.max(1);
    let mut mean = vec![0.0; n];
    for r in rows.chunks_exact(n) {
        for (m, x) in mean.iter_mut().zip(r) {
            *m += x;
        }
    }
    for m in &mut mean {
        *m /= runs as f64;
    }
    let mut cov = vec![0.0; n * n];
    let mut d = vec![0.0; n];
    for r in rows.chunks_exact(n) {
        for i in 0..n {
            d[i] = r[i] - mean[i];
        }
        for i in 0..n {
            for j in 0..=i {
                cov[i * n + j] += d[i] * d[j];
            }
        }
    }
    let div = (runs as f64 - 1.0).max(1.0);
    for i in 0..n {
        for j in 0..=i {
            let v = cov[i * n + j] / div;
            cov[i * n + j] = v;
            cov[j * n + i] = v;
        }
    }
    (mean, cov)
}

/// The structural pass and the per-checkpoint tests of one moment set at `step` (a checkpoint
/// with `prefix` "", a measurement epoch, an innovation sample), every check and test named
/// with `prefix`; `key` names the analytic covariance in an input error. Returns the set's
/// whitening when its moments are finite (otherwise the tests are skipped).
fn moment_set_tests(
    view: &View<'_>,
    step: usize,
    config: &AcceptanceConfig,
    prefix: &str,
    key: &str,
    structural: &mut Vec<StructuralFinding>,
    fam: &mut Family,
) -> Result<Option<Whitening>, InputError> {
    let st =
        structural_pass(view, config, step, &|i| (step, i)).map_err(|e| InputError::at(key, e))?;
    structural.extend(st.findings.into_iter().map(|mut f| {
        f.check = format!("{prefix}{}", f.check);
        f
    }));
    if !st.finite {
        fam.skip(
            &format!("{prefix}checkpoint"),
            -1,
            step,
            "non-finite sample moments: no test computed",
        );
        return Ok(None);
    }
    checkpoint_tests(view, step, &st.whitening, config, prefix, fam);
    Ok(Some(st.whitening))
}
