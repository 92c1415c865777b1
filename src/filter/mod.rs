//! Design filters judged against the truth model (`docs/filters.md`): the Kalman filter a user
//! will fly — often reduced-order or hand-tuned — run against the truth it is meant for.
//!
//! Owns the data flow from a filter's description to what it really does:
//!
//! ```text
//! FilterDesign (T, Φ̂/F̂, Q̂, P̂0, x̂0, channels, Ĥ, R̂)                    (design)
//!   + truth LinearModel, grid ──FilterWalk──▶ per step: K, P̂, μ_e, P_e, S (analysis, rowmap)
//!   + the run's truth segments ──FilterSide──▶ augmented [x; x̂] segments  (augment, ride)
//!        with the shared gains, for the engine; its results split per filter
//!   + the ensemble's e, ν moments, NEES/NIS ──judge──▶ consistent | …     (consistency)
//! ```
//!
//! `analysis` is the exact answer (covariance analysis of the augmented [x; x̂]); it needs no
//! Monte Carlo. The module does not parse scenarios (`crate::scenario` builds designs from
//! `[[filter]]` tables) and draws no random number: the engine simulates the augmented model
//! on the truth's own normals.

pub mod analysis;
pub mod augment;
pub mod consistency;
pub mod design;
pub mod ride;
mod rowmap;

pub use analysis::{
    AnalysisSummary, ErrorCross, FilterMoments, FilterWalk, Innovation, WalkSink, analyze,
    spd_inverse,
};
pub use design::{DesignDynamics, FilterDesign};
