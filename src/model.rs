//! The validated continuous-time model (`docs/models.md` §1, Farrell eqn 4.57) and its time grid.
//!
//! Owns the nouns every later stage consumes: [`LinearModel`] (F(t), G, Q, H, R, μ0, P0, a known
//! input, named states with units), [`Profile`] (a scalar function of time that drives a
//! time-varying F entry or a known input) and [`TimeGrid`] (the step/duration rules of
//! `docs/scenario-format.md` §3.3).
//!
//! A `LinearModel` is built only through [`LinearModel::new`], which checks dimensions,
//! finiteness, symmetry and positive semi-definiteness and reports the offending key; once a
//! value exists nothing downstream re-checks it. This module does no discretization, no
//! sampling and no I/O.

use faer::Mat;

use crate::error::InputError;

/// A named state with its unit (e.g. `dp` in `m`).
#[derive(Debug, Clone, PartialEq)]
pub struct StateInfo {
    /// The state's name, unique within a model (`dp`, `ba_rate`).
    pub name: String,
    /// The unit the state is kept in, as a unit string (`m`, `m/s`, `deg`); `""` for a
    /// unit-less state.
    pub unit: String,
}

/// Many scalar functions of time evaluated together (the entries of an INS block's F(t) and
/// G Q Gᵀ(t) come from one trajectory point): [`Profile::Shared`] entry `index` of them.
pub trait ProfileSource: Send + Sync + std::fmt::Debug {
    /// How many functions.
    fn len(&self) -> usize;
    /// Whether there are none.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// All of them at `t` into `out` (length [`len`](Self::len)).
    fn eval_all(&self, t: f64, out: &mut [f64]);
}

/// Entry `index` of a shared [`ProfileSource`]; the values at the last t asked are kept per
/// thread, so the entries of one step cost one evaluation of the source.
#[derive(Debug, Clone)]
pub struct SharedProfile {
    /// The source.
    pub source: std::sync::Arc<dyn ProfileSource>,
    /// The entry.
    pub index: usize,
}

impl PartialEq for SharedProfile {
    fn eq(&self, other: &Self) -> bool {
        std::sync::Arc::ptr_eq(&self.source, &other.source) && self.index == other.index
    }
}

thread_local! {
    /// (source address, t bits, values) of the last shared evaluation on this thread.
    static SHARED_CACHE: std::cell::RefCell<(usize, u64, Vec<f64>)> =
        const { std::cell::RefCell::new((0, 0, Vec::new())) };
}

impl SharedProfile {
    fn eval(&self, t: f64) -> f64 {
        let key = std::sync::Arc::as_ptr(&self.source) as *const () as usize;
        SHARED_CACHE.with(|c| {
            let mut c = c.borrow_mut();
            if c.0 != key || c.1 != t.to_bits() || c.2.len() != self.source.len() {
                c.2.resize(self.source.len(), 0.0);
                self.source.eval_all(t, &mut c.2);
                c.0 = key;
                c.1 = t.to_bits();
            }
            c.2[self.index]
        })
    }
}

/// A scalar function of time, in the unit of whatever it drives.
#[derive(Debug, Clone, PartialEq)]
pub enum Profile {
    /// `c` for all t.
    Constant(f64),
    /// `offset + amplitude · sin(2π · frequency_hz · t + phase_rad)`.
    Sinusoid {
        /// Amplitude, in the driven quantity's unit.
        amplitude: f64,
        /// Frequency f in Hz (cycles per second, not rad/s).
        frequency_hz: f64,
        /// Phase at t = 0, in radians.
        phase_rad: f64,
        /// Constant added to the sinusoid, in the driven quantity's unit.
        offset: f64,
    },
    /// Piecewise-linear interpolation through `(t_s[i], value[i])`, `t_s` strictly increasing,
    /// held at the end values outside `[t_s[0], t_s[last]]`.
    Table {
        /// Breakpoint times in seconds, strictly increasing, at least one.
        t_s: Vec<f64>,
        /// Values at the breakpoints (same length as `t_s`), in the driven quantity's unit.
        value: Vec<f64>,
    },
    /// One of many functions evaluated together ([`SharedProfile`]).
    Shared(SharedProfile),
}

