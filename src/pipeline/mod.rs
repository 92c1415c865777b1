//! The glue `truthsim run`, `check` and `analytic` share, one concern per file.
//!
//! ```text
//! overrides   flags → a validated Scenario and Execution (each refusal names its flag)
//! limits      resource bounds checked before any work (memory a request would take)
//! prepared    Scenario → Prepared: exact and simulated discretizations, analytic moments
//! design      which steps the acceptance tests look at (a named Design)
//! evidence    engine result | log | another simulator's runs → Evidence
//! inputs      Evidence + the analytic side → AcceptanceInput
//! logged      the overlapped logged run of `truthsim run`
//! record      Prepared / results ⇄ log records and metadata
//! ```
//!
//! It holds no mathematics of its own (that lives in `discrete`, `propagate`, `engine`,
//! `acceptance`) and no terminal code (that is the binary's).

mod design;
mod evidence;
mod inputs;
mod limits;
mod logged;
mod overrides;
mod prepared;
mod record;

pub use design::Design;
pub use evidence::{Evidence, RowSource};
pub use inputs::row_major;
pub use limits::{MAX_KEPT_BYTES, check_kept_memory, check_step_memory};
pub use overrides::{Overrides, check_alpha, execution};
pub use prepared::{Prepared, ensemble_settings, recorded_steps};
pub use record::{
    MEASUREMENTS_SKIPPED, records, scenario_for_log, write_acceptance, write_ensemble,
};
