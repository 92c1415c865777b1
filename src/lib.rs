//! truthsim — Monte Carlo engine for linear stochastic (Gauss–Markov) truth models.
pub mod blocks;
pub mod discrete;
pub mod ensemble;
pub mod error;
pub mod linalg;
pub mod log;
pub mod model;
pub mod normal;
pub mod pipeline;
pub mod plot;
pub mod propagate;
pub mod scenario;
pub mod seed;
pub mod sim;
pub mod stats;
pub mod units;
