//! A design filter: the linear Kalman filter an engineer will fly, with its own model over its
//! own states, described against the truth model it is judged by (`docs/filters.md` §2).
//!
//! Owns [`FilterDesign`] — the map T from truth states to design states, the design's
//! dynamics (a continuous model discretized exactly on the scenario's grid, or a discrete Φ̂,
//! Q̂d per step), its prior (P̂0, x̂0), the truth measurement channels it processes with its own
//! Ĥ and R̂ — and its validation against the truth. It does not parse scenario files (the
//! scenario builder does) and does not run anything (`analysis` does).

use faer::Mat;

use crate::error::InputError;
use crate::model::{LinearModel, StateInfo};

/// How the design's state moves between steps.
#[derive(Debug, Clone)]
pub enum DesignDynamics {
    /// A continuous model over the design states (F̂, Ĝ, Q̂, P̂0, x̂0, time-varying entries, a
    /// known input), discretized exactly on the scenario's grid like the truth. Its own
    /// measurement, if any, is not used: the design's is [`FilterDesign::h`].
    Continuous(Box<LinearModel>),
    /// A discrete design: the same Φ̂ and Q̂d at every step (of the scenario's dt).
    Discrete {
        /// Φ̂ (m_d × m_d).
        phi: Mat<f64>,
        /// Q̂d (m_d × m_d, PSD).
        qd: Mat<f64>,
        /// P̂0.
        p0: Mat<f64>,
        /// x̂0.
        x0_mean: Vec<f64>,
    },
}

/// A design filter judged against a truth model with n states and m measurement channels.
#[derive(Debug, Clone)]
pub struct FilterDesign {
    /// Unique name (topics `/filter/<name>/…`).
    pub name: String,
    /// The design states (m_d of them), with units.
    pub states: Vec<StateInfo>,
    /// T (m_d × n): design state s = T x of the truth state x; the estimation error is
    /// e = T x − x̂.
    pub t: Mat<f64>,
    /// The design's dynamics and prior.
    pub dynamics: DesignDynamics,
    /// The truth measurement channels the filter processes (indices into the truth's H rows),
    /// in the order of Ĥ's rows; each at most once.
    pub channels: Vec<usize>,
    /// Ĥ (channels × m_d).
    pub h: Mat<f64>,
    /// R̂ (channels × channels), positive definite.
    pub r: Mat<f64>,
    /// Built by [`FilterDesign::matched`]: its dynamics are the truth's own model, so its
    /// Φ̂_k, Q̂d_k are the truth's exact steps (taken from them, not discretized again).
    pub same_as_truth: bool,
}

impl FilterDesign {
    /// The full-order matched filter: T = I, the truth's own model, every channel with the
    /// truth's H and R.
    pub fn matched(name: &str, truth: &LinearModel) -> FilterDesign {
        let n = truth.n();
        let m = truth.m();
        FilterDesign {
            name: name.to_string(),
            states: truth.states().to_vec(),
            t: Mat::identity(n, n),
            dynamics: DesignDynamics::Continuous(Box::new(truth.clone())),
            channels: (0..m).collect(),
            h: truth.h().cloned().unwrap_or_else(|| Mat::zeros(0, n)),
            r: truth.r().cloned().unwrap_or_else(|| Mat::zeros(0, 0)),
            same_as_truth: true,
        }
    }

    /// Number of design states m_d.
    pub fn m_d(&self) -> usize {
        self.states.len()
    }

    /// The prior covariance P̂0.
    pub fn p0(&self) -> &Mat<f64> {
        match &self.dynamics {
            DesignDynamics::Continuous(m) => m.p0(),
            DesignDynamics::Discrete { p0, .. } => p0,
        }
    }

    /// The prior mean x̂0.
    pub fn x0_mean(&self) -> &[f64] {
        match &self.dynamics {
            DesignDynamics::Continuous(m) => m.x0_mean(),
            DesignDynamics::Discrete { x0_mean, .. } => x0_mean,
        }
    }

    /// The design state names.
    pub fn state_names(&self) -> Vec<String> {
        self.states.iter().map(|s| s.name.clone()).collect()
    }

