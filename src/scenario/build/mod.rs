//! Validation: raw scenario (serde) → domain values (`LinearModel`, `TimeGrid`, configs).
//!
//! Owns every meaning-level rule of the scenario format (`docs/scenario-format.md`): which keys a
//! block kind uses, unit conversion of datasheet values into state units (recorded as notes),
//! profile construction (including CSV files, which are read through the caller's resolver and
//! kept as attachments), state augmentation through [`crate::blocks::augment`], and the key path
//! of every error. It must not parse TOML (that is `raw`'s), discretize or simulate.
//!
//! [`build`] is a short sequence of builders, one per part, each returning a validated value or
//! an [`InputError`] at its key path. The order of the calls is the order in which problems are
//! reported and notes are written, and is part of the behaviour:
//!
//! * `check` — value checks shared by all (finite, > 0, shapes, "only these keys");
//! * `context` — the build context: g, notes, attachments, named profiles, quantity conversion;
//! * `time` — the grid and the record / measurement cadence;
//! * `profiles` — profiles, `[profiles]` and CSV files;
//! * `model` — the raw states and nominal matrices;
//! * `blocks` — one constructor per building-block kind; `drives` — their couplings;
//! * `ins` — the `ins_ned` block: trajectory, IMU datasheet, initial errors;
//! * `varying` — `F_varying` entries and the known input, after augmentation;
//! * `measurement` — H, R and channel names;
//! * `settings` — `[ensemble]`, `[acceptance]`, `[mutation]`;
//! * `filter` — the `[[filter]]` designs, over the assembled truth model.

mod blocks;
mod check;
mod context;
mod drives;
mod filter;
mod ins;
mod measurement;
mod model;
mod profiles;
mod settings;
mod time;
mod varying;

use super::raw::{RawScenario, RawUnits};
use super::{AcceptanceSpec, EnsembleSpec, Mutation};
use crate::error::InputError;
use crate::model::{LinearModel, TimeGrid};
use crate::units::STANDARD_GRAVITY_MPS2;
use check::{check_dim, err, positive};
use context::Ctx;

pub use profiles::{CsvTable, parse_csv};
pub use time::default_record_every;

/// Reads a file referenced by the scenario (a CSV profile) by its name as written.
pub type Resolver<'a> = dyn Fn(&str) -> Result<Vec<u8>, String> + 'a;

/// Everything a scenario file builds into, before `Scenario` picks the default `record_every`
/// and adds the source.
pub(super) struct Built {
    pub name: String,
    pub description: String,
    pub g_mps2: f64,
    pub model: LinearModel,
    pub grid: TimeGrid,
    pub record_every: Option<usize>,
    pub measurement_every: usize,
    pub ensemble: EnsembleSpec,
    pub acceptance: AcceptanceSpec,
    pub mutation: Option<Mutation>,
    pub notes: Vec<String>,
    pub attachments: Vec<(String, Vec<u8>)>,
    /// The time the model is defined up to (the end of an `ins_ned` trajectory) and the key
    /// that sets it; `None`: any time.
    pub defined_until: Option<(f64, String)>,
    /// The `[[filter]]` designs, in file order.
    pub filters: Vec<crate::filter::FilterDesign>,
}

/// Validates a raw scenario; `resolve` reads the files it references.
pub(super) fn build(raw: RawScenario, resolve: &Resolver<'_>) -> Result<Built, InputError> {
    let name = scenario_name(&raw.name)?;
    check_version(raw.version)?;
    let g = gravity(raw.units.as_ref())?;
    let mut cx = Ctx::new(g, resolve);
    let grid = time::grid(&raw.time)?;
    let record_every = time::record_every(&raw.time)?;
    profiles::named(&mut cx, raw.profiles.as_ref())?;
    for (k, given) in [
        ("Phi", raw.model.phi.is_some()),
        ("Qd", raw.model.qd.is_some()),
    ] {
        if given {
            return Err(err(
                format!("model.{k}"),
                "a discrete Φ, Qd is for a filter design ([filter.model]); the truth is a continuous model",
            ));
        }
    }
    let (model, measurement_every, defined_until) = linear_model(
        &mut cx,
        &raw.model,
        raw.measurement.as_ref(),
        grid.duration_s(),
    )?;
    let filters = filter::filters(
        &mut cx,
        raw.filter.as_deref().unwrap_or(&[]),
        &model,
        grid.duration_s(),
    )?;
    let ensemble = settings::ensemble(&raw.ensemble, &mut cx.notes)?;
    let acceptance = settings::acceptance(raw.acceptance.as_ref(), grid.steps())?;
    if let Some(c) = &acceptance.checkpoints {
        crate::pipeline::check_checkpoint_count(c.len(), model.n())
            .map_err(|reason| InputError::at("acceptance.checkpoints", reason))?;
    }
    let mutation = raw.mutation.as_ref().map(settings::mutation).transpose()?;
    Ok(Built {
        name,
        description: raw.description.unwrap_or_default().trim().to_string(),
        g_mps2: g,
        model,
        grid,
        record_every,
        measurement_every,
        ensemble,
        acceptance,
        mutation,
        notes: cx.notes,
        attachments: cx.attachments,
        defined_until,
        filters,
    })
}

