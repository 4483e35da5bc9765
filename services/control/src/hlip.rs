//! The pure-HLIP walking controller (the paper's baseline): HLIP stepping on the estimated CoM state,
//! Bézier swing trajectories started from the current swing foot, the swing leg by IK + joint PD, the
//! stance leg by task-space tracking of the base height and torso orientation (IK + joint PD) with
//! gravity feed-forward, the arms held at the nominal pose.
//!
//! Gait: single support only (T_DSP = 0), the stance foot switches every T_SSP (1/3 s, or 1/5 s when
//! `fast_steps` is set). The step of each plane is u = u* + K (x⁻ − x*) with x⁻ the pre-impact state
//! predicted from the current one (brace-stepping).

use std::sync::Arc;

use brace_core::msg::{BaseState, ContactWindow, Foot, JointCommand, StepPlan, Vec3, VelocityCommand};
use brace_core::{Kinematics, RobotModel};
use brace_stepping::bezier;
use brace_stepping::hlip::Hlip;
use nalgebra::{Rotation3, UnitQuaternion, Vector2, Vector3};

use crate::ik::{Leg, solve_leg};
use crate::{ControlError, gravity_feedforward};

#[derive(Debug, Clone)]
pub struct HlipParams {
    pub t_ssp_s: f64,
    pub t_ssp_fast_s: f64,
    pub swing_apex_m: f64,
    /// Nominal lateral distance between the feet, m.
    pub step_width_m: f64,
    pub max_step_forward_m: f64,
    pub max_step_lateral_m: f64,
    pub min_step_lateral_m: f64,
    /// Torso damping through the stance hip (roll, pitch, yaw), N m s/rad: τ_hip += D (ω_torso − ω_cmd)
    /// (the hip's reaction on the torso opposes its rotation; yaw relative to the commanded turn).
    pub torso_damping: [f64; 3],
    /// The command the gait follows changes at most this fast: m/s² for vx and vy, rad/s² for wz.
    pub max_accel: [f64; 3],
}

impl Default for HlipParams {
    fn default() -> Self {
        HlipParams {
            t_ssp_s: 1.0 / 3.0,
            t_ssp_fast_s: 1.0 / 5.0,
            swing_apex_m: 0.07,
            step_width_m: 0.20,
            max_step_forward_m: 0.5,
            max_step_lateral_m: 0.4,
            min_step_lateral_m: 0.12,
            max_accel: [0.4, 0.4, 1.0],
            torso_damping: [25.0, 25.0, 5.0],
        }
    }
}

/// The velocity command in the heading frame: vx, vy (m/s), wz (rad/s).
pub type Velocity = [f64; 3];

pub struct HlipController {
    model: Arc<RobotModel>,
    params: HlipParams,
    legs: [Leg; 2],
    nominal_q: Vec<f64>,
    kp: Vec<f64>,
    kd: Vec<f64>,
    base_height_m: f64,
    z0_m: f64,
    /// Gait state: 0 = left stance, 1 = right stance.
    stance: usize,
    step_start_s: f64,
    heading_rad: f64,
    last_time_s: Option<f64>,
    pub fast_steps: bool,
    /// The rate-limited command the gait follows.
    pub command_followed: Velocity,
    qpos: Vec<f64>,
    /// Last step lengths (heading frame), for the plan.
    pub last_step_m: [f64; 2],
    /// The step plan of the last tick (published on stepping/plan).
    pub plan: StepPlan,
}

