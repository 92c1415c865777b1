//! The build context: what every builder shares while a scenario is validated.
//!
//! Owns the value of one g, the unit-conversion notes (in the order the conversions happen, which
//! is the order `Scenario::notes` and the log show them), the files read through the caller's
//! resolver (kept as attachments), the named `[profiles]`, and the conversion of a quantity into
//! the unit its state and meaning imply (`docs/scenario-format.md` §1–2).
//!
//! It must not know which section a quantity comes from: callers pass the key path and the state
//! unit. Profiles are built in `profiles`, which extends [`Ctx`] there.

use std::collections::BTreeMap;

use super::Resolver;
use super::check::{err, finite};
use crate::error::InputError;
use crate::model::Profile;
use crate::scenario::raw::Quantity;
use crate::units::{STANDARD_GRAVITY_MPS2, Unit, fmt_num};

/// What a quantity means, which fixes the unit it must convert to.
#[derive(Clone, Copy)]
pub(super) enum Meaning {
    /// A value or standard deviation of the state: state unit.
    Level,
    /// A noise density √Q of white noise driving the state: state unit/√s.
    Density,
    /// A PSD Q of white noise driving the state: state unit²/s.
    Psd,
}

impl Meaning {
    /// The unit a quantity of this meaning takes for a state in `state`.
    fn target(self, state: &Unit) -> Unit {
        match self {
            Meaning::Level => state.clone(),
            Meaning::Density => state.per_sqrt_second(),
            Meaning::Psd => state.squared_per_second(),
        }
    }

    /// What was expected, for a unit of the wrong dimension.
    fn hint(self) -> &'static str {
        match self {
            Meaning::Level => "a standard deviation or value in the state's unit",
            Meaning::Density => {
                "a noise density √Q such as deg/sqrt(hr), m/s/sqrt(hr) or ug/sqrt(Hz); use `sigma` for a standard deviation or `psd` for Q itself"
            }
            Meaning::Psd => "a PSD Q such as deg^2/s; use `density` for √Q",
        }
    }
}

/// State shared by the builders of one scenario.
pub(super) struct Ctx<'a> {
    /// The value of one g (m/s²) for the units `g`, `mg`, `µg`.
    pub(super) g: f64,
    /// Every conversion and derived value, one line each, in the order made.
    pub(super) notes: Vec<String>,
    /// Reads a referenced file by the name written in the scenario.
    pub(super) resolve: &'a Resolver<'a>,
    /// Files read so far, by the name as written (each read once).
    pub(super) attachments: Vec<(String, Vec<u8>)>,
    /// The `[profiles]` table, once built.
    pub(super) profiles: BTreeMap<String, Profile>,
    /// Multi-column CSV files parsed so far, by the name as written (each parsed once).
    pub(super) tables: BTreeMap<String, std::sync::Arc<super::profiles::CsvTable>>,
}

impl<'a> Ctx<'a> {
    /// A fresh context for g = `g` m/s² (already checked); a non-standard g is noted.
    pub(super) fn new(g: f64, resolve: &'a Resolver<'a>) -> Self {
        let mut cx = Ctx {
            g,
            notes: Vec::new(),
            resolve,
            attachments: Vec::new(),
            profiles: BTreeMap::new(),
            tables: BTreeMap::new(),
        };
        if g != STANDARD_GRAVITY_MPS2 {
            cx.notes.push(format!(
                "units.g_mps2 = {}: the units g, mg and µg use {} m/s² (standard gravity is 9.80665)",
                fmt_num(g),
                fmt_num(g)
            ));
        }
        cx
    }

    /// Parses an optional unit string at `key` (absent or blank: no unit).
    pub(super) fn unit(&self, key: &str, text: Option<&str>) -> Result<Option<Unit>, InputError> {
        match text.map(str::trim) {
            None => Ok(None),
            Some("") => Err(err(
                key,
                "is empty: leave the key out for no unit, or write \"1\" for a dimensionless \
                 quantity",
            )),
            Some(t) => Unit::parse(t, self.g)
                .map(Some)
                .map_err(|e| err(key, format!("bad unit: {e}"))),
        }
    }

    /// [`Ctx::quantity`] for a value that must be >= 0 (a σ, a density, a PSD); a negative value
    /// is reported as written, before conversion.
    pub(super) fn nonneg_quantity(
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

    /// Converts a quantity into the unit `meaning` implies for a state in `state`, noting the
    /// conversion (a plain number is already in that unit and is taken as written).
    pub(super) fn quantity(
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
        let to = meaning.target(state);
        let v = from
            .convert_to(q.value, &to)
            .map_err(|e| err(key, format!("{e}: expected {}", meaning.hint())))?;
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
}

/// A unit as notes show it (`1` is spelled out).
fn shown(u: &Unit) -> String {
    if u.text == "1" {
        "(dimensionless)".to_string()
    } else {
        u.text.clone()
    }
}
