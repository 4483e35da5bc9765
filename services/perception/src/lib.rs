//! brace's perception service: walls from the 2D LiDAR scan, placed with the estimator's pose.
//!
//! - `lines`: split-and-merge and the Pfister weighted line fit (pure).
//! - `walls`: a scan and its tick's pose to walls in the world and the heading frame (pure).
//! - `node`: sim/lidar and estimator/state in, perception/walls out.

pub mod lines;
pub mod node;
pub mod walls;

pub use lines::{Line, LineParams};
pub use walls::WallFinder;
