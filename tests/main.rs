//! The one integration-test binary; each module holds one area of the contract.
mod log;
