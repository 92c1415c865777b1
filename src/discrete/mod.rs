//! Exact discretization of a [`LinearModel`] on a [`TimeGrid`] (`docs/models.md` §2–§5, Farrell
//! 4.103–4.119).
//!
//! Owns Φ_k, Qd_k, the sampling factor L_k (L Lᵀ = Qd_k) and the known-input increment Γ_k u_k
//! of every step, the *same* matrices for the analytic propagator and the simulator. No sampling
//! and no I/O here.
//!
//! ```text
//! structure    which entries of Φ, Qd, Γ, P can be nonzero (graph reachability), the masks
//! exact        one step with constant F: expm, series + doubling, Van Loan, Γ; audit forms
//! short_step   the short steps of time-varying models: series in a sparse F, squarings
//! segment      Discretizer: the steps k0 … k1 − 1 on demand, in parallel, as a Segment
//! ```
//!
//! A long run asks the [`Discretizer`] for one [`Segment`] of steps at a time and keeps nothing
//! else; [`DiscreteModel`] holds every step of a (short) run in memory, for the analytic command,
//! the tests and code that wants random access.
//!
//! # Algorithm
//! Per step of length T (or per sub-step h = T/m of a time-varying model, F held at the left
//! end or midpoint of the sub-step and the sub-steps chained by Φ ← Φ_i Φ, Qd ← Φ_i Qd Φ_iᵀ + Qd_i,
//! Farrell 4.107):
//! - Φ = e^{FT} from [`expm`](crate::linalg::expm) directly (never from the Van Loan block).
//! - Qd = ∫₀ᵀ e^{Fs} W e^{Fᵀs} ds with W = G Q Gᵀ (4.110), by one of three exact paths:
//!   [`doubling_qd`] (balanced power series on T/2ˢ, then s doublings
//!   Qd ← Qd + Φ_h Qd Φ_hᵀ with Φ_h from expm at each level), [`van_loan_qd`] (4.113–4.116),
//!   and for the short steps of time-varying models the sparse series of `short_step`.
//!   [`exact_qd`] picks between the first two; see its documentation and `docs/models.md` for
//!   the measured reasons.
//! - [`taylor_qd`] (4.119, terms to T⁴) and [`first_order_qd`] (GQGᵀT, 4.111) for the audit.
//! - Γ = ∫₀ᵀ e^{Fs} ds B from an augmented exponential ([`input_gamma`]), or from the short-step
//!   series.
//! - Structural zeros are exact: [`Structure`] computes by graph reachability which entries of
//!   Φ, Qd, Γ and P can be nonzero, and everything else is set to exactly 0.
//! - L_k = [`psd_factor`](crate::linalg::psd_factor)(Qd_k) for an LTI model,
//!   [`cholesky_semidefinite`](crate::linalg::cholesky_semidefinite)(Qd_k) for the steps of a
//!   time-varying one.

mod exact;
mod segment;
mod short_step;
mod structure;

use faer::Mat;

pub use exact::{
    ExactChoice, doubling_qd, exact_qd, first_order_qd, input_gamma, taylor_qd, van_loan_qd,
};
pub use segment::{Discretizer, Segment, SegmentReport, StepData, StepRef};
pub use structure::Structure;

/// ∫₀ᵀ e^{Fs} W e^{Fᵀs} ds by the exact path (balanced series and doublings), with the number of
/// doublings: for the steady state of a stable model at a T long against its slowest mode.
pub(crate) fn steady_state_integral(
    f: &crate::linalg::Dense,
    w: &crate::linalg::Dense,
    t: f64,
) -> (crate::linalg::Dense, u32) {
    exact::doubling_dense(f, w, t)
}

use crate::error::NumericalError;
use crate::model::{LinearModel, TimeGrid};

/// How Qd is computed (`--qd`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QdMethod {
    /// Van Loan, or the robust doubling path when the step is stiff or long (chosen automatically).
    Exact,
    /// Taylor series to 4th order in T (4.119): audit only.
    Taylor,
    /// Qd ≈ G Q Gᵀ T (4.111): audit only.
    FirstOrder,
}

