//! Building blocks of truth models (`docs/scenario-format.md` §3.8, Farrell §4.6.3) and state
//! augmentation (4.70–4.78).
//!
//! Owns the catalogue of sensor-error processes — random constant, random walk, first- and
//! second-order Gauss–Markov, white noise on an input — each with its closed-form moments where
//! one exists, and [`augment`], which appends blocks to a nominal model and couples them in:
//!
//! ```text
//! F_a = [[F_n, G_n H_ε, 0], [0, F_ε, 0], [0, 0, F_α]]     (G_n H_ε: the `drives` couplings)
//! G_a = blkdiag(G_n, G_ε, G_α)                            (white inputs add columns to G_n)
//! Q_a = blkdiag(Q_n, q_ε…, q_α…),  P0_a = blkdiag(P0_n, P0_ε, P0_α),  H_a = [H_n, 0, 0]
//! ```
//!
//! Every number here is already in the units of the states it belongs to: unit conversion is the
//! scenario layer's job ([`crate::units`]). This module does no parsing, no discretization and no
//! sampling. Measurement rows that read block states (H_α) are added by the caller, which knows
//! the channels.
//!
//! # Correctness
//!
//! The closed forms are those of Farrell (2008) 4.80 (random constant), 4.83–4.86 (random walk),
//! 4.90 / Example 4.19 (first-order Gauss–Markov); the second-order stationary covariance solves
//! the continuous Lyapunov equation F P + P Fᵀ + G Q Gᵀ = 0 (tested below).

use faer::Mat;

use crate::error::InputError;
use crate::model::{ModelParts, Profile, StateInfo, VaryingEntry};

/// x = x(0): no noise. P(t) = P0.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomConstant {
    /// Initial variance (state unit²).
    pub p0: f64,
}

impl RandomConstant {
    /// P(t) = P0 (4.80).
    pub fn variance(&self, _t_s: f64) -> f64 {
        self.p0
    }
}

/// ẋ = w, PSD `psd` (state unit²/s). P(t) = P0 + psd·t. With P0 > 0 this is Example 4.17's
/// "constant plus random walk".
#[derive(Debug, Clone, PartialEq)]
pub struct RandomWalk {
    /// Two-sided PSD Q of the driving white noise w, (state unit)²/s; the datasheet density is √Q.
    pub psd: f64,
    /// Initial variance P0, (state unit)²; > 0 makes it a constant plus random walk.
    pub p0: f64,
}

impl RandomWalk {
    /// P(t) = P0 + σ² t (4.86).
    pub fn variance(&self, t_s: f64) -> f64 {
        self.p0 + self.psd * t_s
    }
    /// Exact one-step Qd = psd·T.
    pub fn qd(&self, dt_s: f64) -> f64 {
        self.psd * dt_s
    }
}

/// First-order Gauss–Markov: ẋ = −β x + w, PSD `psd`, β = 1/τ.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussMarkov1 {
    /// β = 1/τ (1/s), > 0.
    pub beta: f64,
    /// Two-sided PSD Q of the driving white noise w, (state unit)²/s; P∞ = Q/(2β).
    pub psd: f64,
    /// Initial variance P0, (state unit)²; P0 = P∞ starts the process stationary.
    pub p0: f64,
}

impl GaussMarkov1 {
    /// τ = 1/β (s).
    pub fn tau_s(&self) -> f64 {
        1.0 / self.beta
    }
    /// P∞ = Q/(2β).
    pub fn stationary_variance(&self) -> f64 {
        self.psd / (2.0 * self.beta)
    }
    /// P(t) = Q/(2β) + (P0 − Q/(2β)) e^{−2βt} (4.90).
    pub fn variance(&self, t_s: f64) -> f64 {
        let p_inf = self.stationary_variance();
        p_inf + (self.p0 - p_inf) * (-2.0 * self.beta * t_s).exp()
    }
    /// Stationary autocorrelation E[x(t) x(t+Δ)] = P∞ e^{−β|Δ|}.
    pub fn autocorrelation(&self, lag_s: f64) -> f64 {
        self.stationary_variance() * (-self.beta * lag_s.abs()).exp()
    }
    /// Two-sided PSD of x at angular frequency ω (rad/s): S_x(ω) = Q/(ω² + β²). It integrates
    /// (∫ S dω / 2π) to P∞; for y = Hx with the noise entering through G it scales by H²G².
    pub fn spectral_density(&self, omega_rad_s: f64) -> f64 {
        self.psd / (omega_rad_s * omega_rad_s + self.beta * self.beta)
    }
    /// Exact one-step Φ = e^{−βT} and Qd = P∞ (1 − e^{−2βT}).
    pub fn phi_qd(&self, dt_s: f64) -> (f64, f64) {
        let phi = (-self.beta * dt_s).exp();
        (
            phi,
            self.stationary_variance() * (-(-2.0 * self.beta * dt_s).exp_m1()),
        )
    }
}

