//! Small value checks shared by every builder: finiteness and sign, shapes of raw matrices,
//! size bounds, and the "only these keys" / "at most one of these keys" rules of a table.
//!
//! Each check takes the key path it reports under and returns the checked value or an
//! [`InputError`] at that path. Nothing here knows a scenario section, converts a unit or keeps
//! state: the section builders decide which check applies where (`docs/scenario-format.md`).

use faer::Mat;

use crate::error::InputError;
use crate::scenario::raw::Matrix;

/// Largest number of states, noise channels, measurement rows or input columns accepted: truth
/// models are 1–30 states wide, and a bound keeps a hostile file from allocating gigabytes.
pub(super) const MAX_DIM: usize = 1000;

/// Rejects a count `k` of `what` above [`MAX_DIM`], at `key`.
pub(super) fn check_dim(key: &str, what: &str, k: usize) -> Result<(), InputError> {
    if k > MAX_DIM {
        return Err(err(
            key,
            format!("{k} {what} is more than the supported {MAX_DIM}"),
        ));
    }
    Ok(())
}

/// An error at `key` (shorthand for [`InputError::at`]).
pub(super) fn err(key: impl Into<String>, reason: impl Into<String>) -> InputError {
    InputError::at(key, reason)
}

/// `v` when it is finite and at most [`crate::model::MAX_MAGNITUDE`] in magnitude.
pub(super) fn finite(key: &str, v: f64) -> Result<f64, InputError> {
    crate::model::check_magnitude(key, v).map(|()| v)
}

/// `v` when it is finite and > 0.
pub(super) fn positive(key: &str, v: f64) -> Result<f64, InputError> {
    finite(key, v)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(err(key, format!("must be > 0, got {v}")))
    }
}

/// `v` when it is finite and >= 0.
pub(super) fn nonneg(key: &str, v: f64) -> Result<f64, InputError> {
    finite(key, v)?;
    if v >= 0.0 {
        Ok(v)
    } else {
        Err(err(key, format!("must be >= 0, got {v}")))
    }
}

/// Rejects keys the chosen kind does not use (so a misplaced `tau_s` is not silently ignored).
/// `given` is (key, present) for every optional key of the table at `key`.
pub(super) fn only_keys(
    key: &str,
    kind: &str,
    given: &[(&'static str, bool)],
    allowed: &[&str],
) -> Result<(), InputError> {
    for (k, present) in given {
        if *present && !allowed.contains(k) {
            return Err(err(
                format!("{key}.{k}"),
                format!(
                    "is not used by a {kind:?} entry (it takes: {})",
                    allowed.join(", ")
                ),
            ));
        }
    }
    Ok(())
}

/// At most one of the named options; returns the index of the given one.
pub(super) fn one_of(key: &str, options: &[(&str, bool)]) -> Result<Option<usize>, InputError> {
    let given: Vec<usize> = (0..options.len()).filter(|&i| options[i].1).collect();
    match given.as_slice() {
        [] => Ok(None),
        [i] => Ok(Some(*i)),
        [a, b, ..] => Err(err(
            format!("{key}.{}", options[*b].0),
            format!(
                "give only one of {} (both {} and {} are given)",
                options.iter().map(|o| o.0).collect::<Vec<_>>().join(", "),
                options[*a].0,
                options[*b].0
            ),
        )),
    }
}

/// A raw matrix (a list of rows) that must be `nrows × ncols`.
pub(super) fn matrix(
    key: &str,
    rows: &Matrix,
    nrows: usize,
    ncols: usize,
) -> Result<Mat<f64>, InputError> {
    if rows.len() != nrows {
        return Err(err(
            key,
            format!("must be {nrows}×{ncols}, got {} rows", rows.len()),
        ));
    }
    for (i, r) in rows.iter().enumerate() {
        if r.len() != ncols {
            return Err(err(
                format!("{key}[{i}]"),
                format!(
                    "must have {ncols} entries (the matrix is {nrows}×{ncols}), got {}",
                    r.len()
                ),
            ));
        }
    }
    Ok(Mat::from_fn(nrows, ncols, |i, j| rows[i][j]))
}

/// Column count of a matrix given as rows (rows must all agree; checked by [`matrix`]).
pub(super) fn ncols_of(rows: &Matrix) -> usize {
    rows.first().map_or(0, |r| r.len())
}
