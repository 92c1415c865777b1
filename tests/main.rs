//! The one integration-test binary; each module holds one area and says so in its charter.
mod acceptance;
mod cli;
mod discretization;
mod engine;
mod log;
mod propagation;
mod scenarios;