impl HlipController {
    pub fn new(model: Arc<RobotModel>, kp: Vec<f64>, kd: Vec<f64>, params: HlipParams) -> anyhow::Result<Self> {
        let key = model.keyframe("nominal")?;
        let nominal_q: Vec<f64> = model.joints.iter().map(|j| key.qpos[j.qpos_index]).collect();
        let legs = [Leg::new(&model, "left_foot")?, Leg::new(&model, "right_foot")?];
        let mut q0 = key.qpos.clone();
        q0[0..3].fill(0.0);
        let kin = Kinematics::new(&model, &q0);
        let sole = legs.iter().map(|l| kin.site_pos_world_m(&model, l.site).z).fold(f64::INFINITY, f64::min);
        let base_height_m = -sole;
        let z0_m = kin.com_world_m(&model).z - sole;
        let qpos = key.qpos.clone();
        Ok(HlipController {
            model,
            params,
            legs,
            nominal_q,
            kp,
            kd,
            base_height_m,
            z0_m,
            stance: 1,
            step_start_s: 0.0,
            heading_rad: 0.0,
            last_time_s: None,
            fast_steps: false,
            command_followed: [0.0; 3],
            qpos,
            last_step_m: [0.0; 2],
            plan: StepPlan::default(),
        })
    }

    pub fn reset(&mut self) {
        self.last_time_s = None;
        self.command_followed = [0.0; 3];
        self.stance = 1;
        self.step_start_s = 0.0;
    }

    fn t_ssp(&self) -> f64 {
        if self.fast_steps { self.params.t_ssp_fast_s } else { self.params.t_ssp_s }
    }

