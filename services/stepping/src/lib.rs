//! brace-stepping: the stepping service (Xiong & Ames, T-RO 2022; the paper's eqs. 22-25).
//!
//! - [`hlip`]: step-to-step dynamics of the hybrid linear inverted pendulum, the period-1 (sagittal)
//!   and period-2 (lateral) orbits, and the deadbeat step law u = u* + K (x − x*).
//! - [`bezier`]: the swing-foot Bézier curves (horizontal blend and the 7-point vertical profile).
//! - [`planner`]: the service's pure core, one step plan per estimator tick.
//! - [`command`]: the velocity command in force (schedule, then live commands; bad ones refused).
//! - [`node`]: the Zenoh wiring (estimator/state, cmd/velocity, cmd/gait in; stepping/plan out).

pub mod bezier;
pub mod command;
pub mod hlip;
pub mod node;
pub mod planner;
