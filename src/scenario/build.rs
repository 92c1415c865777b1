//! Validation: raw scenario (serde) → domain values (`LinearModel`, `TimeGrid`, configs).
//!
//! Owns every meaning-level rule of the scenario format: which keys a block kind uses, unit
//! conversion of datasheet values into state units (recorded as notes), profile construction
//! (including CSV files, which are read through the caller's resolver and kept as attachments),
//! state augmentation through [`crate::blocks::augment`], and the key path of every error.

use std::collections::BTreeMap;

use faer::Mat;

use super::raw::{
    Index, Matrix, ProfileSpec, Quantity, RawAcceptance, RawBlock, RawChannel, RawMutation,
    RawProfile, RawScenario,
};
use super::{AcceptanceSpec, EnsembleSpec, Mutation, NoiseDistribution};
use crate::blocks::{
    self, Block, Coupling, Gain, GaussMarkov1, GaussMarkov2, Process, RandomConstant, RandomWalk,
    WhiteNoise,
};
use crate::discrete::QdMethod;
use crate::error::InputError;
use crate::model::{
    Evaluate, KnownInput, LinearModel, ModelParts, Profile, StateInfo, TimeGrid, VaryingEntry,
};
use crate::units::{
    STANDARD_GRAVITY_MPS2, Unit, coupling_entry, coupling_gain_dim, fmt_num, measurement_entry,
};

/// Reads a file referenced by the scenario (a CSV profile) by its name as written.
pub type Resolver<'a> = dyn Fn(&str) -> Result<Vec<u8>, String> + 'a;

/// Largest number of states, noise channels, measurement rows or input columns accepted: truth
/// models are 1–30 states wide, and a bound keeps a hostile file from allocating gigabytes.
pub const MAX_DIM: usize = 1000;

fn check_dim(key: &str, what: &str, k: usize) -> Result<(), InputError> {
    if k > MAX_DIM {
        return Err(err(
            key,
            format!("{k} {what} is more than the supported {MAX_DIM}"),
        ));
    }
    Ok(())
}

/// Above this many steps the default `record_every` decimates to about this many records.
const RECORD_ALL_UP_TO: usize = 2_000;
const TARGET_RECORDS: usize = 1_000;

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
}

/// The default decimation of the moment topics for a grid of `steps` steps.
pub fn default_record_every(steps: usize) -> usize {
    if steps <= RECORD_ALL_UP_TO {
        1
    } else {
        steps.div_ceil(TARGET_RECORDS)
    }
}

/// What a quantity means, which fixes the unit it must convert to.
#[derive(Clone, Copy)]
enum Meaning {
    /// A value or standard deviation of the state: state unit.
    Level,
    /// A noise density √Q of white noise driving the state: state unit/√s.
    Density,
    /// A PSD Q of white noise driving the state: state unit²/s.
    Psd,
}

struct Ctx<'a> {
    g: f64,
    notes: Vec<String>,
    resolve: &'a Resolver<'a>,
    attachments: Vec<(String, Vec<u8>)>,
    profiles: BTreeMap<String, Profile>,
}

fn err(key: impl Into<String>, reason: impl Into<String>) -> InputError {
    InputError::at(key, reason)
}

fn finite(key: &str, v: f64) -> Result<f64, InputError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(err(key, format!("must be a finite number, got {v}")))
    }
}

fn positive(key: &str, v: f64) -> Result<f64, InputError> {
    finite(key, v)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(err(key, format!("must be > 0, got {v}")))
    }
}

fn nonneg(key: &str, v: f64) -> Result<f64, InputError> {
    finite(key, v)?;
    if v >= 0.0 {
        Ok(v)
    } else {
        Err(err(key, format!("must be >= 0, got {v}")))
    }
}

