//! The one integration-test binary; each module says what it holds.
mod discretization;
mod engine;
mod propagation;
mod scenarios;
//! The one integration-test binary; each module holds one area and says so in its charter.