/// Second-order Gauss–Markov: ẍ + 2ζω₀ẋ + ω₀²x = w, PSD `psd`. States [x, ẋ].
#[derive(Debug, Clone, PartialEq)]
pub struct GaussMarkov2 {
    /// Natural frequency ω₀ (rad/s), > 0.
    pub omega0: f64,
    /// Damping ratio ζ, > 0.
    pub zeta: f64,
    /// PSD of w (state unit²/s³).
    pub psd: f64,
    /// Initial variances of [x, ẋ] (initially uncorrelated).
    pub p0: [f64; 2],
}

impl GaussMarkov2 {
    /// F = [[0, 1], [−ω₀², −2ζω₀]].
    pub fn f(&self) -> [[f64; 2]; 2] {
        [
            [0.0, 1.0],
            [-self.omega0 * self.omega0, -2.0 * self.zeta * self.omega0],
        ]
    }
    /// Stationary covariance: diag(Q/(4ζω₀³), Q/(4ζω₀)) — x and ẋ are uncorrelated at equal
    /// times in steady state.
    pub fn stationary_covariance(&self) -> [[f64; 2]; 2] {
        let (w, z, q) = (self.omega0, self.zeta, self.psd);
        [[q / (4.0 * z * w * w * w), 0.0], [0.0, q / (4.0 * z * w)]]
    }
}

/// White noise with PSD `psd` entering the derivative of the states it drives (e.g. accelerometer
/// white noise ν_a entering δv̇, which makes δv a random walk: velocity random walk). It adds a
/// noise channel, no state.
#[derive(Debug, Clone, PartialEq)]
pub struct WhiteNoise {
    /// Two-sided PSD Q of w, (unit of w)²·s = (unit of w)²/Hz, with w in the block's `unit`
    /// (the scenario default: the unit of the first target's derivative); the density is √Q.
    pub psd: f64,
}

/// The process a block models.
#[derive(Debug, Clone, PartialEq)]
pub enum Process {
    /// ẋ = 0 (4.80): one state, no noise channel (`kind = "random_constant"`).
    RandomConstant(RandomConstant),
    /// ẋ = w (4.83–4.86): one state, one noise channel (`kind = "random_walk"`).
    RandomWalk(RandomWalk),
    /// ẋ = −βx + w (4.90): one state, one noise channel (`kind = "gauss_markov"`).
    GaussMarkov1(GaussMarkov1),
    /// ẍ + 2ζω₀ẋ + ω₀²x = w: states [x, ẋ], one noise channel (`kind = "gauss_markov2"`).
    GaussMarkov2(GaussMarkov2),
    /// White noise into the states it drives: no state, one noise channel (`kind = "white"`).
    White(WhiteNoise),
}

impl Process {
    /// The name scenario files use for this kind (`kind = "…"`).
    pub fn kind(&self) -> &'static str {
        match self {
            Process::RandomConstant(_) => "random_constant",
            Process::RandomWalk(_) => "random_walk",
            Process::GaussMarkov1(_) => "gauss_markov",
            Process::GaussMarkov2(_) => "gauss_markov2",
            Process::White(_) => "white",
        }
    }
}

