//! IMU parameters: datasheet quantities in, SI values out.
//!
//! Owns [`ImuDatasheet`] (what a user copies from a datasheet, per sensor triad with per-axis
//! overrides, every value a number with its unit such as `"0.05 m/s/sqrt(hr)"` or
//! `"50 ug/sqrt(Hz)"`) and [`ImuSpec`] (the same in SI: white-noise densities √Q, the bias as a
//! first-order Gauss–Markov process or a random walk, the turn-on σ that becomes the bias
//! states' P0, and optional scale-factor σ). The conversion goes through [`crate::units`], which
//! refuses a unit of the wrong dimension; the error names the key (`imu.gyro.x.bias_sigma`).
//! Every conversion is recorded in [`ImuSpec::notes`] so a user can see which unit was assumed.
//!
//! # Conventions (`docs/ins.md` §5)
//! * A noise density ND is √Q, Q the two-sided PSD level of the white noise (IEEE
//!   Allan-variance convention, σ²(τ) = ND²/τ). So VRW N m/s/√hr → √Q = N/60 m/s/√s and ARW
//!   N deg/√hr → √Q = N/60 · π/180 rad/√s; N µg/√Hz → √Q = N·1e-6·g m/s²·√s.
//! * Bias: ḃ = −b/τ + w_b. With a finite τ and a stationary σ, Q_b = 2σ²/τ. With τ = ∞ (omitted,
//!   or `"inf s"`) the bias is a random walk with the density `bias_rw_density` (√Q_b; a gyro's
//!   rate random walk in deg/hr/√hr, an accelerometer's in m/s²/√s or ug/√s), or a random
//!   constant without it.
//! * Turn-on σ is the standard deviation of the bias at t = 0 (its P0). Default: the stationary
//!   σ for a Gauss–Markov bias (a stationary start), 0 for a random walk.

use crate::error::InputError;
use crate::units::{STANDARD_GRAVITY_MPS2, Unit, fmt_num};

/// A datasheet value: a number and the unit it is written in.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantity {
    /// The number as written.
    pub value: f64,
    /// Its unit, as written (e.g. `deg/hr`).
    pub unit: String,
}

impl Quantity {
    /// `Quantity { value, unit }`.
    pub fn new(value: f64, unit: impl Into<String>) -> Self {
        Quantity {
            value,
            unit: unit.into(),
        }
    }

    /// Parses `"<number> <unit>"`, e.g. `"0.05 m/s/sqrt(hr)"`, `"inf s"`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let t = text.trim();
        let (num, unit) = match t.find(char::is_whitespace) {
            Some(i) => (&t[..i], t[i..].trim()),
            None => (t, ""),
        };
        let value: f64 = num.parse().map_err(|_| {
            format!(r#"expected "<number> <unit>" such as "0.3 deg/sqrt(hr)", got {text:?}"#)
        })?;
        if unit.is_empty() {
            return Err(format!("{text:?} has no unit"));
        }
        Ok(Quantity::new(value, unit))
    }
}

/// The datasheet parameters of one axis (or of all axes of a triad). Every field is optional: a
/// per-axis table overrides the triad's field by field.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SensorDatasheet {
    /// White-noise density √Q: accelerometer VRW (`m/s/sqrt(hr)`) or `ug/sqrt(Hz)`; gyro ARW
    /// (`deg/sqrt(hr)`) or `deg/s/sqrt(Hz)`.
    pub noise_density: Option<Quantity>,
    /// Stationary σ of a Gauss–Markov bias (`mg`, `ug`, `m/s^2`; `deg/hr`, `deg/s`).
    pub bias_sigma: Option<Quantity>,
    /// Bias correlation time τ (`s`, `min`, `hr`); absent or infinite: a random walk.
    pub bias_tau: Option<Quantity>,
    /// Random-walk density of a τ = ∞ bias (`deg/hr/sqrt(hr)`, `m/s^2/sqrt(s)`).
    pub bias_rw_density: Option<Quantity>,
    /// σ of the bias at turn-on (t = 0), the bias states' P0.
    pub turn_on_sigma: Option<Quantity>,
    /// σ of the scale-factor error (`ppm`), a random constant; used by the 21-state option.
    pub scale_factor_sigma: Option<Quantity>,
}

