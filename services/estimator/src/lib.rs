//! brace-estimator: the robot's base state from its own sensors (IMU, joint encoders, foot contact
//! sensors), never from the simulator's truth.
//!
//! [`Estimator`] is the pure core (one call per control tick); [`node::run`] is the Zenoh wiring.
//! Orientation θ and ω come from the IMU (its attitude quaternion and gyro, rotated to the world);
//! the IMU site's position and velocity from the Kalman filter in [`filter`] (the filter tracks the
//! accelerometer's own point, so its input needs no lever-arm term: the IMU sits 0.14 m below the base
//! origin, and ω̇ × r alone reaches about 1 m/s² while walking); the base from the IMU site through the
//! rigid offset (v_base = v_imu − ω × R r_imu); the CoM position and velocity from
//! the filter's base state, the IMU orientation and the MJCF kinematics (p_c = p_base + R c(q),
//! ṗ_c = J_com(q) [v_base, ω_body, q̇]).
//!
//! Start pose: the robot starts at the world origin (x = y = 0, the scenario's start line) with its
//! soles on flat ground at z = 0; the filter begins there.

pub mod filter;
pub mod node;

use std::sync::Arc;

use brace_core::msg::{BaseState, Quat, SensorFrame, Vec3};
use brace_core::{Kinematics, RobotModel};
use filter::{BaseFilter, FilterNoise, State};
use nalgebra::{DVector, UnitQuaternion, Vector3};

