//! Couplings (`drives`, `docs/scenario-format.md` §2.3 and §3.8): where a block's output enters,
//! ẋ_target += gain · x_source, with the gain read in SI units (or in the drive's `unit`) and
//! turned into the F (or G) entry `gain · scale(source) / scale(target)`, each factor noted.
//!
//! Owns the dimension check of a gain and the rule that a white block's gain is a constant. It
//! must not place the entries in a matrix: that is [`crate::blocks::augment`]'s.

use super::check::err;
use super::context::Ctx;
use super::model::{StateU, state_list};
use crate::blocks::{Coupling, Gain};
use crate::error::InputError;
use crate::model::Profile;
use crate::scenario::raw::DriveSpec;
use crate::units::{Dim, Unit, coupling_entry, coupling_gain_dim, fmt_num};

/// The couplings of the block at `key` (its `drives` entries `specs`) from a source in `source`
/// into `states`; `white`: the block is white noise, whose gains must be constant.
pub(super) fn couplings(
    cx: &mut Ctx<'_>,
    key: &str,
    specs: &[DriveSpec],
    source: Option<&Unit>,
    states: &[StateU],
    white: bool,
) -> Result<Vec<Coupling>, InputError> {
    let mut out = Vec::with_capacity(specs.len());
    for (j, d) in specs.iter().enumerate() {
        let dkey = format!("{key}.drives[{j}]");
        out.push(coupling(cx, &dkey, d, source, states, white)?);
    }
    Ok(out)
}

/// One `drives` entry, at `dkey`.
fn coupling(
    cx: &mut Ctx<'_>,
    dkey: &str,
    d: &DriveSpec,
    source: Option<&Unit>,
    states: &[StateU],
    white: bool,
) -> Result<Coupling, InputError> {
    let target = states.iter().find(|s| s.name == d.state).ok_or_else(|| {
        err(
            format!("{dkey}.state"),
            format!(
                "no state named {:?} (states: {})",
                d.state,
                state_list(states)
            ),
        )
    })?;
    let gain_key = format!("{dkey}.gain");
    let profile = match &d.gain {
        None => Profile::Constant(1.0),
        Some(spec) => cx.profile(&gain_key, spec)?,
    };
    let factor = match (target.unit.as_ref(), source) {
        (Some(tu), Some(su)) => unit_factor(cx, dkey, d, tu, su)?,
        _ => {
            if d.unit.is_some() {
                return Err(err(
                    format!("{dkey}.unit"),
                    "a gain unit needs units on both the block and the state it drives",
                ));
            }
            1.0
        }
    };
    let gain = match profile {
        Profile::Constant(c) => Gain::Constant(c * factor),
        _ if white => {
            return Err(err(
                gain_key,
                "white noise enters through the constant G: its gain must be a number",
            ));
        }
        p => Gain::Varying {
            scale: factor,
            profile: p,
        },
    };
    Ok(Coupling {
        target: d.state.clone(),
        gain,
    })
}

/// The factor from a gain as written to the F (or G) entry, for a source in `su` driving a
/// target in `tu`; a factor other than 1 is noted. A gain left out must be dimensionless.
fn unit_factor(
    cx: &mut Ctx<'_>,
    dkey: &str,
    d: &DriveSpec,
    tu: &Unit,
    su: &Unit,
) -> Result<f64, InputError> {
    let need = coupling_gain_dim(tu, su);
    let gain_scale = match &d.unit {
        Some(text) => gain_unit_scale(cx, dkey, text, need, tu, su)?,
        None => 1.0,
    };
    if d.gain.is_none() && need != Dim::NONE {
        return Err(err(
            format!("{dkey}.gain"),
            format!(
                "missing: a coupling from {:?} into the derivative of {:?} needs a gain of dimension {need} (a gain of 1 would mix dimensions)",
                su.text, tu.text
            ),
        ));
    }
    let f = coupling_entry(gain_scale, tu, su);
    if f != 1.0 {
        cx.notes.push(format!(
            "{dkey}: gain × {} (unit factor {} → d/dt {})",
            fmt_num(f),
            d.unit.as_deref().unwrap_or(&su.text),
            tu.text
        ));
    }
    Ok(f)
}

/// The SI scale of the gain unit `text`, which must have the dimension `need`.
fn gain_unit_scale(
    cx: &Ctx<'_>,
    dkey: &str,
    text: &str,
    need: Dim,
    tu: &Unit,
    su: &Unit,
) -> Result<f64, InputError> {
    let gu = Unit::parse(text, cx.g)
        .map_err(|e| err(format!("{dkey}.unit"), format!("bad unit: {e}")))?;
    if gu.dim != need {
        return Err(err(
            format!("{dkey}.unit"),
            format!(
                "a gain from {:?} into the derivative of {:?} must have dimension {need}, but {text:?} has {}",
                su.text, tu.text, gu.dim
            ),
        ));
    }
    Ok(gu.scale)
}