/// How a block's output enters the derivative of another state: ẋ_target += gain · x_block (for a
/// white block: ẋ_target += gain · w).
#[derive(Debug, Clone, PartialEq)]
pub enum Gain {
    /// A constant gain, added to the F entry (for a white block: the G entry) of the coupling,
    /// in (target unit/s) per unit of the block's output, already converted from the file's units.
    Constant(f64),
    /// `scale · profile(t)`: a time-varying F entry (e.g. a(t)·δk). Not allowed for white noise,
    /// whose gain lives in the constant G.
    Varying {
        /// Constant factor of the entry, including the unit conversion between the two states.
        scale: f64,
        /// The time function (e.g. the true acceleration a(t)), evaluated in seconds.
        profile: Profile,
    },
}

/// One coupling of a block into a named state.
#[derive(Debug, Clone, PartialEq)]
pub struct Coupling {
    /// Name of the driven state (a nominal state or another block's state, never the block's own).
    pub target: String,
    /// The factor with which the block's output enters the target's derivative.
    pub gain: Gain,
}

/// A sensor- or measurement-error block, in the units of its own states.
#[derive(Debug, Clone, PartialEq)]
pub struct Block {
    /// Name of the (first) state, or of the noise channel for a white block.
    pub name: String,
    /// Unit of the (first) state ("" when unspecified).
    pub unit: String,
    /// The process the block models, with its parameters in the block's own units.
    pub process: Process,
    /// Initial mean of the (first) state.
    pub mean0: f64,
    /// Name of the block's noise channel (unused by a random constant).
    pub noise_name: String,
    /// Where the block's output enters other states (for a white block: at least one).
    pub drives: Vec<Coupling>,
}

impl Block {
    /// The states this block appends (none for a white block; [x, ẋ] for second order, the
    /// rate named `<name>_rate` in `<unit>/s`).
    pub fn states(&self) -> Vec<StateInfo> {
        let s = |name: &str, unit: &str| StateInfo {
            name: name.to_string(),
            unit: unit.to_string(),
        };
        match &self.process {
            Process::White(_) => vec![],
            Process::GaussMarkov2(_) => vec![
                s(&self.name, &self.unit),
                s(&format!("{}_rate", self.name), &rate_unit(&self.unit)),
            ],
            _ => vec![s(&self.name, &self.unit)],
        }
    }

    /// Number of appended states.
    pub fn n_states(&self) -> usize {
        match &self.process {
            Process::White(_) => 0,
            Process::GaussMarkov2(_) => 2,
            _ => 1,
        }
    }

    /// PSD of the block's noise channel, `None` for a random constant (no channel).
    pub fn psd(&self) -> Option<f64> {
        match &self.process {
            Process::RandomConstant(_) => None,
            Process::RandomWalk(b) => Some(b.psd),
            Process::GaussMarkov1(b) => Some(b.psd),
            Process::GaussMarkov2(b) => Some(b.psd),
            Process::White(b) => Some(b.psd),
        }
    }

    /// Closed-form variance of the block's (first) state at time t when it stands alone, if one
    /// exists: random constant, random walk, first-order GM, and second order started stationary.
    pub fn variance(&self, t_s: f64) -> Option<f64> {
        match &self.process {
            Process::RandomConstant(b) => Some(b.variance(t_s)),
            Process::RandomWalk(b) => Some(b.variance(t_s)),
            Process::GaussMarkov1(b) => Some(b.variance(t_s)),
            Process::GaussMarkov2(b) => {
                let s = b.stationary_covariance();
                (b.p0 == [s[0][0], s[1][1]]).then_some(s[0][0])
            }
            Process::White(_) => None,
        }
    }

    /// (F block, noise gain column, P0 diagonal) in the block's own states.
    fn own_matrices(&self) -> (Vec<Vec<f64>>, Vec<f64>, Vec<f64>) {
        match &self.process {
            Process::RandomConstant(b) => (vec![vec![0.0]], vec![0.0], vec![b.p0]),
            Process::RandomWalk(b) => (vec![vec![0.0]], vec![1.0], vec![b.p0]),
            Process::GaussMarkov1(b) => (vec![vec![-b.beta]], vec![1.0], vec![b.p0]),
            Process::GaussMarkov2(b) => {
                let f = b.f();
                (
                    vec![f[0].to_vec(), f[1].to_vec()],
                    vec![0.0, 1.0],
                    b.p0.to_vec(),
                )
            }
            Process::White(_) => (vec![], vec![], vec![]),
        }
    }

