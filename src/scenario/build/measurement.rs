//! The measurement model (`docs/scenario-format.md` §3.5 and §3.9): H, R and the channel names,
//! given either as `[[measurement.channels]]` (coefficients by state name, with units, σ or
//! variance per channel) or as the raw `model.H` / `model.R` matrices, never both.
//!
//! Channel coefficients are read in SI units and converted (noted); raw H and R are numbers as
//! written, H padded with zero columns for the block states when it covers the raw states only.
//! The cadence (`every_steps`) is `time`'s; R's definiteness is [`crate::model::LinearModel`]'s.

use faer::Mat;

use super::check::{check_dim, err, finite, matrix, ncols_of, nonneg, one_of};
use super::context::{Ctx, Meaning};
use super::model::{StateU, state_list};
use crate::blocks;
use crate::error::InputError;
use crate::model::ModelParts;
use crate::scenario::raw::{RawChannel, RawMeasurement, RawModel};
use crate::units::{Unit, fmt_num, measurement_entry};

/// Sets the H, R and measurement names of `parts` (the assembled model over `states`, `n_nom`
/// of them raw) from `[measurement]` or `model.H` / `model.R`; leaves them unset when neither
/// is given.
pub(super) fn add_measurement(
    cx: &mut Ctx<'_>,
    meas: Option<&RawMeasurement>,
    m: &RawModel,
    states: &[StateU],
    n_nom: usize,
    parts: &mut ModelParts,
) -> Result<(), InputError> {
    let channels = meas.and_then(|x| x.channels.as_deref());
    match (channels, &m.h, &m.r) {
        (Some(_), Some(_), _) | (Some(_), _, Some(_)) => Err(err(
            "measurement.channels",
            "give the measurement either as model.H/model.R or as measurement.channels, not both",
        )),
        (Some(_), None, None) if m.measurements.is_some() => Err(err(
            "model.measurements",
            "measurement.channels name their own channels",
        )),
        (Some(chs), None, None) => {
            let ch = build_channels(cx, chs, states)?;
            parts.h = Some(ch.h);
            parts.r = Some(ch.r);
            parts.measurement_names = ch.names;
            Ok(())
        }
        (None, _, _) => raw_measurement(m, n_nom, parts),
    }
}

/// `model.H` (m × n, or m × n_raw padded), its row names `model.measurements`, and `model.R`.
fn raw_measurement(m: &RawModel, n_nom: usize, parts: &mut ModelParts) -> Result<(), InputError> {
    let n = parts.states.len();
    if let Some(hr) = &m.h {
        let mrows = hr.len();
        check_dim("model.H", "measurement rows", mrows)?;
        let cols = if ncols_of(hr) == n_nom && n_nom != n {
            n_nom
        } else {
            n
        };
        parts.h = Some(blocks::pad_cols(&matrix("model.H", hr, mrows, cols)?, n));
        parts.measurement_names = match &m.measurements {
            Some(names) if names.len() != mrows => {
                return Err(err(
                    "model.measurements",
                    format!("has {} names but H has {mrows} rows", names.len()),
                ));
            }
            Some(names) => names.clone(),
            None => (0..mrows).map(|i| format!("y{i}")).collect(),
        };
    } else if m.measurements.is_some() {
        return Err(err("model.measurements", "is given but model.H is missing"));
    }
    if let Some(rr) = &m.r {
        let k = rr.len();
        parts.r = Some(matrix("model.R", rr, k, k)?);
    }
    Ok(())
}

/// H, R and the channel names built from `[[measurement.channels]]`.
struct Channels {
    h: Mat<f64>,
    r: Mat<f64>,
    names: Vec<String>,
}

/// Every channel, in file order: a row of H and a diagonal entry of R each.
fn build_channels(
    cx: &mut Ctx<'_>,
    chs: &[RawChannel],
    states: &[StateU],
) -> Result<Channels, InputError> {
    let n = states.len();
    let m = chs.len();
    check_dim("measurement.channels", "channels", m)?;
    if m == 0 {
        return Err(err("measurement.channels", "is empty"));
    }
    let mut h = Mat::<f64>::zeros(m, n);
    let mut r = Mat::<f64>::zeros(m, m);
    let mut names = Vec::with_capacity(m);
    for (i, c) in chs.iter().enumerate() {
        let key = format!("measurement.channels[{i}]");
        if names.contains(&c.name) {
            return Err(err(
                format!("{key}.name"),
                format!("duplicate channel name {:?}", c.name),
            ));
        }
        names.push(c.name.clone());
        let cu = cx.unit(&format!("{key}.unit"), c.unit.as_deref())?;
        for (j, v) in channel_row(cx, &key, c, cu.as_ref(), states)? {
            h[(i, j)] = v;
        }
        r[(i, i)] = channel_variance(cx, &key, c, cu.as_ref())?;
    }
    Ok(Channels { h, r, names })
}

/// The H entries (state index, coefficient in state units) of the channel at `key`, whose unit
/// is `cu`.
fn channel_row(
    cx: &mut Ctx<'_>,
    key: &str,
    c: &RawChannel,
    cu: Option<&Unit>,
    states: &[StateU],
) -> Result<Vec<(usize, f64)>, InputError> {
    if c.h.is_empty() {
        return Err(err(format!("{key}.H"), "must read at least one state"));
    }
    let mut row = Vec::with_capacity(c.h.len());
    for (sname, coeff) in &c.h {
        let hkey = format!("{key}.H.{sname}");
        let j = states
            .iter()
            .position(|s| &s.name == sname)
            .ok_or_else(|| {
                err(
                    &hkey,
                    format!("no state named {sname:?} (states: {})", state_list(states)),
                )
            })?;
        let coeff = finite(&hkey, *coeff)?;
        let v = match (cu, states[j].unit.as_ref()) {
            (Some(cu), Some(su)) => {
                let v = measurement_entry(coeff, cu, su);
                if v != coeff {
                    cx.notes.push(format!(
                        "{hkey}: coefficient × {} (state in {}, channel in {})",
                        fmt_num(v / coeff),
                        su.text,
                        cu.text
                    ));
                }
                v
            }
            _ => coeff,
        };
        row.push((j, v));
    }
    Ok(row)
}

/// The noise variance of the channel at `key`: `sigma` (a quantity in the channel unit `cu`)
/// squared, or `variance`; exactly one.
fn channel_variance(
    cx: &mut Ctx<'_>,
    key: &str,
    c: &RawChannel,
    cu: Option<&Unit>,
) -> Result<f64, InputError> {
    match one_of(
        key,
        &[
            ("sigma", c.sigma.is_some()),
            ("variance", c.variance.is_some()),
        ],
    )? {
        Some(0) => {
            let sd = cx.nonneg_quantity(
                &format!("{key}.sigma"),
                c.sigma.as_ref().expect("checked"),
                cu,
                Meaning::Level,
            )?;
            Ok(sd * sd)
        }
        Some(_) => nonneg(&format!("{key}.variance"), c.variance.unwrap_or(0.0)),
        None => Err(err(
            format!("{key}.sigma"),
            "missing: a channel needs `sigma` (standard deviation of its white noise) or `variance`",
        )),
    }
}
