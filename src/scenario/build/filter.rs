//! `[[filter]]` tables (`docs/scenario-format.md` §3.13, `docs/filters.md` §2): each a design
//! filter over the assembled truth model, validated into a [`FilterDesign`].
//!
//! Owns the filter keys: `name` (unique), `same_as_truth`, the design `states` and the `map` to
//! truth states (T), `[filter.model]` (the keys of `[model]` over the design states, or `Phi`
//! and `Qd` for a discrete design), `[filter.measurement]` (`channels`, `H`, `R` or
//! `inflate_R`), and their defaults: P̂0 = T P0 Tᵀ and x̂0 = T μ0 on the listed design states,
//! every truth channel, Ĥ with Ĥ T = H when T selects every state the channel reads, R̂ = R
//! (times `inflate_R`). Errors name `filter[i].<key>`.

use faer::Mat;

use super::check::{err, matrix};
use super::context::Ctx;
use super::model::{StateU, initial_covariance, initial_mean};
use crate::error::InputError;
use crate::filter::{DesignDynamics, FilterDesign};
use crate::model::{LinearModel, StateInfo};
use crate::scenario::raw::{Quantity, RawFilter, RawFilterMeasurement, RawModel};

/// Every `[[filter]]` table, in file order, over `truth` (a scenario of `duration_s`).
pub(super) fn filters(
    cx: &mut Ctx<'_>,
    raw: &[RawFilter],
    truth: &LinearModel,
    duration_s: f64,
) -> Result<Vec<FilterDesign>, InputError> {
    let mut out: Vec<FilterDesign> = Vec::with_capacity(raw.len());
    for (i, f) in raw.iter().enumerate() {
        let key = format!("filter[{i}]");
        let name = f.name.trim();
        if name.is_empty()
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-'))
        {
            return Err(err(
                format!("{key}.name"),
                format!(
                    "must be non-empty and use only letters, digits, '_' and '-', got {:?}",
                    f.name
                ),
            ));
        }
        if out.iter().any(|d| d.name == name) {
            return Err(err(
                format!("{key}.name"),
                format!("{name:?} is the name of an earlier filter: names must be unique"),
            ));
        }
        let d = design(cx, &key, name, f, truth, duration_s)?;
        d.validate(truth).map_err(|e| e.under(&key))?;
        out.push(d);
    }
    Ok(out)
}