impl QdMethod {
    /// `exact`, `taylor` or `first-order` (the `--qd` spelling).
    pub fn as_str(&self) -> &'static str {
        match self {
            QdMethod::Exact => "exact",
            QdMethod::Taylor => "taylor",
            QdMethod::FirstOrder => "first-order",
        }
    }
    /// The method a `--qd` value names (`first_order` accepted too).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "exact" => Some(QdMethod::Exact),
            "taylor" => Some(QdMethod::Taylor),
            "first-order" | "first_order" => Some(QdMethod::FirstOrder),
            _ => None,
        }
    }
}

/// The algorithm the exact path actually used (reported to the user and logged as `qd_method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExactPath {
    /// Van Loan's block exponential (4.113–4.116).
    VanLoan,
    /// Taylor on T/2^levels then doubling with Φ from expm at each level.
    Doubling {
        /// The number of doublings.
        levels: u32,
    },
    /// The short-step series in a sparse F of a time-varying model, then `squarings`
    /// squarings (`docs/models.md` §2.3).
    ShortStep {
        /// The number of squarings.
        squarings: u32,
    },
}

impl ExactPath {
    /// The path in words, as the report prints it.
    pub fn describe(&self) -> String {
        match self {
            ExactPath::VanLoan => "Van Loan".to_string(),
            ExactPath::Doubling { levels: 0 } => "series".to_string(),
            ExactPath::Doubling { levels: 1 } => "series + 1 doubling".to_string(),
            ExactPath::Doubling { levels } => format!("series + {levels} doublings"),
            ExactPath::ShortStep { squarings: 0 } => "short-step series".to_string(),
            ExactPath::ShortStep { squarings: 1 } => "short-step series + 1 squaring".to_string(),
            ExactPath::ShortStep { squarings } => {
                format!("short-step series + {squarings} squarings")
            }
        }
    }
}

/// Matrices of one step k → k+1.
#[derive(Debug, Clone)]
pub struct Step {
    /// Φ_k.
    pub phi: Mat<f64>,
    /// Qd_k (exactly symmetric).
    pub qd: Mat<f64>,
    /// n × n factor with L Lᵀ = Qd (zero columns where Qd is rank deficient).
    pub factor: Mat<f64>,
}

/// What was done, for reports and logs.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscretizationReport {
    /// The method asked for.
    pub method: QdMethod,
    /// Paths used by the exact method over the steps (e.g. Van Loan for all).
    pub paths: Vec<ExactPath>,
    /// A one-line human description, e.g. "exact (Van Loan), 1 substep, F at left end".
    pub description: String,
}

/// Φ_k, Qd_k, L_k and Γ_k u_k for every step of a grid.
#[derive(Debug, Clone)]
pub struct DiscreteModel {
    n: usize,
    n_steps: usize,
    /// One entry when the model is LTI (shared by every step), else one per step.
    steps: Vec<Step>,
    /// Γ_k u_k per step when there is a known input.
    input: Option<Vec<Vec<f64>>>,
    report: DiscretizationReport,
}

impl DiscreteModel {
    /// Discretizes `model` on `grid` with `method`.
    ///
    /// An LTI model gets one [`Step`] shared by all steps (sub-steps do not change an exact LTI
    /// step; they only refine how a known input is sampled). A time-varying model gets one step
    /// per grid step, each the chain of `grid.substeps()` sub-steps with F held at
    /// `grid.evaluate()`. A known input u is sampled at the same points (the left end or the
    /// midpoint of each sub-step) and held over the sub-step (zero-order hold). The report lists
    /// each distinct exact path once, in order of first use.
    ///
    /// # Errors
    /// A non-finite Φ or Qd (the model grows by more than ~e^709 over a step), or a Qd that is
    /// significantly indefinite (only possible with the audit methods' truncated series — the
    /// exact paths sum positive semi-definite terms).
    pub fn new(
        model: &LinearModel,
        grid: &TimeGrid,
        method: QdMethod,
    ) -> Result<Self, NumericalError> {
        let d = Discretizer::new(model, grid, method)?;
        let (seg, done) = d.segment(0, grid.steps())?;
        let to_mat = |n: usize, v: &[f64]| Mat::from_fn(n, n, |i, j| v[i * n + j]);
        let n = d.n();
        let steps = match d.lti_step() {
            Some(s) => vec![Step {
                phi: to_mat(n, &s.phi),
                qd: to_mat(n, &s.qd),
                factor: to_mat(n, &s.factor),
            }],
            None => (0..grid.steps())
                .map(|k| {
                    let s = seg.step(k);
                    Step {
                        phi: to_mat(n, s.phi),
                        qd: to_mat(n, s.qd),
                        factor: to_mat(n, s.factor),
                    }
                })
                .collect(),
        };
        let input = model.input().map(|_| {
            (0..grid.steps())
                .map(|k| seg.step(k).input.expect("an input per step").to_vec())
                .collect()
        });
        Ok(DiscreteModel {
            n,
            n_steps: grid.steps(),
            steps,
            input,
            report: d.report(Some(&done)),
        })
    }

