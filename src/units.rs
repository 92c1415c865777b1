//! Datasheet units: parsing unit strings and converting values into the units a state is kept in.
//!
//! Owns the unit vocabulary of scenario files (`deg/sqrt(hr)`, `µg/√Hz`, `m/s^2`, `ppm`, …), the
//! dimension check that stops a σ from being read as a PSD, and the noise conventions of
//! `docs/scenario-format.md` §1.
//! It knows nothing about TOML keys or models: the scenario layer calls it with a value, the unit
//! the user wrote and the unit of the state the value belongs to, and records what it converted.
//!
//! # Conventions
//!
//! * Dimensions are length, angle and time. Angle is kept as its own dimension (although SI calls
//!   the radian dimensionless) so that a value in `deg` can never be silently taken as metres.
//!   Exponents may be half-integers (`sqrt(hr)`).
//! * `g` is one standard gravity, 9.80665 m/s² ([`STANDARD_GRAVITY_MPS2`]), unless the scenario
//!   sets another value; `mg` and `µg` follow it.
//! * A datasheet *noise density* ND (angle random walk, velocity random walk, `µg/√Hz`,
//!   `deg/s/√Hz`, rate random walk) is √Q, the square root of the two-sided PSD level of the white
//!   noise (the IEEE Allan-variance convention, σ²(τ) = ND²/τ). An ARW of N deg/√hr is therefore
//!   σ = N/60 deg/√s and Q = (N/60)² deg²/s, because √(3600 s) = 60 √s.
//! * `Hz` is 1/s, so `µg/√Hz` = µg·√s: the density of an acceleration noise has the same dimension
//!   as the density of the velocity random walk it drives (m·s^-3/2).

use std::f64::consts::PI;
use std::fmt;

/// One standard gravity (m/s²), the default value of the unit `g`.
pub const STANDARD_GRAVITY_MPS2: f64 = 9.80665;

/// Maximum nesting of parentheses/`sqrt` in a unit string (bounded recursion on hostile input).
const MAX_DEPTH: usize = 16;
/// Largest |exponent| accepted for one dimension (doubled: 24 means power 12).
const MAX_EXP2: i32 = 24;

/// Physical dimension, as *doubled* exponents of length, angle and time (so √s is `time2 = 1`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Dim {
    /// Twice the exponent of length (m): `m²` is 4, `√m` is 1.
    pub length2: i32,
    /// Twice the exponent of angle (rad), kept apart from "dimensionless": `deg` is 2.
    pub angle2: i32,
    /// Twice the exponent of time (s): `1/√Hz` = `√s` is 1, `m/s` has −2.
    pub time2: i32,
}

impl Dim {
    /// Dimensionless (`1`, `ppm`, `%`).
    pub const NONE: Dim = Dim {
        length2: 0,
        angle2: 0,
        time2: 0,
    };
    /// Time (s).
    pub const TIME: Dim = Dim {
        length2: 0,
        angle2: 0,
        time2: 2,
    };

    fn add(self, o: Dim) -> Dim {
        Dim {
            length2: self.length2 + o.length2,
            angle2: self.angle2 + o.angle2,
            time2: self.time2 + o.time2,
        }
    }

    fn sub(self, o: Dim) -> Dim {
        self.add(Dim {
            length2: -o.length2,
            angle2: -o.angle2,
            time2: -o.time2,
        })
    }

    /// Multiplies every doubled exponent by `k2 / 2` (`k2` is the doubled power); `None` when a
    /// result would not be a half-integer power.
    fn pow2(self, k2: i32) -> Option<Dim> {
        let f = |e: i32| {
            let p = e * k2;
            (p % 2 == 0).then_some(p / 2)
        };
        Some(Dim {
            length2: f(self.length2)?,
            angle2: f(self.angle2)?,
            time2: f(self.time2)?,
        })
    }

    fn in_range(self) -> bool {
        [self.length2, self.angle2, self.time2]
            .iter()
            .all(|e| e.abs() <= MAX_EXP2)
    }
}

impl fmt::Display for Dim {
    /// SI spelling of the dimension, e.g. `m·s^(-3/2)`, `rad·s^-1`, `1 (dimensionless)`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        for (sym, e2) in [("m", self.length2), ("rad", self.angle2), ("s", self.time2)] {
            if e2 == 0 {
                continue;
            }
            let p = if e2 % 2 == 0 {
                if e2 == 2 {
                    sym.to_string()
                } else {
                    format!("{sym}^{}", e2 / 2)
                }
            } else {
                format!("{sym}^({e2}/2)")
            };
            parts.push(p);
        }
        if parts.is_empty() {
            write!(f, "1 (dimensionless)")
        } else {
            write!(f, "{}", parts.join("·"))
        }
    }
}