fn design(
    cx: &mut Ctx<'_>,
    key: &str,
    name: &str,
    f: &RawFilter,
    truth: &LinearModel,
    duration_s: f64,
) -> Result<FilterDesign, InputError> {
    if f.same_as_truth == Some(true) {
        for (k, given) in [
            ("states", f.states.is_some()),
            ("map", f.map.is_some()),
            ("model", f.model.is_some()),
            ("measurement", f.measurement.is_some()),
        ] {
            if given {
                return Err(err(
                    format!("{key}.{k}"),
                    "a same_as_truth filter is the truth's own model and channels: leave the other keys out, or write the design out in full",
                ));
            }
        }
        return Ok(FilterDesign::matched(name, truth));
    }
    let listed = f.states.as_deref().unwrap_or(&[]);
    let has_blocks = f
        .model
        .as_ref()
        .is_some_and(|m| m.blocks.as_ref().is_some_and(|b| !b.is_empty()));
    if listed.is_empty() && !has_blocks {
        return Err(err(
            format!("{key}.states"),
            "missing: list the design states (truth state names select them; others need a `map` row), give [[filter.model.blocks]], or write same_as_truth = true",
        ));
    }
    for (j, s) in listed.iter().enumerate() {
        if listed[..j].contains(s) {
            return Err(err(
                format!("{key}.states[{j}]"),
                format!("{s:?} is listed twice"),
            ));
        }
    }
    let Some(m) = &f.model else {
        return Err(err(
            format!("{key}.model"),
            "missing: [filter.model] with the design's F, G, Q (or Phi and Qd for a discrete design)",
        ));
    };
    for (k, given) in [
        ("H", m.h.is_some()),
        ("R", m.r.is_some()),
        ("measurements", m.measurements.is_some()),
        ("states", m.states.is_some()),
    ] {
        if given {
            return Err(err(
                format!("{key}.model.{k}"),
                if k == "states" {
                    "the design states are the filter's `states` key"
                } else {
                    "the filter's measurement is [filter.measurement]"
                },
            ));
        }
    }
    let truth_names = truth.state_names();
    // T rows of the listed design states (the model's blocks may add more below).
    let row_of = |s: &str| -> Result<Vec<f64>, InputError> {
        let n = truth.n();
        if let Some(row) = f.map.as_ref().and_then(|mp| mp.get(s)) {
            let mut r = vec![0.0; n];
            for (ts, c) in row {
                let j = truth_names.iter().position(|t| t == ts).ok_or_else(|| {
                    err(
                        format!("{key}.map.{s}.{ts}"),
                        format!(
                            "no truth state named {ts:?} (truth states: {})",
                            truth_names.join(", ")
                        ),
                    )
                })?;
                if !c.is_finite() {
                    return Err(err(
                        format!("{key}.map.{s}.{ts}"),
                        format!("must be finite, got {c}"),
                    ));
                }
                r[j] = *c;
            }
            return Ok(r);
        }
        match truth_names.iter().position(|t| t == s) {
            Some(j) => {
                let mut r = vec![0.0; n];
                r[j] = 1.0;
                Ok(r)
            }
            None => Err(err(
                format!("{key}.states"),
                format!(
                    "design state {s:?} is not a truth state: give its row in `map` (map = {{ {s} = {{ <truth state> = 1.0 }} }}); truth states: {}",
                    truth_names.join(", ")
                ),
            )),
        }
    };
    let unit_of = |s: &str| -> Option<String> {
        let single = |ts: &str| {
            truth
                .states()
                .iter()
                .find(|t| t.name == ts)
                .map(|t| t.unit.clone())
        };
        match f.map.as_ref().and_then(|mp| mp.get(s)) {
            Some(row) if row.len() == 1 => single(row.keys().next().expect("one")),
            Some(_) => None,
            None => single(s),
        }
    };
    let mut t_rows = Vec::with_capacity(listed.len());
    for s in listed {
        t_rows.push(row_of(s)?);
    }
    let states_u: Vec<StateU> = listed
        .iter()
        .map(|s| {
            let unit = unit_of(s).filter(|u| !u.is_empty());
            Ok(StateU {
                name: s.clone(),
                unit: cx.unit(&format!("{key}.states"), unit.as_deref())?,
            })
        })
        .collect::<Result<_, InputError>>()?;
    let t_listed = Mat::from_fn(listed.len(), truth.n(), |i, j| t_rows[i][j]);
    let discrete = m.phi.is_some() || m.qd.is_some();
    let (states, t, dynamics) = if discrete {
        let (states, dynamics) = discrete_design(cx, key, m, &states_u, &t_listed, truth)?;
        (states, t_listed, dynamics)
    } else {
        continuous_design(cx, key, m, &states_u, &t_listed, truth, duration_s, &row_of)?
    };
    if let Some(mp) = &f.map {
        for s in mp.keys() {
            if !states.iter().any(|d| &d.name == s) {
                return Err(err(
                    format!("{key}.map.{s}"),
                    format!(
                        "{s:?} is not a design state (states: {})",
                        listed.join(", ")
                    ),
                ));
            }
        }
    }
    let (channels, h, r) = measurement(key, f.measurement.as_ref(), truth, &t)?;
    Ok(FilterDesign {
        name: name.to_string(),
        states,
        t,
        dynamics,
        channels,
        h,
        r,
        same_as_truth: false,
    })
}

/// The listed states' prior defaults written into a copy of the raw model: P0 = T P0 Tᵀ,
/// x0_mean = T μ0 (on the listed states only; blocks keep their own).
fn with_prior_defaults(m: &RawModel, t: &Mat<f64>, truth: &LinearModel) -> RawModelPrior {
    let md = t.nrows();
    let p0 = (m.p0.is_none() && m.sigma0.is_none()).then(|| {
        let tp = crate::linalg::sandwich(t.as_ref(), truth.p0().as_ref());
        (0..md)
            .map(|i| (0..md).map(|j| tp[(i, j)]).collect())
            .collect()
    });
    let x0 = m.x0_mean.is_none().then(|| {
        (0..md)
            .map(|i| Quantity {
                value: (0..t.ncols()).map(|j| t[(i, j)] * truth.x0_mean()[j]).sum(),
                unit: None,
            })
            .collect()
    });
    RawModelPrior { p0, x0 }
}

