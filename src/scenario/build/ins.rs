//! The `ins_ned` building block (`docs/scenario-format.md` §3.8.1): its keys, its trajectory (a
//! CSV file read through the resolver and attached, or a built-in kind), its IMU datasheet, its
//! initial navigation errors and its Earth rate, validated with their key paths and turned into
//! the block's model parts by [`crate::ins::model_parts`].
//!
//! Owns which keys the block and each trajectory kind take, the units those keys are read in
//! (an angle needs its unit; a bare length, speed or time is in m, m/s or s) and the defaults
//! (a built-in trajectory lasts as long as the scenario, rows every 1 s, a stationary one has
//! two rows). The physics is [`crate::ins`]'s.

use super::check::{err, one_of, only_keys};
use super::context::Ctx;
use super::model::StateU;
use crate::error::InputError;
use crate::ins::{
    self, Builtin, Flight, ImuDatasheet, ImuSpec, InsModel, InsOptions, InsStates, Leg,
    SensorDatasheet, Stationary, Straight, Trajectory, TriadDatasheet, Turn, TurnSize,
};
use crate::model::ModelParts;
use crate::scenario::raw::{Quantity, RawBlock, RawLeg, RawSensor, RawTrajectory, Triple};
use crate::units::{Unit, fmt_num};

/// The block's kind.
pub(super) const KIND: &str = "ins_ned";

/// Keys an `ins_ned` block takes besides `kind` and `name`.
const KEYS: &[&str] = &[
    "states",
    "trajectory",
    "imu",
    "earth_rate",
    "sigma0_position",
    "sigma0_velocity",
    "sigma0_attitude",
];

/// Row spacing of a moving built-in trajectory when `dt` is not given (s).
const DEFAULT_ROW_DT_S: f64 = 1.0;

/// The block's state set from `states` (9, 15 or 21; default 15).
fn state_set(key: &str, b: &RawBlock) -> Result<InsStates, InputError> {
    match b.states {
        None | Some(15) => Ok(InsStates::Biases15),
        Some(9) => Ok(InsStates::Nav9),
        Some(21) => Ok(InsStates::ScaleFactors21),
        Some(other) => Err(err(
            format!("{key}.states"),
            format!(
                "must be 9 (navigation only), 15 (with the sensor biases) or 21 (with scale factors), got {other}"
            ),
        )),
    }
}

/// The states the block adds, named `<name>_dr_n …` with their SI units (first pass).
pub(super) fn states(cx: &Ctx<'_>, key: &str, b: &RawBlock) -> Result<Vec<StateU>, InputError> {
    only_keys(key, KIND, &b.given_keys(), KEYS)?;
    let set = state_set(key, b)?;
    InsModel::check_name(&b.name).map_err(|e| err(format!("{key}.name"), e.reason))?;
    set.state_names(&b.name)
        .into_iter()
        .zip(set.state_units())
        .map(|(name, unit)| {
            Ok(StateU {
                name,
                unit: cx.unit(&format!("{key}.unit"), Some(unit))?,
            })
        })
        .collect()
}

