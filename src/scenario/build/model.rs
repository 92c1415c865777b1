//! The raw part of `[model]` (`docs/scenario-format.md` §3.5): the listed states with their
//! units, and the nominal matrices F, G, Q, P0 (or `sigma0`), `x0_mean` and the noise names,
//! as the [`ModelParts`] that blocks are appended to. Also the state list every later builder
//! resolves names against ([`StateU`]).
//!
//! Raw matrices are numbers in the state units and are never converted; only the quantities
//! `sigma0` and `x0_mean` are. Symmetry and definiteness are [`crate::model::LinearModel::new`]'s
//! to check, not this module's.

use faer::Mat;

use super::check::{check_dim, err, matrix, ncols_of, one_of};
use super::context::{Ctx, Meaning};
use crate::error::InputError;
use crate::model::{ModelParts, StateInfo};
use crate::scenario::raw::{Index, RawModel};
use crate::units::Unit;

/// A state of the assembled model with its parsed unit.
pub(super) struct StateU {
    pub(super) name: String,
    pub(super) unit: Option<Unit>,
}

/// The state names, comma-separated, for "no state named …" messages.
pub(super) fn state_list(states: &[StateU]) -> String {
    states
        .iter()
        .map(|s| s.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The position of the state `idx` names (a 0-based index or a name) among `states`.
pub(super) fn resolve_index(
    key: &str,
    idx: &Index,
    states: &[StateU],
) -> Result<usize, InputError> {
    match idx {
        Index::Position(i) if *i < states.len() => Ok(*i),
        Index::Position(i) => Err(err(
            key,
            format!(
                "state index {i} is out of range (the model has {} states)",
                states.len()
            ),
        )),
        Index::Name(name) => states.iter().position(|s| &s.name == name).ok_or_else(|| {
            err(
                key,
                format!("no state named {name:?} (states: {})", state_list(states)),
            )
        }),
    }
}

/// The states of `model.states` with their parsed units.
pub(super) fn raw_states(cx: &Ctx<'_>, m: &RawModel) -> Result<Vec<StateU>, InputError> {
    let specs = m.states.as_deref().unwrap_or(&[]);
    check_dim("model.states", "states", specs.len())?;
    let mut states = Vec::with_capacity(specs.len());
    for (i, s) in specs.iter().enumerate() {
        states.push(StateU {
            name: s.name.clone(),
            unit: cx.unit(&format!("model.states[{i}].unit"), s.unit.as_deref())?,
        });
    }
    Ok(states)
}

/// The nominal model of the raw states `states` (those of [`raw_states`]); without raw states,
/// an empty one, which needs blocks (`has_blocks`) and admits no raw matrices.
pub(super) fn nominal(
    cx: &mut Ctx<'_>,
    m: &RawModel,
    states: &[StateU],
    has_blocks: bool,
) -> Result<ModelParts, InputError> {
    if states.is_empty() {
        no_raw_part(m, has_blocks)?;
        return Ok(ModelParts::empty());
    }
    let n = states.len();
    let f =
        m.f.as_ref()
            .ok_or_else(|| err("model.F", "missing: F is required with model.states"))?;
    let f = matrix("model.F", f, n, n)?;
    let (g, q) = noise_matrices(m, n)?;
    let noise_names = noise_names(m, g.ncols())?;
    let p0 = initial_covariance(cx, m, states)?;
    let x0_mean = initial_mean(cx, m, states)?;
    Ok(ModelParts {
        states: state_infos(m),
        noise_names,
        measurement_names: vec![],
        f,
        f_varying: vec![],
        w_varying: vec![],
        g,
        q,
        h: None,
        r: None,
        p0,
        x0_mean,
        input: None,
    })
}

/// Without `model.states`: no raw matrix may be given, and there must be blocks.
fn no_raw_part(m: &RawModel, has_blocks: bool) -> Result<(), InputError> {
    for (k, given) in [
        ("F", m.f.is_some()),
        ("G", m.g.is_some()),
        ("Q", m.q.is_some()),
        ("P0", m.p0.is_some()),
        ("sigma0", m.sigma0.is_some()),
        ("x0_mean", m.x0_mean.is_some()),
        ("noise", m.noise.is_some()),
    ] {
        if given {
            return Err(err(
                format!("model.{k}"),
                "is given but model.states is empty or missing: raw matrices describe the listed states",
            ));
        }
    }
    if !has_blocks {
        return Err(err(
            "model",
            "has no states: give `states` with raw matrices (F, G, Q, P0, …), or [[model.blocks]], or both",
        ));
    }
    Ok(())
}

/// The raw states as the model lists them (name, unit as written).
fn state_infos(m: &RawModel) -> Vec<StateInfo> {
    m.states
        .iter()
        .flatten()
        .map(|s| StateInfo {
            name: s.name.clone(),
            unit: s.unit.clone().unwrap_or_default().trim().to_string(),
        })
        .collect()
}

/// G (n × p) and Q (p × p): both or neither (then p = 0).
fn noise_matrices(m: &RawModel, n: usize) -> Result<(Mat<f64>, Mat<f64>), InputError> {
    match (&m.g, &m.q) {
        (None, None) => Ok((Mat::zeros(n, 0), Mat::zeros(0, 0))),
        (Some(_), None) => Err(err("model.Q", "missing: G is given, so Q is needed")),
        (None, Some(_)) => Err(err("model.G", "missing: Q is given, so G is needed")),
        (Some(gr), Some(qr)) => {
            let p = ncols_of(gr);
            check_dim("model.G", "noise channels", p)?;
            let g = matrix("model.G", gr, n, p)?;
            let q = matrix("model.Q", qr, p, p)?;
            Ok((g, q))
        }
    }
}

/// The names of the `p` columns of G (default `w0`, `w1`, …).
fn noise_names(m: &RawModel, p: usize) -> Result<Vec<String>, InputError> {
    match &m.noise {
        Some(names) if names.len() != p => Err(err(
            "model.noise",
            format!("has {} names but G has {p} columns", names.len()),
        )),
        Some(names) => Ok(names.clone()),
        None => Ok((0..p).map(|j| format!("w{j}")).collect()),
    }
}

/// P0, given as the matrix `P0` or as the standard deviations `sigma0` (exactly one).
pub(super) fn initial_covariance(
    cx: &mut Ctx<'_>,
    m: &RawModel,
    states: &[StateU],
) -> Result<Mat<f64>, InputError> {
    let n = states.len();
    match one_of(
        "model",
        &[("P0", m.p0.is_some()), ("sigma0", m.sigma0.is_some())],
    )? {
        Some(0) => matrix("model.P0", m.p0.as_ref().expect("checked"), n, n),
        Some(_) => {
            let s = m.sigma0.as_ref().expect("checked");
            if s.len() != n {
                return Err(err(
                    "model.sigma0",
                    format!("has {} entries, expected {n} (one per state)", s.len()),
                ));
            }
            let mut p0 = Mat::zeros(n, n);
            for (i, q) in s.iter().enumerate() {
                let key = format!("model.sigma0[{i}]");
                let sd = cx.nonneg_quantity(&key, q, states[i].unit.as_ref(), Meaning::Level)?;
                p0[(i, i)] = sd * sd;
            }
            Ok(p0)
        }
        None => Err(err(
            "model.P0",
            format!(
                "missing: give P0 ({n}×{n}) or sigma0 ({n} standard deviations); write zeros for a known initial state"
            ),
        )),
    }
}

/// `x0_mean`, one quantity per state (default zeros).
pub(super) fn initial_mean(
    cx: &mut Ctx<'_>,
    m: &RawModel,
    states: &[StateU],
) -> Result<Vec<f64>, InputError> {
    let n = states.len();
    let Some(v) = &m.x0_mean else {
        return Ok(vec![0.0; n]);
    };
    if v.len() != n {
        return Err(err(
            "model.x0_mean",
            format!("has {} entries, expected {n} (one per state)", v.len()),
        ));
    }
    let mut out = Vec::with_capacity(n);
    for (i, q) in v.iter().enumerate() {
        out.push(cx.quantity(
            &format!("model.x0_mean[{i}]"),
            q,
            states[i].unit.as_ref(),
            Meaning::Level,
        )?);
    }
    Ok(out)
}