impl Profile {
    /// Value at time `t` (seconds).
    pub fn eval(&self, t: f64) -> f64 {
        match self {
            Profile::Constant(c) => *c,
            Profile::Sinusoid {
                amplitude,
                frequency_hz,
                phase_rad,
                offset,
            } => offset + amplitude * (std::f64::consts::TAU * frequency_hz * t + phase_rad).sin(),
            Profile::Table { t_s, value } => {
                let last = t_s.len() - 1;
                if t <= t_s[0] {
                    return value[0];
                }
                if t >= t_s[last] {
                    return value[last];
                }
                // First index with t_s[i] > t; t_s[i-1] <= t < t_s[i].
                let i = t_s.partition_point(|&ti| ti <= t);
                let (t0, t1) = (t_s[i - 1], t_s[i]);
                let (v0, v1) = (value[i - 1], value[i]);
                v0 + (v1 - v0) * ((t - t0) / (t1 - t0))
            }
            Profile::Shared(s) => s.eval(t),
        }
    }

    /// Checks finiteness and, for tables, at least one point and strictly increasing times.
    pub fn validate(&self) -> Result<(), InputError> {
        match self {
            Profile::Constant(c) => finite_scalar("value", *c),
            Profile::Sinusoid {
                amplitude,
                frequency_hz,
                phase_rad,
                offset,
            } => {
                finite_scalar("amplitude", *amplitude)?;
                finite_scalar("frequency_hz", *frequency_hz)?;
                finite_scalar("phase_rad", *phase_rad)?;
                finite_scalar("offset", *offset)
            }
            Profile::Shared(s) => {
                if s.index >= s.source.len() {
                    return Err(InputError::at(
                        "index",
                        format!("entry {} of a source of {}", s.index, s.source.len()),
                    ));
                }
                Ok(())
            }
            Profile::Table { t_s, value } => {
                if t_s.is_empty() {
                    return Err(InputError::at("t_s", "a table needs at least one point"));
                }
                if t_s.len() != value.len() {
                    return Err(InputError::at(
                        "value",
                        format!("has {} entries but t_s has {}", value.len(), t_s.len()),
                    ));
                }
                for (i, (&t, &v)) in t_s.iter().zip(value).enumerate() {
                    // The key is formatted only for an error: a table may have millions of rows.
                    if !t.is_finite() {
                        finite_scalar(&format!("t_s[{i}]"), t)?;
                    }
                    if !v.is_finite() {
                        finite_scalar(&format!("value[{i}]"), v)?;
                    }
                    if i > 0 && t <= t_s[i - 1] {
                        return Err(InputError::at(
                            format!("t_s[{i}]"),
                            format!(
                                "times must be strictly increasing, got {t} after {}",
                                t_s[i - 1]
                            ),
                        ));
                    }
                }
                Ok(())
            }
        }
    }
}

/// `F[row][col](t) = F0[row][col] + scale · profile(t)`.
#[derive(Debug, Clone, PartialEq)]
pub struct VaryingEntry {
    /// 0-based row of the entry in F (the state whose derivative it feeds).
    pub row: usize,
    /// 0-based column of the entry in F (the state it multiplies).
    pub col: usize,
    /// Constant factor of the entry, unit conversion between the two states included.
    pub scale: f64,
    /// The time function (seconds in, the profile's unit out), e.g. the true acceleration a(t).
    pub profile: Profile,
}

/// A known deterministic input (`docs/models.md` §5, Farrell section 4.8): ẋ gains `B u(t)`; it
/// moves the mean only.
#[derive(Debug, Clone, PartialEq)]
pub struct KnownInput {
    /// n × l input matrix.
    pub b: Mat<f64>,
    /// One profile per input channel (length l).
    pub u: Vec<Profile>,
    /// Names of the input channels (length l).
    pub names: Vec<String>,
}

/// Where a time-varying F is evaluated within each (sub-)step (`[time] evaluate`,
/// `docs/scenario-format.md` §3.3; accuracy in `docs/models.md` §5).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Evaluate {
    /// F held at F(t_k) over [t_k, t_k + h) — first-order accurate in h.
    Left,
    /// F held at F(t_k + h/2) — second-order accurate in h.
    Midpoint,
}

impl Evaluate {
    /// The scenario-file spelling: `left` or `midpoint`.
    pub fn as_str(&self) -> &'static str {
        match self {
            Evaluate::Left => "left",
            Evaluate::Midpoint => "midpoint",
        }
    }
}