/// The block built (second pass): its model parts, and the end of its trajectory (s), beyond
/// which the model is not defined. `duration_s` is the scenario's.
pub(super) fn block(
    cx: &mut Ctx<'_>,
    key: &str,
    b: &RawBlock,
    duration_s: f64,
) -> Result<(ModelParts, f64), InputError> {
    let set = state_set(key, b)?;
    let earth_rate = match &b.earth_rate {
        None => crate::ins::geodesy::EARTH_RATE_RPS,
        Some(q) => si(cx, &format!("{key}.earth_rate"), q, "rad/s", false)?,
    };
    let imu_key = format!("{key}.imu");
    let sheet = datasheet(cx, &imu_key, b)?;
    let imu = ImuSpec::from_datasheet(&sheet, &imu_key)?;
    // A triad-level value converts once per axis: note it once.
    for n in &imu.notes {
        if !cx.notes.contains(n) {
            cx.notes.push(n.clone());
        }
    }
    let options = InsOptions {
        states: set,
        earth_rate_rps: earth_rate,
    };
    let model = InsModel::new(&b.name, options, imu).map_err(|e| {
        let k = if e.key == "name" {
            "name"
        } else {
            "earth_rate"
        };
        err(format!("{key}.{k}"), e.reason)
    })?;
    let mut nav_sigma = [0.0; 9];
    for (g, (name, q, unit)) in [
        ("sigma0_position", &b.sigma0_position, "m"),
        ("sigma0_velocity", &b.sigma0_velocity, "m/s"),
        ("sigma0_attitude", &b.sigma0_attitude, "rad"),
    ]
    .into_iter()
    .enumerate()
    {
        if let Some(t) = q {
            let v = triple(cx, &format!("{key}.{name}"), t, unit)?;
            nav_sigma[3 * g..3 * g + 3].copy_from_slice(&v);
        }
    }
    let tkey = format!("{key}.trajectory");
    let raw = b.trajectory.as_ref().ok_or_else(|| {
        err(
            &tkey,
            r#"missing: give a file { file = "flight.csv" } or a built-in kind such as { kind = "stationary", lat = "45 deg", lon = "7 deg" }"#,
        )
    })?;
    let trajectory = trajectory(cx, &tkey, raw, Some(duration_s))?;
    trajectory.require_covers(duration_s).map_err(|e| {
        if e.file.is_empty() {
            // A built-in trajectory: its length is the `duration` key.
            err(format!("{tkey}.duration"), e.reason)
        } else {
            e
        }
    })?;
    let end = trajectory.end_s();
    let rows = trajectory.samples().len();
    let parts = ins::model_parts(model, trajectory, &nav_sigma).map_err(|e| e.under(key))?;
    cx.notes.push(format!(
        "{tkey}: {rows} rows over 0 … {} s; F has {} time-varying entries{}",
        fmt_num(end),
        parts.f_varying.len(),
        if parts.w_varying.is_empty() {
            String::new()
        } else {
            format!(
                ", G·Q·Gᵀ {} (the noise turns with the attitude)",
                parts.w_varying.len()
            )
        }
    ));
    Ok((parts, end))
}

/// A quantity in SI `to`; without a unit it is taken as SI unless `need_unit` (angles).
fn si(
    cx: &mut Ctx<'_>,
    key: &str,
    q: &Quantity,
    to: &str,
    need_unit: bool,
) -> Result<f64, InputError> {
    if !q.value.is_finite() {
        return Err(err(
            key,
            format!("must be a finite number, got {}", q.value),
        ));
    }
    let target = Unit::parse(to, cx.g).expect("built-in unit");
    let Some(text) = &q.unit else {
        if need_unit {
            return Err(err(
                key,
                format!(
                    "needs its unit, e.g. \"{} deg\" or \"{} rad\"",
                    fmt_num(q.value),
                    fmt_num(q.value)
                ),
            ));
        }
        return Ok(q.value);
    };
    let from = Unit::parse(text, cx.g).map_err(|e| err(key, format!("bad unit: {e}")))?;
    let v = from.convert_to(q.value, &target).map_err(|e| {
        err(
            key,
            format!("{e}: expected a quantity in {to} or a unit of its dimension"),
        )
    })?;
    if from.text != target.text {
        cx.notes.push(format!(
            "{key} = {} {text} → {} {to}",
            fmt_num(q.value),
            fmt_num(v)
        ));
    }
    Ok(v)
}

/// One σ for all three axes, or three (N, E, D), each ≥ 0, in SI `unit`.
fn triple(cx: &mut Ctx<'_>, key: &str, t: &Triple, unit: &str) -> Result<[f64; 3], InputError> {
    let qs: Vec<(String, &Quantity)> = match t {
        Triple::One(q) => vec![(key.to_string(), q); 3],
        Triple::Three(v) if v.len() == 3 => v
            .iter()
            .enumerate()
            .map(|(i, q)| (format!("{key}[{i}]"), q))
            .collect(),
        Triple::Three(v) => {
            return Err(err(
                key,
                format!(
                    "must be one value or a list of three (N, E, D), got {}",
                    v.len()
                ),
            ));
        }
    };
    let mut out = [0.0; 3];
    for (o, (k, q)) in out.iter_mut().zip(&qs) {
        let v = si(cx, k, q, unit, false)?;
        if v < 0.0 {
            return Err(err(k, format!("must be >= 0, got {}", fmt_num(q.value))));
        }
        *o = v;
    }
    Ok(out)
}