/// A parsed unit: one of it equals `scale` SI units (m, rad, s) of dimension `dim`.
#[derive(Debug, Clone, PartialEq)]
pub struct Unit {
    /// Size of one of this unit in SI units of its dimension (m, rad, s); e.g. `deg/sqrt(hr)` is
    /// (π/180)/60 rad·s^(-1/2).
    pub scale: f64,
    /// Its physical dimension.
    pub dim: Dim,
    /// The text as written (trimmed), for messages.
    pub text: String,
}

impl fmt::Display for Unit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.text)
    }
}

impl Unit {
    /// The dimensionless unit `1`.
    pub fn one() -> Unit {
        Unit {
            scale: 1.0,
            dim: Dim::NONE,
            text: "1".into(),
        }
    }

    /// Parses a unit string such as `deg/sqrt(hr)`, `m/s/√hr`, `µg/√Hz`, `m/s^2`, `deg²/s`,
    /// `ppm`, `1`. `g_mps2` is the value of the unit `g` (and of `mg`, `µg`).
    ///
    /// Grammar: factors joined by `*`, `·` or `/` (left to right, so `m/s/sqrt(hr)` is
    /// m·s⁻¹·hr^-½); a factor is a unit name, `1`, `(…)`, `sqrt(…)` or `√factor`, optionally raised
    /// to a power `^k`, `^-k`, `^(1/2)`, `^0.5`, `²` or `³`.
    pub fn parse(text: &str, g_mps2: f64) -> Result<Unit, String> {
        let t = text.trim();
        if t.is_empty() {
            return Err("empty unit string".into());
        }
        let mut p = Parser {
            chars: t.chars().collect(),
            pos: 0,
            g: g_mps2,
        };
        let (scale, dim) = p.expr(0)?;
        p.skip_ws();
        if p.pos != p.chars.len() {
            return Err(format!(
                "unexpected {:?} at character {} of unit {t:?}",
                p.chars[p.pos],
                p.pos + 1
            ));
        }
        if !scale.is_finite() || scale <= 0.0 {
            return Err(format!("unit {t:?} has a non-finite scale"));
        }
        Ok(Unit {
            scale,
            dim,
            text: t.to_string(),
        })
    }

    /// `self / √s`: the unit of a noise density whose white noise drives a state in `self`.
    pub fn per_sqrt_second(&self) -> Unit {
        Unit {
            scale: self.scale,
            dim: Dim {
                time2: self.dim.time2 - 1,
                ..self.dim
            },
            text: format!("{}/√s", paren(&self.text)),
        }
    }

    /// `self · s`: the unit whose derivative is in `self` (e.g. the velocity a white acceleration
    /// noise integrates into, for converting that noise's density).
    pub fn times_second(&self) -> Unit {
        Unit {
            scale: self.scale,
            dim: Dim {
                time2: self.dim.time2 + 2,
                ..self.dim
            },
            text: format!("{}·s", paren(&self.text)),
        }
    }

    /// `self² / s`: the unit of a PSD whose white noise drives a state in `self`.
    pub fn squared_per_second(&self) -> Unit {
        Unit {
            scale: self.scale * self.scale,
            dim: Dim {
                length2: 2 * self.dim.length2,
                angle2: 2 * self.dim.angle2,
                time2: 2 * self.dim.time2 - 2,
            },
            text: format!("{}²/s", paren(&self.text)),
        }
    }

    /// Converts `value` in `self` to the unit `to` (same dimension required).
    pub fn convert_to(&self, value: f64, to: &Unit) -> Result<f64, String> {
        if self.dim != to.dim {
            return Err(format!(
                "unit {:?} has dimension {} but {} is needed (as in {:?})",
                self.text, self.dim, to.dim, to.text
            ));
        }
        Ok(value * (self.scale / to.scale))
    }
}

/// The dimension `target / (time · source)` a coupling gain must have when a state in `source`
/// drives the derivative of a state in `target` (ẋ_target += gain · x_source).
pub fn coupling_gain_dim(target: &Unit, source: &Unit) -> Dim {
    target.dim.sub(Dim::TIME).sub(source.dim)
}

