//! truthsim — Monte Carlo engine for linear stochastic (Gauss–Markov) truth models.
pub mod blocks;
pub mod discrete;
pub mod error;
pub mod model;
pub mod scenario;
pub mod units;
