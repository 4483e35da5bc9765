//! brace-mpc: the paper's force-and-moment SRB-MPC (section III-B to III-E).
//!
//! - [`srb`]: the single-rigid-body model (eqs. 9-15), contact input maps (eq. 8), exact ZOH.
//! - [`qp`]: the QP (eqs. 17-19) in the sparse and the condensed formulation on one in-place Clarabel
//!   solver, bounded in iterations and time.
//! - [`problem`]: one problem from the estimate and the step plan.
//! - [`detection`]: the prediction's deviations from what the gait expects (push detection).
//!
//! Pure cores, no I/O; the service's Zenoh node wraps them.

pub mod detection;
pub mod node;
pub mod problem;
pub mod qp;
pub mod srb;

pub use problem::{HandContact, ProblemBuilder};
pub use qp::{Formulation, Mpc, MpcConfig, MpcError, MpcProblem, MpcSolution};