    /// Checks the preconditions of the numbers (the scenario layer reports user-facing keys
    /// first; this guards direct library use). Keys are relative to the block.
    fn check(&self) -> Result<(), InputError> {
        let nonneg = |key: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(InputError::at(
                    key,
                    format!("must be finite and >= 0, got {v}"),
                ))
            }
        };
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(InputError::at(
                    key,
                    format!("must be finite and > 0, got {v}"),
                ))
            }
        };
        if let Some(q) = self.psd() {
            nonneg("psd", q)?;
        }
        match &self.process {
            Process::RandomConstant(b) => nonneg("p0", b.p0)?,
            Process::RandomWalk(b) => nonneg("p0", b.p0)?,
            Process::GaussMarkov1(b) => {
                positive("beta", b.beta)?;
                nonneg("p0", b.p0)?;
            }
            Process::GaussMarkov2(b) => {
                positive("omega0_rad_s", b.omega0)?;
                positive("zeta", b.zeta)?;
                nonneg("p0", b.p0[0])?;
                nonneg("p0", b.p0[1])?;
            }
            Process::White(_) => {
                if self.drives.is_empty() {
                    return Err(InputError::at(
                        "drives",
                        "a white-noise block must drive at least one state",
                    ));
                }
            }
        }
        if !self.mean0.is_finite() {
            return Err(InputError::at("mean0", "must be a finite number"));
        }
        Ok(())
    }
}

/// The unit of the derivative of a state in `unit` (`""` stays unspecified).
pub fn rate_unit(unit: &str) -> String {
    match unit.trim() {
        "" => String::new(),
        "1" => "1/s".into(),
        u if u.contains('/') || u.contains('*') => format!("({u})/s"),
        u => format!("{u}/s"),
    }
}

