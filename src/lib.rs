//! truthsim — Monte Carlo engine for linear stochastic (Gauss–Markov) truth models.
//!
//! It holds two routes to the same answer against each other: the *analytic* mean and
//! covariance of a linear model ẋ = F(t)x + Gw + Bu (Farrell, *Aided Navigation*, 2008, ch. 4,
//! eqn 4.57), discretized exactly, and a seeded *Monte Carlo* ensemble of the same model; then
//! calibrated statistical acceptance tests say whether they agree.
//!
//! ```text
//! scenario.toml ──parse/validate──▶ Scenario                         (scenario, units, blocks)
//!     Scenario.model: LinearModel { F(t), G, Q, H, R, μ0, P0 }         (model)
//!     ──discretize(dt)──▶ DiscreteModel { Φ_k, Qd_k, L_k, Γ_k u_k }    (discrete, linalg)
//!     ──propagate──▶ Analytic { μ_k, P_k }                              (propagate)
//!     ──run_ensemble (seed, run, purpose) → streams──▶ EnsembleResult   (seed, normal, sim, ensemble, stats)
//!     ──acceptance::evaluate──▶ AcceptanceReport                        (acceptance)
//!     ──LogWriter──▶ MCAP log; RunLog reads it back; plot renders SVG   (log, plot)
//! ```
//!
//! [`pipeline`] is the glue `truthsim run` and `check` use, and the shortest way to do the same
//! from a test of your own:
//!
//! ```no_run
//! use std::sync::atomic::AtomicBool;
//! use truthsim::ensemble::Execution;
//! use truthsim::pipeline::{acceptance_design, Evidence, Prepared};
//! use truthsim::scenario::Scenario;
//!
//! let scenario = Scenario::load("gauss_markov")?;          // a built-in, or a path to a TOML file
//! let prepared = Prepared::new(scenario)?;                 // exact Φ, Qd; analytic μ_k, P_k
//! let (checkpoints, joint, normality) = acceptance_design(&prepared.scenario);
//! let result = prepared.simulate(&checkpoints, Execution::default(), &mut (), &AtomicBool::new(false))?;
//! let evidence = Evidence::from_result(&result, prepared.dm.n());
//! let input = prepared.acceptance_input(&evidence, &joint, &normality);
//! let report = truthsim::acceptance::evaluate(&input, 1e-3);
//! assert!(report.accepted(), "{}", report.table());
//! # Ok::<(), truthsim::error::Error>(())
//! ```
//!
//! The contracts: the seed contract and bit-reproducibility in `docs/reproducibility.md`, the
//! statistics (α, power, calibration) in `docs/statistics.md`, the maths with the book's
//! equation numbers in `docs/models.md`, the scenario format in `docs/scenario-format.md`, the
//! log format in `docs/log-format.md`.
pub mod acceptance;
pub mod blocks;
pub mod discrete;
pub mod distributions;
pub mod ensemble;
pub mod error;
pub mod ins;
pub mod linalg;
pub mod log;
pub mod model;
pub mod normal;
pub mod pipeline;
pub mod plot;
pub mod propagate;
pub mod samples;
pub mod scenario;
pub mod seed;
pub mod sim;
pub mod stats;
pub mod timing;
pub mod units;
