//! brace-hlip: the hybrid linear inverted pendulum (Xiong & Ames, T-RO 2022; the paper's eqs.
//! 22-25), used by the stepping service to plan steps and by the MPC's push detection to predict
//! the gait's orbit.
//!
//! - [`hlip`]: step-to-step dynamics, the period-1 (sagittal) and period-2 (lateral) orbits, and the
//!   deadbeat step law u = u* + K (x − x*).
//! - [`bezier`]: the swing-foot Bézier curves (horizontal blend and the 7-point vertical profile).

pub mod bezier;
pub mod hlip;

pub use hlip::{Hlip, HlipError, Orbit};
