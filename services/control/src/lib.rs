//! brace-control: joint-level control. For now the `stand` controller: joint PD toward the nominal
//! pose (MJCF keyframe `nominal`) plus feed-forward gravity compensation computed from the MJCF
//! kinematics: τ_ff = −Σ_b J_bᵀ m_b g − Σ_feet J_fᵀ F_f, where F_f is the share of the body weight
//! that foot f carries (split by where the CoM lies between the feet, only over feet in contact).
//!
//! Controllers: `stand` ([`StandController`]), `hlip` ([`hlip::HlipController`], the paper's
//! pure-HLIP walking baseline) and `srb-mpc-hlip` (the same stepping and swing leg, the stance leg
//! driven by the MPC's contact wrench, eqs. 20-21). Both read the estimator's [`BaseState`] (which carries the tick's joint
//! state); [`node::run`] is the Zenoh wiring.

pub(crate) mod bracing;
pub(crate) mod fallback;
pub mod hlip;
pub mod ik;
pub mod node;
pub mod recovery;

use std::sync::Arc;

use brace_core::config::StandConfig;
use brace_core::msg::{BaseState, JointCommand};
use brace_core::{Controller, Kinematics, RobotModel};
use nalgebra::{DVector, Vector3};

/// A foot carries load only above this measured normal force, N.
const FOOT_CONTACT_THRESHOLD_N: f64 = 5.0;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ControlError {
    #[error("sensor frame field {field}: expected {expected} values, got {got}")]
    WrongLength { field: &'static str, expected: usize, got: usize },
    #[error("sensor frame field {field} is not finite")]
    NotFinite { field: &'static str },
    #[error("sensor frame has no {0}")]
    Missing(&'static str),
}

pub struct StandController {
    model: Arc<RobotModel>,
    nominal_q_rad: Vec<f64>,
    kp: Vec<f64>,
    kd: Vec<f64>,
    gravity_compensation: bool,
    legs: [ik::Leg; 2],
    qpos: Vec<f64>,
}

impl StandController {
    pub fn new(model: Arc<RobotModel>, cfg: &StandConfig) -> anyhow::Result<Self> {
        let key = model.keyframe("nominal")?;
        let nominal_q_rad: Vec<f64> = model.joints.iter().map(|j| key.qpos[j.qpos_index]).collect();
        let mut kp = Vec::with_capacity(model.joints.len());
        let mut kd = Vec::with_capacity(model.joints.len());
        for j in &model.joints {
            let (kps, kds): (&[f64], &[f64]) = if j.name.contains("shoulder") || j.name.contains("elbow") {
                (&cfg.kp_arm, &cfg.kd_arm)
            } else {
                (&cfg.kp_leg, &cfg.kd_leg)
            };
            let slot = joint_slot(&j.name)
                .ok_or_else(|| anyhow::anyhow!("joint {:?} has no gain slot in [control.stand]", j.name))?;
            kp.push(kps[slot]);
            kd.push(kds[slot]);
        }
        let legs = [ik::Leg::new(&model, "left_foot")?, ik::Leg::new(&model, "right_foot")?];
        let qpos = key.qpos.clone();
        Ok(StandController { model, nominal_q_rad, kp, kd, gravity_compensation: cfg.gravity_compensation, legs, qpos })
    }

    /// The per-joint PD gains of this controller (also used by `hlip`).
    pub fn gains(&self) -> (Vec<f64>, Vec<f64>) {
        (self.kp.clone(), self.kd.clone())
    }

    /// Computes the joint command for one estimator state, writing into `out` (same tick).
    pub fn step(&mut self, state: &BaseState, out: &mut JointCommand) -> Result<(), ControlError> {
        let n = self.model.joints.len();
        let joints = state.joints.as_ref().ok_or(ControlError::Missing("joints"))?;
        check_len("joints.position_rad", &joints.position_rad, n)?;
        check_len("joints.velocity_rad_s", &joints.velocity_rad_s, n)?;
        let quat = state.orientation_world_wxyz.ok_or(ControlError::Missing("orientation_world_wxyz"))?;
        let q = [quat.w, quat.x, quat.y, quat.z];
        if !q.iter().all(|v| v.is_finite()) || q.iter().map(|v| v * v).sum::<f64>() < 1e-6 {
            return Err(ControlError::NotFinite { field: "orientation_world_wxyz" });
        }

        start_command(out, state, Controller::Stand, &self.nominal_q_rad, &self.kp, &self.kd);
        if !self.gravity_compensation {
            return Ok(());
        }

        // Base at the origin: only the orientation matters for the torques.
        self.qpos[0..3].fill(0.0);
        self.qpos[3..7].copy_from_slice(&q);
        for (j, joint) in self.model.joints.iter().enumerate() {
            self.qpos[joint.qpos_index] = joints.position_rad[j];
        }
        let model = &*self.model;
        let kin = Kinematics::new(model, &self.qpos);
        let contacts = state.contacts.unwrap_or_default();
        let left_loaded = contacts.left_foot_normal_force_n > FOOT_CONTACT_THRESHOLD_N;
        let right_loaded = contacts.right_foot_normal_force_n > FOOT_CONTACT_THRESHOLD_N;
        let com = kin.com_world_m(model);
        let pl = kin.site_pos_world_m(model, self.legs[0].site);
        let pr = kin.site_pos_world_m(model, self.legs[1].site);
        let share_left = match (left_loaded, right_loaded) {
            (true, true) => {
                let lateral = pl - pr;
                let s = (com - pr).dot(&lateral) / lateral.norm_squared().max(1e-9);
                s.clamp(0.0, 1.0)
            }
            (true, false) => 1.0,
            (false, true) => 0.0,
            (false, false) => 0.5,
        };
        gravity_feedforward(
            model,
            &kin,
            [&self.legs[0], &self.legs[1]],
            [share_left, 1.0 - share_left],
            &mut out.tau_ff_nm,
        );
        Ok(())
    }
}

/// Starts a joint command for `state`'s tick: targets `q_des` at rest, the gains, no feed-forward.
pub(crate) fn start_command(
    out: &mut JointCommand,
    state: &BaseState,
    controller: Controller,
    q_des: &[f64],
    kp: &[f64],
    kd: &[f64],
) {
    let n = q_des.len();
    out.header = state.header;
    out.controller = controller.name().into();
    out.q_des_rad.clear();
    out.q_des_rad.extend_from_slice(q_des);
    out.qd_des_rad_s.clear();
    out.qd_des_rad_s.resize(n, 0.0);
    out.kp_nm_per_rad.clear();
    out.kp_nm_per_rad.extend_from_slice(kp);
    out.kd_nm_s_per_rad.clear();
    out.kd_nm_s_per_rad.extend_from_slice(kd);
    out.tau_ff_nm.clear();
    out.tau_ff_nm.resize(n, 0.0);
}

/// Gravity feed-forward into `tau_ff` (one entry per joint), clipped to the torque limits:
/// τ = −Σ_b J_bᵀ m_b g − Σ_feet J_fᵀ (share_f · m g_up), where share_f is the fraction of the body
/// weight foot f carries. `kin` must hold the measured joints and the torso's orientation.
pub fn gravity_feedforward(
    model: &RobotModel,
    kin: &Kinematics,
    legs: [&ik::Leg; 2],
    shares: [f64; 2],
    tau_ff: &mut [f64],
) {
    let weight = -model.gravity_m_s2 * model.total_mass_kg();
    let wrenches = shares.map(|share| (share != 0.0).then(|| (weight * share, Vector3::zeros())));
    contact_feedforward(model, kin, legs, wrenches, tau_ff);
}

/// Feed-forward for given foot wrenches into `tau_ff`, clipped to the torque limits: the links' own
/// weight, τ = −Σ_b J_bᵀ m_b g, plus for each foot with a wrench (F, M) on the robot (world frame)
/// the leg torques that make the ground push it, τ_leg = −J_pᵀ F − J_oᵀ M (eqs. 20-21).
pub fn contact_feedforward(
    model: &RobotModel,
    kin: &Kinematics,
    legs: [&ik::Leg; 2],
    wrenches: [Option<(Vector3<f64>, Vector3<f64>)>; 2],
    tau_ff: &mut [f64],
) {
    let gravity = model.gravity_m_s2;
    let mut tau = DVector::<f64>::zeros(model.nv());
    for (b, body) in model.bodies.iter().enumerate().skip(1) {
        let jac = kin.point_jacobian(model, b, &kin.body_com_world_m[b]);
        tau -= jac.jacp.transpose() * (gravity * body.mass_kg);
    }
    for (leg, wrench) in legs.into_iter().zip(wrenches) {
        let Some((force, moment)) = wrench else { continue };
        let jac = kin.site_jacobian(model, leg.site);
        let t = jac.jacp.transpose() * force + jac.jacr.transpose() * moment;
        for &j in &leg.joints {
            let dof = model.joints[j].dof_index;
            tau[dof] -= t[dof];
        }
    }
    for (j, joint) in model.joints.iter().enumerate() {
        let limit = joint.torque_limit_nm;
        tau_ff[j] = tau[joint.dof_index].clamp(-limit, limit);
    }
}

/// Gain slot of a joint within its group: legs hip yaw, hip roll, hip pitch, knee, ankle; arms
/// shoulder pitch, shoulder roll, shoulder yaw, elbow.
fn joint_slot(name: &str) -> Option<usize> {
    const SLOTS: [(&str, usize); 9] = [
        ("hip_yaw", 0),
        ("hip_roll", 1),
        ("hip_pitch", 2),
        ("knee", 3),
        ("ankle", 4),
        ("shoulder_pitch", 0),
        ("shoulder_roll", 1),
        ("shoulder_yaw", 2),
        ("elbow", 3),
    ];
    SLOTS.iter().find(|(suffix, _)| name.ends_with(suffix)).map(|&(_, s)| s)
}

pub(crate) fn check_len(field: &'static str, v: &[f64], expected: usize) -> Result<(), ControlError> {
    if v.len() != expected {
        return Err(ControlError::WrongLength { field, expected, got: v.len() });
    }
    if !v.iter().all(|x| x.is_finite()) {
        return Err(ControlError::NotFinite { field });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::{ContactSensors, JointState, Quat};

    fn model() -> Arc<RobotModel> {
        Arc::new(RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap())
    }

    fn frame(model: &RobotModel) -> BaseState {
        let key = model.keyframe("nominal").unwrap();
        BaseState {
            header: Some(brace_core::msg::Header { tick: 7, sim_time_s: 0.014 }),
            orientation_world_wxyz: Some(Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }),
            joints: Some(JointState {
                position_rad: model.joints.iter().map(|j| key.qpos[j.qpos_index]).collect(),
                velocity_rad_s: vec![0.0; 18],
                applied_torque_nm: vec![],
            }),
            contacts: Some(ContactSensors {
                left_foot_normal_force_n: 98.0,
                right_foot_normal_force_n: 98.0,
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn at_the_nominal_pose_the_command_is_pure_feed_forward_and_symmetric() {
        let m = model();
        let mut c = StandController::new(m.clone(), &StandConfig::default()).unwrap();
        let mut out = JointCommand::default();
        c.step(&frame(&m), &mut out).unwrap();
        assert_eq!(out.header.unwrap().tick, 7);
        assert_eq!(out.q_des_rad.len(), 18);
        assert!(out.tau_ff_nm.iter().all(|t| t.is_finite()));
        // Knees carry the weight: a clearly non-zero extension torque, equal on both sides.
        let lk = m.joint_index("left_knee").unwrap();
        let rk = m.joint_index("right_knee").unwrap();
        assert!(out.tau_ff_nm[lk].abs() > 1.0, "knee tau {}", out.tau_ff_nm[lk]);
        assert!((out.tau_ff_nm[lk] - out.tau_ff_nm[rk]).abs() < 1e-9);
    }

    #[test]
    fn bad_sensor_frames_are_errors_not_nan_torques() {
        let m = model();
        let mut c = StandController::new(m.clone(), &StandConfig::default()).unwrap();
        let mut out = JointCommand::default();
        let mut f = frame(&m);
        f.joints.as_mut().unwrap().position_rad.pop();
        assert!(matches!(c.step(&f, &mut out), Err(ControlError::WrongLength { .. })));
        let mut f = frame(&m);
        f.joints.as_mut().unwrap().velocity_rad_s[2] = f64::NAN;
        assert!(matches!(c.step(&f, &mut out), Err(ControlError::NotFinite { .. })));
        let mut f = frame(&m);
        f.orientation_world_wxyz = None;
        assert_eq!(c.step(&f, &mut out), Err(ControlError::Missing("orientation_world_wxyz")));
    }
}
