//! The `ins_ned` block's core: the 9/15/21-state NED inertial-navigation error model, its
//! trajectories and its IMU parameters.
//!
//! Owns the physics that turns a true trajectory and an IMU datasheet into the continuous-time
//! matrices F(t), G(t), Q and P0 of a linear Gauss–Markov truth model:
//!
//! ```text
//! ImuDatasheet ──ImuSpec::from_datasheet──▶ ImuSpec (SI)                       (imu)
//! CSV file / Builtin kind ──▶ Trajectory ──at(t)──▶ Sample ──▶ NavPoint       (trajectory)
//! InsModel { name, InsOptions, ImuSpec } ──f/g/q/gqgt/p0(NavPoint)──▶ faer::Mat (error_model)
//!          WGS-84 radii, normal gravity, Earth and transport rate            (geodesy)
//! InsModel + Trajectory ──model_parts──▶ ModelParts: F0 + shared F(t), W(t) entries (parts)
//! ```
//!
//! It does no discretization, no scenario parsing and no I/O beyond the trajectory CSV: the
//! matrices it returns plug into [`crate::model::LinearModel`] as a time-varying F(t) and G(t).
//! The model, its equations and sources, the sign conventions (ψ, and how to convert from
//! φ = −ψ), the datasheet conversions and the trajectory format are in `docs/ins.md`.

pub mod error_model;
pub mod geodesy;
pub mod imu;
pub mod parts;
pub mod trajectory;

pub use error_model::{InsModel, InsOptions, InsStates, NavPoint};
pub use imu::{
    AxisSpec, BiasModel, ImuDatasheet, ImuSpec, Quantity, SensorDatasheet, TriadDatasheet,
};
pub use parts::model_parts;
pub use trajectory::{
    AngleUnit, Builtin, Flight, Leg, Origin, Sample, Stationary, Straight, Trajectory, Turn,
    TurnSize,
};