/// The numeric F entry (in state units) of a coupling `ẋ_target = gain · x_source` when `gain_si`
/// is in SI units: `gain_si · scale(source) / scale(target)`.
pub fn coupling_entry(gain_si: f64, target: &Unit, source: &Unit) -> f64 {
    gain_si * source.scale / target.scale
}

/// The numeric H entry of `y = coefficient · x` with the coefficient in SI units.
pub fn measurement_entry(coefficient_si: f64, channel: &Unit, state: &Unit) -> f64 {
    coefficient_si * state.scale / channel.scale
}

/// A short, lossless-enough rendering of a number for conversion notes.
pub fn fmt_num(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if (1e-3..1e5).contains(&a) {
        let s = format!("{v:.6}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_string()
    } else {
        format!("{v:.6e}")
    }
}

fn paren(t: &str) -> String {
    if t.contains('/') || t.contains('*') || t.contains('·') {
        format!("({t})")
    } else {
        t.to_string()
    }
}

struct Parser {
    chars: Vec<char>,
    pos: usize,
    g: f64,
}

impl Parser {
    fn skip_ws(&mut self) {
        while self.pos < self.chars.len() && self.chars[self.pos].is_whitespace() {
            self.pos += 1;
        }
    }

    fn peek(&mut self) -> Option<char> {
        self.skip_ws();
        self.chars.get(self.pos).copied()
    }

    fn expr(&mut self, depth: usize) -> Result<(f64, Dim), String> {
        if depth > MAX_DEPTH {
            return Err("unit string is nested too deeply".into());
        }
        let (mut scale, mut dim) = self.factor(depth)?;
        loop {
            match self.peek() {
                Some('*') | Some('·') => {
                    self.pos += 1;
                    let (s, d) = self.factor(depth)?;
                    scale *= s;
                    dim = dim.add(d);
                }
                Some('/') => {
                    self.pos += 1;
                    let (s, d) = self.factor(depth)?;
                    scale /= s;
                    dim = dim.sub(d);
                }
                _ => break,
            }
            if !dim.in_range() {
                return Err("unit exponent out of range".into());
            }
        }
        Ok((scale, dim))
    }

    fn factor(&mut self, depth: usize) -> Result<(f64, Dim), String> {
        let (scale, dim) = self.primary(depth)?;
        let k2 = match self.peek() {
            Some('^') => {
                self.pos += 1;
                self.exponent()?
            }
            Some('²') => {
                self.pos += 1;
                4
            }
            Some('³') => {
                self.pos += 1;
                6
            }
            _ => return Ok((scale, dim)),
        };
        let d = dim
            .pow2(k2)
            .filter(|d| d.in_range())
            .ok_or_else(|| "unit power is not a half-integer or is out of range".to_string())?;
        Ok((scale.powf(k2 as f64 / 2.0), d))
    }

    /// Parses an exponent after `^`; returns it doubled.
    fn exponent(&mut self) -> Result<i32, String> {
        let parenthesized = self.peek() == Some('(');
        if parenthesized {
            self.pos += 1;
        }
        let num = self.number()?;
        let mut value = num;
        if parenthesized && self.peek() == Some('/') {
            self.pos += 1;
            let den = self.number()?;
            if den == 0.0 {
                return Err("zero denominator in a unit exponent".into());
            }
            value = num / den;
        }
        if parenthesized {
            if self.peek() != Some(')') {
                return Err("missing ')' in a unit exponent".into());
            }
            self.pos += 1;
        }
        let v2 = value * 2.0;
        if !v2.is_finite() || (v2 - v2.round()).abs() > 1e-12 || v2.abs() > MAX_EXP2 as f64 {
            return Err(format!(
                "unit exponent {value} is not a small multiple of 1/2"
            ));
        }
        Ok(v2.round() as i32)
    }

    fn number(&mut self) -> Result<f64, String> {
        self.skip_ws();
        let start = self.pos;
        if matches!(self.chars.get(self.pos), Some('-') | Some('+')) {
            self.pos += 1;
        }
        while self
            .chars
            .get(self.pos)
            .is_some_and(|c| c.is_ascii_digit() || *c == '.')
        {
            self.pos += 1;
        }
        let s: String = self.chars[start..self.pos].iter().collect();
        s.parse::<f64>()
            .map_err(|_| format!("expected a number in a unit exponent, got {s:?}"))
    }

    fn primary(&mut self, depth: usize) -> Result<(f64, Dim), String> {
        match self.peek() {
            None => Err("unit string ends where a unit was expected".into()),
            Some('(') => {
                self.pos += 1;
                let r = self.expr(depth + 1)?;
                if self.peek() != Some(')') {
                    return Err("missing ')' in unit".into());
                }
                self.pos += 1;
                Ok(r)
            }
            Some('√') => {
                self.pos += 1;
                if depth >= MAX_DEPTH {
                    return Err("unit string is nested too deeply".into());
                }
                let (s, d) = self.primary(depth + 1)?;
                let d = d
                    .pow2(1)
                    .ok_or_else(|| "square root of a unit with an odd power".to_string())?;
                Ok((s.sqrt(), d))
            }
            Some(c) if c.is_ascii_digit() => {
                let start = self.pos;
                while self.chars.get(self.pos).is_some_and(|c| c.is_ascii_digit()) {
                    self.pos += 1;
                }
                let s: String = self.chars[start..self.pos].iter().collect();
                if s == "1" {
                    Ok((1.0, Dim::NONE))
                } else {
                    Err(format!(
                        "a number ({s}) is not a unit; only `1` (dimensionless) is"
                    ))
                }
            }
            Some(c) if is_name_char(c) => {
                let start = self.pos;
                while self.chars.get(self.pos).is_some_and(|c| is_name_char(*c)) {
                    self.pos += 1;
                }
                let name: String = self.chars[start..self.pos].iter().collect();
                if name == "sqrt" {
                    if self.peek() != Some('(') {
                        return Err("`sqrt` must be followed by '('".into());
                    }
                    self.pos += 1;
                    let (s, d) = self.expr(depth + 1)?;
                    if self.peek() != Some(')') {
                        return Err("missing ')' after sqrt(".into());
                    }
                    self.pos += 1;
                    let d = d
                        .pow2(1)
                        .ok_or_else(|| "square root of a unit with an odd power".to_string())?;
                    return Ok((s.sqrt(), d));
                }
                named_unit(&name, self.g).ok_or_else(|| {
                    format!("unknown unit {name:?} (known: {})", KNOWN_UNITS.join(", "))
                })
            }
            Some(c) => Err(format!("unexpected {c:?} in unit")),
        }
    }
}

fn is_name_char(c: char) -> bool {
    c.is_alphabetic() || c == '°' || c == '%' || c == 'µ' || c == 'μ'
}

/// The unit names [`Unit::parse`] accepts (for messages and docs).
pub const KNOWN_UNITS: &[&str] = &[
    "m", "km", "cm", "mm", "um", "µm", "rad", "mrad", "urad", "µrad", "deg", "°", "arcmin",
    "arcsec", "s", "ms", "us", "µs", "min", "h", "hr", "Hz", "g", "mg", "ug", "µg", "ppm", "ppb",
    "%", "1",
];

fn named_unit(name: &str, g: f64) -> Option<(f64, Dim)> {
    let length = Dim {
        length2: 2,
        ..Dim::NONE
    };
    let angle = Dim {
        angle2: 2,
        ..Dim::NONE
    };
    let time = Dim::TIME;
    let accel = Dim {
        length2: 2,
        angle2: 0,
        time2: -4,
    };
    let deg = PI / 180.0;
    Some(match name {
        "m" => (1.0, length),
        "km" => (1e3, length),
        "cm" => (1e-2, length),
        "mm" => (1e-3, length),
        "um" | "µm" | "μm" => (1e-6, length),
        "rad" => (1.0, angle),
        "mrad" => (1e-3, angle),
        "urad" | "µrad" | "μrad" => (1e-6, angle),
        "deg" | "°" => (deg, angle),
        "arcmin" => (deg / 60.0, angle),
        "arcsec" => (deg / 3600.0, angle),
        "s" => (1.0, time),
        "ms" => (1e-3, time),
        "us" | "µs" | "μs" => (1e-6, time),
        "min" => (60.0, time),
        "h" | "hr" => (3600.0, time),
        "Hz" => (1.0, Dim::NONE.sub(time)),
        "g" => (g, accel),
        "mg" => (1e-3 * g, accel),
        "ug" | "µg" | "μg" => (1e-6 * g, accel),
        "ppm" => (1e-6, Dim::NONE),
        "ppb" => (1e-9, Dim::NONE),
        "%" => (1e-2, Dim::NONE),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn u(s: &str) -> Unit {
        Unit::parse(s, STANDARD_GRAVITY_MPS2).unwrap()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-14 * a.abs().max(b.abs())
    }

    #[test]
    fn arw_converts_to_deg_per_root_second() {
        let arw = u("deg/sqrt(hr)");
        let state = u("deg");
        let v = arw.convert_to(4.0, &state.per_sqrt_second()).unwrap();
        assert!(close(v, 4.0 / 60.0), "{v}");
        let q = v * v;
        assert!(close(q, (4.0f64 / 60.0).powi(2)));
        // Same ARW into a state kept in rad.
        let vr = arw.convert_to(4.0, &u("rad").per_sqrt_second()).unwrap();
        assert!(close(vr, 4.0 / 60.0 * PI / 180.0));
        // Spelled with the root sign and h.
        assert!(close(u("deg/√h").scale, arw.scale));
        assert_eq!(u("deg/√h").dim, arw.dim);
    }

    #[test]
    fn accelerometer_densities() {
        let dv = u("m/s");
        let vrw = u("m/s/sqrt(hr)")
            .convert_to(0.1, &dv.per_sqrt_second())
            .unwrap();
        assert!(close(vrw, 0.1 / 60.0));
        let nd = u("ug/sqrt(Hz)")
            .convert_to(50.0, &dv.per_sqrt_second())
            .unwrap();
        assert!(close(nd, 50e-6 * STANDARD_GRAVITY_MPS2));
        assert_eq!(u("µg/√Hz").dim, u("m/s^2*s^(1/2)").dim);
        assert!(close(u("μg/√Hz").scale, u("ug/sqrt(Hz)").scale));
    }

    #[test]
    fn gravity_units_follow_g() {
        assert!(close(u("mg").scale, 9.80665e-3));
        let g981 = Unit::parse("mg", 9.81).unwrap();
        assert!(close(g981.scale, 9.81e-3));
        assert_eq!(u("g").dim, u("m/s²").dim);
        assert!(close(u("m/s^2").convert_to(9.80665, &u("g")).unwrap(), 1.0));
    }

    #[test]
    fn plain_units_and_rates() {
        assert!(close(u("deg/hr").scale, PI / 180.0 / 3600.0));
        assert!(close(u("deg/s").scale, PI / 180.0));
        assert!(close(u("ppm").scale, 1e-6));
        assert_eq!(u("ppm").dim, Dim::NONE);
        assert_eq!(u("1").dim, Dim::NONE);
        assert!(close(u("deg^2/s").scale, (PI / 180.0).powi(2)));
        assert_eq!(u("deg²/s").dim, u("deg").squared_per_second().dim);
        assert_eq!(u("m/s^(3/2)").dim, u("m/s/sqrt(s)").dim);
        assert_eq!(u("m*s^-1.5").dim, u("m/s/sqrt(s)").dim);
        assert_eq!(
            u("deg/hr/sqrt(hr)").dim,
            u("deg").per_sqrt_second().dim.sub(Dim::TIME)
        );
    }

    #[test]
    fn sigma_cannot_be_read_as_density() {
        let e = u("deg")
            .convert_to(1.0, &u("deg").per_sqrt_second())
            .unwrap_err();
        assert!(e.contains("dimension"), "{e}");
        assert!(u("m").convert_to(1.0, &u("deg")).is_err());
    }

    #[test]
    fn bad_unit_strings_are_errors() {
        for s in [
            "", "furlong", "deg/", "sqrt(", "m^", "m^x", "m^(1/0)", "m^0.3", "2", "(m", "m)",
            "deg//s", "√", "m^99",
        ] {
            assert!(Unit::parse(s, 9.8).is_err(), "{s:?} should be rejected");
        }
        let deep = format!("{}m{}", "(".repeat(100), ")".repeat(100));
        assert!(Unit::parse(&deep, 9.8).is_err());
        let deep_root = format!("{}m", "√".repeat(100));
        assert!(Unit::parse(&deep_root, 9.8).is_err());
    }

    #[test]
    fn couplings_convert_between_state_units() {
        // A bias kept in mg drives dv in m/s: the F entry carries the unit factor.
        let e = coupling_entry(1.0, &u("m/s"), &u("mg"));
        assert!(close(e, 9.80665e-3));
        assert_eq!(coupling_gain_dim(&u("m/s"), &u("mg")), Dim::NONE);
        // A scale factor (dimensionless) needs a gain with the dimension of acceleration.
        assert_eq!(coupling_gain_dim(&u("m/s"), &u("1")), u("m/s^2").dim);
        assert!(close(
            measurement_entry(1.0, &u("rad"), &u("deg")),
            PI / 180.0
        ));
    }
}