/// The `imu` table as a datasheet (values with their units; the conversion is `ImuSpec`'s).
fn datasheet(cx: &Ctx<'_>, key: &str, b: &RawBlock) -> Result<ImuDatasheet, InputError> {
    let imu = b.imu.as_ref().ok_or_else(|| {
        err(
            key,
            "missing: give [model.blocks.imu.accel] and [model.blocks.imu.gyro] with at least noise_density",
        )
    })?;
    let triad = |name: &str, s: &Option<RawSensor>| -> Result<TriadDatasheet, InputError> {
        let k = format!("{key}.{name}");
        let s = s.as_ref().ok_or_else(|| {
            err(
                &k,
                "missing: every triad needs at least its noise_density (VRW or ARW)",
            )
        })?;
        let mut axes: [SensorDatasheet; 3] = Default::default();
        for (i, (axis, over)) in [("x", &s.x), ("y", &s.y), ("z", &s.z)]
            .into_iter()
            .enumerate()
        {
            if let Some(o) = over {
                let ak = format!("{k}.{axis}");
                if o.x.is_some() || o.y.is_some() || o.z.is_some() {
                    return Err(err(
                        &ak,
                        "an axis override cannot have axis overrides of its own",
                    ));
                }
                axes[i] = sensor(&ak, o)?;
            }
        }
        Ok(TriadDatasheet {
            all: sensor(&k, s)?,
            axes,
        })
    };
    Ok(ImuDatasheet {
        accel: triad("accel", &imu.accel)?,
        gyro: triad("gyro", &imu.gyro)?,
        g_mps2: cx.g,
    })
}

/// One axis's (or a triad's) values; each needs its unit.
fn sensor(key: &str, s: &RawSensor) -> Result<SensorDatasheet, InputError> {
    let q = |field: &str, v: &Option<Quantity>| -> Result<Option<ins::Quantity>, InputError> {
        v.as_ref()
            .map(|q| match &q.unit {
                Some(u) => Ok(ins::Quantity::new(q.value, u.clone())),
                None => Err(err(
                    format!("{key}.{field}"),
                    format!(
                        "needs its unit as on the datasheet, e.g. \"{} deg/sqrt(hr)\" or \"{} ug\"",
                        fmt_num(q.value),
                        fmt_num(q.value)
                    ),
                )),
            })
            .transpose()
    };
    Ok(SensorDatasheet {
        noise_density: q("noise_density", &s.noise_density)?,
        bias_sigma: q("bias_sigma", &s.bias_sigma)?,
        bias_tau: q("bias_tau", &s.bias_tau)?,
        bias_rw_density: q("bias_rw_density", &s.bias_rw_density)?,
        turn_on_sigma: q("turn_on_sigma", &s.turn_on_sigma)?,
        scale_factor_sigma: q("scale_factor_sigma", &s.scale_factor_sigma)?,
    })
}

/// (key, present) of every optional trajectory key, for "not used by this kind".
fn trajectory_keys(t: &RawTrajectory) -> Vec<(&'static str, bool)> {
    vec![
        ("file", t.file.is_some()),
        ("lat", t.lat.is_some()),
        ("lon", t.lon.is_some()),
        ("h", t.h.is_some()),
        ("roll", t.roll.is_some()),
        ("pitch", t.pitch.is_some()),
        ("yaw", t.yaw.is_some()),
        ("speed", t.speed.is_some()),
        ("heading", t.heading.is_some()),
        ("radius", t.radius.is_some()),
        ("rate", t.rate.is_some()),
        ("duration", t.duration.is_some()),
        ("dt", t.dt.is_some()),
        ("legs", t.legs.is_some()),
    ]
}

/// A built-in trajectory on its own (`truthsim trajectory`): no scenario, so no file and no
/// default duration. Errors name `trajectory.<key>`.
pub(super) fn standalone(t: &RawTrajectory) -> Result<Trajectory, InputError> {
    let no_files = |name: &str| -> Result<Vec<u8>, String> {
        Err(format!(
            "{name:?}: a trajectory file is read by a scenario, not generated"
        ))
    };
    let mut cx = Ctx::new(crate::units::STANDARD_GRAVITY_MPS2, &no_files);
    if t.file.is_some() {
        return Err(err("trajectory.file", "only a built-in kind is generated"));
    }
    trajectory(&mut cx, "trajectory", t, None)
}

