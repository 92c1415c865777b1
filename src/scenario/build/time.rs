//! Time (`docs/scenario-format.md` §3.3, §3.9): the `[time]` grid, the record cadence
//! (`record_every` and its default) and the measurement cadence (`measurement.every_steps`).
//!
//! The grid's own rules (dt a whole number of nanoseconds, a whole number of steps) belong to
//! [`TimeGrid::new`]; this module only reads the keys and adds the cadence rules. It must not
//! look at the model beyond whether it has a measurement.

use super::check::err;
use crate::error::InputError;
use crate::model::{Evaluate, TimeGrid};
use crate::scenario::raw::{RawMeasurement, RawTime};

/// Above this many steps the default `record_every` decimates to about this many records.
const RECORD_ALL_UP_TO: usize = 2_000;
const TARGET_RECORDS: usize = 1_000;

/// The default decimation of the moment topics for a grid of `steps` steps.
pub fn default_record_every(steps: usize) -> usize {
    if steps <= RECORD_ALL_UP_TO {
        1
    } else {
        steps.div_ceil(TARGET_RECORDS)
    }
}

/// The time grid of `[time]`, with its evaluation rule and substeps.
pub(super) fn grid(t: &RawTime) -> Result<TimeGrid, InputError> {
    let evaluate = match t.evaluate.as_deref() {
        None | Some("left") => Evaluate::Left,
        Some("midpoint") => Evaluate::Midpoint,
        Some(o) => {
            return Err(err(
                "time.evaluate",
                format!("must be \"left\" or \"midpoint\", got {o:?}"),
            ));
        }
    };
    TimeGrid::new(t.dt_s, t.duration_s, evaluate, t.substeps.unwrap_or(1))
}

/// `time.record_every` as given (`None`: the default for the grid, chosen later).
pub(super) fn record_every(t: &RawTime) -> Result<Option<usize>, InputError> {
    if t.record_every == Some(0) {
        return Err(err("time.record_every", "must be >= 1, got 0"));
    }
    Ok(t.record_every)
}

/// Steps between measurements (default 1); `every_steps` needs a measurement model.
pub(super) fn measurement_every(
    meas: Option<&RawMeasurement>,
    has_measurement: bool,
) -> Result<usize, InputError> {
    match meas.and_then(|x| x.every_steps) {
        None => Ok(1),
        Some(0) => Err(err("measurement.every_steps", "must be >= 1, got 0")),
        Some(_) if !has_measurement => Err(err(
            "measurement.every_steps",
            "is given but there is no measurement model (measurement.channels or model.H/R)",
        )),
        Some(k) => Ok(k),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_every_default() {
        assert_eq!(default_record_every(2_000), 1);
        assert_eq!(default_record_every(2_001), 3);
        assert_eq!(default_record_every(10_000), 10);
        assert_eq!(default_record_every(1_000_000), 1_000);
    }
}