/// Appends `blocks` to the nominal model (augmentation, 4.70–4.78) and returns the assembled
/// parts. Block states follow the nominal states in block order; block noise channels follow the
/// nominal channels in block order. Existing H columns and B rows are padded with zeros for the
/// new states. Errors carry keys relative to the block list (`blocks[2].drives[0].state`).
pub fn augment(nominal: ModelParts, blocks: &[Block]) -> Result<ModelParts, InputError> {
    let n_nom = nominal.states.len();
    let p_nom = nominal.g.ncols();
    for (key, (r, c), (er, ec)) in [
        ("F", (nominal.f.nrows(), nominal.f.ncols()), (n_nom, n_nom)),
        ("G", (nominal.g.nrows(), p_nom), (n_nom, p_nom)),
        ("Q", (nominal.q.nrows(), nominal.q.ncols()), (p_nom, p_nom)),
        (
            "P0",
            (nominal.p0.nrows(), nominal.p0.ncols()),
            (n_nom, n_nom),
        ),
        ("x0_mean", (nominal.x0_mean.len(), 1), (n_nom, 1)),
    ] {
        if (r, c) != (er, ec) {
            return Err(InputError::at(
                key,
                format!("the nominal model has {n_nom} states: must be {er}×{ec}, got {r}×{c}"),
            ));
        }
    }
    let mut states = nominal.states.clone();
    let mut first_state = Vec::with_capacity(blocks.len());
    for (i, b) in blocks.iter().enumerate() {
        let key = format!("blocks[{i}]");
        b.check().map_err(|e| e.under(&key))?;
        if b.name.trim().is_empty() {
            return Err(InputError::at(format!("{key}.name"), "must not be empty"));
        }
        first_state.push(states.len());
        let mut names: Vec<String> = b.states().into_iter().map(|s| s.name).collect();
        if matches!(b.process, Process::White(_)) {
            // A white block names a noise channel, not a state; it must not shadow a state name
            // either, so that error messages stay unambiguous.
            names.push(b.name.clone());
        }
        for name in names {
            if states.iter().any(|s| s.name == name) {
                return Err(InputError::at(
                    format!("{key}.name"),
                    format!("{name:?} is already the name of a state"),
                ));
            }
        }
        states.extend(b.states());
    }
    let n = states.len();
    let p = p_nom + blocks.iter().filter(|b| b.psd().is_some()).count();

    let mut f = Mat::<f64>::zeros(n, n);
    let mut g = Mat::<f64>::zeros(n, p);
    let mut q = Mat::<f64>::zeros(p, p);
    let mut p0 = Mat::<f64>::zeros(n, n);
    let mut x0 = nominal.x0_mean.clone();
    for i in 0..n_nom {
        for j in 0..n_nom {
            f[(i, j)] = nominal.f[(i, j)];
            p0[(i, j)] = nominal.p0[(i, j)];
        }
        for j in 0..p_nom {
            g[(i, j)] = nominal.g[(i, j)];
        }
    }
    for i in 0..p_nom {
        for j in 0..p_nom {
            q[(i, j)] = nominal.q[(i, j)];
        }
    }
    let mut f_varying = nominal.f_varying.clone();
    let mut noise_names = nominal.noise_names.clone();

    let mut col = p_nom;
    for (i, b) in blocks.iter().enumerate() {
        let key = format!("blocks[{i}]");
        let s0 = first_state[i];
        let (fb, gb, p0b) = b.own_matrices();
        for (r, row) in fb.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                f[(s0 + r, s0 + c)] = *v;
            }
        }
        for (r, v) in p0b.iter().enumerate() {
            p0[(s0 + r, s0 + r)] = *v;
        }
        if b.n_states() > 0 {
            x0.push(b.mean0);
            x0.resize(s0 + b.n_states(), 0.0); // a rate state starts at mean 0
        }
        let noise_col = b.psd().map(|psd| {
            q[(col, col)] = psd;
            for (r, v) in gb.iter().enumerate() {
                g[(s0 + r, col)] = *v;
            }
            noise_names.push(b.noise_name.clone());
            col += 1;
            col - 1
        });
        let own: Vec<usize> = (s0..s0 + b.n_states()).collect();
        for (j, c) in b.drives.iter().enumerate() {
            let ckey = format!("{key}.drives[{j}]");
            let target = states
                .iter()
                .position(|s| s.name == c.target)
                .ok_or_else(|| {
                    InputError::at(
                        format!("{ckey}.state"),
                        format!(
                            "no state named {:?} (states: {})",
                            c.target,
                            states
                                .iter()
                                .map(|s| s.name.as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    )
                })?;
            if own.contains(&target) {
                return Err(InputError::at(
                    format!("{ckey}.state"),
                    "a block cannot drive its own states (that would change its own dynamics)",
                ));
            }
            match (&b.process, &c.gain) {
                (Process::White(_), Gain::Constant(k)) => {
                    let col = noise_col.expect("a white block has a noise channel");
                    g[(target, col)] += *k;
                }
                (Process::White(_), Gain::Varying { .. }) => {
                    return Err(InputError::at(
                        format!("{ckey}.gain"),
                        "white noise enters through the constant G: its gain must be a number",
                    ));
                }
                (_, Gain::Constant(k)) => f[(target, s0)] += *k,
                (_, Gain::Varying { scale, profile }) => f_varying.push(VaryingEntry {
                    row: target,
                    col: s0,
                    scale: *scale,
                    profile: profile.clone(),
                }),
            }
        }
    }

    let h = nominal.h.as_ref().map(|h| pad_cols(h, n));
    let input = nominal.input.clone().map(|mut inp| {
        inp.b = pad_rows(&inp.b, n);
        inp
    });
    Ok(ModelParts {
        states,
        noise_names,
        measurement_names: nominal.measurement_names,
        f,
        f_varying,
        w_varying: nominal.w_varying.clone(),
        g,
        q,
        h,
        r: nominal.r,
        p0,
        x0_mean: x0,
        input,
    })
}

/// `a` with zero columns appended up to `n` columns.
pub(crate) fn pad_cols(a: &Mat<f64>, n: usize) -> Mat<f64> {
    Mat::from_fn(a.nrows(), n.max(a.ncols()), |i, j| {
        if j < a.ncols() { a[(i, j)] } else { 0.0 }
    })
}

