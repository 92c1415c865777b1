//! The scenario file as written: serde structs that mirror the TOML one to one.
//!
//! Every table denies unknown keys. Values that may be spelled several ways (a quantity as a
//! number, a `"4.0 deg/sqrt(hr)"` string or a `{ value, unit }` table; a profile as a number, a
//! name or a table; a state as a name or a `{ name, unit }` table) have small hand-written
//! visitors so that a wrong value is reported at its own key with a message saying which forms
//! are accepted. Nothing here checks meaning: that is `build`.

use std::collections::BTreeMap;
use std::fmt;

use serde::Deserialize;
use serde::de::value::{MapAccessDeserializer, SeqAccessDeserializer};
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};

pub type Matrix = Vec<Vec<f64>>;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawScenario {
    pub name: String,
    pub description: Option<String>,
    pub version: Option<i64>,
    pub units: Option<RawUnits>,
    pub time: RawTime,
    pub profiles: Option<BTreeMap<String, ProfileSpec>>,
    pub model: RawModel,
    pub measurement: Option<RawMeasurement>,
    pub ensemble: RawEnsemble,
    pub acceptance: Option<RawAcceptance>,
    pub mutation: Option<RawMutation>,
    pub filter: Option<Vec<RawFilter>>,
}

/// One `[[filter]]` table: a design filter run against the truth.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawFilter {
    pub name: String,
    pub same_as_truth: Option<bool>,
    pub states: Option<Vec<String>>,
    pub map: Option<BTreeMap<String, BTreeMap<String, f64>>>,
    pub model: Option<RawModel>,
    pub measurement: Option<RawFilterMeasurement>,
}