/// The time grid of `docs/scenario-format.md` §3.3: K = round(duration/dt) steps, t_k = k·dt, dt
/// a whole number of ns.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeGrid {
    dt_s: f64,
    dt_ns: u64,
    steps: usize,
    evaluate: Evaluate,
    substeps: usize,
}

/// Most substeps of one step (`[time] substeps`).
pub const MAX_SUBSTEPS: usize = 10_000;

impl TimeGrid {
    /// Validates dt > 0, dt a whole number of nanoseconds, K·dt = duration within 1e-9 relative,
    /// K ≥ 1, substeps ≥ 1. Keys are reported under `time`.
    pub fn new(
        dt_s: f64,
        duration_s: f64,
        evaluate: Evaluate,
        substeps: usize,
    ) -> Result<Self, InputError> {
        if !dt_s.is_finite() || dt_s <= 0.0 {
            return Err(InputError::at(
                "time.dt_s",
                format!("must be > 0, got {dt_s}"),
            ));
        }
        if !duration_s.is_finite() || duration_s <= 0.0 {
            return Err(InputError::at(
                "time.duration_s",
                format!("must be > 0, got {duration_s}"),
            ));
        }
        let ns = dt_s * 1e9;
        let dt_ns = ns.round();
        // Whole nanoseconds up to the rounding of dt_s · 1e9 itself (a few ulps), not to a
        // relative tolerance: 0.1000000005 s is 100 000 000.5 ns, not a whole number.
        if !(1.0..=1e18).contains(&dt_ns)
            || (ns - dt_ns).abs() > 1e-6_f64.max(4.0 * f64::EPSILON * ns)
        {
            return Err(InputError::at(
                "time.dt_s",
                format!("must be a whole number of nanoseconds, got {dt_s} s"),
            ));
        }
        let k = (duration_s / dt_s).round();
        if k < 1.0 {
            return Err(InputError::at(
                "time.duration_s",
                format!("must be at least one step (dt_s = {dt_s}), got {duration_s}"),
            ));
        }
        if k > 1e9 {
            return Err(InputError::at(
                "time.duration_s",
                format!("{k} steps is more than the supported 1e9"),
            ));
        }
        if (k * dt_s - duration_s).abs() > 1e-9 * duration_s {
            return Err(InputError::at(
                "time.duration_s",
                format!(
                    "must be a whole number of steps of dt_s = {dt_s}: {duration_s} / {dt_s} = {}",
                    duration_s / dt_s
                ),
            ));
        }
        if substeps == 0 {
            return Err(InputError::at("time.substeps", "must be >= 1, got 0"));
        }
        if substeps > MAX_SUBSTEPS {
            return Err(InputError::at(
                "time.substeps",
                format!(
                    "{substeps} substeps is more than the supported {MAX_SUBSTEPS} (each step \
                     evaluates F(t) and G Q Gᵀ that many times)"
                ),
            ));
        }
        if (substeps as f64) * k > 1e10 {
            return Err(InputError::at(
                "time.substeps",
                format!(
                    "{substeps} substeps × {k} steps = {:e} sub-steps is more than the supported \
                     1e10",
                    substeps as f64 * k
                ),
            ));
        }
        Ok(TimeGrid {
            dt_s,
            dt_ns: dt_ns as u64,
            steps: k as usize,
            evaluate,
            substeps,
        })
    }

    /// The step dt in seconds, as given.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }
    /// The step dt in whole nanoseconds (dt_s · 1e9, rounded; the log's time unit).
    pub fn dt_ns(&self) -> u64 {
        self.dt_ns
    }
    /// Number of steps K; epochs are 0..=K.
    pub fn steps(&self) -> usize {
        self.steps
    }
    /// Where a time-varying F (and a known input) is held within each sub-step.
    pub fn evaluate(&self) -> Evaluate {
        self.evaluate
    }
    /// Number m ≥ 1 of sub-steps of length dt/m over which a time-varying F and a known input
    /// are held and chained (an LTI model without input is unaffected).
    pub fn substeps(&self) -> usize {
        self.substeps
    }
    /// t_k = k·dt (seconds).
    pub fn time(&self, k: usize) -> f64 {
        k as f64 * self.dt_s
    }
    /// log_time of epoch k: k·dt_ns exactly.
    pub fn time_ns(&self, k: usize) -> u64 {
        k as u64 * self.dt_ns
    }
    /// Simulated duration K·dt in seconds (the time of the last epoch).
    pub fn duration_s(&self) -> f64 {
        self.time(self.steps)
    }
    /// The same grid with another number of steps (for `--duration` overrides).
    pub fn with_duration(&self, duration_s: f64) -> Result<Self, InputError> {
        TimeGrid::new(self.dt_s, duration_s, self.evaluate, self.substeps)
    }
}