/// `a` with zero rows appended up to `n` rows.
pub(crate) fn pad_rows(a: &Mat<f64>, n: usize) -> Mat<f64> {
    Mat::from_fn(n.max(a.nrows()), a.ncols(), |i, j| {
        if i < a.nrows() { a[(i, j)] } else { 0.0 }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::LinearModel;

    fn block(name: &str, process: Process, drives: Vec<Coupling>) -> Block {
        Block {
            name: name.into(),
            unit: "m".into(),
            process,
            mean0: 0.0,
            noise_name: format!("w_{name}"),
            drives,
        }
    }

    fn assert_rows<const C: usize>(a: &Mat<f64>, rows: &[[f64; C]], what: &str) {
        assert_eq!((a.nrows(), a.ncols()), (rows.len(), C), "{what} shape");
        for (i, row) in rows.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert_eq!(a[(i, j)], *v, "{what}[{i}][{j}]");
            }
        }
    }

    fn empty_nominal() -> ModelParts {
        ModelParts::empty()
    }

    #[test]
    fn gauss_markov_closed_forms_are_consistent() {
        let b = GaussMarkov1 {
            beta: 1.0 / 60.0,
            psd: 2.0 / 60.0,
            p0: 0.0,
        };
        assert!((b.stationary_variance() - 1.0).abs() < 1e-15);
        assert_eq!(b.variance(0.0), 0.0);
        // Ṗ = −2βP + Q holds for the closed form (central difference).
        let (t, h) = (37.0, 1e-4);
        let dp = (b.variance(t + h) - b.variance(t - h)) / (2.0 * h);
        assert!((dp - (-2.0 * b.beta * b.variance(t) + b.psd)).abs() < 1e-9);
        // One-step Qd from a stationary start keeps the variance stationary.
        let (phi, qd) = b.phi_qd(1.0);
        assert!((phi * phi * 1.0 + qd - 1.0).abs() < 1e-15);
        // Golden value (gm1_tau60_T1): Qd = 0.0327838995179941.
        assert!((qd - 0.032_783_899_517_994_1).abs() < 1e-16);
        // The PSD integrates to P∞: ∫ Q/(ω²+β²) dω / 2π = Q/(2β).
        let n = 2_000_000;
        let wmax = 2000.0 * b.beta;
        let dw = 2.0 * wmax / n as f64;
        let integral: f64 = (0..n)
            .map(|k| b.spectral_density(-wmax + (k as f64 + 0.5) * dw) * dw)
            .sum::<f64>()
            / std::f64::consts::TAU;
        // The tails beyond ±wmax carry 2·Q/(2π wmax) = 1/(1000π) of P∞·2β/Q... bound it.
        let tail = 2.0 * b.psd / (std::f64::consts::TAU * wmax);
        assert!((integral + tail - 1.0).abs() < 1e-6, "{integral}");
        assert!((b.autocorrelation(-60.0) - (-1.0f64).exp()).abs() < 1e-15);
    }

    #[test]
    fn second_order_stationary_covariance_solves_lyapunov() {
        let b = GaussMarkov2 {
            omega0: 0.1,
            zeta: 0.3,
            psd: 0.004,
            p0: [0.0, 0.0],
        };
        let f = b.f();
        let p = b.stationary_covariance();
        // F P + P Fᵀ + G Q Gᵀ with G = [0, 1]ᵀ.
        for i in 0..2 {
            for j in 0..2 {
                let mut r = 0.0;
                for k in 0..2 {
                    r += f[i][k] * p[k][j] + p[i][k] * f[j][k];
                }
                if i == 1 && j == 1 {
                    r += b.psd;
                }
                assert!(r.abs() < 1e-15, "residual {r} at ({i},{j})");
            }
        }
    }

    #[test]
    fn augment_builds_example_4_18() {
        let mut nominal = empty_nominal();
        nominal.states = vec![
            StateInfo {
                name: "dp".into(),
                unit: "m".into(),
            },
            StateInfo {
                name: "dv".into(),
                unit: "m/s".into(),
            },
        ];
        nominal.f = Mat::from_fn(2, 2, |i, j| if i == 0 && j == 1 { 1.0 } else { 0.0 });
        nominal.g = Mat::zeros(2, 0);
        nominal.p0 = Mat::from_fn(2, 2, |i, j| if i == j { 1.0 } else { 0.0 });
        nominal.x0_mean = vec![0.0, 0.0];
        let accel = Profile::Sinusoid {
            amplitude: 2.0,
            frequency_hz: 0.05,
            phase_rad: 0.0,
            offset: 0.0,
        };
        let to_dv = |gain| {
            vec![Coupling {
                target: "dv".into(),
                gain,
            }]
        };
        let blocks = vec![
            block(
                "nu_a",
                Process::White(WhiteNoise { psd: 6.9e-7 }),
                to_dv(Gain::Constant(1.0)),
            ),
            block(
                "dk",
                Process::RandomConstant(RandomConstant { p0: 2.5e-7 }),
                to_dv(Gain::Varying {
                    scale: 1.0,
                    profile: accel.clone(),
                }),
            ),
            block(
                "db_a",
                Process::RandomWalk(RandomWalk {
                    psd: 9e-10,
                    p0: 4e-4,
                }),
                to_dv(Gain::Constant(1.0)),
            ),
            block(
                "zeta",
                Process::GaussMarkov1(GaussMarkov1 {
                    beta: 1.0 / 60.0,
                    psd: 2.0 * 0.25 / 60.0,
                    p0: 0.25,
                }),
                vec![],
            ),
        ];
        let parts = augment(nominal, &blocks).unwrap();
        let m = LinearModel::new(parts).unwrap();
        assert_eq!(m.state_names(), ["dp", "dv", "dk", "db_a", "zeta"]);
        assert_eq!(m.noise_names(), ["w_nu_a", "w_db_a", "w_zeta"]);
        let t = 3.0;
        let a = accel.eval(t);
        let f_expect = [
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, a, 1.0, 0.0],
            [0.0; 5],
            [0.0; 5],
            [0.0, 0.0, 0.0, 0.0, -1.0 / 60.0],
        ];
        assert_rows(&m.f_at(t), &f_expect, "F");
        let g_expect = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ];
        assert_rows(m.g(), &g_expect, "G");
        assert_eq!(m.p0()[(2, 2)], 2.5e-7);
        assert_eq!(m.q()[(1, 1)], 9e-10);
    }

    #[test]
    fn augment_rejects_bad_couplings() {
        let rw = |drives| {
            block(
                "b",
                Process::RandomWalk(RandomWalk { psd: 1.0, p0: 0.0 }),
                drives,
            )
        };
        let e = augment(
            empty_nominal(),
            &[rw(vec![Coupling {
                target: "nope".into(),
                gain: Gain::Constant(1.0),
            }])],
        )
        .unwrap_err();
        assert_eq!(e.key, "blocks[0].drives[0].state");
        let e = augment(
            empty_nominal(),
            &[rw(vec![Coupling {
                target: "b".into(),
                gain: Gain::Constant(1.0),
            }])],
        )
        .unwrap_err();
        assert_eq!(e.key, "blocks[0].drives[0].state");
        let e = augment(empty_nominal(), &[rw(vec![]), rw(vec![])]).unwrap_err();
        assert_eq!(e.key, "blocks[1].name");
        let bad = block(
            "g",
            Process::GaussMarkov1(GaussMarkov1 {
                beta: -1.0,
                psd: 1.0,
                p0: 0.0,
            }),
            vec![],
        );
        assert_eq!(
            augment(empty_nominal(), &[bad]).unwrap_err().key,
            "blocks[0].beta"
        );
    }

    #[test]
    fn second_order_block_states_and_variance() {
        let gm2 = GaussMarkov2 {
            omega0: 0.1,
            zeta: 1.0,
            psd: 0.004,
            p0: [0.0, 0.0],
        };
        let s = gm2.stationary_covariance();
        let mut b = block("x", Process::GaussMarkov2(gm2.clone()), vec![]);
        assert_eq!(b.variance(1.0), None);
        b.process = Process::GaussMarkov2(GaussMarkov2 {
            p0: [s[0][0], s[1][1]],
            ..gm2
        });
        assert_eq!(b.variance(5.0), Some(s[0][0]));
        let st = b.states();
        assert_eq!(st[1].name, "x_rate");
        assert_eq!(st[1].unit, "m/s");
        assert_eq!(rate_unit("m/s"), "(m/s)/s");
    }
}
