//! truthsim — Monte Carlo engine for linear stochastic (Gauss–Markov) truth models.
pub mod discrete;
pub mod ensemble;
pub mod error;
pub mod linalg;
pub mod model;
pub mod normal;
pub mod propagate;
pub mod seed;
pub mod sim;
pub mod stats;