    /// Checks the design against `truth`. Errors name the key under the filter (`T`, `H`, `R`,
    /// `channels`, `model.P0`, `Qd`, …); the caller prefixes `filter[i]`.
    pub fn validate(&self, truth: &LinearModel) -> Result<(), InputError> {
        let (n, md) = (truth.n(), self.m_d());
        if md == 0 {
            return Err(InputError::at("states", "the filter has no states"));
        }
        if (self.t.nrows(), self.t.ncols()) != (md, n) {
            return Err(InputError::at(
                "map",
                format!(
                    "T must be {md}×{n}, got {}×{}",
                    self.t.nrows(),
                    self.t.ncols()
                ),
            ));
        }
        for i in 0..md {
            let row: Vec<f64> = (0..n).map(|j| self.t[(i, j)]).collect();
            if let Some(v) = row.iter().find(|v| !v.is_finite()) {
                return Err(InputError::at(
                    format!("map.{}", self.states[i].name),
                    format!("must be finite, got {v}"),
                ));
            }
            if row.iter().all(|&v| v == 0.0) {
                return Err(InputError::at(
                    format!("map.{}", self.states[i].name),
                    "is a row of zeros: a design state must depend on some truth state",
                ));
            }
        }
        match &self.dynamics {
            DesignDynamics::Continuous(m) => {
                if m.n() != md {
                    return Err(InputError::at(
                        "model",
                        format!("has {} states, the filter {md}", m.n()),
                    ));
                }
            }
            DesignDynamics::Discrete {
                phi,
                qd,
                p0,
                x0_mean,
            } => {
                for (key, a) in [("Phi", phi), ("Qd", qd), ("P0", p0)] {
                    square(key, a, md)?;
                }
                psd("Qd", qd)?;
                psd("P0", p0)?;
                if x0_mean.len() != md {
                    return Err(InputError::at(
                        "x0_mean",
                        format!("must have {md} entries, got {}", x0_mean.len()),
                    ));
                }
            }
        }
        let c = self.channels.len();
        for (i, &ch) in self.channels.iter().enumerate() {
            if ch >= truth.m() {
                return Err(InputError::at(
                    format!("measurement.channels[{i}]"),
                    format!("the truth has {} channels", truth.m()),
                ));
            }
            if self.channels[..i].contains(&ch) {
                return Err(InputError::at(
                    format!("measurement.channels[{i}]"),
                    format!("{:?} is listed twice", truth.measurement_names()[ch]),
                ));
            }
        }
        if (self.h.nrows(), self.h.ncols()) != (c, md) {
            return Err(InputError::at(
                "measurement.H",
                format!(
                    "must be {c}×{md} (channels × design states), got {}×{}",
                    self.h.nrows(),
                    self.h.ncols()
                ),
            ));
        }
        square("measurement.R", &self.r, c)?;
        if c > 0 {
            let symmetric = (0..c).all(|i| (0..i).all(|j| self.r[(i, j)] == self.r[(j, i)]));
            if !symmetric || super::analysis::spd_inverse(&self.r).is_none() {
                return Err(InputError::at(
                    "measurement.R",
                    "must be symmetric positive definite (the filter divides by S = Ĥ P̂ Ĥᵀ + R̂)",
                ));
            }
        }
        for (key, a) in [("measurement.H", &self.h), ("measurement.R", &self.r)] {
            if let Some(v) = (0..a.nrows())
                .flat_map(|i| (0..a.ncols()).map(move |j| a[(i, j)]))
                .find(|v| !v.is_finite())
            {
                return Err(InputError::at(key, format!("must be finite, got {v}")));
            }
        }
        Ok(())
    }
}

fn square(key: &str, a: &Mat<f64>, k: usize) -> Result<(), InputError> {
    if (a.nrows(), a.ncols()) != (k, k) {
        return Err(InputError::at(
            key,
            format!("must be {k}×{k}, got {}×{}", a.nrows(), a.ncols()),
        ));
    }
    if let Some(v) = (0..k)
        .flat_map(|i| (0..k).map(move |j| a[(i, j)]))
        .find(|v| !v.is_finite())
    {
        return Err(InputError::at(key, format!("must be finite, got {v}")));
    }
    Ok(())
}

fn psd(key: &str, a: &Mat<f64>) -> Result<(), InputError> {
    let k = a.nrows();
    for i in 0..k {
        for j in 0..i {
            if a[(i, j)] != a[(j, i)] {
                return Err(InputError::at(key, "must be symmetric"));
            }
        }
    }
    crate::model::check_sym_psd(key, &mut a.clone())
}