/// The trajectory of `trajectory = { file = … }` or `{ kind = …, … }`; a built-in kind lasts
/// `duration_s` (the scenario's) unless its `duration` says otherwise.
fn trajectory(
    cx: &mut Ctx<'_>,
    key: &str,
    t: &RawTrajectory,
    duration_s: Option<f64>,
) -> Result<Trajectory, InputError> {
    let given = trajectory_keys(t);
    match (&t.file, &t.kind) {
        (Some(_), Some(_)) => Err(err(
            format!("{key}.kind"),
            "give either a file or a built-in kind, not both",
        )),
        (Some(file), None) => {
            only_keys(key, "file", &given, &["file"])?;
            let bytes = cx.file_bytes(&format!("{key}.file"), file)?;
            let text = String::from_utf8(bytes).map_err(|_| {
                InputError::at("", "is not UTF-8 text").in_file(file.trim().to_string())
            })?;
            Trajectory::parse_csv(file.trim(), &text)
        }
        (None, None) => Err(err(
            key,
            r#"needs a file { file = "flight.csv" } or a kind: "stationary", "straight", "turn" or "flight""#,
        )),
        (None, Some(kind)) => {
            let builtin = builtin(cx, key, kind, t, &given, duration_s)?;
            builtin.generate().map_err(|e| {
                // The generator names `trajectory.<field>` in SI; the scenario's key is `key`.
                let field = e.key.strip_prefix("trajectory.").unwrap_or(&e.key);
                let field = field
                    .trim_end_matches("_rad")
                    .trim_end_matches("_mps")
                    .trim_end_matches("_rps")
                    .trim_end_matches("_m")
                    .trim_end_matches("_s");
                err(format!("{key}.{field}"), e.reason)
            })
        }
    }
}

/// A built-in kind's parameters, in SI.
fn builtin(
    cx: &mut Ctx<'_>,
    key: &str,
    kind: &str,
    t: &RawTrajectory,
    given: &[(&'static str, bool)],
    duration_s: Option<f64>,
) -> Result<Builtin, InputError> {
    let k = |f: &str| format!("{key}.{f}");
    let allowed: &[&str] = match kind {
        "stationary" => &["lat", "lon", "h", "roll", "pitch", "yaw", "duration", "dt"],
        "straight" => &["lat", "lon", "h", "speed", "heading", "duration", "dt"],
        "turn" => &[
            "lat", "lon", "h", "speed", "heading", "radius", "rate", "duration", "dt",
        ],
        "flight" => &["lat", "lon", "h", "speed", "heading", "legs", "dt"],
        other => {
            return Err(err(
                k("kind"),
                format!(
                    "unknown trajectory kind {other:?}: expected \"stationary\", \"straight\", \"turn\" or \"flight\" (or give a file)"
                ),
            ));
        }
    };
    only_keys(key, kind, given, allowed)?;
    let opt = |cx: &mut Ctx<'_>, f: &str, q: &Option<Quantity>, to: &str, angle: bool, d: f64| {
        q.as_ref().map_or(Ok(d), |q| si(cx, &k(f), q, to, angle))
    };
    let lat = match &t.lat {
        Some(q) => si(cx, &k("lat"), q, "rad", true)?,
        None => return Err(err(k("lat"), "missing: the latitude, e.g. \"45 deg\"")),
    };
    let lon = opt(cx, "lon", &t.lon, "rad", true, 0.0)?;
    let h = opt(cx, "h", &t.h, "m", false, 0.0)?;
    let duration = match (&t.duration, duration_s) {
        (Some(q), _) => si(cx, &k("duration"), q, "s", false)?,
        (None, Some(d)) => d,
        (None, None) if kind == "flight" => 0.0, // the sum of the legs
        (None, None) => {
            return Err(err(
                k("duration"),
                "missing: the trajectory's length, e.g. \"600 s\"",
            ));
        }
    };
    let moving_dt = opt(cx, "dt", &t.dt, "s", false, DEFAULT_ROW_DT_S)?;
    let speed_of = |cx: &mut Ctx<'_>| -> Result<f64, InputError> {
        match &t.speed {
            Some(q) => si(cx, &k("speed"), q, "m/s", false),
            None => Err(err(
                k("speed"),
                "missing: the ground speed, e.g. \"60 m/s\"",
            )),
        }
    };
    Ok(match kind {
        "stationary" => Builtin::Stationary(Stationary {
            lat_rad: lat,
            lon_rad: lon,
            h_m: h,
            roll_rad: opt(cx, "roll", &t.roll, "rad", true, 0.0)?,
            pitch_rad: opt(cx, "pitch", &t.pitch, "rad", true, 0.0)?,
            yaw_rad: opt(cx, "yaw", &t.yaw, "rad", true, 0.0)?,
            duration_s: duration,
            // At rest every row is the same state: two rows carry it.
            dt_s: opt(cx, "dt", &t.dt, "s", false, duration)?,
        }),
        "straight" => Builtin::Straight(Straight {
            lat_rad: lat,
            lon_rad: lon,
            h_m: h,
            speed_mps: speed_of(cx)?,
            heading_rad: opt(cx, "heading", &t.heading, "rad", true, 0.0)?,
            duration_s: duration,
            dt_s: moving_dt,
        }),
        "turn" => {
            let Some(size) = turn_size(cx, key, &t.radius, &t.rate)? else {
                return Err(err(
                    key,
                    "a turn needs its radius (\"2 km\"; positive: to the right) or its rate (\"3 deg/s\")",
                ));
            };
            Builtin::Turn(Turn {
                lat_rad: lat,
                lon_rad: lon,
                h_m: h,
                speed_mps: speed_of(cx)?,
                heading_rad: opt(cx, "heading", &t.heading, "rad", true, 0.0)?,
                size,
                duration_s: duration,
                dt_s: moving_dt,
            })
        }
        _ => {
            let speed_mps = speed_of(cx)?;
            let raw_legs = t.legs.as_deref().unwrap_or(&[]);
            if raw_legs.is_empty() {
                return Err(err(
                    k("legs"),
                    r#"missing: a list of legs such as [{ kind = "straight", duration = "300 s" }, { kind = "turn", rate = "3 deg/s", duration = "60 s" }]"#,
                ));
            }
            let mut legs = Vec::with_capacity(raw_legs.len());
            for (i, l) in raw_legs.iter().enumerate() {
                legs.push(leg(cx, &k(&format!("legs[{i}]")), l, speed_mps)?);
            }
            Builtin::Flight(Flight {
                lat_rad: lat,
                lon_rad: lon,
                h_m: h,
                speed_mps,
                heading_rad: opt(cx, "heading", &t.heading, "rad", true, 0.0)?,
                legs,
                dt_s: moving_dt,
            })
        }
    })
}