/// Defaults to write into a raw design model.
struct RawModelPrior {
    p0: Option<Vec<Vec<f64>>>,
    x0: Option<Vec<Quantity>>,
}

fn discrete_design(
    cx: &mut Ctx<'_>,
    key: &str,
    m: &RawModel,
    states: &[StateU],
    t: &Mat<f64>,
    truth: &LinearModel,
) -> Result<(Vec<StateInfo>, DesignDynamics), InputError> {
    for (k, given) in [
        ("F", m.f.is_some()),
        ("G", m.g.is_some()),
        ("Q", m.q.is_some()),
        ("noise", m.noise.is_some()),
        ("F_varying", m.f_varying.is_some()),
        ("input", m.input.is_some()),
        ("blocks", m.blocks.is_some()),
    ] {
        if given {
            return Err(err(
                format!("{key}.model.{k}"),
                "a discrete design (Phi, Qd) takes only Phi, Qd, P0 or sigma0, and x0_mean",
            ));
        }
    }
    let md = states.len();
    let phi = m.phi.as_ref().ok_or_else(|| {
        err(
            format!("{key}.model.Phi"),
            "missing: a discrete design needs Phi and Qd",
        )
    })?;
    let qd = m.qd.as_ref().ok_or_else(|| {
        err(
            format!("{key}.model.Qd"),
            "missing: a discrete design needs Phi and Qd",
        )
    })?;
    let phi = matrix(&format!("{key}.model.Phi"), phi, md, md)?;
    let qd = matrix(&format!("{key}.model.Qd"), qd, md, md)?;
    let prior = with_prior_defaults(m, t, truth);
    let p0 = match prior.p0 {
        Some(rows) => Mat::from_fn(md, md, |i, j| rows[i][j]),
        None => initial_covariance(cx, m, states).map_err(|e| e.under(key))?,
    };
    let x0_mean = match prior.x0 {
        Some(q) => q.iter().map(|q| q.value).collect(),
        None => initial_mean(cx, m, states).map_err(|e| e.under(key))?,
    };
    let infos = states
        .iter()
        .map(|s| StateInfo {
            name: s.name.clone(),
            unit: s.unit.as_ref().map(|u| u.text.clone()).unwrap_or_default(),
        })
        .collect();
    Ok((
        infos,
        DesignDynamics::Discrete {
            phi,
            qd,
            p0,
            x0_mean,
        },
    ))
}

#[allow(clippy::too_many_arguments)]
fn continuous_design(
    cx: &mut Ctx<'_>,
    key: &str,
    m: &RawModel,
    states: &[StateU],
    t_listed: &Mat<f64>,
    truth: &LinearModel,
    duration_s: f64,
    row_of: &dyn Fn(&str) -> Result<Vec<f64>, InputError>,
) -> Result<(Vec<StateInfo>, Mat<f64>, DesignDynamics), InputError> {
    // The builder reads the design states from `states`; a copy of the raw model carries them
    // and the prior defaults.
    let prior = if states.is_empty() {
        // Blocks only: they carry their own priors.
        RawModelPrior { p0: None, x0: None }
    } else {
        with_prior_defaults(m, t_listed, truth)
    };
    let raw = RawModel {
        states: (!states.is_empty()).then(|| {
            states
                .iter()
                .map(|s| crate::scenario::raw::StateSpec {
                    name: s.name.clone(),
                    unit: s.unit.as_ref().map(|u| u.text.clone()),
                })
                .collect()
        }),
        noise: m.noise.clone(),
        measurements: None,
        f: m.f.clone(),
        g: m.g.clone(),
        q: m.q.clone(),
        p0: prior.p0.or_else(|| m.p0.clone()),
        sigma0: m.sigma0.clone(),
        x0_mean: prior.x0.or_else(|| m.x0_mean.clone()),
        h: None,
        r: None,
        f_varying: m.f_varying.clone(),
        input: m.input.clone(),
        blocks: m.blocks.clone(),
        phi: None,
        qd: None,
    };
    let (model, _, _) = super::linear_model(cx, &raw, None, duration_s).map_err(|e| {
        // The builder names `model.…`; under the filter that is `filter[i].model.…`.
        e.under(key)
    })?;
    // Block states of the design: a truth state's name selects it, or a `map` row gives it.
    let mut rows: Vec<Vec<f64>> = (0..t_listed.nrows())
        .map(|i| (0..t_listed.ncols()).map(|j| t_listed[(i, j)]).collect())
        .collect();
    for s in &model.states()[states.len()..] {
        rows.push(row_of(&s.name).map_err(|e| {
            if e.key.ends_with(".states") {
                err(
                    format!("{key}.model.blocks"),
                    format!(
                        "the design block state {:?} {}",
                        s.name,
                        e.reason.split_once(": ").map_or("", |x| x.1)
                    ),
                )
            } else {
                e
            }
        })?);
    }
    let t = Mat::from_fn(rows.len(), truth.n(), |i, j| rows[i][j]);
    Ok((
        model.states().to_vec(),
        t,
        DesignDynamics::Continuous(Box::new(model)),
    ))
}