impl SensorDatasheet {
    /// `self`, with every field that `over` gives replaced.
    fn overridden_by(&self, over: &SensorDatasheet) -> SensorDatasheet {
        let pick = |a: &Option<Quantity>, b: &Option<Quantity>| b.clone().or_else(|| a.clone());
        SensorDatasheet {
            noise_density: pick(&self.noise_density, &over.noise_density),
            bias_sigma: pick(&self.bias_sigma, &over.bias_sigma),
            bias_tau: pick(&self.bias_tau, &over.bias_tau),
            bias_rw_density: pick(&self.bias_rw_density, &over.bias_rw_density),
            turn_on_sigma: pick(&self.turn_on_sigma, &over.turn_on_sigma),
            scale_factor_sigma: pick(&self.scale_factor_sigma, &over.scale_factor_sigma),
        }
    }

    /// Which keys were given, for locating an error in an override or the triad table.
    fn has(&self, field: &str) -> bool {
        match field {
            "noise_density" => self.noise_density.is_some(),
            "bias_sigma" => self.bias_sigma.is_some(),
            "bias_tau" => self.bias_tau.is_some(),
            "bias_rw_density" => self.bias_rw_density.is_some(),
            "turn_on_sigma" => self.turn_on_sigma.is_some(),
            "scale_factor_sigma" => self.scale_factor_sigma.is_some(),
            _ => false,
        }
    }
}

/// A sensor triad's datasheet: values for all axes, and per-axis overrides.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriadDatasheet {
    /// Values for every axis.
    pub all: SensorDatasheet,
    /// Overrides for the x, y, z body axes.
    pub axes: [SensorDatasheet; 3],
}

/// The datasheet of an IMU: accelerometer and gyro triads, and the value of the unit `g`.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuDatasheet {
    /// The accelerometer triad.
    pub accel: TriadDatasheet,
    /// The gyro triad.
    pub gyro: TriadDatasheet,
    /// The value of the units `g`, `mg`, `ug` (m/s²).
    pub g_mps2: f64,
}

impl Default for ImuDatasheet {
    fn default() -> Self {
        ImuDatasheet {
            accel: TriadDatasheet::default(),
            gyro: TriadDatasheet::default(),
            g_mps2: STANDARD_GRAVITY_MPS2,
        }
    }
}

/// A bias process in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BiasModel {
    /// ḃ = −b/τ + w, stationary σ (Q = 2σ²/τ).
    GaussMarkov {
        /// Stationary σ.
        sigma: f64,
        /// Correlation time τ (s).
        tau_s: f64,
    },
    /// ḃ = w with density √Q = `density` (0: a random constant).
    RandomWalk {
        /// √Q of the driving noise.
        density: f64,
    },
}

impl BiasModel {
    /// β = 1/τ (0 for a random walk), the bias state's F entry is −β.
    pub fn beta(&self) -> f64 {
        match *self {
            BiasModel::GaussMarkov { tau_s, .. } => 1.0 / tau_s,
            BiasModel::RandomWalk { .. } => 0.0,
        }
    }

    /// The PSD Q of the driving white noise: 2σ²/τ or density².
    pub fn psd(&self) -> f64 {
        match *self {
            BiasModel::GaussMarkov { sigma, tau_s } => 2.0 * sigma * sigma / tau_s,
            BiasModel::RandomWalk { density } => density * density,
        }
    }
}

/// One axis of a sensor, in SI: accelerometer values in m/s² (densities m/s/√s, random walk
/// m/s²/√s), gyro values in rad/s (densities rad/√s, random walk rad/s/√s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisSpec {
    /// √Q of the white measurement noise.
    pub noise_density: f64,
    /// The bias process.
    pub bias: BiasModel,
    /// σ of the bias at t = 0.
    pub turn_on_sigma: f64,
    /// σ of the scale-factor error (dimensionless; 1 ppm = 1e-6).
    pub scale_factor_sigma: f64,
}