/// The unvalidated parts of a model; [`LinearModel::new`] checks them.
#[derive(Debug, Clone)]
pub struct ModelParts {
    /// Named states with units, in model order (length n).
    pub states: Vec<StateInfo>,
    /// Names of the process-noise channels (length p = columns of G).
    pub noise_names: Vec<String>,
    /// Names of the measurement channels (length m = rows of H), empty without a measurement.
    pub measurement_names: Vec<String>,
    /// F0, n × n (the time-independent part of F).
    pub f: Mat<f64>,
    /// Time-varying entries added to F0.
    pub f_varying: Vec<VaryingEntry>,
    /// Time-varying entries added to W = G Q Gᵀ (a noise input that turns with the attitude,
    /// `docs/ins.md`): entries with row ≤ col, mirrored below the diagonal; W(t) must stay
    /// positive semi-definite (the discretization checks every Qd it makes).
    pub w_varying: Vec<VaryingEntry>,
    /// n × p.
    pub g: Mat<f64>,
    /// p × p PSD of w (two-sided, (unit)²·s).
    pub q: Mat<f64>,
    /// m × n, or None without a measurement model.
    pub h: Option<Mat<f64>>,
    /// m × m measurement-noise covariance; required with `h`.
    pub r: Option<Mat<f64>>,
    /// n × n initial covariance.
    pub p0: Mat<f64>,
    /// Initial mean (length n).
    pub x0_mean: Vec<f64>,
    /// The known deterministic input B u(t), `None` without one.
    pub input: Option<KnownInput>,
}

impl ModelParts {
    /// A model with no states (what blocks are appended to).
    pub fn empty() -> Self {
        ModelParts {
            states: vec![],
            noise_names: vec![],
            measurement_names: vec![],
            f: Mat::zeros(0, 0),
            f_varying: vec![],
            w_varying: vec![],
            g: Mat::zeros(0, 0),
            q: Mat::zeros(0, 0),
            h: None,
            r: None,
            p0: Mat::zeros(0, 0),
            x0_mean: vec![],
            input: None,
        }
    }

    /// Appends `other`'s states and noise channels after this model's, block-diagonally: F, G,
    /// Q and P0 gain `other`'s blocks, its varying entries move by this model's state count.
    /// Neither part may have a measurement or a known input yet (they are added to the assembled
    /// model); an error names `other`'s state that is already a state here.
    pub fn append(mut self, other: ModelParts) -> Result<ModelParts, InputError> {
        debug_assert!(self.h.is_none() && other.h.is_none());
        debug_assert!(self.input.is_none() && other.input.is_none());
        if let Some(s) = other
            .states
            .iter()
            .find(|s| self.states.iter().any(|t| t.name == s.name))
        {
            return Err(InputError::at(
                "states",
                format!("{:?} is already the name of a state", s.name),
            ));
        }
        let n1 = self.states.len();
        let (n2, p2) = (other.states.len(), other.g.ncols());
        let diag = |a: &Mat<f64>, b: &Mat<f64>| {
            let mut m = Mat::<f64>::zeros(a.nrows() + b.nrows(), a.ncols() + b.ncols());
            for j in 0..a.ncols() {
                for i in 0..a.nrows() {
                    m[(i, j)] = a[(i, j)];
                }
            }
            for j in 0..b.ncols() {
                for i in 0..b.nrows() {
                    m[(a.nrows() + i, a.ncols() + j)] = b[(i, j)];
                }
            }
            m
        };
        debug_assert_eq!((self.g.nrows(), other.g.nrows()), (n1, n2));
        debug_assert_eq!((other.q.nrows(), other.q.ncols()), (p2, p2));
        self.f = diag(&self.f, &other.f);
        self.g = diag(&self.g, &other.g);
        self.q = diag(&self.q, &other.q);
        self.p0 = diag(&self.p0, &other.p0);
        self.states.extend(other.states);
        self.noise_names.extend(other.noise_names);
        self.x0_mean.extend(other.x0_mean);
        let shift = |mut e: VaryingEntry| {
            e.row += n1;
            e.col += n1;
            e
        };
        self.f_varying
            .extend(other.f_varying.into_iter().map(shift));
        self.w_varying
            .extend(other.w_varying.into_iter().map(shift));
        Ok(self)
    }
}