    pub fn step(&mut self, state: &BaseState, command: Velocity, out: &mut JointCommand) -> Result<(), ControlError> {
        let model = self.model.clone();
        let model = &*model;
        let n = model.joints.len();
        let joints = state.joints.as_ref().ok_or(ControlError::Missing("joints"))?;
        crate::check_len("joints.position_rad", &joints.position_rad, n)?;
        crate::check_len("joints.velocity_rad_s", &joints.velocity_rad_s, n)?;
        let q = state.orientation_world_wxyz.ok_or(ControlError::Missing("orientation_world_wxyz"))?;
        let t = state.header.map(|h| h.sim_time_s).unwrap_or(0.0);
        let com = state.com_position_world_m.ok_or(ControlError::Missing("com_position_world_m"))?.to_vector();
        let com_v = state.com_velocity_world_m_s.ok_or(ControlError::Missing("com_velocity_world_m_s"))?.to_vector();
        let base = state.base_position_world_m.ok_or(ControlError::Missing("base_position_world_m"))?.to_vector();
        let feet = [
            state.left_foot_world_m.ok_or(ControlError::Missing("left_foot_world_m"))?.to_vector(),
            state.right_foot_world_m.ok_or(ControlError::Missing("right_foot_world_m"))?.to_vector(),
        ];
        let yaw_est = state.rpy_rad.map(|r| r.z).unwrap_or(0.0);
        let dt = match self.last_time_s {
            None => {
                self.step_start_s = t;
                self.heading_rad = yaw_est;
                0.0
            }
            Some(last) => (t - last).max(0.0),
        };
        self.last_time_s = Some(t);
        for ((followed, wanted), accel) in self.command_followed.iter_mut().zip(command).zip(self.params.max_accel) {
            *followed += (wanted - *followed).clamp(-accel * dt, accel * dt);
        }
        let command = self.command_followed;
        self.heading_rad += command[2] * dt;

        // Gait clock: switch stance at the end of each single-support phase.
        let t_ssp = self.t_ssp();
        if t - self.step_start_s >= t_ssp - 1e-9 {
            self.stance = 1 - self.stance;
            self.step_start_s = t;
        }
        let swing = 1 - self.stance;
        let tau = ((t - self.step_start_s) / t_ssp).clamp(0.0, 1.0);
        let remaining = (t_ssp - (t - self.step_start_s)).max(0.0);

        // HLIP in the heading frame, relative to the stance foot.
        let heading = Rotation3::from_axis_angle(&Vector3::z_axis(), self.heading_rad);
        let rel = heading.inverse() * (com - feet[self.stance]);
        // The torso's CoM velocity, not the whole-body CoM's: the swing leg's momentum would otherwise
        // feed back into the step it is taking (the torso carries 55 % of the mass). Not the base
        // origin's either: it sits 0.16 m above the torso's CoM and sways with every step's roll.
        let base_v = state.base_velocity_world_m_s.ok_or(ControlError::Missing("base_velocity_world_m_s"))?.to_vector();
        let omega = state.angular_velocity_world_rad_s.map(|w| w.to_vector()).unwrap_or_default();
        let orientation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        let torso_com_v = base_v + omega.cross(&(orientation * model.bodies[0].com_in_body_m)); // body 0: the torso
        let vel = heading.inverse() * torso_com_v;
        let _ = com_v;
        let hlip = Hlip::new(self.z0_m, -model.gravity_m_s2.z, t_ssp, 0.0).expect("valid HLIP parameters");
        let gain = hlip.deadbeat_gain();
        let x_pre = hlip.predict_pre_impact(Vector2::new(rel.x, vel.x), remaining);
        let sagittal = hlip.period1_orbit(command[0]);
        let mut u_x = hlip.step_length(x_pre, &sagittal, &gain);
        let y_pre = hlip.predict_pre_impact(Vector2::new(rel.y, vel.y), remaining);
        // Left swing (right stance) steps to +y: u_L = w + vy T; right swing: u_R = −w + vy T.
        let w = self.params.step_width_m;
        let u_left = w + command[1] * hlip.period_s();
        let (before_left, before_right) = hlip.period2_orbit(command[1], u_left);
        let lateral = if swing == 0 { before_left } else { before_right };
        let mut u_y = hlip.step_length(y_pre, &lateral, &gain);
        let p = &self.params;
        u_x = u_x.clamp(-p.max_step_forward_m, p.max_step_forward_m);
        u_y = if swing == 0 {
            u_y.clamp(p.min_step_lateral_m, p.max_step_lateral_m)
        } else {
            u_y.clamp(-p.max_step_lateral_m, -p.min_step_lateral_m)
        };
        self.last_step_m = [u_x, u_y];
        tracing::debug!(
            t,
            stance = self.stance,
            tau,
            rel_x = rel.x,
            rel_y = rel.y,
            vx = vel.x,
            vy = vel.y,
            u_x,
            u_y,
            lf_x = feet[0].x,
            lf_y = feet[0].y,
            lf_z = feet[0].z,
            rf_x = feet[1].x,
            rf_y = feet[1].y,
            rf_z = feet[1].z,
            "hlip"
        );
        let target = feet[self.stance] + heading * Vector3::new(u_x, u_y, 0.0);

        // Swing foot: horizontal Bézier from the current foot, vertical 7-point profile.
        let current = feet[swing];
        let b = bezier::bezier(&bezier::HORIZONTAL_BLEND, tau);
        let mut swing_des = current * (1.0 - b) + target * b;
        swing_des.z = bezier::swing_height_m(p.swing_apex_m, tau);
        let heading_axis = heading * Vector3::x();
        self.fill_plan(state, t, tau, &feet[self.stance], &target, &swing_des, command);

        // Joint targets: start from the measured joints.
        self.qpos[3..7].copy_from_slice(&[q.w, q.x, q.y, q.z]);
        self.qpos[0..3].copy_from_slice(base.as_slice());
        for (j, joint) in model.joints.iter().enumerate() {
            self.qpos[joint.qpos_index] = joints.position_rad[j];
        }
        let measured = self.qpos.clone();
        let kin_measured = Kinematics::new(model, &measured);
        // Swing leg: IK at the estimated base pose.
        let mut q_swing = measured.clone();
        solve_leg(model, &mut q_swing, &self.legs[swing], &swing_des, &heading_axis, 4);
        // Stance leg: IK at the desired base pose (current x, y; nominal height; level, heading yaw),
        // keeping the stance foot where it is, flat, with its own yaw.
        let stance_site = &model.sites[self.legs[self.stance].site];
        let foot_axis = kin_measured.body_rot_world[stance_site.body].column(0).into_owned();
        let foot_axis = Vector3::new(foot_axis.x, foot_axis.y, 0.0);
        let mut q_stance = measured.clone();
        let level = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.heading_rad);
        q_stance[0..3].copy_from_slice(&[base.x, base.y, feet[self.stance].z + self.base_height_m]);
        q_stance[3..7].copy_from_slice(&[level.w, level.i, level.j, level.k]);
        solve_leg(model, &mut q_stance, &self.legs[self.stance], &feet[self.stance], &foot_axis, 4);

