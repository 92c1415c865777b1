//! The one integration-test binary: each module below holds one area's tests.
mod acceptance;
