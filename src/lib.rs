//! truthsim — Monte Carlo engine for linear stochastic (Gauss–Markov) truth models.
//!
//! It holds two routes to the same answer against each other: the *analytic* mean and
//! covariance of a linear model ẋ = F(t)x + Gw + Bu (Farrell, *Aided Navigation*, 2008, ch. 4,
//! eqn 4.57), discretized exactly, and a seeded *Monte Carlo* ensemble of the same model; then
//! calibrated statistical acceptance tests say whether they agree.
//!
//! ```text
//! scenario.toml ──parse/validate──▶ Scenario                          scenario, units, blocks
//!     Scenario.model: LinearModel { F(t), G, Q, H, R, μ0, P0 }          model
//!     ──discretize(dt)──▶ DiscreteModel { Φ_k, Qd_k, L_k, Γ_k u_k }     discrete, linalg
//!     ──propagate──▶ Analytic { μ_k, P_k }                               propagate
//!     ──run_ensemble (seed, run, purpose) → streams──▶ EnsembleResult    engine
//!     ──Evidence + analytic ──▶ AcceptanceInput ──evaluate──▶ AcceptanceReport
//!                                                                        pipeline, acceptance
//!     ──LogWriter──▶ MCAP log; RunLog reads it back; plot renders SVG    log, plot
//! ```
//!
//! [`Experiment`] holds the whole of it for a user: load or build, then run and assert.
//!
//! ```
//! let report = truthsim::Experiment::load("gauss_markov")?.with_runs(512)?.run()?;
//! assert!(report.accepted(), "{report}");
//! # Ok::<(), truthsim::Error>(())
//! ```
//!
//! A model built in Rust works the same way ([`Experiment::from_model`]); [`Experiment::simulate`]
//! and [`Experiment::check`] are the two halves, e.g. to check one model's ensemble against
//! another's analytic side.
//!
//! The contracts: the seed contract and bit-reproducibility in `docs/reproducibility.md`, the
//! statistics (α, power, calibration) in `docs/statistics.md`, the maths with the book's
//! equation numbers in `docs/models.md`, the scenario format in `docs/scenario-format.md`, the
//! log format in `docs/log-format.md`, the layout of this crate in `docs/architecture.md`.
#![warn(missing_docs)]

pub mod acceptance;
pub mod blocks;
pub mod discrete;
pub mod distributions;
pub mod engine;
pub mod error;
pub mod experiment;
pub mod files;
pub mod filter;
pub mod ins;
pub mod linalg;
pub mod log;
pub mod model;
pub mod moments;
pub mod pipeline;
pub mod platform;
pub mod plot;
pub mod propagate;
pub mod samples;
pub mod scenario;
pub mod shard;
pub mod timing;
pub mod units;

pub use acceptance::{AcceptanceConfig, AcceptanceReport, Verdict};
pub use discrete::{DiscreteModel, QdMethod};
pub use engine::{EnsembleResult, EnsembleSettings, Execution, Flow, Observer};
pub use error::{Error, InputError, NumericalError};
pub use experiment::{Experiment, RunOutcome};
pub use log::{LogWriter, RunLog};
pub use model::{LinearModel, ModelParts, TimeGrid};
pub use moments::{Moments, StackedMoments};
pub use pipeline::{Design, Evidence, Overrides, Prepared};
pub use propagate::Analytic;
pub use scenario::Scenario;

/// The README's examples are compiled and run as doctests.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