        crate::start_command(out, state, "hlip", &self.nominal_q, &self.kp, &self.kd);
        for &j in &self.legs[swing].joints {
            out.q_des_rad[j] = q_swing[model.joints[j].qpos_index];
        }
        for &j in &self.legs[self.stance].joints {
            out.q_des_rad[j] = q_stance[model.joints[j].qpos_index];
        }
        let mut loads = [0.0; 2];
        loads[self.stance] = 1.0;
        let legs = [&self.legs[0], &self.legs[1]];
        gravity_feedforward(model, &kin_measured, legs, loads, &mut out.tau_ff_nm);
        if let Some(w) = state.angular_velocity_world_rad_s {
            let w_heading = heading.inverse() * w.to_vector();
            let stance_joints = &self.legs[self.stance].joints;
            // Leg joints are hip yaw, hip roll, hip pitch, knee, ankle.
            let d = self.params.torso_damping;
            let rates = [(1, w_heading.x, d[0]), (2, w_heading.y, d[1]), (0, w_heading.z - command[2], d[2])];
            for (slot, rate, gain) in rates {
                let j = stance_joints[slot];
                let limit = model.joints[j].torque_limit_nm;
                out.tau_ff_nm[j] = (out.tau_ff_nm[j] + gain * rate).clamp(-limit, limit);
            }
        }
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn fill_plan(
        &mut self,
        state: &BaseState,
        t: f64,
        tau: f64,
        stance_foot: &Vector3<f64>,
        foothold: &Vector3<f64>,
        swing_reference: &Vector3<f64>,
        command: Velocity,
    ) {
        const STEPS_AHEAD: usize = 4;
        let period = self.t_ssp();
        let v3 = |p: &Vector3<f64>| Vec3 { x: p.x, y: p.y, z: p.z };
        let touchdown = self.step_start_s + period;
        let plan = &mut self.plan;
        plan.header = state.header;
        plan.stance_foot = if self.stance == 0 { Foot::Left } else { Foot::Right } as i32;
        plan.step_period_s = period;
        plan.phase = tau;
        plan.touchdown_time_s = touchdown;
        plan.foothold_world_m = Some(v3(foothold));
        plan.swing_reference_world_m = Some(v3(swing_reference));
        plan.stance_foot_world_m = Some(v3(stance_foot));
        plan.command = Some(VelocityCommand { vx_m_s: command[0], vy_m_s: command[1], wz_rad_s: command[2] });
        plan.schedule.clear();
        for k in 0..STEPS_AHEAD {
            let stance_left = (self.stance == 0) == (k % 2 == 0);
            let start = if k == 0 { t } else { touchdown + (k - 1) as f64 * period };
            plan.schedule.push(ContactWindow {
                t_start_s: start,
                t_end_s: touchdown + k as f64 * period,
                left_foot: stance_left,
                right_foot: !stance_left,
            });
        }
    }

