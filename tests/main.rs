//! The one integration-test binary; each module says what it holds.
mod discretization;
mod engine;
mod log;
mod propagation;
mod scenarios;
//! The one integration-test binary; each module holds one area and says so in its charter.
//! The one integration-test binary; each module holds one area of the contract.