/// Rejects keys the chosen kind does not use (so a misplaced `tau_s` is not silently ignored).
fn only_keys(
    key: &str,
    kind: &str,
    given: &[(&'static str, bool)],
    allowed: &[&str],
) -> Result<(), InputError> {
    for (k, present) in given {
        if *present && !allowed.contains(k) {
            return Err(err(
                format!("{key}.{k}"),
                format!(
                    "is not used by a {kind:?} entry (it takes: {})",
                    allowed.join(", ")
                ),
            ));
        }
    }
    Ok(())
}

/// At most one of the named options; returns the index of the given one.
fn one_of(key: &str, options: &[(&str, bool)]) -> Result<Option<usize>, InputError> {
    let given: Vec<usize> = (0..options.len()).filter(|&i| options[i].1).collect();
    match given.as_slice() {
        [] => Ok(None),
        [i] => Ok(Some(*i)),
        [a, b, ..] => Err(err(
            format!("{key}.{}", options[*b].0),
            format!(
                "give only one of {} (both {} and {} are given)",
                options.iter().map(|o| o.0).collect::<Vec<_>>().join(", "),
                options[*a].0,
                options[*b].0
            ),
        )),
    }
}

fn matrix(key: &str, rows: &Matrix, nrows: usize, ncols: usize) -> Result<Mat<f64>, InputError> {
    if rows.len() != nrows {
        return Err(err(
            key,
            format!("must be {nrows}×{ncols}, got {} rows", rows.len()),
        ));
    }
    for (i, r) in rows.iter().enumerate() {
        if r.len() != ncols {
            return Err(err(
                format!("{key}[{i}]"),
                format!(
                    "must have {ncols} entries (the matrix is {nrows}×{ncols}), got {}",
                    r.len()
                ),
            ));
        }
    }
    Ok(Mat::from_fn(nrows, ncols, |i, j| rows[i][j]))
}

/// Column count of a matrix given as rows (rows must all agree; checked by [`matrix`]).
fn ncols_of(rows: &Matrix) -> usize {
    rows.first().map_or(0, |r| r.len())
}

impl Ctx<'_> {
    fn unit(&self, key: &str, text: Option<&str>) -> Result<Option<Unit>, InputError> {
        match text.map(str::trim) {
            None | Some("") => Ok(None),
            Some(t) => Unit::parse(t, self.g)
                .map(Some)
                .map_err(|e| err(key, format!("bad unit: {e}"))),
        }
    }

    /// Converts a quantity into the unit `meaning` implies for a state in `state`.
    /// [`Ctx::quantity`] for a value that must be >= 0 (a σ, a density, a PSD); a negative value
    /// is reported as written, before conversion.
    fn nonneg_quantity(
        &mut self,
        key: &str,
        q: &Quantity,
        state: Option<&Unit>,
        meaning: Meaning,
    ) -> Result<f64, InputError> {
        finite(key, q.value)?;
        if q.value < 0.0 {
            return Err(err(
                key,
                format!(
                    "must be >= 0, got {}{}",
                    q.value,
                    q.unit
                        .as_deref()
                        .map(|u| format!(" {u}"))
                        .unwrap_or_default()
                ),
            ));
        }
        self.quantity(key, q, state, meaning)
    }

    fn quantity(
        &mut self,
        key: &str,
        q: &Quantity,
        state: Option<&Unit>,
        meaning: Meaning,
    ) -> Result<f64, InputError> {
        finite(key, q.value)?;
        let Some(text) = &q.unit else {
            return Ok(q.value);
        };
        let Some(state) = state else {
            return Err(err(
                key,
                format!(
                    "has the unit {text:?} but its state has no unit: give the state (or block) a `unit`, or write a plain number in the state's units"
                ),
            ));
        };
        let from = Unit::parse(text, self.g).map_err(|e| err(key, format!("bad unit: {e}")))?;
        let to = match meaning {
            Meaning::Level => state.clone(),
            Meaning::Density => state.per_sqrt_second(),
            Meaning::Psd => state.squared_per_second(),
        };
        let v = from.convert_to(q.value, &to).map_err(|e| {
            let hint = match meaning {
                Meaning::Level => "a standard deviation or value in the state's unit",
                Meaning::Density => {
                    "a noise density √Q such as deg/sqrt(hr), m/s/sqrt(hr) or ug/sqrt(Hz); use `sigma` for a standard deviation or `psd` for Q itself"
                }
                Meaning::Psd => "a PSD Q such as deg^2/s; use `density` for √Q",
            };
            err(key, format!("{e}: expected {hint}"))
        })?;
        let shown = |u: &Unit| {
            if u.text == "1" {
                "(dimensionless)".to_string()
            } else {
                u.text.clone()
            }
        };
        // A value already in the state's unit needs no note unless a PSD is derived from it.
        let derived = matches!(meaning, Meaning::Density);
        if from.text == to.text && !derived {
            return Ok(v);
        }
        let mut note = format!(
            "{key} = {} {text} → {} {}",
            fmt_num(q.value),
            fmt_num(v),
            shown(&to)
        );
        if derived {
            note.push_str(&format!(
                " → PSD Q = {} {}",
                fmt_num(v * v),
                state.squared_per_second().text
            ));
        }
        self.notes.push(note);
        Ok(v)
    }

    fn profile(&mut self, key: &str, spec: &ProfileSpec) -> Result<Profile, InputError> {
        match spec {
            ProfileSpec::Number(v) => Ok(Profile::Constant(finite(key, *v)?)),
            ProfileSpec::Named(name) => self.profiles.get(name).cloned().ok_or_else(|| {
                let known: Vec<&str> = self.profiles.keys().map(String::as_str).collect();
                err(
                    key,
                    if known.is_empty() {
                        format!("no profile named {name:?}: there is no [profiles] table")
                    } else {
                        format!(
                            "no profile named {name:?} in [profiles] (defined: {})",
                            known.join(", ")
                        )
                    },
                )
            }),
            ProfileSpec::Table(t) => self.profile_table(key, t),
        }
    }

    fn profile_table(&mut self, key: &str, t: &RawProfile) -> Result<Profile, InputError> {
        let given = t.given_keys();
        let kind = t.kind.as_str();
        let p = match kind {
            "constant" => {
                only_keys(key, kind, &given, &["value"])?;
                let v = t.value.ok_or_else(|| {
                    err(
                        format!("{key}.value"),
                        "missing: a constant profile needs `value`",
                    )
                })?;
                Profile::Constant(finite(&format!("{key}.value"), v)?)
            }
            "sinusoid" => {
                only_keys(
                    key,
                    kind,
                    &given,
                    &[
                        "amplitude",
                        "frequency_hz",
                        "period_s",
                        "phase_rad",
                        "offset",
                    ],
                )?;
                let amplitude = t.amplitude.ok_or_else(|| {
                    err(
                        format!("{key}.amplitude"),
                        "missing: a sinusoid needs `amplitude`",
                    )
                })?;
                finite(&format!("{key}.amplitude"), amplitude)?;
                let frequency_hz = match one_of(
                    key,
                    &[
                        ("frequency_hz", t.frequency_hz.is_some()),
                        ("period_s", t.period_s.is_some()),
                    ],
                )? {
                    Some(0) => nonneg(
                        &format!("{key}.frequency_hz"),
                        t.frequency_hz.unwrap_or(0.0),
                    )?,
                    Some(_) => {
                        1.0 / positive(&format!("{key}.period_s"), t.period_s.unwrap_or(0.0))?
                    }
                    None => {
                        return Err(err(
                            format!("{key}.frequency_hz"),
                            "missing: a sinusoid needs `frequency_hz` or `period_s`",
                        ));
                    }
                };
                Profile::Sinusoid {
                    amplitude,
                    frequency_hz,
                    phase_rad: finite(&format!("{key}.phase_rad"), t.phase_rad.unwrap_or(0.0))?,
                    offset: finite(&format!("{key}.offset"), t.offset.unwrap_or(0.0))?,
                }
            }
            "table" => {
                only_keys(key, kind, &given, &["t_s", "values"])?;
                let t_s = t.t_s.clone().ok_or_else(|| {
                    err(
                        format!("{key}.t_s"),
                        "missing: a table profile needs `t_s` and `values`",
                    )
                })?;
                let values = t.values.clone().ok_or_else(|| {
                    err(
                        format!("{key}.values"),
                        "missing: a table profile needs `t_s` and `values`",
                    )
                })?;
                if values.len() != t_s.len() {
                    return Err(err(
                        format!("{key}.values"),
                        format!("has {} entries but t_s has {}", values.len(), t_s.len()),
                    ));
                }
                for (i, v) in values.iter().enumerate() {
                    finite(&format!("{key}.values[{i}]"), *v)?;
                }
                Profile::Table { t_s, value: values }
            }
            "csv" => {
                only_keys(key, kind, &given, &["file"])?;
                let fkey = format!("{key}.file");
                let file = t
                    .file
                    .as_deref()
                    .ok_or_else(|| err(&fkey, "missing: a csv profile needs `file`"))?;
                let (t_s, value) = self.csv(&fkey, file)?;
                Profile::Table { t_s, value }
            }
            other => {
                return Err(err(
                    format!("{key}.kind"),
                    format!(
                        "unknown profile kind {other:?}: expected \"constant\", \"sinusoid\", \"table\" or \"csv\""
                    ),
                ));
            }
        };
        p.validate().map_err(|e| e.under(key))?;
        Ok(p)
    }

    /// Reads and parses a two-column CSV (`t_s,value` header, then rows), keeping the bytes as an
    /// attachment under the name as written.
    fn csv(&mut self, key: &str, file: &str) -> Result<(Vec<f64>, Vec<f64>), InputError> {
        let f = file.trim();
        if f.is_empty() || f.starts_with('/') || f.starts_with('\\') || f.contains(':') {
            return Err(err(
                key,
                format!("{file:?} must be a path relative to the scenario file"),
            ));
        }
        let bytes = match self.attachments.iter().find(|(n, _)| n == f) {
            Some((_, b)) => b.clone(),
            None => {
                let b = (self.resolve)(f).map_err(|e| err(key, e))?;
                self.attachments.push((f.to_string(), b.clone()));
                b
            }
        };
        parse_csv(f, &bytes).map_err(|e| err(key, e))
    }
}

/// Parses a two-column CSV: a header line (e.g. `t_s,value`), then `t,value` rows with strictly
/// increasing t. Blank lines and lines starting with `#` are skipped.
pub fn parse_csv(name: &str, bytes: &[u8]) -> Result<(Vec<f64>, Vec<f64>), String> {
    let text = std::str::from_utf8(bytes).map_err(|_| format!("{name} is not UTF-8 text"))?;
    let mut header_seen = false;
    let (mut t_s, mut values) = (Vec::new(), Vec::new());
    for (i, raw_line) in text.lines().enumerate() {
        let line = raw_line.trim();
        let ln = i + 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != 2 {
            return Err(format!(
                "{name} line {ln}: expected 2 comma-separated columns (t_s,value), got {}",
                fields.len()
            ));
        }
        if !header_seen {
            header_seen = true;
            if fields.iter().all(|f| f.parse::<f64>().is_ok()) {
                return Err(format!(
                    "{name} line {ln}: the first line must be a header such as `t_s,value`"
                ));
            }
            continue;
        }
        let mut nums = [0.0; 2];
        for (k, f) in fields.iter().enumerate() {
            nums[k] = f
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("{name} line {ln}: {f:?} is not a finite number"))?;
        }
        if let Some(&last) = t_s.last()
            && nums[0] <= last
        {
            return Err(format!(
                "{name} line {ln}: times must be strictly increasing, got {} after {last}",
                nums[0]
            ));
        }
        t_s.push(nums[0]);
        values.push(nums[1]);
    }
    if t_s.is_empty() {
        return Err(format!("{name}: no data rows after the header"));
    }
    Ok((t_s, values))
}