    /// The current stance foot (0 left, 1 right) and the phase of the step in [0, 1].
    pub fn gait(&self, t_s: f64) -> (usize, f64) {
        (self.stance, ((t_s - self.step_start_s) / self.t_ssp()).clamp(0.0, 1.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::{ContactSensors, Header, JointState, Quat, Vec3};

    fn nominal_state(model: &RobotModel, t: f64) -> BaseState {
        let key = model.keyframe("nominal").unwrap();
        let mut q0 = key.qpos.clone();
        q0[0..3].fill(0.0);
        let kin = Kinematics::new(model, &q0);
        let sole = ["left_foot", "right_foot"].map(|s| kin.site_pos_world_m(model, model.site_index(s).unwrap()));
        let lift = -sole[0].z;
        let v = |p: Vector3<f64>| Vec3 { x: p.x, y: p.y, z: p.z + lift };
        BaseState {
            header: Some(Header { tick: (t / 0.002).round() as u64, sim_time_s: t }),
            orientation_world_wxyz: Some(Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }),
            rpy_rad: Some(Vec3::default()),
            angular_velocity_world_rad_s: Some(Vec3::default()),
            com_position_world_m: Some(v(kin.com_world_m(model))),
            com_velocity_world_m_s: Some(Vec3::default()),
            base_position_world_m: Some(Vec3 { x: 0.0, y: 0.0, z: lift }),
            base_velocity_world_m_s: Some(Vec3::default()),
            left_foot_world_m: Some(v(sole[0])),
            right_foot_world_m: Some(v(sole[1])),
            left_foot_contact: true,
            right_foot_contact: true,
            joints: Some(JointState {
                position_rad: model.joints.iter().map(|j| key.qpos[j.qpos_index]).collect(),
                velocity_rad_s: vec![0.0; model.joints.len()],
                applied_torque_nm: vec![],
            }),
            contacts: Some(ContactSensors::default()),
        }
    }

    fn controller() -> (Arc<RobotModel>, HlipController) {
        let model = Arc::new(
            RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap(),
        );
        let n = model.joints.len();
        let c = HlipController::new(model.clone(), vec![100.0; n], vec![1.0; n], HlipParams::default()).unwrap();
        (model, c)
    }

    #[test]
    fn commands_are_finite_within_limits_and_alternate_stance_every_step() {
        let (model, mut c) = controller();
        let mut out = JointCommand::default();
        let mut stances = Vec::new();
        for k in 0..400 {
            let t = k as f64 * 0.002;
            c.step(&nominal_state(&model, t), [0.3, 0.0, 0.0], &mut out).unwrap();
            assert!(out.q_des_rad.iter().chain(&out.tau_ff_nm).all(|v| v.is_finite()));
            for (j, joint) in model.joints.iter().enumerate() {
                assert!(out.tau_ff_nm[j].abs() <= joint.torque_limit_nm + 1e-9);
            }
            stances.push(c.gait(t).0);
        }
        let switches = stances.windows(2).filter(|w| w[0] != w[1]).count();
        assert_eq!(switches, 2, "0.8 s at 1/3 s per step switches stance twice");
        let plan = &c.plan;
        assert_eq!(plan.schedule.len(), 4);
        // Steps start at the first control tick at or after the period ends (2 ms ticks): 0, 0.334, 0.668.
        assert!((plan.touchdown_time_s - 1.0).abs() < 0.005, "third step lands at 1.0 s: {}", plan.touchdown_time_s);
        assert!(plan.schedule.windows(2).all(|w| (w[0].t_end_s - w[1].t_start_s).abs() < 1e-12));
        assert!(plan.schedule.windows(2).all(|w| w[0].left_foot != w[1].left_foot));
        // The first swing is the left foot (right stance) and steps to the left.
        assert_eq!(stances[0], 1);
    }

    #[test]
    fn missing_estimates_are_errors_not_nan() {
        let (model, mut c) = controller();
        let mut out = JointCommand::default();
        let mut s = nominal_state(&model, 0.0);
        s.com_velocity_world_m_s = None;
        assert_eq!(c.step(&s, [0.0; 3], &mut out), Err(ControlError::Missing("com_velocity_world_m_s")));
        let mut s = nominal_state(&model, 0.0);
        s.joints.as_mut().unwrap().position_rad[3] = f64::NAN;
        assert!(matches!(c.step(&s, [0.0; 3], &mut out), Err(ControlError::NotFinite { .. })));
    }

    #[test]
    fn fast_steps_shorten_the_step_period_to_a_fifth_of_a_second() {
        let (model, mut c) = controller();
        c.fast_steps = true;
        let mut out = JointCommand::default();
        let mut stance = Vec::new();
        for k in 0..250 {
            let t = k as f64 * 0.002;
            c.step(&nominal_state(&model, t), [0.0; 3], &mut out).unwrap();
            stance.push(c.gait(t).0);
        }
        assert_eq!(stance.windows(2).filter(|w| w[0] != w[1]).count(), 2, "0.5 s at 1/5 s per step");
    }
}