/// A validated continuous-time linear Gauss–Markov model, ẋ = F(t)x + Gw + Bu, y = Hx + v.
#[derive(Debug, Clone)]
pub struct LinearModel {
    parts: ModelParts,
}

impl LinearModel {
    /// Validates and builds. Errors name the key under `model` (e.g. `model.Q`).
    pub fn new(mut parts: ModelParts) -> Result<Self, InputError> {
        let n = parts.states.len();
        if n == 0 {
            return Err(InputError::at("model.states", "needs at least one state"));
        }
        for (i, s) in parts.states.iter().enumerate() {
            if s.name.trim().is_empty() {
                return Err(InputError::at(
                    format!("model.states[{i}]"),
                    "empty state name",
                ));
            }
            if parts.states[..i].iter().any(|o| o.name == s.name) {
                return Err(InputError::at(
                    format!("model.states[{i}]"),
                    format!("duplicate state name {:?}", s.name),
                ));
            }
        }
        check_shape("model.F", &parts.f, n, n)?;
        check_finite("model.F", &parts.f)?;
        let p = parts.g.ncols();
        check_shape("model.G", &parts.g, n, p)?;
        check_finite("model.G", &parts.g)?;
        check_shape("model.Q", &parts.q, p, p)?;
        check_sym_psd("model.Q", &mut parts.q)?;
        if parts.noise_names.len() != p {
            return Err(InputError::at(
                "model.noise",
                format!(
                    "{} noise names for {p} noise channels",
                    parts.noise_names.len()
                ),
            ));
        }
        check_names("model.noise", "noise channel", &parts.noise_names)?;
        check_names("model.H", "measurement", &parts.measurement_names)?;
        check_shape("model.P0", &parts.p0, n, n)?;
        check_sym_psd("model.P0", &mut parts.p0)?;
        if parts.x0_mean.len() != n {
            return Err(InputError::at(
                "model.x0_mean",
                format!(
                    "has {} entries, expected {n} (one per state)",
                    parts.x0_mean.len()
                ),
            ));
        }
        for (i, v) in parts.x0_mean.iter().enumerate() {
            finite_scalar(&format!("model.x0_mean[{i}]"), *v)?;
        }
        match (&parts.h, &mut parts.r) {
            (None, None) => {
                if !parts.measurement_names.is_empty() {
                    return Err(InputError::at("model.H", "measurement names without H"));
                }
            }
            (Some(_), None) => {
                return Err(InputError::at("model.R", "H is given but R is missing"));
            }
            (None, Some(_)) => {
                return Err(InputError::at("model.H", "R is given but H is missing"));
            }
            (Some(h), Some(r)) => {
                let m = h.nrows();
                if m == 0 {
                    return Err(InputError::at("model.H", "needs at least one row"));
                }
                check_shape("model.H", h, m, n)?;
                check_finite("model.H", h)?;
                check_shape("model.R", r, m, m)?;
                check_sym_psd("model.R", r)?;
                if parts.measurement_names.len() != m {
                    return Err(InputError::at(
                        "model.H",
                        format!(
                            "{} measurement names for {m} rows of H",
                            parts.measurement_names.len()
                        ),
                    ));
                }
            }
        }
        for (i, e) in parts.w_varying.iter().enumerate() {
            let key = format!("model.W_varying[{i}]");
            if e.row >= n || e.col >= n || e.row > e.col {
                return Err(InputError::at(
                    key,
                    format!(
                        "entry ({}, {}) is not in the upper triangle of the {n}×{n} W",
                        e.row, e.col
                    ),
                ));
            }
            finite_scalar(&format!("{key}.scale"), e.scale)?;
            e.profile
                .validate()
                .map_err(|err| err.under(&format!("{key}.profile")))?;
        }
        for (i, e) in parts.f_varying.iter().enumerate() {
            let key = format!("model.F_varying[{i}]");
            if e.row >= n || e.col >= n {
                return Err(InputError::at(
                    key,
                    format!("entry ({}, {}) is outside the {n}×{n} F", e.row, e.col),
                ));
            }
            finite_scalar(&format!("{key}.scale"), e.scale)?;
            e.profile
                .validate()
                .map_err(|err| err.under(&format!("{key}.profile")))?;
        }
        if let Some(inp) = &parts.input {
            let l = inp.b.ncols();
            check_shape("model.input.B", &inp.b, n, l)?;
            check_finite("model.input.B", &inp.b)?;
            if inp.u.len() != l || inp.names.len() != l {
                return Err(InputError::at(
                    "model.input.u",
                    format!(
                        "{} profiles and {} names for {l} input columns",
                        inp.u.len(),
                        inp.names.len()
                    ),
                ));
            }
            for (i, u) in inp.u.iter().enumerate() {
                u.validate()
                    .map_err(|err| err.under(&format!("model.input.u[{i}]")))?;
            }
            check_names("model.input.names", "input", &inp.names)?;
        }
        Ok(LinearModel { parts })
    }

