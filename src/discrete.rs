//! Exact discretization of a [`LinearModel`] on a [`TimeGrid`] (SPEC §1.2, Farrell 4.103–4.119).
//!
//! Owns Φ_k, Qd_k, the sampling factor L_k (L Lᵀ = Qd_k) and the known-input increment Γ_k u_k
//! for every step, computed once and shared by the analytic propagator and the simulator, so both
//! use the *same* matrices. No sampling, no threads, no I/O here.
//!
//! INTERFACE FILE: the public API below is what the rest of the crate codes against; the
//! algorithms are filled in by the numerics work (issue #2).

use faer::Mat;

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
    pub fn as_str(&self) -> &'static str {
        match self {
            QdMethod::Exact => "exact",
            QdMethod::Taylor => "taylor",
            QdMethod::FirstOrder => "first-order",
        }
    }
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
    VanLoan,
    /// Taylor on T/2^levels then doubling with Φ from expm at each level.
    Doubling {
        levels: u32,
    },
}

/// Matrices of one step k → k+1.
#[derive(Debug, Clone)]
pub struct Step {
    pub phi: Mat<f64>,
    pub qd: Mat<f64>,
    /// n × n factor with L Lᵀ = Qd (zero columns where Qd is rank deficient).
    pub factor: Mat<f64>,
}

/// What was done, for reports and logs.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscretizationReport {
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
    pub fn new(
        model: &LinearModel,
        grid: &TimeGrid,
        method: QdMethod,
    ) -> Result<Self, NumericalError> {
        let _ = (model, grid, method);
        unimplemented!("issue #2: exact discretization")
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
    pub fn report(&self) -> &DiscretizationReport {
        &self.report
    }
}
