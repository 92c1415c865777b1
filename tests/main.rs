//! The one integration-test binary; each module holds one area.
mod engine;
