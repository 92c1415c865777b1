//! Building blocks (`docs/scenario-format.md` §3.8): one validated constructor per
//! `[[model.blocks]]` kind — random constant, random walk, first- and second-order Gauss–Markov,
//! white noise — each turning its raw table into a [`Block`] in the units of its own states,
//! with its key-path errors and its unit notes.
//!
//! Owns which keys a kind takes, which noise parameter (σ, √Q, Q) it reads and how, and the
//! states blocks add to the model (names and units, known before any block is built so that a
//! coupling can target a later block). Couplings are `drives`'s; the closed forms and the
//! assembly of blocks into the model are [`crate::blocks`]'s, not this module's.

use super::check::{err, one_of, only_keys, positive};
use super::context::{Ctx, Meaning};
use super::drives::couplings;
use super::model::StateU;
use crate::blocks::{
    self, Block, GaussMarkov1, GaussMarkov2, Process, RandomConstant, RandomWalk, WhiteNoise,
};
use crate::error::InputError;
use crate::scenario::raw::{DriveSpec, Quantity, RawBlock};
use crate::units::{Unit, fmt_num};

/// Keys of a `random_walk` block.
const RANDOM_WALK_KEYS: &[&str] = &[
    "unit",
    "noise_name",
    "sigma0",
    "mean0",
    "psd",
    "density",
    "drives",
];

/// Keys of a `gauss_markov` block.
const GAUSS_MARKOV_KEYS: &[&str] = &[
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
];

/// Keys of a `gauss_markov2` block.
const GAUSS_MARKOV2_KEYS: &[&str] = &[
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
];

/// First pass over the blocks: appends the states they add to `states` (a `gauss_markov2` adds
/// `<name>` and `<name>_rate`, a `white` block none) and returns each block's unit (`None` for
/// a white block, whose `unit` is that of its noise signal).
pub(super) fn block_states(
    cx: &Ctx<'_>,
    raw: &[RawBlock],
    states: &mut Vec<StateU>,
) -> Result<Vec<Option<Unit>>, InputError> {
    let mut units = Vec::with_capacity(raw.len());
    for (i, b) in raw.iter().enumerate() {
        let key = format!("model.blocks[{i}]");
        if b.kind == super::ins::KIND {
            // An INS block's states follow the raw states, before any scalar block's: the
            // model's state order is the file's.
            if let Some(j) = raw[..i].iter().position(|p| p.kind != super::ins::KIND) {
                return Err(err(
                    format!("{key}.kind"),
                    format!(
                        "an \"ins_ned\" block must come before the scalar blocks (model.blocks[{j}] is a {:?} block): list it first",
                        raw[j].kind
                    ),
                ));
            }
            states.extend(super::ins::states(cx, &key, b)?);
            units.push(None);
            continue;
        }
        let unit = if b.kind == "white" {
            None
        } else {
            cx.unit(&format!("{key}.unit"), b.unit.as_deref())?
        };
        match b.kind.as_str() {
            "white" => {}
            "gauss_markov2" => {
                let unit_text = b.unit.clone().unwrap_or_default();
                states.push(StateU {
                    name: b.name.clone(),
                    unit: unit.clone(),
                });
                let rate = cx.unit(&format!("{key}.unit"), Some(&blocks::rate_unit(&unit_text)))?;
                states.push(StateU {
                    name: format!("{}_rate", b.name),
                    unit: rate,
                });
            }
            _ => states.push(StateU {
                name: b.name.clone(),
                unit: unit.clone(),
            }),
        }
        units.push(unit);
    }
    Ok(units)
}

/// Second pass: every block, in file order, with the units of [`block_states`] and the states of
/// the whole model (`states`).
pub(super) fn build_blocks(
    cx: &mut Ctx<'_>,
    raw: &[RawBlock],
    units: &[Option<Unit>],
    states: &[StateU],
) -> Result<Vec<Block>, InputError> {
    let mut out = Vec::with_capacity(raw.len());
    for (i, b) in raw.iter().enumerate() {
        if b.kind == super::ins::KIND {
            continue; // built by `ins` into the nominal part
        }
        let key = format!("model.blocks[{i}]");
        out.push(block(cx, &key, b, units[i].as_ref(), states)?);
    }
    Ok(out)
}

/// One block, by its `kind`.
fn block(
    cx: &mut Ctx<'_>,
    key: &str,
    b: &RawBlock,
    unit: Option<&Unit>,
    states: &[StateU],
) -> Result<Block, InputError> {
    let e = Entry::new(cx, key, b, unit)?;
    match b.kind.as_str() {
        "random_constant" => random_constant(cx, &e, states),
        "random_walk" => random_walk(cx, &e, states),
        "gauss_markov" => gauss_markov(cx, &e, states),
        "gauss_markov2" => gauss_markov2(cx, &e, states),
        "white" => white(cx, &e, states),
        other => Err(err(
            e.k("kind"),
            format!(
                "unknown block kind {other:?}: expected \"random_constant\", \"random_walk\", \"gauss_markov\", \"gauss_markov2\", \"white\" or \"ins_ned\""
            ),
        )),
    }
}

