//! brace-stepping: the HLIP stepping core (Xiong & Ames, T-RO 2022; the paper's eqs. 22-25).
//!
//! - [`hlip`]: step-to-step dynamics of the hybrid linear inverted pendulum, the period-1 (sagittal)
//!   and period-2 (lateral) orbits, and the deadbeat step law u = u* + K (x − x*).
//! - [`bezier`]: the swing-foot Bézier curves (horizontal blend and the 7-point vertical profile).
//!
//! Pure math, no I/O: the stepping service (HLIP walking issue) wraps it.

pub mod bezier;
pub mod hlip;