    /// Number of states n.
    pub fn n(&self) -> usize {
        self.parts.states.len()
    }
    /// Number of process-noise channels p.
    pub fn p(&self) -> usize {
        self.parts.g.ncols()
    }
    /// Number of measurement channels m (0 without a measurement model).
    pub fn m(&self) -> usize {
        self.parts.h.as_ref().map_or(0, |h| h.nrows())
    }
    /// The named states with their units, in model order (length n).
    pub fn states(&self) -> &[StateInfo] {
        &self.parts.states
    }
    /// The state names alone, in model order.
    pub fn state_names(&self) -> Vec<String> {
        self.parts.states.iter().map(|s| s.name.clone()).collect()
    }
    /// Names of the process-noise channels, one per column of G (length p).
    pub fn noise_names(&self) -> &[String] {
        &self.parts.noise_names
    }
    /// Names of the measurement channels, one per row of H (empty without a measurement model).
    pub fn measurement_names(&self) -> &[String] {
        &self.parts.measurement_names
    }
    /// F0, the time-independent part of F.
    pub fn f0(&self) -> &Mat<f64> {
        &self.parts.f
    }
    /// The time-varying entries added to F0 (empty for an LTI model).
    pub fn f_varying(&self) -> &[VaryingEntry] {
        &self.parts.f_varying
    }
    /// Whether F or W = G Q Gᵀ depends on t (at least one varying entry); H and R never do.
    pub fn is_time_varying(&self) -> bool {
        !self.parts.f_varying.is_empty() || !self.parts.w_varying.is_empty()
    }
    /// The time-varying entries added to W = G Q Gᵀ (row ≤ col, mirrored; empty unless the
    /// noise input varies).
    pub fn w_varying(&self) -> &[VaryingEntry] {
        &self.parts.w_varying
    }
    /// W(t) = G Q Gᵀ + the varying entries (mirrored).
    pub fn w_at(&self, t: f64) -> Mat<f64> {
        let mut w = self.gqgt();
        for e in &self.parts.w_varying {
            let v = e.scale * e.profile.eval(t);
            w[(e.row, e.col)] += v;
            if e.row != e.col {
                w[(e.col, e.row)] += v;
            }
        }
        w
    }
    /// F(t) = F0 + Σ scale·profile(t) at the varying entries.
    pub fn f_at(&self, t: f64) -> Mat<f64> {
        let mut f = self.parts.f.clone();
        for e in &self.parts.f_varying {
            f[(e.row, e.col)] += e.scale * e.profile.eval(t);
        }
        f
    }
    /// Noise input matrix G, n × p (constant).
    pub fn g(&self) -> &Mat<f64> {
        &self.parts.g
    }
    /// Q, p × p: the two-sided PSD of the process noise w, (unit)²·s; symmetric positive
    /// semi-definite (symmetrized on construction).
    pub fn q(&self) -> &Mat<f64> {
        &self.parts.q
    }
    /// G Q Gᵀ (symmetrized).
    pub fn gqgt(&self) -> Mat<f64> {
        let w = &self.parts.g * &self.parts.q * self.parts.g.transpose();
        symmetrized(&w)
    }
    /// Measurement matrix H, m × n, `None` without a measurement model.
    pub fn h(&self) -> Option<&Mat<f64>> {
        self.parts.h.as_ref()
    }
    /// Measurement-noise covariance R, m × m, per measurement epoch (a covariance, not a PSD), in
    /// the measurement units squared; `None` without a measurement model.
    pub fn r(&self) -> Option<&Mat<f64>> {
        self.parts.r.as_ref()
    }
    /// Initial covariance P0 of x(0), n × n, in the state units (symmetric positive
    /// semi-definite).
    pub fn p0(&self) -> &Mat<f64> {
        &self.parts.p0
    }
    /// Initial mean μ0 of x(0) (length n), in the state units.
    pub fn x0_mean(&self) -> &[f64] {
        &self.parts.x0_mean
    }
    /// The known input B u(t), `None` without one.
    pub fn input(&self) -> Option<&KnownInput> {
        self.parts.input.as_ref()
    }
    /// u(t), empty without a known input.
    pub fn u_at(&self, t: f64) -> Vec<f64> {
        self.parts
            .input
            .as_ref()
            .map_or_else(Vec::new, |inp| inp.u.iter().map(|p| p.eval(t)).collect())
    }
    /// The validated parts (to inspect every matrix, or to edit a copy via
    /// [`with_parts`](Self::with_parts)).
    pub fn parts(&self) -> &ModelParts {
        &self.parts
    }
    /// Replace P0 and re-validate (used by mutations and tests).
    pub fn with_parts(&self, edit: impl FnOnce(&mut ModelParts)) -> Result<Self, InputError> {
        let mut parts = self.parts.clone();
        edit(&mut parts);
        LinearModel::new(parts)
    }
}