/// An IMU in SI units, per axis (index 0, 1, 2 = body x, y, z).
#[derive(Debug, Clone, PartialEq)]
pub struct ImuSpec {
    /// The accelerometer triad.
    pub accel: [AxisSpec; 3],
    /// The gyro triad.
    pub gyro: [AxisSpec; 3],
    /// One line per converted value: key, value as written, SI value (and Q where it matters).
    pub notes: Vec<String>,
}

/// The SI units of one triad's parameters and the words for messages.
struct TriadUnits {
    /// The quantity the sensor measures: `m/s^2` or `rad/s`.
    measured: &'static str,
    /// What the white noise integrates into: `m/s` or `rad`.
    integrated: &'static str,
    density_hint: &'static str,
    sigma_hint: &'static str,
    rw_hint: &'static str,
}

const ACCEL_UNITS: TriadUnits = TriadUnits {
    measured: "m/s^2",
    integrated: "m/s",
    density_hint: "a velocity random walk such as \"0.05 m/s/sqrt(hr)\" or a density such as \"50 ug/sqrt(Hz)\"",
    sigma_hint: "an acceleration such as \"0.5 mg\" or \"0.01 m/s^2\"",
    rw_hint: "an acceleration random-walk density such as \"1e-5 m/s^2/sqrt(s)\" or \"10 ug/sqrt(s)\"",
};

const GYRO_UNITS: TriadUnits = TriadUnits {
    measured: "rad/s",
    integrated: "rad",
    density_hint: "an angle random walk such as \"0.3 deg/sqrt(hr)\" or a density such as \"0.005 deg/s/sqrt(Hz)\"",
    sigma_hint: "an angular rate such as \"10 deg/hr\"",
    rw_hint: "a rate random walk such as \"0.1 deg/hr/sqrt(hr)\"",
};

impl ImuSpec {
    /// Converts a datasheet to SI. `prefix` is the key path of the IMU table (e.g. `imu`); an
    /// error names `<prefix>.<accel|gyro>[.<x|y|z>].<field>` and says which unit was expected.
    ///
    /// Rules: `noise_density` is required for every axis; a bias is either Gauss–Markov
    /// (`bias_sigma` and a finite `bias_tau`) or τ = ∞ (`bias_tau` absent or infinite, with an
    /// optional `bias_rw_density`); negative values are errors; `turn_on_sigma` defaults as in
    /// the module doc; `scale_factor_sigma` defaults to 0.
    pub fn from_datasheet(sheet: &ImuDatasheet, prefix: &str) -> Result<ImuSpec, InputError> {
        let g = sheet.g_mps2;
        if !(g.is_finite() && g > 0.0) {
            return Err(InputError::at(
                join(prefix, "g_mps2"),
                format!("must be > 0, got {g}"),
            ));
        }
        let mut notes = Vec::new();
        let accel = triad(
            &sheet.accel,
            &join(prefix, "accel"),
            &ACCEL_UNITS,
            g,
            &mut notes,
        )?;
        let gyro = triad(
            &sheet.gyro,
            &join(prefix, "gyro"),
            &GYRO_UNITS,
            g,
            &mut notes,
        )?;
        Ok(ImuSpec { accel, gyro, notes })
    }
}

fn join(prefix: &str, k: &str) -> String {
    if prefix.is_empty() {
        k.to_string()
    } else {
        format!("{prefix}.{k}")
    }
}