/// One `[[model.blocks]]` entry under construction: its key path, its table, its state unit and
/// its initial mean (read first, whatever the kind).
struct Entry<'a> {
    key: &'a str,
    raw: &'a RawBlock,
    unit: Option<&'a Unit>,
    mean0: f64,
}

impl<'a> Entry<'a> {
    /// The entry at `key`, its `mean0` converted into its state unit `unit`.
    fn new(
        cx: &mut Ctx<'_>,
        key: &'a str,
        raw: &'a RawBlock,
        unit: Option<&'a Unit>,
    ) -> Result<Self, InputError> {
        let mean0 = match &raw.mean0 {
            Some(q) => cx.quantity(&format!("{key}.mean0"), q, unit, Meaning::Level)?,
            None => 0.0,
        };
        Ok(Entry {
            key,
            raw,
            unit,
            mean0,
        })
    }

    /// The key path of the entry's key `name`.
    fn k(&self, name: &str) -> String {
        format!("{}.{name}", self.key)
    }

    /// Rejects keys this kind does not use.
    fn only(&self, allowed: &[&str]) -> Result<(), InputError> {
        only_keys(self.key, &self.raw.kind, &self.raw.given_keys(), allowed)
    }

    /// The noise parameters given: `sigma`, `psd`, `density`.
    fn noise_keys(&self) -> [(&'static str, bool); 3] {
        [
            ("sigma", self.raw.sigma.is_some()),
            ("psd", self.raw.psd.is_some()),
            ("density", self.raw.density.is_some()),
        ]
    }

    /// A standard deviation `q` (key `name`) of a state in `u`, if given.
    fn sd(
        &self,
        cx: &mut Ctx<'_>,
        q: &Option<Quantity>,
        name: &str,
        u: Option<&Unit>,
    ) -> Result<Option<f64>, InputError> {
        q.as_ref()
            .map(|q| cx.nonneg_quantity(&self.k(name), q, u, Meaning::Level))
            .transpose()
    }

    /// The PSD Q of the noise on a state in `u`, from `psd` (Q) or `density` (√Q), if given
    /// (random walk, Gauss–Markov: the state; second order: the rate state).
    fn noise_psd(&self, cx: &mut Ctx<'_>, u: Option<&Unit>) -> Result<Option<f64>, InputError> {
        if let Some(q) = &self.raw.psd {
            return cx
                .nonneg_quantity(&self.k("psd"), q, u, Meaning::Psd)
                .map(Some);
        }
        if let Some(q) = &self.raw.density {
            let d = cx.nonneg_quantity(&self.k("density"), q, u, Meaning::Density)?;
            return Ok(Some(d * d));
        }
        Ok(None)
    }

    /// The block of a kind with states: `process` plus the entry's couplings, unit, initial mean
    /// and noise name (default `w_<name>`).
    fn with_process(
        &self,
        cx: &mut Ctx<'_>,
        process: Process,
        states: &[StateU],
    ) -> Result<Block, InputError> {
        let b = self.raw;
        let drives = couplings(cx, self.key, drive_specs(b), self.unit, states, false)?;
        Ok(Block {
            name: b.name.clone(),
            unit: b.unit.clone().unwrap_or_default().trim().to_string(),
            process,
            mean0: self.mean0,
            noise_name: b
                .noise_name
                .clone()
                .unwrap_or_else(|| format!("w_{}", b.name)),
            drives,
        })
    }
}

/// The block's `drives` entries (none when absent).
fn drive_specs(b: &RawBlock) -> &[DriveSpec] {
    b.drives.as_ref().map_or(&[], |d| d.0.as_slice())
}

/// `random_constant`: ẋ = 0, `sigma0` required.
fn random_constant(
    cx: &mut Ctx<'_>,
    e: &Entry<'_>,
    states: &[StateU],
) -> Result<Block, InputError> {
    e.only(&["unit", "sigma0", "mean0", "drives"])?;
    let s = e.sd(cx, &e.raw.sigma0, "sigma0", e.unit)?.ok_or_else(|| {
        err(
            e.k("sigma0"),
            "missing: a random constant needs sigma0 (its standard deviation)",
        )
    })?;
    e.with_process(
        cx,
        Process::RandomConstant(RandomConstant { p0: s * s }),
        states,
    )
}

/// `random_walk`: ẋ = w, `density` or `psd` required, `sigma0` (0).
fn random_walk(cx: &mut Ctx<'_>, e: &Entry<'_>, states: &[StateU]) -> Result<Block, InputError> {
    e.only(RANDOM_WALK_KEYS)?;
    one_of(e.key, &e.noise_keys()[1..])?;
    let s0 = e.sd(cx, &e.raw.sigma0, "sigma0", e.unit)?.unwrap_or(0.0);
    let psd = e.noise_psd(cx, e.unit)?.ok_or_else(|| {
        err(
            e.k("density"),
            "missing: a random walk needs `density` (√Q, e.g. an ARW) or `psd` (Q)",
        )
    })?;
    e.with_process(
        cx,
        Process::RandomWalk(RandomWalk { psd, p0: s0 * s0 }),
        states,
    )
}

/// `gauss_markov`: ẋ = −βx + w; `sigma0` defaults to the stationary σ.
fn gauss_markov(cx: &mut Ctx<'_>, e: &Entry<'_>, states: &[StateU]) -> Result<Block, InputError> {
    e.only(GAUSS_MARKOV_KEYS)?;
    let beta = gm1_beta(e)?;
    let psd = gm1_psd(cx, e, beta)?;
    let stationary = psd / (2.0 * beta);
    let p0 = e
        .sd(cx, &e.raw.sigma0, "sigma0", e.unit)?
        .map_or(stationary, |s| s * s);
    e.with_process(
        cx,
        Process::GaussMarkov1(GaussMarkov1 { beta, psd, p0 }),
        states,
    )
}

/// β (1/s) from exactly one of `tau_s` and `beta`, > 0.
fn gm1_beta(e: &Entry<'_>) -> Result<f64, InputError> {
    let b = e.raw;
    match one_of(
        e.key,
        &[("tau_s", b.tau_s.is_some()), ("beta", b.beta.is_some())],
    )? {
        Some(0) => Ok(1.0 / positive(&e.k("tau_s"), b.tau_s.unwrap_or(0.0))?),
        Some(_) => positive(&e.k("beta"), b.beta.unwrap_or(0.0)),
        None => Err(err(
            e.k("tau_s"),
            "missing: a gauss_markov block needs tau_s (correlation time, s) or beta (1/s)",
        )),
    }
}

/// Q of a first-order Gauss–Markov block: from the stationary `sigma` (Q = 2βσ², noted), or
/// from `density` or `psd`.
fn gm1_psd(cx: &mut Ctx<'_>, e: &Entry<'_>, beta: f64) -> Result<f64, InputError> {
    let unit = e.unit;
    match one_of(e.key, &e.noise_keys())? {
        Some(0) => {
            let s = e.sd(cx, &e.raw.sigma, "sigma", unit)?.unwrap_or(0.0);
            let q = 2.0 * beta * s * s;
            cx.notes.push(format!(
                "{}: stationary σ = {} {}, τ = {} s → PSD Q = 2σ²/τ = {} {}",
                e.key,
                fmt_num(s),
                unit.map_or("", |u| u.text.as_str()),
                fmt_num(1.0 / beta),
                fmt_num(q),
                unit.map_or(String::new(), |u| u.squared_per_second().text)
            ));
            Ok(q)
        }
        Some(_) => Ok(e.noise_psd(cx, unit)?.expect("one noise key is given")),
        None => Err(err(
            e.k("sigma"),
            "missing: a gauss_markov block needs `sigma` (stationary σ), `density` (√Q) or `psd` (Q)",
        )),
    }
}

/// `gauss_markov2`: ẍ + 2ζω₀ẋ + ω₀²x = w, states `<name>` and `<name>_rate`; `sigma0` and
/// `sigma0_rate` default to the stationary values.
fn gauss_markov2(cx: &mut Ctx<'_>, e: &Entry<'_>, states: &[StateU]) -> Result<Block, InputError> {
    e.only(GAUSS_MARKOV2_KEYS)?;
    let (omega0, zeta) = gm2_dynamics(e)?;
    let rate_unit = states
        .iter()
        .find(|s| s.name == format!("{}_rate", e.raw.name))
        .and_then(|s| s.unit.clone());
    let psd = gm2_psd(cx, e, omega0, zeta, rate_unit.as_ref())?;
    let model = GaussMarkov2 {
        omega0,
        zeta,
        psd,
        p0: [0.0, 0.0],
    };
    let st = model.stationary_covariance();
    let p0x = e
        .sd(cx, &e.raw.sigma0, "sigma0", e.unit)?
        .map_or(st[0][0], |s| s * s);
    let p0v = e
        .sd(cx, &e.raw.sigma0_rate, "sigma0_rate", rate_unit.as_ref())?
        .map_or(st[1][1], |s| s * s);
    let process = Process::GaussMarkov2(GaussMarkov2 {
        p0: [p0x, p0v],
        ..model
    });
    e.with_process(cx, process, states)
}

/// ω₀ (rad/s) and ζ of a second-order block, both required and > 0.
fn gm2_dynamics(e: &Entry<'_>) -> Result<(f64, f64), InputError> {
    let b = e.raw;
    let omega0 = positive(
        &e.k("omega0_rad_s"),
        b.omega0_rad_s.ok_or_else(|| {
            err(
                e.k("omega0_rad_s"),
                "missing: a gauss_markov2 block needs omega0_rad_s",
            )
        })?,
    )?;
    let zeta = positive(
        &e.k("zeta"),
        b.zeta
            .ok_or_else(|| err(e.k("zeta"), "missing: a gauss_markov2 block needs zeta"))?,
    )?;
    Ok((omega0, zeta))
}

/// Q of a second-order block: from the stationary `sigma` of x (Q = 4ζω₀³σ², noted), or from
/// `density` or `psd` of the noise on ẍ (converted as the noise on the rate state, in
/// `rate_unit`).
fn gm2_psd(
    cx: &mut Ctx<'_>,
    e: &Entry<'_>,
    omega0: f64,
    zeta: f64,
    rate_unit: Option<&Unit>,
) -> Result<f64, InputError> {
    match one_of(e.key, &e.noise_keys())? {
        Some(0) => {
            let s = e.sd(cx, &e.raw.sigma, "sigma", e.unit)?.unwrap_or(0.0);
            let q = 4.0 * zeta * omega0.powi(3) * s * s;
            cx.notes.push(format!(
                "{}: stationary σ = {} {}, ω₀ = {} rad/s, ζ = {} → PSD Q = 4ζω₀³σ² = {}",
                e.key,
                fmt_num(s),
                e.unit.map_or("", |u| u.text.as_str()),
                fmt_num(omega0),
                fmt_num(zeta),
                fmt_num(q)
            ));
            Ok(q)
        }
        Some(_) => Ok(e.noise_psd(cx, rate_unit)?.expect("one noise key is given")),
        None => Err(err(
            e.k("sigma"),
            "missing: a gauss_markov2 block needs `sigma` (stationary σ of x), `density` or `psd` (of the noise on ẍ)",
        )),
    }
}

/// `white`: noise entering the derivatives of the states it `drives` (required, constant
/// gains); `density` or `psd` required. Adds a noise channel named after the block, no state.
fn white(cx: &mut Ctx<'_>, e: &Entry<'_>, states: &[StateU]) -> Result<Block, InputError> {
    e.only(&["unit", "psd", "density", "drives"])?;
    one_of(e.key, &e.noise_keys()[1..])?;
    if e.raw.drives.is_none() {
        return Err(err(
            e.k("drives"),
            "missing: a white-noise block must name the state whose derivative it drives",
        ));
    }
    let (signal, integrated) = white_units(cx, e, states)?;
    let psd = e.noise_psd(cx, integrated.as_ref())?.ok_or_else(|| {
        err(
            e.k("density"),
            "missing: a white-noise block needs `density` (√Q, e.g. ug/sqrt(Hz) or m/s/sqrt(hr)) or `psd` (Q)",
        )
    })?;
    let drives = couplings(cx, e.key, drive_specs(e.raw), signal.as_ref(), states, true)?;
    Ok(Block {
        name: e.raw.name.clone(),
        unit: signal.map(|u| u.text).unwrap_or_default(),
        process: Process::White(WhiteNoise { psd }),
        mean0: 0.0,
        noise_name: e.raw.name.clone(),
        drives,
    })
}

/// The unit U_w of a white block's noise signal and the unit its density converts like.
///
/// U_w is as given, or the unit of the first target's derivative. The density is in
/// U_w·√s = (U_w·s)/√s, so it converts like the density of a state in U_w·s (for the default
/// U_w, that state is the target itself).
fn white_units(
    cx: &Ctx<'_>,
    e: &Entry<'_>,
    states: &[StateU],
) -> Result<(Option<Unit>, Option<Unit>), InputError> {
    if let Some(t) = e.raw.unit.as_deref() {
        let u = cx.unit(&e.k("unit"), Some(t))?;
        let i = u.as_ref().map(Unit::times_second);
        return Ok((u, i));
    }
    let first = drive_specs(e.raw).first();
    let target_unit = first
        .and_then(|d| states.iter().find(|s| s.name == d.state))
        .and_then(|s| s.unit.clone());
    match target_unit {
        Some(tu) => {
            let u =
                Unit::parse(&blocks::rate_unit(&tu.text), cx.g).map_err(|m| err(e.k("unit"), m))?;
            Ok((Some(u), Some(tu)))
        }
        None => Ok((None, None)),
    }
}
