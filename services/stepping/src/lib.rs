//! brace-stepping: the stepping service (Xiong & Ames, T-RO 2022; the paper's eqs. 22-25).
//!
//! The HLIP model and the swing curves are the pure library brace-hlip (re-exported here).
//!
//! - [`planner`]: the service's pure core, one step plan per estimator tick.
//! - [`command`]: the velocity command in force (schedule, then live commands; bad ones refused).
//! - [`node`]: the Zenoh wiring (estimator/state, cmd/velocity, cmd/gait in; stepping/plan out).

pub mod command;
pub mod node;
pub mod planner;

pub use brace_hlip::{bezier, hlip};