/// A built model, its measurement cadence and the time it is defined up to.
type BuiltModel = (LinearModel, usize, Option<(f64, String)>);

/// The model of `[model]` and `[measurement]`: the raw part, the `ins_ned` blocks and then the
/// scalar blocks appended to it, the time-varying entries and known input, the measurement; with
/// the measurement cadence, which is checked against it before the assembled model is
/// validated, and the end of the shortest INS trajectory.
fn linear_model(
    cx: &mut Ctx<'_>,
    m: &super::raw::RawModel,
    meas: Option<&super::raw::RawMeasurement>,
    duration_s: f64,
) -> Result<BuiltModel, InputError> {
    let blocks_raw = m.blocks.as_deref().unwrap_or(&[]);
    // Block states are named before any block is built, so couplings can target any state.
    let mut states = model::raw_states(cx, m)?;
    let n_nom = states.len();
    let mut nominal = model::nominal(cx, m, &states, !blocks_raw.is_empty())?;
    let units = blocks::block_states(cx, blocks_raw, &mut states)?;
    check_dim("model.blocks", "states in total", states.len())?;
    let mut defined_until: Option<(f64, String)> = None;
    for (i, b) in blocks_raw.iter().enumerate() {
        if b.kind == ins::KIND {
            let key = format!("model.blocks[{i}]");
            let (parts, end) = ins::block(cx, &key, b, duration_s)?;
            nominal = nominal
                .append(parts)
                .map_err(|e| InputError::at(format!("{key}.name"), e.reason))?;
            if defined_until.as_ref().is_none_or(|(t, _)| end < *t) {
                defined_until = Some((end, format!("{key}.trajectory")));
            }
        }
    }
    let blocks = blocks::build_blocks(cx, blocks_raw, &units, &states)?;
    let mut parts = crate::blocks::augment(nominal, &blocks).map_err(|e| e.under("model"))?;
    // Raw time-varying F entries and the input come after augmentation: they may name block
    // states.
    varying::add_f_varying(cx, m, &states, &mut parts)?;
    if let Some(inp) = &m.input {
        let n = parts.states.len();
        parts.input = Some(varying::known_input(cx, inp, n_nom, n)?);
    }
    measurement::add_measurement(cx, meas, m, &states, n_nom, &mut parts)?;
    let measurement_every = time::measurement_every(meas, parts.h.is_some())?;
    Ok((LinearModel::new(parts)?, measurement_every, defined_until))
}

/// A built-in trajectory from its raw table (`truthsim trajectory`).
pub(super) fn standalone_trajectory(
    t: &super::raw::RawTrajectory,
) -> Result<crate::ins::Trajectory, InputError> {
    ins::standalone(t)
}

/// `name`: non-empty, letters, digits, `_`, `-` and `.` only (trimmed).
fn scenario_name(raw: &str) -> Result<String, InputError> {
    let name = raw.trim().to_string();
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
    {
        return Err(err(
            "name",
            format!(
                "must be non-empty and use only letters, digits, '_', '-' and '.', got {raw:?}"
            ),
        ));
    }
    Ok(name)
}

/// `version`: 1 when given.
fn check_version(version: Option<i64>) -> Result<(), InputError> {
    match version {
        Some(v) if v != 1 => Err(err(
            "version",
            format!("only version 1 is supported, got {v}"),
        )),
        _ => Ok(()),
    }
}

/// The value of one g (`units.g_mps2`, > 0; default standard gravity).
fn gravity(units: Option<&RawUnits>) -> Result<f64, InputError> {
    match units.and_then(|u| u.g_mps2) {
        Some(g) => positive("units.g_mps2", g),
        None => Ok(STANDARD_GRAVITY_MPS2),
    }
}
