//! What `[model]` adds to the assembled model (`docs/scenario-format.md` §3.6–3.7): the raw
//! time-varying F entries (`[[model.F_varying]]`, which may name block states) and the known
//! input B u(t) (`[model.input]`, whose B may cover the raw states only); their mathematics is
//! `docs/models.md` §5.
//!
//! Both are read after augmentation, against the states of the whole model. Profiles are
//! `profiles`'s; this module must not change the blocks' own entries, only put the raw ones
//! first.

use super::check::{check_dim, err, finite, matrix, ncols_of};
use super::context::Ctx;
use super::model::{StateU, resolve_index};
use crate::blocks;
use crate::error::InputError;
use crate::model::{KnownInput, ModelParts, VaryingEntry};
use crate::scenario::raw::{RawInput, RawModel};

/// Puts the raw `F_varying` entries, in file order, before the ones the blocks' couplings made.
pub(super) fn add_f_varying(
    cx: &mut Ctx<'_>,
    m: &RawModel,
    states: &[StateU],
    parts: &mut ModelParts,
) -> Result<(), InputError> {
    let mut raw_varying = Vec::new();
    for (i, v) in m.f_varying.iter().flatten().enumerate() {
        let key = format!("model.F_varying[{i}]");
        let row = resolve_index(&format!("{key}.row"), &v.row, states)?;
        let col = resolve_index(&format!("{key}.col"), &v.col, states)?;
        let scale = finite(&format!("{key}.scale"), v.scale.unwrap_or(1.0))?;
        let profile = cx.profile(&format!("{key}.profile"), &v.profile)?;
        raw_varying.push(VaryingEntry {
            row,
            col,
            scale,
            profile,
        });
    }
    raw_varying.append(&mut parts.f_varying);
    parts.f_varying = raw_varying;
    Ok(())
}

/// The known input of a model with `n` states, `n_nom` of them raw: B has a row per state, or
/// per raw state (the block rows are then zero).
pub(super) fn known_input(
    cx: &mut Ctx<'_>,
    inp: &RawInput,
    n_nom: usize,
    n: usize,
) -> Result<KnownInput, InputError> {
    let l = ncols_of(&inp.b);
    check_dim("model.input.B", "input columns", l)?;
    let rows = if inp.b.len() == n_nom && n_nom != n {
        n_nom
    } else {
        n
    };
    let b = blocks::pad_rows(&matrix("model.input.B", &inp.b, rows, l)?, n);
    if inp.u.len() != l {
        return Err(err(
            "model.input.u",
            format!("has {} profiles but B has {l} columns", inp.u.len()),
        ));
    }
    let mut u = Vec::with_capacity(l);
    for (j, spec) in inp.u.iter().enumerate() {
        u.push(cx.profile(&format!("model.input.u[{j}]"), spec)?);
    }
    let names = match &inp.names {
        Some(names) if names.len() != l => {
            return Err(err(
                "model.input.names",
                format!("has {} names but B has {l} columns", names.len()),
            ));
        }
        Some(names) => names.clone(),
        None => (0..l).map(|j| format!("u{j}")).collect(),
    };
    Ok(KnownInput { b, u, names })
}
