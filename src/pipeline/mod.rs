//! The glue `truthsim run`, `check` and `analytic` share, one concern per file.
//!
//! ```text
//! overrides   flags → a validated Scenario and Execution (each refusal names its flag)
//! limits      resource bounds checked before any work (memory a request would take)
//! prepared    Scenario → Prepared: which model is discretized how (exact, simulated side)
//! design      which steps the acceptance tests look at (a named Design)
//! filters     the covariance analysis of the scenario's design filters
//! streamed    the run through time in segments: discretize, propagate, simulate (and the
//!             analytic-only pass of check and analytic)
//! evidence    engine result | log | another simulator's runs → Evidence
//! inputs      Evidence + the analytic side → AcceptanceInput
//! logged      the logged run of `truthsim run`: records streamed to a log thread
//! to_log      the log file around it: created, finished complete or interrupted
//! record      Prepared / results ⇄ log metadata and the closing records
//! ```
//!
//! It holds no mathematics of its own (that lives in `discrete`, `propagate`, `engine`,
//! `acceptance`) and no terminal code (that is the binary's).

mod design;
mod evidence;
mod filters;
mod inputs;
mod limits;
mod logged;
mod overrides;
mod prepared;
mod record;
mod streamed;
mod to_log;

pub use design::Design;
pub use evidence::{Evidence, RowSource};
pub use filters::{
    FilterAnalysis, FilterVerdicts, analyze_filters, filter_runs_from_log, filter_verdicts,
    filters_json, sigma_ratios_json,
};
pub use inputs::row_major;
pub use limits::{
    MAX_CHECKPOINTS, MAX_KEPT_BYTES, MAX_KEPT_RUNS, MAX_STACK_DIM, check_checkpoint_count,
    check_design, check_kept_memory, check_kept_runs,
};
pub use logged::LoggedRun;
pub use overrides::{Overrides, check_alpha, execution};
pub use prepared::{Prepared, ensemble_settings, recorded_steps};
pub use record::{
    MEASUREMENTS_SKIPPED, attached_scenario, records, scenario_for_log, write_acceptance,
    write_checkpoints, write_filter_checkpoints, write_filter_verdicts,
};
pub use streamed::{AnalyticRecords, AnalyticWalk, FilterRun, Streamed, walk_analytic};
pub use to_log::{create_log, finish_log, interrupted_path};