/// `[filter.measurement]`: the truth channels a filter processes, with its own H and R.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawFilterMeasurement {
    pub channels: Option<Vec<String>>,
    #[serde(rename = "H")]
    pub h: Option<Matrix>,
    #[serde(rename = "R")]
    pub r: Option<Matrix>,
    #[serde(rename = "inflate_R")]
    pub inflate_r: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawUnits {
    pub g_mps2: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTime {
    pub dt_s: f64,
    pub duration_s: f64,
    pub evaluate: Option<String>,
    pub substeps: Option<usize>,
    pub record_every: Option<usize>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawModel {
    pub states: Option<Vec<StateSpec>>,
    pub noise: Option<Vec<String>>,
    pub measurements: Option<Vec<String>>,
    #[serde(rename = "F")]
    pub f: Option<Matrix>,
    #[serde(rename = "G")]
    pub g: Option<Matrix>,
    #[serde(rename = "Q")]
    pub q: Option<Matrix>,
    #[serde(rename = "P0")]
    pub p0: Option<Matrix>,
    pub sigma0: Option<Vec<Quantity>>,
    pub x0_mean: Option<Vec<Quantity>>,
    #[serde(rename = "H")]
    pub h: Option<Matrix>,
    #[serde(rename = "R")]
    pub r: Option<Matrix>,
    #[serde(rename = "F_varying")]
    pub f_varying: Option<Vec<RawVarying>>,
    pub input: Option<RawInput>,
    pub blocks: Option<Vec<RawBlock>>,
    /// A discrete filter design's Φ̂ (only in `[filter.model]`).
    #[serde(rename = "Phi")]
    pub phi: Option<Matrix>,
    /// A discrete filter design's Q̂d (only in `[filter.model]`).
    #[serde(rename = "Qd")]
    pub qd: Option<Matrix>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawVarying {
    pub row: Index,
    pub col: Index,
    pub scale: Option<f64>,
    pub profile: ProfileSpec,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawInput {
    pub names: Option<Vec<String>>,
    #[serde(rename = "B")]
    pub b: Matrix,
    pub u: Vec<ProfileSpec>,
}

/// One `[[model.blocks]]` entry. All parameters are optional here; `build` checks which ones the
/// block's `kind` needs and rejects the ones it does not use.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawBlock {
    pub kind: String,
    pub name: String,
    pub unit: Option<String>,
    pub noise_name: Option<String>,
    pub sigma0: Option<Quantity>,
    pub sigma0_rate: Option<Quantity>,
    pub mean0: Option<Quantity>,
    pub tau_s: Option<f64>,
    pub beta: Option<f64>,
    pub omega0_rad_s: Option<f64>,
    pub zeta: Option<f64>,
    pub sigma: Option<Quantity>,
    pub psd: Option<Quantity>,
    pub density: Option<Quantity>,
    pub drives: Option<Drives>,
    /// `ins_ned`: 9, 15 or 21 error states.
    pub states: Option<i64>,
    /// `ins_ned`: the true trajectory.
    pub trajectory: Option<RawTrajectory>,
    /// `ins_ned`: the IMU datasheet.
    pub imu: Option<RawImu>,
    /// `ins_ned`: the Earth rate Ω (0 for the textbook's non-rotating Earth).
    pub earth_rate: Option<Quantity>,
    /// `ins_ned`: initial σ of the position error (one value or N, E, D).
    pub sigma0_position: Option<Triple>,
    /// `ins_ned`: initial σ of the velocity error (one value or N, E, D).
    pub sigma0_velocity: Option<Triple>,
    /// `ins_ned`: initial σ of the attitude error ψ (one value or N, E, D).
    pub sigma0_attitude: Option<Triple>,
}

impl RawBlock {
    /// (key, present) for every optional parameter, for "not used by this kind" checks.
    pub fn given_keys(&self) -> Vec<(&'static str, bool)> {
        vec![
            ("unit", self.unit.is_some()),
            ("noise_name", self.noise_name.is_some()),
            ("sigma0", self.sigma0.is_some()),
            ("sigma0_rate", self.sigma0_rate.is_some()),
            ("mean0", self.mean0.is_some()),
            ("tau_s", self.tau_s.is_some()),
            ("beta", self.beta.is_some()),
            ("omega0_rad_s", self.omega0_rad_s.is_some()),
            ("zeta", self.zeta.is_some()),
            ("sigma", self.sigma.is_some()),
            ("psd", self.psd.is_some()),
            ("density", self.density.is_some()),
            ("drives", self.drives.is_some()),
            ("states", self.states.is_some()),
            ("trajectory", self.trajectory.is_some()),
            ("imu", self.imu.is_some()),
            ("earth_rate", self.earth_rate.is_some()),
            ("sigma0_position", self.sigma0_position.is_some()),
            ("sigma0_velocity", self.sigma0_velocity.is_some()),
            ("sigma0_attitude", self.sigma0_attitude.is_some()),
        ]
    }
}

/// `trajectory = { file = "…" }` or a built-in `{ kind = "stationary" | "straight" | "turn" |
/// "flight", … }` of an `ins_ned` block. Which keys a kind takes is `build`'s.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTrajectory {
    pub file: Option<String>,
    pub kind: Option<String>,
    pub lat: Option<Quantity>,
    pub lon: Option<Quantity>,
    pub h: Option<Quantity>,
    pub roll: Option<Quantity>,
    pub pitch: Option<Quantity>,
    pub yaw: Option<Quantity>,
    pub speed: Option<Quantity>,
    pub heading: Option<Quantity>,
    pub radius: Option<Quantity>,
    pub rate: Option<Quantity>,
    pub duration: Option<Quantity>,
    pub dt: Option<Quantity>,
    pub legs: Option<Vec<RawLeg>>,
}

/// One leg of a `flight` trajectory: `{ kind = "straight" | "turn", duration = …, radius | rate }`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawLeg {
    pub kind: String,
    pub duration: Quantity,
    pub radius: Option<Quantity>,
    pub rate: Option<Quantity>,
}

/// The `imu` table of an `ins_ned` block: one table per sensor triad.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawImu {
    pub accel: Option<RawSensor>,
    pub gyro: Option<RawSensor>,
}

/// A triad's datasheet values for all axes, with per-axis overrides `x`, `y`, `z` (tables of
/// the same keys; an override has no overrides of its own, which `build` checks).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSensor {
    pub noise_density: Option<Quantity>,
    pub bias_sigma: Option<Quantity>,
    pub bias_tau: Option<Quantity>,
    pub bias_rw_density: Option<Quantity>,
    pub turn_on_sigma: Option<Quantity>,
    pub scale_factor_sigma: Option<Quantity>,
    pub x: Option<Box<RawSensor>>,
    pub y: Option<Box<RawSensor>>,
    pub z: Option<Box<RawSensor>>,
}

/// One quantity for all three axes, or a list of three (N, E, D).
#[derive(Debug, Clone, PartialEq)]
pub enum Triple {
    /// The same value on every axis.
    One(Quantity),
    /// One value per axis.
    Three(Vec<Quantity>),
}

