//! The run settings (`docs/scenario-format.md` §3.10–3.12): `[ensemble]` (runs, seed, kept
//! runs), `[acceptance]` (α and the epochs of the tests) and `[mutation]` (the must-fail
//! changes to the simulated side).
//!
//! None of these touch the model: this module only needs the number of steps of the grid, to
//! bound the acceptance epochs. What the settings do is `ensemble`'s, `acceptance`'s and
//! `pipeline`'s.

use super::check::{err, positive};
use crate::discrete::QdMethod;
use crate::error::InputError;
use crate::scenario::raw::{RawAcceptance, RawEnsemble, RawMutation};
use crate::scenario::{AcceptanceSpec, EnsembleSpec, Mutation, NoiseDistribution};

/// `[ensemble]`: at least two runs; `keep_runs` above `runs` keeps every run (a note says so,
/// as for `--keep-runs`).
pub(super) fn ensemble(
    e: &RawEnsemble,
    notes: &mut Vec<String>,
) -> Result<EnsembleSpec, InputError> {
    if e.runs < 2 {
        return Err(err(
            "ensemble.runs",
            format!("must be >= 2 (a covariance needs two runs), got {}", e.runs),
        ));
    }
    let mut keep_runs = e.keep_runs.unwrap_or(0);
    if keep_runs as u64 > e.runs {
        notes.push(format!(
            "ensemble.keep_runs = {keep_runs} is more than the {} runs: every run is kept",
            e.runs
        ));
        keep_runs = e.runs as usize;
    }
    Ok(EnsembleSpec {
        runs: e.runs,
        seed: e.seed,
        keep_runs,
    })
}

/// `[acceptance]` for a grid of `steps` steps (absent: the defaults).
pub(super) fn acceptance(
    a: Option<&RawAcceptance>,
    steps: usize,
) -> Result<AcceptanceSpec, InputError> {
    let Some(a) = a else {
        return Ok(AcceptanceSpec::default());
    };
    let alpha = match a.alpha {
        None => AcceptanceSpec::default().alpha,
        Some(x) => {
            if !(x.is_finite() && x > 0.0 && x < 1.0) {
                return Err(err(
                    "acceptance.alpha",
                    format!("must be strictly between 0 and 1, got {x}"),
                ));
            }
            x
        }
    };
    let checkpoints = a
        .checkpoints
        .as_deref()
        .map(|v| epochs("acceptance.checkpoints", v, steps, 1))
        .transpose()?;
    let cps = checkpoints.as_deref();
    let joint = test_epochs("acceptance.joint", a.joint.as_deref(), steps, 2, cps)?;
    let normality = test_epochs(
        "acceptance.normality",
        a.normality.as_deref(),
        steps,
        1,
        cps,
    )?;
    Ok(AcceptanceSpec {
        alpha,
        checkpoints,
        joint,
        normality,
    })
}

/// The epochs of one test (`joint`, `normality`), if given: [`epochs`], each one of the
/// `checkpoints` when those are given.
fn test_epochs(
    key: &str,
    v: Option<&[usize]>,
    steps: usize,
    min_len: usize,
    checkpoints: Option<&[usize]>,
) -> Result<Option<Vec<usize>>, InputError> {
    let Some(v) = v else {
        return Ok(None);
    };
    let v = epochs(key, v, steps, min_len)?;
    if let Some(cps) = checkpoints {
        for (i, k) in v.iter().enumerate() {
            if !cps.contains(k) {
                return Err(err(
                    format!("{key}[{i}]"),
                    format!("step {k} is not one of acceptance.checkpoints"),
                ));
            }
        }
    }
    Ok(Some(v))
}

/// At least `min_len` steps, strictly increasing, none beyond `steps`.
fn epochs(key: &str, v: &[usize], steps: usize, min_len: usize) -> Result<Vec<usize>, InputError> {
    if v.len() < min_len {
        return Err(err(
            key,
            format!("needs at least {min_len} epochs, got {}", v.len()),
        ));
    }
    for (i, &k) in v.iter().enumerate() {
        if k > steps {
            return Err(err(
                format!("{key}[{i}]"),
                format!("step {k} is beyond the last step {steps}"),
            ));
        }
        if i > 0 && k <= v[i - 1] {
            return Err(err(
                format!("{key}[{i}]"),
                format!(
                    "steps must be strictly increasing, got {k} after {}",
                    v[i - 1]
                ),
            ));
        }
    }
    Ok(v.to_vec())
}

/// `[mutation]`: it must change something.
pub(super) fn mutation(m: &RawMutation) -> Result<Mutation, InputError> {
    let qd_method = match m.qd_method.as_deref() {
        None => None,
        Some(s) => Some(QdMethod::parse(s).ok_or_else(|| {
            err(
                "mutation.qd_method",
                format!("must be \"exact\", \"taylor\" or \"first-order\", got {s:?}"),
            )
        })?),
    };
    let qd_scale = match m.qd_scale {
        None => 1.0,
        Some(s) => positive("mutation.qd_scale", s)?,
    };
    let distribution = match m.distribution.as_deref() {
        None | Some("normal") => NoiseDistribution::Normal,
        Some("uniform") => NoiseDistribution::Uniform,
        Some(o) => {
            return Err(err(
                "mutation.distribution",
                format!("must be \"normal\" or \"uniform\", got {o:?}"),
            ));
        }
    };
    let mutation = Mutation {
        description: m.description.clone().unwrap_or_default(),
        qd_method,
        qd_scale,
        qd_diagonal: m.qd_diagonal.unwrap_or(false),
        noise_per_sample: m.noise_per_sample.unwrap_or(false),
        distribution,
    };
    if mutation.is_identity() {
        return Err(err(
            "mutation",
            "changes nothing (set qd_method, qd_scale, qd_diagonal, noise_per_sample or distribution), remove the section",
        ));
    }
    Ok(mutation)
}
