//! truthsim — Monte Carlo engine for linear stochastic (Gauss–Markov) truth models.
pub mod acceptance;
pub mod discrete;
pub mod distributions;
pub mod error;
pub mod model;