impl<'de> Deserialize<'de> for Triple {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Triple;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(r#"a quantity such as "1 m", or a list of three ["1 m", "1 m", "2 m"]"#)
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Triple, E> {
                self.visit_f64(v as f64)
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Triple, E> {
                self.visit_f64(v as f64)
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Triple, E> {
                Ok(Triple::One(Quantity {
                    value: v,
                    unit: None,
                }))
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Triple, E> {
                parse_quantity_str(s).map(Triple::One).map_err(E::custom)
            }
            fn visit_map<A: MapAccess<'de>>(self, m: A) -> Result<Triple, A::Error> {
                Quantity::deserialize(MapAccessDeserializer::new(m)).map(Triple::One)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, s: A) -> Result<Triple, A::Error> {
                Vec::<Quantity>::deserialize(SeqAccessDeserializer::new(s)).map(Triple::Three)
            }
        }
        d.deserialize_any(V)
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawMeasurement {
    pub every_steps: Option<usize>,
    pub channels: Option<Vec<RawChannel>>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawChannel {
    pub name: String,
    pub unit: Option<String>,
    #[serde(rename = "H")]
    pub h: BTreeMap<String, f64>,
    pub sigma: Option<Quantity>,
    pub variance: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawEnsemble {
    pub runs: u64,
    pub seed: u64,
    pub keep_runs: Option<usize>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawAcceptance {
    pub alpha: Option<f64>,
    pub checkpoints: Option<Vec<usize>>,
    pub joint: Option<Vec<usize>>,
    pub normality: Option<Vec<usize>>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawMutation {
    pub description: Option<String>,
    pub qd_method: Option<String>,
    pub qd_scale: Option<f64>,
    pub qd_diagonal: Option<bool>,
    pub noise_per_sample: Option<bool>,
    pub distribution: Option<String>,
}

/// A state: `"dp"` or `{ name = "dp", unit = "m" }`.
#[derive(Debug, Clone)]
pub struct StateSpec {
    pub name: String,
    pub unit: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StateTable {
    name: String,
    unit: Option<String>,
}

impl<'de> Deserialize<'de> for StateSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = StateSpec;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(r#"a state name or a table { name = "dp", unit = "m" }"#)
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<StateSpec, E> {
                Ok(StateSpec {
                    name: s.to_string(),
                    unit: None,
                })
            }
            fn visit_map<A: MapAccess<'de>>(self, m: A) -> Result<StateSpec, A::Error> {
                let t = StateTable::deserialize(MapAccessDeserializer::new(m))?;
                Ok(StateSpec {
                    name: t.name,
                    unit: t.unit,
                })
            }
        }
        d.deserialize_any(V)
    }
}

/// A value with an optional unit: `4.0`, `"4.0 deg/sqrt(hr)"` or `{ value = 4.0, unit = "…" }`.
/// Without a unit the value is in the units of the state it belongs to.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantity {
    pub value: f64,
    pub unit: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct QuantityTable {
    value: f64,
    unit: Option<String>,
}

impl<'de> Deserialize<'de> for Quantity {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Quantity;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(
                    r#"a number, a string such as "4.0 deg/sqrt(hr)", or a table { value = 4.0, unit = "deg/sqrt(hr)" }"#,
                )
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Quantity, E> {
                Ok(Quantity {
                    value: v as f64,
                    unit: None,
                })
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Quantity, E> {
                Ok(Quantity {
                    value: v as f64,
                    unit: None,
                })
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Quantity, E> {
                Ok(Quantity {
                    value: v,
                    unit: None,
                })
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Quantity, E> {
                parse_quantity_str(s).map_err(E::custom)
            }
            fn visit_map<A: MapAccess<'de>>(self, m: A) -> Result<Quantity, A::Error> {
                let t = QuantityTable::deserialize(MapAccessDeserializer::new(m))?;
                Ok(Quantity {
                    value: t.value,
                    unit: t.unit,
                })
            }
        }
        d.deserialize_any(V)
    }
}

/// `"4.0 deg/sqrt(hr)"` → 4.0 and `deg/sqrt(hr)`. The number and the unit are separated by
/// whitespace; a unit is required (a bare number needs no quotes).
pub fn parse_quantity_str(s: &str) -> Result<Quantity, String> {
    let t = s.trim();
    let (num, unit) = match t.find(char::is_whitespace) {
        Some(i) => (&t[..i], t[i..].trim()),
        None => (t, ""),
    };
    let value: f64 = num.parse().map_err(|_| {
        format!(r#"expected "<number> <unit>" such as "4.0 deg/sqrt(hr)", got {s:?}"#)
    })?;
    if unit.is_empty() {
        return Err(format!(
            "{s:?} has no unit: write the number without quotes, or add its unit"
        ));
    }
    Ok(Quantity {
        value,
        unit: Some(unit.to_string()),
    })
}

/// A state index: `1` or `"dv"`.
#[derive(Debug, Clone, PartialEq)]
pub enum Index {
    Position(usize),
    Name(String),
}

impl<'de> Deserialize<'de> for Index {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Index;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a state name or a 0-based state index")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Index, E> {
                usize::try_from(v)
                    .map(Index::Position)
                    .map_err(|_| E::custom(format!("a state index must be >= 0, got {v}")))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Index, E> {
                usize::try_from(v)
                    .map(Index::Position)
                    .map_err(|_| E::custom(format!("state index {v} is too large")))
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Index, E> {
                Ok(Index::Name(s.to_string()))
            }
        }
        d.deserialize_any(V)
    }
}

/// A scalar function of time: a number (constant), the name of a `[profiles]` entry, or a table
/// with `kind = "constant" | "sinusoid" | "table" | "csv"`.
#[derive(Debug, Clone)]
pub enum ProfileSpec {
    Number(f64),
    Named(String),
    Table(RawProfile),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawProfile {
    pub kind: String,
    pub value: Option<f64>,
    pub amplitude: Option<f64>,
    pub frequency_hz: Option<f64>,
    pub period_s: Option<f64>,
    pub phase_rad: Option<f64>,
    pub offset: Option<f64>,
    pub t_s: Option<Vec<f64>>,
    pub values: Option<Vec<f64>>,
    pub file: Option<String>,
    pub column: Option<String>,
}

impl RawProfile {
    pub fn given_keys(&self) -> Vec<(&'static str, bool)> {
        vec![
            ("value", self.value.is_some()),
            ("amplitude", self.amplitude.is_some()),
            ("frequency_hz", self.frequency_hz.is_some()),
            ("period_s", self.period_s.is_some()),
            ("phase_rad", self.phase_rad.is_some()),
            ("offset", self.offset.is_some()),
            ("t_s", self.t_s.is_some()),
            ("values", self.values.is_some()),
            ("file", self.file.is_some()),
            ("column", self.column.is_some()),
        ]
    }
}

impl<'de> Deserialize<'de> for ProfileSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = ProfileSpec;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(
                    r#"a number, the name of a [profiles] entry, or a table such as { kind = "sinusoid", amplitude = 1.0, period_s = 20.0 }"#,
                )
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<ProfileSpec, E> {
                Ok(ProfileSpec::Number(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<ProfileSpec, E> {
                Ok(ProfileSpec::Number(v as f64))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<ProfileSpec, E> {
                Ok(ProfileSpec::Number(v))
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<ProfileSpec, E> {
                Ok(ProfileSpec::Named(s.to_string()))
            }
            fn visit_map<A: MapAccess<'de>>(self, m: A) -> Result<ProfileSpec, A::Error> {
                RawProfile::deserialize(MapAccessDeserializer::new(m)).map(ProfileSpec::Table)
            }
        }
        d.deserialize_any(V)
    }
}

/// Where a block's output goes: `"dv"`, `{ state = "dv", gain = …, unit = "…" }`, or a list of
/// those.
#[derive(Debug, Clone)]
pub struct Drives(pub Vec<DriveSpec>);

#[derive(Debug, Clone)]
pub struct DriveSpec {
    pub state: String,
    pub gain: Option<ProfileSpec>,
    pub unit: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DriveTable {
    state: String,
    gain: Option<ProfileSpec>,
    unit: Option<String>,
}

impl<'de> Deserialize<'de> for DriveSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = DriveSpec;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(r#"a state name or a table { state = "dv", gain = 1.0 }"#)
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<DriveSpec, E> {
                Ok(DriveSpec {
                    state: s.to_string(),
                    gain: None,
                    unit: None,
                })
            }
            fn visit_map<A: MapAccess<'de>>(self, m: A) -> Result<DriveSpec, A::Error> {
                let t = DriveTable::deserialize(MapAccessDeserializer::new(m))?;
                Ok(DriveSpec {
                    state: t.state,
                    gain: t.gain,
                    unit: t.unit,
                })
            }
        }
        d.deserialize_any(V)
    }
}

impl<'de> Deserialize<'de> for Drives {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Drives;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(
                    r#"a state name, a table { state = "dv", gain = 1.0 }, or a list of those"#,
                )
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Drives, E> {
                Ok(Drives(vec![DriveSpec {
                    state: s.to_string(),
                    gain: None,
                    unit: None,
                }]))
            }
            fn visit_map<A: MapAccess<'de>>(self, m: A) -> Result<Drives, A::Error> {
                let t = DriveTable::deserialize(MapAccessDeserializer::new(m))?;
                Ok(Drives(vec![DriveSpec {
                    state: t.state,
                    gain: t.gain,
                    unit: t.unit,
                }]))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, s: A) -> Result<Drives, A::Error> {
                Vec::<DriveSpec>::deserialize(SeqAccessDeserializer::new(s)).map(Drives)
            }
        }
        d.deserialize_any(V)
    }
}