fn triad(
    t: &TriadDatasheet,
    prefix: &str,
    u: &TriadUnits,
    g: f64,
    notes: &mut Vec<String>,
) -> Result<[AxisSpec; 3], InputError> {
    let mut out = [AxisSpec {
        noise_density: 0.0,
        bias: BiasModel::RandomWalk { density: 0.0 },
        turn_on_sigma: 0.0,
        scale_factor_sigma: 0.0,
    }; 3];
    for (i, axis) in ["x", "y", "z"].iter().enumerate() {
        let merged = t.all.overridden_by(&t.axes[i]);
        // The key a field of this axis came from.
        let key = |field: &str| {
            if t.axes[i].has(field) {
                format!("{prefix}.{axis}.{field}")
            } else {
                format!("{prefix}.{field}")
            }
        };
        let measured = Unit::parse(u.measured, g).expect("built-in unit");
        let integrated = Unit::parse(u.integrated, g).expect("built-in unit");
        let second = Unit::parse("s", g).expect("built-in unit");
        let one = Unit::one();
        let mut convert = |field: &str, q: &Quantity, to: &Unit, hint: &str, allow_inf: bool| {
            let k = key(field);
            let bad = q.value.is_nan() || q.value < 0.0 || (q.value.is_infinite() && !allow_inf);
            if bad {
                return Err(InputError::at(
                    k,
                    format!("must be a finite number >= 0, got {} {}", q.value, q.unit),
                ));
            }
            let from = Unit::parse(&q.unit, g)
                .map_err(|e| InputError::at(&k, format!("bad unit: {e}")))?;
            let v = from
                .convert_to(q.value, to)
                .map_err(|e| InputError::at(&k, format!("{e}: expected {hint}")))?;
            notes.push(format!(
                "{k}: {} {} = {} {} (SI)",
                fmt_num(q.value),
                q.unit,
                fmt_num(v),
                to
            ));
            Ok(v)
        };
        let Some(nd) = &merged.noise_density else {
            return Err(InputError::at(
                format!("{prefix}.noise_density"),
                format!("missing for axis {axis}: give {}", u.density_hint),
            ));
        };
        let noise_density = convert(
            "noise_density",
            nd,
            &integrated.per_sqrt_second(),
            u.density_hint,
            false,
        )?;
        let tau = match &merged.bias_tau {
            None => f64::INFINITY,
            Some(q) => {
                let v = convert(
                    "bias_tau",
                    q,
                    &second,
                    "a time such as \"300 s\" or \"inf s\"",
                    true,
                )?;
                if v == 0.0 {
                    return Err(InputError::at(
                        key("bias_tau"),
                        "must be > 0 (or infinite for a random walk)",
                    ));
                }
                v
            }
        };
        let bias = if tau.is_finite() {
            if merged.bias_rw_density.is_some() {
                return Err(InputError::at(
                    key("bias_rw_density"),
                    format!(
                        "a random-walk density needs bias_tau = ∞; with a finite bias_tau ({} s) give the stationary bias_sigma",
                        fmt_num(tau)
                    ),
                ));
            }
            let Some(s) = &merged.bias_sigma else {
                return Err(InputError::at(
                    key("bias_tau"),
                    format!(
                        "a finite bias_tau needs the stationary bias_sigma (axis {axis}): give {}",
                        u.sigma_hint
                    ),
                ));
            };
            let sigma = convert("bias_sigma", s, &measured, u.sigma_hint, false)?;
            BiasModel::GaussMarkov { sigma, tau_s: tau }
        } else {
            if merged.bias_sigma.is_some() {
                return Err(InputError::at(
                    key("bias_sigma"),
                    "a stationary σ needs a finite bias_tau; for a τ = ∞ bias give bias_rw_density and turn_on_sigma",
                ));
            }
            let density = match &merged.bias_rw_density {
                Some(q) => convert(
                    "bias_rw_density",
                    q,
                    &measured.per_sqrt_second(),
                    u.rw_hint,
                    false,
                )?,
                None => 0.0,
            };
            BiasModel::RandomWalk { density }
        };
        let turn_on_sigma = match &merged.turn_on_sigma {
            Some(q) => convert("turn_on_sigma", q, &measured, u.sigma_hint, false)?,
            None => match bias {
                BiasModel::GaussMarkov { sigma, .. } => sigma,
                BiasModel::RandomWalk { .. } => 0.0,
            },
        };
        let scale_factor_sigma = match &merged.scale_factor_sigma {
            Some(q) => convert(
                "scale_factor_sigma",
                q,
                &one,
                "a dimensionless σ such as \"300 ppm\"",
                false,
            )?,
            None => 0.0,
        };
        out[i] = AxisSpec {
            noise_density,
            bias,
            turn_on_sigma,
            scale_factor_sigma,
        };
    }
    Ok(out)
}