/// (A + Aᵀ)/2.
pub fn symmetrized(a: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(a.nrows(), a.ncols(), |i, j| 0.5 * (a[(i, j)] + a[(j, i)]))
}

/// Largest magnitude of any number of a model (a mean, a σ, an entry of F, G, Q, H, R, P0, an
/// input): its square — a variance, a second moment — must still be a double, so nothing built
/// from finite input overflows to ±∞ in the moments (`docs/scenario-format.md`, resource limits).
pub const MAX_MAGNITUDE: f64 = 1e150;

/// `v` finite and at most [`MAX_MAGNITUDE`] in magnitude, or the error at `key`.
///
/// # Errors
/// A NaN, an infinity or a magnitude above the bound.
pub fn check_magnitude(key: &str, v: f64) -> Result<(), InputError> {
    if !v.is_finite() {
        return Err(InputError::at(
            key,
            format!("must be a finite number, got {v}"),
        ));
    }
    if v.abs() > MAX_MAGNITUDE {
        return Err(InputError::at(
            key,
            format!(
                "{v:e} is beyond the supported magnitude 1e150 (its square, a variance or a \
                 second moment, must be a finite double)"
            ),
        ));
    }
    Ok(())
}

/// No empty name and no name twice among `names` (the noise channels, the measurements, the
/// inputs: each names a log field or a column).
fn check_names(key: &str, what: &str, names: &[String]) -> Result<(), InputError> {
    for (i, name) in names.iter().enumerate() {
        if name.trim().is_empty() {
            return Err(InputError::at(
                format!("{key}[{i}]"),
                format!("empty {what} name"),
            ));
        }
        if let Some(j) = names[..i].iter().position(|o| o == name) {
            return Err(InputError::at(
                format!("{key}[{i}]"),
                format!("duplicate {what} name {name:?} (also #{j})"),
            ));
        }
    }
    Ok(())
}

fn finite_scalar(key: &str, v: f64) -> Result<(), InputError> {
    check_magnitude(key, v)
}

fn check_shape(key: &str, a: &Mat<f64>, rows: usize, cols: usize) -> Result<(), InputError> {
    if a.nrows() != rows || a.ncols() != cols {
        return Err(InputError::at(
            key,
            format!("must be {rows}×{cols}, got {}×{}", a.nrows(), a.ncols()),
        ));
    }
    Ok(())
}

fn check_finite(key: &str, a: &Mat<f64>) -> Result<(), InputError> {
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            check_magnitude(&format!("{key}[{i}][{j}]"), a[(i, j)])?;
        }
    }
    Ok(())
}