/// A turn's size from `radius` (m) or `rate` (an angle per time, its unit required), at most one
/// given; `None` when neither is.
fn turn_size(
    cx: &mut Ctx<'_>,
    key: &str,
    radius: &Option<Quantity>,
    rate: &Option<Quantity>,
) -> Result<Option<TurnSize>, InputError> {
    let k = |f: &str| format!("{key}.{f}");
    one_of(
        key,
        &[("radius", radius.is_some()), ("rate", rate.is_some())],
    )?;
    Ok(match (radius, rate) {
        (Some(r), _) => Some(TurnSize::RadiusM(si(cx, &k("radius"), r, "m", false)?)),
        (None, Some(w)) => Some(TurnSize::RateRps(si(cx, &k("rate"), w, "rad/s", true)?)),
        (None, None) => None,
    })
}

/// One leg of a `flight`.
fn leg(cx: &mut Ctx<'_>, key: &str, l: &RawLeg, speed_mps: f64) -> Result<Leg, InputError> {
    let k = |f: &str| format!("{key}.{f}");
    let duration_s = si(cx, &k("duration"), &l.duration, "s", false)?;
    let given = [("radius", l.radius.is_some()), ("rate", l.rate.is_some())];
    let rate_rps = match l.kind.as_str() {
        "straight" => {
            only_keys(key, "straight", &given, &[])?;
            0.0
        }
        "turn" => match turn_size(cx, key, &l.radius, &l.rate)? {
            Some(TurnSize::RadiusM(r)) => {
                if !(r.is_finite() && r != 0.0) {
                    return Err(err(
                        k("radius"),
                        "must be a finite nonzero radius (positive: to the right)",
                    ));
                }
                speed_mps / r
            }
            Some(TurnSize::RateRps(w)) => {
                if w == 0.0 {
                    return Err(err(
                        k("rate"),
                        "must be nonzero (positive: to the right); use a straight leg",
                    ));
                }
                w
            }
            None => {
                return Err(err(
                    key,
                    "a turn leg needs its radius (\"2 km\") or its rate (\"3 deg/s\")",
                ));
            }
        },
        other => {
            return Err(err(
                k("kind"),
                format!("unknown leg kind {other:?}: expected \"straight\" or \"turn\""),
            ));
        }
    };
    Ok(Leg {
        duration_s,
        rate_rps,
    })
}
