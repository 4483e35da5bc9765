//! brace-core: what every brace service shares.
//!
//! - [`msg`]: the protobuf messages generated from `proto/brace.proto` at build time.
//! - [`keys`]: the key-expression catalogue (`proto/keys.toml`), all under `brace/<robot-id>/`.
//! - [`node`]: the Zenoh session from config, liveliness tokens, and typed publish/decode helpers.
//! - [`model`] and [`kinematics`]: the robot read from the MJCF, forward kinematics, Jacobians,
//!   whole-body CoM and the composite inertia.
//! - [`scenario`] and [`config`]: the scenario TOML format and the typed service configuration.

pub mod config;
pub mod controller;
pub mod graph;
pub mod keys;
pub mod kinematics;
pub mod model;
pub mod node;
pub mod scenario;

/// Generated protobuf messages (package `brace.v1`).
pub mod msg {
    include!(concat!(env!("OUT_DIR"), "/brace.v1.rs"));

    /// The messages' protobuf package: a message's full name is `brace.v1.<Name>`.
    pub const PACKAGE: &str = "brace.v1";

    /// proto/brace.proto compiled: an encoded `google.protobuf.FileDescriptorSet`.
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/brace_descriptor_set.bin"));

    impl Vec3 {
        pub fn from_array(v: [f64; 3]) -> Self {
            Vec3 { x: v[0], y: v[1], z: v[2] }
        }
        pub fn to_vector(&self) -> nalgebra::Vector3<f64> {
            nalgebra::Vector3::new(self.x, self.y, self.z)
        }
    }
}

pub use controller::Controller;
pub use kinematics::Kinematics;
pub use model::RobotModel;

/// The repository root: `BRACE_ROOT` if set, else the nearest ancestor of the current directory
/// that holds `proto/keys.toml`, else the directory this crate was built from.
pub fn repo_root() -> std::path::PathBuf {
    if let Some(root) = std::env::var_os("BRACE_ROOT") {
        return root.into();
    }
    if let Ok(mut dir) = std::env::current_dir() {
        loop {
            if dir.join("proto/keys.toml").is_file() {
                return dir;
            }
            if !dir.pop() {
                break;
            }
        }
    }
    std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}