/// Checks that `a` is finite, symmetric (to 1e-12 relative) and positive semi-definite (smallest
/// eigenvalue ≥ −1e-12·largest), then makes it exactly symmetric.
pub(crate) fn check_sym_psd(key: &str, a: &mut Mat<f64>) -> Result<(), InputError> {
    check_finite(key, a)?;
    let n = a.nrows();
    for i in 0..n {
        if a[(i, i)] < 0.0 {
            return Err(InputError::at(
                format!("{key}[{i}][{i}]"),
                format!("a variance or PSD must be >= 0, got {}", a[(i, i)]),
            ));
        }
    }
    for i in 0..n {
        for j in 0..i {
            let (x, y) = (a[(i, j)], a[(j, i)]);
            let scale = (a[(i, i)] * a[(j, j)]).sqrt().max(x.abs()).max(y.abs());
            if (x - y).abs() > 1e-12 * scale {
                return Err(InputError::at(
                    format!("{key}[{i}][{j}]"),
                    format!("must be symmetric: [{i}][{j}] = {x} but [{j}][{i}] = {y}"),
                ));
            }
        }
    }
    *a = symmetrized(a);
    if n == 0 {
        return Ok(());
    }
    // Correlation-scale before the eigenvalue test so badly scaled covariances (1e6 m² next to
    // 1e-6 rad²) are judged by their correlation structure, not by their units.
    let d: Vec<f64> = (0..n)
        .map(|i| {
            if a[(i, i)] > 0.0 {
                a[(i, i)].sqrt()
            } else {
                1.0
            }
        })
        .collect();
    for i in 0..n {
        for j in 0..n {
            if a[(i, i)] == 0.0 && a[(i, j)] != 0.0 {
                return Err(InputError::at(
                    format!("{key}[{i}][{j}]"),
                    format!(
                        "is not positive semi-definite: row {i} has zero variance but a nonzero covariance {}",
                        a[(i, j)]
                    ),
                ));
            }
        }
    }
    let c = Mat::from_fn(n, n, |i, j| a[(i, j)] / (d[i] * d[j]));
    let ev = c
        .self_adjoint_eigenvalues(faer::Side::Lower)
        .map_err(|_| InputError::at(key, "eigenvalue computation failed"))?;
    let max = ev.iter().cloned().fold(0.0_f64, f64::max);
    let min = ev.iter().cloned().fold(f64::INFINITY, f64::min);
    if min < -1e-10 * max.max(1.0) {
        return Err(InputError::at(
            key,
            format!(
                "must be positive semi-definite: its correlation matrix has eigenvalue {min:.3e}"
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_profile_interpolates_and_holds() {
        let p = Profile::Table {
            t_s: vec![0.0, 1.0, 3.0],
            value: vec![0.0, 2.0, 0.0],
        };
        assert_eq!(p.eval(-1.0), 0.0);
        assert_eq!(p.eval(0.5), 1.0);
        assert_eq!(p.eval(1.0), 2.0);
        assert_eq!(p.eval(2.0), 1.0);
        assert_eq!(p.eval(10.0), 0.0);
    }

    #[test]
    fn time_grid_rules() {
        let g = TimeGrid::new(0.01, 100.0, Evaluate::Left, 1).unwrap();
        assert_eq!(g.steps(), 10_000);
        assert_eq!(g.dt_ns(), 10_000_000);
        assert_eq!(g.time_ns(3), 30_000_000);
        assert!(TimeGrid::new(0.3, 1.0, Evaluate::Left, 1).is_err());
        assert!(TimeGrid::new(0.0, 1.0, Evaluate::Left, 1).is_err());
        assert!(TimeGrid::new(1e-10, 1.0, Evaluate::Left, 1).is_err());
        let e = TimeGrid::new(-1.0, 1.0, Evaluate::Left, 1).unwrap_err();
        assert_eq!(e.key, "time.dt_s");
    }

    #[test]
    fn psd_check_is_scale_free_and_catches_indefinite() {
        let mut ok = Mat::from_fn(2, 2, |i, j| [[1e6, 0.5], [0.5, 1e-6]][i][j]);
        assert!(check_sym_psd("P0", &mut ok).is_ok());
        let mut bad = Mat::from_fn(2, 2, |i, j| [[1.0, 2.0], [2.0, 1.0]][i][j]);
        assert!(check_sym_psd("P0", &mut bad).is_err());
        let mut asym = Mat::from_fn(2, 2, |i, j| [[1.0, 0.1], [0.2, 1.0]][i][j]);
        assert_eq!(check_sym_psd("P0", &mut asym).unwrap_err().key, "P0[1][0]");
    }
}
