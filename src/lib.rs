//! truthsim — Monte Carlo engine for linear stochastic (Gauss–Markov) truth models.
pub mod discrete;
pub mod error;
pub mod log;
pub mod model;
pub mod plot;