/// A state of the assembled model with its parsed unit.
struct StateU {
    name: String,
    unit: Option<Unit>,
}

pub(super) fn build(raw: RawScenario, resolve: &Resolver<'_>) -> Result<Built, InputError> {
    let name = raw.name.trim().to_string();
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
    {
        return Err(err(
            "name",
            format!(
                "must be non-empty and use only letters, digits, '_', '-' and '.', got {:?}",
                raw.name
            ),
        ));
    }
    if let Some(v) = raw.version
        && v != 1
    {
        return Err(err(
            "version",
            format!("only version 1 is supported, got {v}"),
        ));
    }
    let g = match raw.units.as_ref().and_then(|u| u.g_mps2) {
        Some(g) => positive("units.g_mps2", g)?,
        None => STANDARD_GRAVITY_MPS2,
    };
    let mut cx = Ctx {
        g,
        notes: Vec::new(),
        resolve,
        attachments: Vec::new(),
        profiles: BTreeMap::new(),
    };
    if g != STANDARD_GRAVITY_MPS2 {
        cx.notes.push(format!(
            "units.g_mps2 = {}: the units g, mg and µg use {} m/s² (standard gravity is 9.80665)",
            fmt_num(g),
            fmt_num(g)
        ));
    }

    // Time grid.
    let evaluate = match raw.time.evaluate.as_deref() {
        None | Some("left") => Evaluate::Left,
        Some("midpoint") => Evaluate::Midpoint,
        Some(o) => {
            return Err(err(
                "time.evaluate",
                format!("must be \"left\" or \"midpoint\", got {o:?}"),
            ));
        }
    };
    let grid = TimeGrid::new(
        raw.time.dt_s,
        raw.time.duration_s,
        evaluate,
        raw.time.substeps.unwrap_or(1),
    )?;
    if raw.time.record_every == Some(0) {
        return Err(err("time.record_every", "must be >= 1, got 0"));
    }

    // Named profiles.
    if let Some(profiles) = &raw.profiles {
        for (pname, spec) in profiles {
            let key = format!("profiles.{pname}");
            if let ProfileSpec::Named(other) = spec {
                return Err(err(
                    key,
                    format!(
                        "a named profile must be defined here, not refer to another ({other:?})"
                    ),
                ));
            }
            let p = cx.profile(&key, spec)?;
            cx.profiles.insert(pname.clone(), p);
        }
    }

    // Nominal (raw-matrix) part.
    let m = &raw.model;
    let state_specs = m.states.clone().unwrap_or_default();
    let n_nom = state_specs.len();
    check_dim("model.states", "states", n_nom)?;
    let mut all_states: Vec<StateU> = Vec::new();
    let mut nominal_infos = Vec::new();
    for (i, s) in state_specs.iter().enumerate() {
        let unit = cx.unit(&format!("model.states[{i}].unit"), s.unit.as_deref())?;
        nominal_infos.push(StateInfo {
            name: s.name.clone(),
            unit: s.unit.clone().unwrap_or_default().trim().to_string(),
        });
        all_states.push(StateU {
            name: s.name.clone(),
            unit,
        });
    }
    let blocks_raw: &[RawBlock] = m.blocks.as_deref().unwrap_or(&[]);
    let nominal = if n_nom == 0 {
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
        if blocks_raw.is_empty() {
            return Err(err(
                "model",
                "has no states: give `states` with raw matrices (F, G, Q, P0, …), or [[model.blocks]], or both",
            ));
        }
        ModelParts::empty()
    } else {
        let f =
            m.f.as_ref()
                .ok_or_else(|| err("model.F", "missing: F is required with model.states"))?;
        let f = matrix("model.F", f, n_nom, n_nom)?;
        let (g_mat, q_mat) = match (&m.g, &m.q) {
            (None, None) => (Mat::zeros(n_nom, 0), Mat::zeros(0, 0)),
            (Some(_), None) => return Err(err("model.Q", "missing: G is given, so Q is needed")),
            (None, Some(_)) => return Err(err("model.G", "missing: Q is given, so G is needed")),
            (Some(gr), Some(qr)) => {
                let p = ncols_of(gr);
                check_dim("model.G", "noise channels", p)?;
                let g_mat = matrix("model.G", gr, n_nom, p)?;
                let q_mat = matrix("model.Q", qr, p, p)?;
                (g_mat, q_mat)
            }
        };
        let p = g_mat.ncols();
        let noise_names = match &m.noise {
            Some(names) => {
                if names.len() != p {
                    return Err(err(
                        "model.noise",
                        format!("has {} names but G has {p} columns", names.len()),
                    ));
                }
                names.clone()
            }
            None => (0..p).map(|j| format!("w{j}")).collect(),
        };
        let p0 = match one_of(
            "model",
            &[("P0", m.p0.is_some()), ("sigma0", m.sigma0.is_some())],
        )? {
            Some(0) => matrix("model.P0", m.p0.as_ref().expect("checked"), n_nom, n_nom)?,
            Some(_) => {
                let s = m.sigma0.as_ref().expect("checked");
                if s.len() != n_nom {
                    return Err(err(
                        "model.sigma0",
                        format!("has {} entries, expected {n_nom} (one per state)", s.len()),
                    ));
                }
                let mut p0 = Mat::zeros(n_nom, n_nom);
                for (i, q) in s.iter().enumerate() {
                    let key = format!("model.sigma0[{i}]");
                    let sd =
                        cx.nonneg_quantity(&key, q, all_states[i].unit.as_ref(), Meaning::Level)?;
                    p0[(i, i)] = sd * sd;
                }
                p0
            }
            None => {
                return Err(err(
                    "model.P0",
                    format!(
                        "missing: give P0 ({n_nom}×{n_nom}) or sigma0 ({n_nom} standard deviations); write zeros for a known initial state"
                    ),
                ));
            }
        };
        let x0_mean = match &m.x0_mean {
            None => vec![0.0; n_nom],
            Some(v) => {
                if v.len() != n_nom {
                    return Err(err(
                        "model.x0_mean",
                        format!("has {} entries, expected {n_nom} (one per state)", v.len()),
                    ));
                }
                let mut out = Vec::with_capacity(n_nom);
                for (i, q) in v.iter().enumerate() {
                    out.push(cx.quantity(
                        &format!("model.x0_mean[{i}]"),
                        q,
                        all_states[i].unit.as_ref(),
                        Meaning::Level,
                    )?);
                }
                out
            }
        };
        ModelParts {
            states: nominal_infos,
            noise_names,
            measurement_names: vec![],
            f,
            f_varying: vec![],
            g: g_mat,
            q: q_mat,
            h: None,
            r: None,
            p0,
            x0_mean,
            input: None,
        }
    };

    // Block states (first pass: names and units, so couplings can target any state).
    let mut block_units: Vec<Option<Unit>> = Vec::with_capacity(blocks_raw.len());
    for (i, b) in blocks_raw.iter().enumerate() {
        let key = format!("model.blocks[{i}]");
        let unit = if b.kind == "white" {
            None
        } else {
            cx.unit(&format!("{key}.unit"), b.unit.as_deref())?
        };
        match b.kind.as_str() {
            "white" => {}
            "gauss_markov2" => {
                let unit_text = b.unit.clone().unwrap_or_default();
                all_states.push(StateU {
                    name: b.name.clone(),
                    unit: unit.clone(),
                });
                let rate = cx.unit(&format!("{key}.unit"), Some(&blocks::rate_unit(&unit_text)))?;
                all_states.push(StateU {
                    name: format!("{}_rate", b.name),
                    unit: rate,
                });
            }
            _ => all_states.push(StateU {
                name: b.name.clone(),
                unit: unit.clone(),
            }),
        }
        block_units.push(unit);
    }

    check_dim("model.blocks", "states in total", all_states.len())?;

    // Blocks (second pass).
    let mut blocks = Vec::with_capacity(blocks_raw.len());
    for (i, b) in blocks_raw.iter().enumerate() {
        let key = format!("model.blocks[{i}]");
        blocks.push(build_block(
            &mut cx,
            &key,
            b,
            block_units[i].as_ref(),
            &all_states,
        )?);
    }
    let mut parts = blocks::augment(nominal, &blocks).map_err(|e| e.under("model"))?;
    let n = parts.states.len();

    // Raw time-varying F entries (after augmentation: they may name block states).
    let mut raw_varying = Vec::new();
    for (i, v) in m.f_varying.iter().flatten().enumerate() {
        let key = format!("model.F_varying[{i}]");
        let row = resolve_index(&format!("{key}.row"), &v.row, &all_states)?;
        let col = resolve_index(&format!("{key}.col"), &v.col, &all_states)?;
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

    // Known input.
    if let Some(inp) = &m.input {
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
        parts.input = Some(KnownInput { b, u, names });
    }

    // Measurement model.
    let meas = raw.measurement.as_ref();
    let channels = meas.and_then(|x| x.channels.as_deref());
    match (channels, &m.h, &m.r) {
        (Some(_), Some(_), _) | (Some(_), _, Some(_)) => {
            return Err(err(
                "measurement.channels",
                "give the measurement either as model.H/model.R or as measurement.channels, not both",
            ));
        }
        (Some(_), None, None) if m.measurements.is_some() => {
            return Err(err(
                "model.measurements",
                "measurement.channels name their own channels",
            ));
        }
        (Some(chs), None, None) => {
            let ch = build_channels(&mut cx, chs, &all_states)?;
            parts.h = Some(ch.h);
            parts.r = Some(ch.r);
            parts.measurement_names = ch.names;
        }
        (None, h, r) => {
            if let Some(hr) = h {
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
            if let Some(rr) = r {
                let k = rr.len();
                parts.r = Some(matrix("model.R", rr, k, k)?);
            }
        }
    }
    let measurement_every = match meas.and_then(|x| x.every_steps) {
        None => 1,
        Some(0) => return Err(err("measurement.every_steps", "must be >= 1, got 0")),
        Some(k) => {
            if parts.h.is_none() {
                return Err(err(
                    "measurement.every_steps",
                    "is given but there is no measurement model (measurement.channels or model.H/R)",
                ));
            }
            k
        }
    };
    let model = LinearModel::new(parts)?;

    // Ensemble, acceptance, mutation.
    let e = &raw.ensemble;
    if e.runs < 2 {
        return Err(err(
            "ensemble.runs",
            format!("must be >= 2 (a covariance needs two runs), got {}", e.runs),
        ));
    }
    let keep_runs = e.keep_runs.unwrap_or(0);
    if keep_runs as u64 > e.runs {
        return Err(err(
            "ensemble.keep_runs",
            format!("must be <= runs ({}), got {keep_runs}", e.runs),
        ));
    }
    let ensemble = EnsembleSpec {
        runs: e.runs,
        seed: e.seed,
        keep_runs,
    };
    let acceptance = build_acceptance(raw.acceptance.as_ref(), grid.steps())?;
    let mutation = raw.mutation.as_ref().map(build_mutation).transpose()?;

    Ok(Built {
        name,
        description: raw.description.unwrap_or_default().trim().to_string(),
        g_mps2: g,
        model,
        grid,
        record_every: raw.time.record_every,
        measurement_every,
        ensemble,
        acceptance,
        mutation,
        notes: cx.notes,
        attachments: cx.attachments,
    })
}

fn state_list(states: &[StateU]) -> String {
    states
        .iter()
        .map(|s| s.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

fn resolve_index(key: &str, idx: &Index, states: &[StateU]) -> Result<usize, InputError> {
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

fn build_block(
    cx: &mut Ctx<'_>,
    key: &str,
    b: &RawBlock,
    unit: Option<&Unit>,
    states: &[StateU],
) -> Result<Block, InputError> {
    let kind = b.kind.as_str();
    let given = b.given_keys();
    let k = |name: &str| format!("{key}.{name}");
    let noise_keys = [
        ("sigma", b.sigma.is_some()),
        ("psd", b.psd.is_some()),
        ("density", b.density.is_some()),
    ];
    let sigma0 = |cx: &mut Ctx<'_>, q: &Option<Quantity>, name: &str, u: Option<&Unit>| {
        q.as_ref()
            .map(|q| cx.nonneg_quantity(&k(name), q, u, Meaning::Level))
            .transpose()
    };
    // Noise of a block's own state in `u` (random walk, GM: the state; GM2: the rate state).
    let noise_psd = |cx: &mut Ctx<'_>, u: Option<&Unit>| -> Result<Option<f64>, InputError> {
        if let Some(q) = &b.psd {
            return cx.nonneg_quantity(&k("psd"), q, u, Meaning::Psd).map(Some);
        }
        if let Some(q) = &b.density {
            let d = cx.nonneg_quantity(&k("density"), q, u, Meaning::Density)?;
            return Ok(Some(d * d));
        }
        Ok(None)
    };
    let mean0 = match &b.mean0 {
        Some(q) => cx.quantity(&k("mean0"), q, unit, Meaning::Level)?,
        None => 0.0,
    };
    let process = match kind {
        "random_constant" => {
            only_keys(key, kind, &given, &["unit", "sigma0", "mean0", "drives"])?;
            let s = sigma0(cx, &b.sigma0, "sigma0", unit)?.ok_or_else(|| {
                err(
                    k("sigma0"),
                    "missing: a random constant needs sigma0 (its standard deviation)",
                )
            })?;
            Process::RandomConstant(RandomConstant { p0: s * s })
        }
        "random_walk" => {
            only_keys(
                key,
                kind,
                &given,
                &[
                    "unit",
                    "noise_name",
                    "sigma0",
                    "mean0",
                    "psd",
                    "density",
                    "drives",
                ],
            )?;
            one_of(key, &noise_keys[1..])?;
            let s0 = sigma0(cx, &b.sigma0, "sigma0", unit)?.unwrap_or(0.0);
            let psd = noise_psd(cx, unit)?.ok_or_else(|| {
                err(
                    k("density"),
                    "missing: a random walk needs `density` (√Q, e.g. an ARW) or `psd` (Q)",
                )
            })?;
            Process::RandomWalk(RandomWalk { psd, p0: s0 * s0 })
        }
        "gauss_markov" => {
            only_keys(
                key,
                kind,
                &given,
                &[
                    "unit",
                    "noise_name",
                    "sigma0",
                    "mean0",
                    "tau_s",
                    "beta",
                    "sigma",
                    "psd",
                    "density",
                    "drives",
                ],
            )?;
            let beta = match one_of(
                key,
                &[("tau_s", b.tau_s.is_some()), ("beta", b.beta.is_some())],
            )? {
                Some(0) => 1.0 / positive(&k("tau_s"), b.tau_s.unwrap_or(0.0))?,
                Some(_) => positive(&k("beta"), b.beta.unwrap_or(0.0))?,
                None => {
                    return Err(err(
                        k("tau_s"),
                        "missing: a gauss_markov block needs tau_s (correlation time, s) or beta (1/s)",
                    ));
                }
            };
            let psd = match one_of(key, &noise_keys)? {
                Some(0) => {
                    let s = sigma0(cx, &b.sigma, "sigma", unit)?.unwrap_or(0.0);
                    let q = 2.0 * beta * s * s;
                    cx.notes.push(format!(
                        "{key}: stationary σ = {} {}, τ = {} s → PSD Q = 2σ²/τ = {} {}",
                        fmt_num(s),
                        unit.map_or("", |u| u.text.as_str()),
                        fmt_num(1.0 / beta),
                        fmt_num(q),
                        unit.map_or(String::new(), |u| u.squared_per_second().text)
                    ));
                    q
                }
                Some(_) => noise_psd(cx, unit)?.expect("one noise key is given"),
                None => {
                    return Err(err(
                        k("sigma"),
                        "missing: a gauss_markov block needs `sigma` (stationary σ), `density` (√Q) or `psd` (Q)",
                    ));
                }
            };
            let stationary = psd / (2.0 * beta);
            let p0 = sigma0(cx, &b.sigma0, "sigma0", unit)?.map_or(stationary, |s| s * s);
            Process::GaussMarkov1(GaussMarkov1 { beta, psd, p0 })
        }
        "gauss_markov2" => {
            only_keys(
                key,
                kind,
                &given,
                &[
                    "unit",
                    "noise_name",
                    "sigma0",
                    "sigma0_rate",
                    "mean0",
                    "omega0_rad_s",
                    "zeta",
                    "sigma",
                    "psd",
                    "density",
                    "drives",
                ],
            )?;
            let omega0 = positive(
                &k("omega0_rad_s"),
                b.omega0_rad_s.ok_or_else(|| {
                    err(
                        k("omega0_rad_s"),
                        "missing: a gauss_markov2 block needs omega0_rad_s",
                    )
                })?,
            )?;
            let zeta = positive(
                &k("zeta"),
                b.zeta
                    .ok_or_else(|| err(k("zeta"), "missing: a gauss_markov2 block needs zeta"))?,
            )?;
            let rate_unit = states
                .iter()
                .find(|s| s.name == format!("{}_rate", b.name))
                .and_then(|s| s.unit.clone());
            let psd = match one_of(key, &noise_keys)? {
                Some(0) => {
                    let s = sigma0(cx, &b.sigma, "sigma", unit)?.unwrap_or(0.0);
                    let q = 4.0 * zeta * omega0.powi(3) * s * s;
                    cx.notes.push(format!(
                        "{key}: stationary σ = {} {}, ω₀ = {} rad/s, ζ = {} → PSD Q = 4ζω₀³σ² = {}",
                        fmt_num(s),
                        unit.map_or("", |u| u.text.as_str()),
                        fmt_num(omega0),
                        fmt_num(zeta),
                        fmt_num(q)
                    ));
                    q
                }
                Some(_) => noise_psd(cx, rate_unit.as_ref())?.expect("one noise key is given"),
                None => {
                    return Err(err(
                        k("sigma"),
                        "missing: a gauss_markov2 block needs `sigma` (stationary σ of x), `density` or `psd` (of the noise on ẍ)",
                    ));
                }
            };
            let model = GaussMarkov2 {
                omega0,
                zeta,
                psd,
                p0: [0.0, 0.0],
            };
            let st = model.stationary_covariance();
            let p0x = sigma0(cx, &b.sigma0, "sigma0", unit)?.map_or(st[0][0], |s| s * s);
            let p0v = sigma0(cx, &b.sigma0_rate, "sigma0_rate", rate_unit.as_ref())?
                .map_or(st[1][1], |s| s * s);
            Process::GaussMarkov2(GaussMarkov2 {
                p0: [p0x, p0v],
                ..model
            })
        }
        "white" => {
            only_keys(key, kind, &given, &["unit", "psd", "density", "drives"])?;
            one_of(key, &noise_keys[1..])?;
            if b.drives.is_none() {
                return Err(err(
                    k("drives"),
                    "missing: a white-noise block must name the state whose derivative it drives",
                ));
            }
            // The noise signal w has a unit U_w: as given, or the unit of the first target's
            // derivative. Its density is in U_w·√s = (U_w·s)/√s, so it converts like the density
            // of a state in U_w·s (for the default U_w, that state is the target itself).
            let first = b.drives.as_ref().and_then(|d| d.0.first());
            let target_unit = first
                .and_then(|d| states.iter().find(|s| s.name == d.state))
                .and_then(|s| s.unit.clone());
            let (signal, integrated) = match b.unit.as_deref() {
                Some(t) => {
                    let u = cx.unit(&k("unit"), Some(t))?;
                    let i = u.as_ref().map(Unit::times_second);
                    (u, i)
                }
                None => match target_unit {
                    Some(tu) => {
                        let u = Unit::parse(&blocks::rate_unit(&tu.text), cx.g)
                            .map_err(|e| err(k("unit"), e))?;
                        (Some(u), Some(tu))
                    }
                    None => (None, None),
                },
            };
            let psd = noise_psd(cx, integrated.as_ref())?.ok_or_else(|| {
                err(
                    k("density"),
                    "missing: a white-noise block needs `density` (√Q, e.g. ug/sqrt(Hz) or m/s/sqrt(hr)) or `psd` (Q)",
                )
            })?;
            let drives = build_drives(cx, key, b, signal.as_ref(), states, true)?;
            return Ok(Block {
                name: b.name.clone(),
                unit: signal.map(|u| u.text).unwrap_or_default(),
                process: Process::White(WhiteNoise { psd }),
                mean0: 0.0,
                noise_name: b.name.clone(),
                drives,
            });
        }
        other => {
            return Err(err(
                k("kind"),
                format!(
                    "unknown block kind {other:?}: expected \"random_constant\", \"random_walk\", \"gauss_markov\", \"gauss_markov2\" or \"white\""
                ),
            ));
        }
    };
    let drives = build_drives(cx, key, b, unit, states, false)?;
    Ok(Block {
        name: b.name.clone(),
        unit: b.unit.clone().unwrap_or_default().trim().to_string(),
        process,
        mean0,
        noise_name: b
            .noise_name
            .clone()
            .unwrap_or_else(|| format!("w_{}", b.name)),
        drives,
    })
}

/// Couplings of a block into other states, with unit conversion of the gain: ẋ_target +=
/// gain · x_source, where the gain is in SI units (or in the drive's `unit`), so the F (or G)
/// entry is `gain · scale(source) / scale(target)`.
fn build_drives(
    cx: &mut Ctx<'_>,
    key: &str,
    b: &RawBlock,
    source: Option<&Unit>,
    states: &[StateU],
    white: bool,
) -> Result<Vec<Coupling>, InputError> {
    let mut out = Vec::new();
    for (j, d) in b.drives.iter().flat_map(|d| d.0.iter()).enumerate() {
        let dkey = format!("{key}.drives[{j}]");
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
            (Some(tu), Some(su)) => {
                let need = coupling_gain_dim(tu, su);
                let gain_scale = match &d.unit {
                    Some(text) => {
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
                        gu.scale
                    }
                    None => 1.0,
                };
                if d.gain.is_none() && need != crate::units::Dim::NONE {
                    return Err(err(
                        gain_key,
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
                f
            }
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
        out.push(Coupling {
            target: d.state.clone(),
            gain,
        });
    }
    Ok(out)
}

/// H, R and the channel names built from `[[measurement.channels]]`.
struct Channels {
    h: Mat<f64>,
    r: Mat<f64>,
    names: Vec<String>,
}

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
        if c.h.is_empty() {
            return Err(err(format!("{key}.H"), "must read at least one state"));
        }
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
            h[(i, j)] = match (cu.as_ref(), states[j].unit.as_ref()) {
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
        }
        let var = match one_of(
            &key,
            &[
                ("sigma", c.sigma.is_some()),
                ("variance", c.variance.is_some()),
            ],
        )? {
            Some(0) => {
                let sd = cx.nonneg_quantity(
                    &format!("{key}.sigma"),
                    c.sigma.as_ref().expect("checked"),
                    cu.as_ref(),
                    Meaning::Level,
                )?;
                sd * sd
            }
            Some(_) => nonneg(&format!("{key}.variance"), c.variance.unwrap_or(0.0))?,
            None => {
                return Err(err(
                    format!("{key}.sigma"),
                    "missing: a channel needs `sigma` (standard deviation of its white noise) or `variance`",
                ));
            }
        };
        r[(i, i)] = var;
    }
    Ok(Channels { h, r, names })
}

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

fn build_acceptance(a: Option<&RawAcceptance>, steps: usize) -> Result<AcceptanceSpec, InputError> {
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
    let subset = |key: &str, v: &[usize]| -> Result<(), InputError> {
        if let Some(cps) = &checkpoints {
            for (i, k) in v.iter().enumerate() {
                if !cps.contains(k) {
                    return Err(err(
                        format!("{key}[{i}]"),
                        format!("step {k} is not one of acceptance.checkpoints"),
                    ));
                }
            }
        }
        Ok(())
    };
    let joint = match a.joint.as_deref() {
        None => None,
        Some(v) => {
            let v = epochs("acceptance.joint", v, steps, 2)?;
            subset("acceptance.joint", &v)?;
            Some(v)
        }
    };
    let normality = match a.normality.as_deref() {
        None => None,
        Some(v) => {
            let v = epochs("acceptance.normality", v, steps, 1)?;
            subset("acceptance.normality", &v)?;
            Some(v)
        }
    };
    Ok(AcceptanceSpec {
        alpha,
        checkpoints,
        joint,
        normality,
    })
}

fn build_mutation(m: &RawMutation) -> Result<Mutation, InputError> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_parsing() {
        let (t, v) = parse_csv("a.csv", b"t_s,value\n0,1\n# c\n\n1.5, 2\r\n").unwrap();
        assert_eq!(t, [0.0, 1.5]);
        assert_eq!(v, [1.0, 2.0]);
        for (bad, what) in [
            (&b"0,1\n1,2\n"[..], "header"),
            (b"t,v\n0,1\n0,2\n", "increasing"),
            (b"t,v\n0,1,3\n", "2 comma"),
            (b"t,v\n0,x\n", "finite"),
            (b"t,v\n0,nan\n", "finite"),
            (b"t,v\n", "no data"),
            (b"\xff\xfe", "UTF-8"),
        ] {
            let e = parse_csv("a.csv", bad).unwrap_err();
            assert!(e.contains(what), "{e}");
        }
    }

    #[test]
    fn record_every_default() {
        assert_eq!(default_record_every(2_000), 1);
        assert_eq!(default_record_every(2_001), 3);
        assert_eq!(default_record_every(10_000), 10);
        assert_eq!(default_record_every(1_000_000), 1_000);
    }
}
