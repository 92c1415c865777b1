//! The one integration-test binary; each module holds one area and says so in its charter.
mod scenarios;