/// The processed channels (truth H rows), Ĥ and R̂.
type DesignMeasurement = (Vec<usize>, Mat<f64>, Mat<f64>);

/// The processed channels, Ĥ and R̂.
fn measurement(
    key: &str,
    meas: Option<&RawFilterMeasurement>,
    truth: &LinearModel,
    t: &Mat<f64>,
) -> Result<DesignMeasurement, InputError> {
    let names = truth.measurement_names();
    let md = t.nrows();
    let channels: Vec<usize> = match meas.and_then(|m| m.channels.as_ref()) {
        None => (0..names.len()).collect(),
        Some(list) => list
            .iter()
            .enumerate()
            .map(|(i, c)| {
                names.iter().position(|n| n == c).ok_or_else(|| {
                    err(
                        format!("{key}.measurement.channels[{i}]"),
                        if names.is_empty() {
                            format!("the truth has no measurement channels, so there is no {c:?}")
                        } else {
                            format!(
                                "the truth has no channel {c:?} (channels: {})",
                                names.join(", ")
                            )
                        },
                    )
                })
            })
            .collect::<Result<_, _>>()?,
    };
    let c = channels.len();
    let h = match meas.and_then(|m| m.h.as_ref()) {
        Some(rows) => matrix(&format!("{key}.measurement.H"), rows, c, md)?,
        None => derived_h(key, truth, t, &channels)?,
    };
    let truth_r = truth.r().cloned().unwrap_or_else(|| Mat::zeros(0, 0));
    let r = match (
        meas.and_then(|m| m.r.as_ref()),
        meas.and_then(|m| m.inflate_r),
    ) {
        (Some(_), Some(_)) => {
            return Err(err(
                format!("{key}.measurement.inflate_R"),
                "give R or inflate_R, not both",
            ));
        }
        (Some(rows), None) => matrix(&format!("{key}.measurement.R"), rows, c, c)?,
        (None, factor) => {
            let f = factor.unwrap_or(1.0);
            if !(f.is_finite() && f > 0.0) {
                return Err(err(
                    format!("{key}.measurement.inflate_R"),
                    format!("must be a finite factor > 0, got {f}"),
                ));
            }
            Mat::from_fn(c, c, |i, j| f * truth_r[(channels[i], channels[j])])
        }
    };
    Ok((channels, h, r))
}

/// Ĥ with Ĥ T = H on the processed channels, when every truth state a channel reads is
/// selected by a unit row of T.
fn derived_h(
    key: &str,
    truth: &LinearModel,
    t: &Mat<f64>,
    channels: &[usize],
) -> Result<Mat<f64>, InputError> {
    let (md, n) = (t.nrows(), t.ncols());
    let h = truth.h().cloned().unwrap_or_else(|| Mat::zeros(0, n));
    let selects = |j: usize| -> Option<usize> {
        (0..md).find(|&i| (0..n).all(|c| t[(i, c)] == if c == j { 1.0 } else { 0.0 }))
    };
    let mut out = Mat::<f64>::zeros(channels.len(), md);
    for (r, &ch) in channels.iter().enumerate() {
        for j in 0..n {
            if h[(ch, j)] == 0.0 {
                continue;
            }
            let Some(i) = selects(j) else {
                return Err(err(
                    format!("{key}.measurement.H"),
                    format!(
                        "missing: channel {:?} reads the truth state {:?}, which no design state selects; give H (channels × design states)",
                        truth.measurement_names()[ch],
                        truth.state_names()[j]
                    ),
                ));
            };
            out[(r, i)] = h[(ch, j)];
        }
    }
    Ok(out)
}