    /// The steps k0 … k1 − 1 as a [`Segment`] (copied), so code written for the streamed
    /// discretization runs on a discrete model held in memory too.
    pub fn segment(&self, k0: usize, k1: usize) -> Segment {
        assert!(
            k0 <= k1 && k1 <= self.n_steps,
            "segment {k0}..{k1} is out of range"
        );
        let n = self.n;
        let row_major = |a: &Mat<f64>| {
            let mut v = Vec::with_capacity(n * n);
            for i in 0..n {
                for j in 0..n {
                    v.push(a[(i, j)]);
                }
            }
            v
        };
        let data = |s: &Step| StepData {
            phi: row_major(&s.phi),
            qd: row_major(&s.qd),
            factor: row_major(&s.factor),
        };
        let input = self
            .input
            .as_ref()
            .map(|g| g[k0..k1].iter().flatten().copied().collect());
        if self.is_constant() {
            let lti = std::sync::Arc::new(data(&self.steps[0]));
            return Segment::from_parts(
                k0,
                k1 - k0,
                n,
                Some(lti),
                (Vec::new(), Vec::new(), Vec::new()),
                input,
            );
        }
        let (mut phi, mut qd, mut factor) = (Vec::new(), Vec::new(), Vec::new());
        for s in &self.steps[k0..k1] {
            let d = data(s);
            phi.extend(d.phi);
            qd.extend(d.qd);
            factor.extend(d.factor);
        }
        Segment::from_parts(k0, k1 - k0, n, None, (phi, qd, factor), input)
    }

    /// Assembles a discrete model from given matrices (tests and mutations). `steps` has one
    /// entry (LTI) or `n_steps` entries.
    pub fn from_parts(
        n_steps: usize,
        steps: Vec<Step>,
        input: Option<Vec<Vec<f64>>>,
        report: DiscretizationReport,
    ) -> Self {
        assert!(!steps.is_empty() && (steps.len() == 1 || steps.len() == n_steps));
        let n = steps[0].phi.nrows();
        DiscreteModel {
            n,
            n_steps,
            steps,
            input,
            report,
        }
    }

    /// The number of states.
    pub fn n(&self) -> usize {
        self.n
    }
    /// Number of steps K (epochs 0..=K).
    pub fn n_steps(&self) -> usize {
        self.n_steps
    }
    /// True when every step shares one Φ, Qd, L.
    pub fn is_constant(&self) -> bool {
        self.steps.len() == 1
    }
    /// Matrices of step k (k → k+1), k < n_steps.
    pub fn step(&self, k: usize) -> &Step {
        debug_assert!(k < self.n_steps);
        if self.steps.len() == 1 {
            &self.steps[0]
        } else {
            &self.steps[k]
        }
    }
    /// Γ_k u_k of step k, None without a known input.
    pub fn input(&self, k: usize) -> Option<&[f64]> {
        self.input.as_ref().map(|v| v[k].as_slice())
    }
    /// What was done, for reports and logs.
    pub fn report(&self) -> &DiscretizationReport {
        &self.report
    }
}