/// Contact on above this foot force, N; off below [`CONTACT_OFF_N`] (hysteresis).
pub const CONTACT_ON_N: f64 = 30.0;
pub const CONTACT_OFF_N: f64 = 15.0;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EstimatorError {
    #[error("sensor frame has no {0}")]
    Missing(&'static str),
    #[error("sensor frame field {field}: expected {expected} values, got {got}")]
    WrongLength { field: &'static str, expected: usize, got: usize },
    #[error("sensor frame field {0} is not finite")]
    NotFinite(&'static str),
    #[error("sensor frame time went backwards ({previous_s} s, then {now_s} s)")]
    TimeBackwards { previous_s: f64, now_s: f64 },
}

pub struct Estimator {
    model: Arc<RobotModel>,
    feet: [usize; 2],
    imu: usize,
    /// Toe and heel spheres of each foot.
    soles: [[usize; 2]; 2],
    filter: Option<BaseFilter>,
    noise: FilterNoise,
    contact: [bool; 2],
    last_time_s: f64,
    qpos: Vec<f64>,
    qvel: DVector<f64>,
}

impl Estimator {
    pub fn new(model: Arc<RobotModel>, noise: FilterNoise) -> anyhow::Result<Self> {
        let feet = [model.site_index("left_foot")?, model.site_index("right_foot")?];
        let imu = model.site_index("imu")?;
        let sphere = |name: &str| model.contact_sphere_index(name);
        let soles = [
            [sphere("left_toe_geom")?, sphere("left_heel_geom")?],
            [sphere("right_toe_geom")?, sphere("right_heel_geom")?],
        ];
        let qpos = vec![0.0; model.nq()];
        let qvel = DVector::zeros(model.nv());
        Ok(Estimator {
            model,
            feet,
            imu,
            soles,
            filter: None,
            noise,
            contact: [true, true],
            last_time_s: 0.0,
            qpos,
            qvel,
        })
    }

    /// Forgets the state (a new run).
    pub fn reset(&mut self) {
        self.filter = None;
        self.contact = [true, true];
    }

    /// Estimates the state for one sensor frame into `out`.
    pub fn step(&mut self, frame: &SensorFrame, out: &mut BaseState) -> Result<(), EstimatorError> {
        let model = &*self.model;
        let n = model.joints.len();
        let header = frame.header.unwrap_or_default();
        let imu = frame.imu.as_ref().ok_or(EstimatorError::Missing("imu"))?;
        let joints = frame.joints.as_ref().ok_or(EstimatorError::Missing("joints"))?;
        for (field, v) in
            [("joints.position_rad", &joints.position_rad), ("joints.velocity_rad_s", &joints.velocity_rad_s)]
        {
            if v.len() != n {
                return Err(EstimatorError::WrongLength { field, expected: n, got: v.len() });
            }
            if !v.iter().all(|x| x.is_finite()) {
                return Err(EstimatorError::NotFinite(field));
            }
        }
        let q = imu.orientation_world_wxyz.ok_or(EstimatorError::Missing("imu.orientation_world_wxyz"))?;
        let gyro = imu.angular_velocity_body_rad_s.ok_or(EstimatorError::Missing("imu.angular_velocity_body_rad_s"))?;
        let accel =
            imu.linear_acceleration_body_m_s2.ok_or(EstimatorError::Missing("imu.linear_acceleration_body_m_s2"))?;
        let quat_values = [q.w, q.x, q.y, q.z];
        if !quat_values.iter().chain(&[gyro.x, gyro.y, gyro.z, accel.x, accel.y, accel.z]).all(|v| v.is_finite())
            || quat_values.iter().map(|v| v * v).sum::<f64>() < 1e-6
        {
            return Err(EstimatorError::NotFinite("imu"));
        }
        let orientation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        let rot = orientation.to_rotation_matrix();

        // Feet and IMU relative to the base, world-oriented: kinematics with the base at the origin.
        self.qpos[0..3].fill(0.0);
        self.qpos[3..7].copy_from_slice(&[orientation.w, orientation.i, orientation.j, orientation.k]);
        for (j, joint) in model.joints.iter().enumerate() {
            self.qpos[joint.qpos_index] = joints.position_rad[j];
        }
        let kin_rel = Kinematics::new(model, &self.qpos);
        let imu_rel = kin_rel.site_pos_world_m(model, self.imu);
        let feet_rel = self.feet.map(|s| kin_rel.site_pos_world_m(model, s));
        let feet_from_imu = feet_rel.map(|f| f - imu_rel);
        // A loaded foot rolls on its toe or heel: the lower of the two rests on the ground, not the sole's
        // centre (which would rise up to 2 cm off the ground and read as the body sinking).
        let sole_lift = std::array::from_fn(|side| {
            let lowest = self.soles[side]
                .iter()
                .map(|&s| kin_rel.sphere_bottom_world_m(model, s).z)
                .fold(f64::INFINITY, f64::min);
            feet_rel[side].z - lowest
        });

        let forces = frame.contacts.unwrap_or_default();
        for (i, f) in [forces.left_foot_normal_force_n, forces.right_foot_normal_force_n].into_iter().enumerate() {
            self.contact[i] = if self.contact[i] { f > CONTACT_OFF_N } else { f > CONTACT_ON_N };
        }

        match &mut self.filter {
            None => {
                let lowest = (0..2).map(|i| feet_from_imu[i].z - sole_lift[i]).fold(f64::INFINITY, f64::min);
                let imu_start = Vector3::new(imu_rel.x, imu_rel.y, -lowest);
                let mut x0 = State::zeros();
                x0.fixed_rows_mut::<3>(0).copy_from(&imu_start);
                x0.fixed_rows_mut::<3>(6).copy_from(&(imu_start + feet_from_imu[0]));
                x0.fixed_rows_mut::<3>(9).copy_from(&(imu_start + feet_from_imu[1]));
                self.filter = Some(BaseFilter::new(x0, self.noise));
            }
            Some(filter) => {
                let dt = header.sim_time_s - self.last_time_s;
                if dt < 0.0 {
                    return Err(EstimatorError::TimeBackwards {
                        previous_s: self.last_time_s,
                        now_s: header.sim_time_s,
                    });
                }
                let accel_world = rot * accel.to_vector() + model.gravity_m_s2;
                filter.predict(dt, &accel_world, self.contact);
                filter.update(feet_from_imu, sole_lift, self.contact);
            }
        }
        self.last_time_s = header.sim_time_s;
        let filter = self.filter.as_ref().expect("initialised above");
        let omega_world = rot * gyro.to_vector();
        let base_p = filter.imu_position() - imu_rel;
        let base_v = filter.imu_velocity() - omega_world.cross(&imu_rel);

        // CoM and its velocity from the full kinematics at the estimated base pose.
        self.qpos[0..3].copy_from_slice(base_p.as_slice());
        let kin = Kinematics::new(model, &self.qpos);
        let com = kin.com_world_m(model);
        self.qvel.fixed_rows_mut::<3>(0).copy_from(&base_v);
        self.qvel.fixed_rows_mut::<3>(3).copy_from(&gyro.to_vector());
        for (j, joint) in model.joints.iter().enumerate() {
            self.qvel[joint.dof_index] = joints.velocity_rad_s[j];
        }
        let com_v = kin.com_jacobian(model) * &self.qvel;
        let (roll, pitch, yaw) = orientation.euler_angles();

        out.header = frame.header;
        out.orientation_world_wxyz =
            Some(Quat { w: orientation.w, x: orientation.i, y: orientation.j, z: orientation.k });
        out.rpy_rad = Some(Vec3 { x: roll, y: pitch, z: yaw });
        out.angular_velocity_world_rad_s = Some(v3(&omega_world));
        out.com_position_world_m = Some(v3(&com));
        out.com_velocity_world_m_s = Some(Vec3 { x: com_v[0], y: com_v[1], z: com_v[2] });
        out.base_position_world_m = Some(v3(&base_p));
        out.base_velocity_world_m_s = Some(v3(&base_v));
        out.left_foot_world_m = Some(v3(&filter.foot(0)));
        out.right_foot_world_m = Some(v3(&filter.foot(1)));
        out.left_foot_contact = self.contact[0];
        out.right_foot_contact = self.contact[1];
        out.joints = Some(joints.clone());
        out.contacts = frame.contacts;
        Ok(())
    }
}

fn v3(v: &Vector3<f64>) -> Vec3 {
    Vec3 { x: v.x, y: v.y, z: v.z }
}
