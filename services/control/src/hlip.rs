//! The joint level of the pure-HLIP walking controller (the paper's baseline): it follows the stepping
//! service's plan (stepping/plan) for the same tick. The swing leg tracks the plan's swing reference
//! by IK + joint PD; the stance leg tracks the base height and a level torso at the plan's heading by
//! task-space IK + joint PD with gravity feed-forward and torso-rate damping through the stance hip;
//! the arms hold the nominal pose.

use std::sync::Arc;

use brace_core::config::SrbStanceConfig;
use brace_core::msg::{BaseState, Foot, JointCommand, StepPlan};
use brace_core::{Controller, Kinematics, RobotModel};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use crate::ik::{Leg, solve_leg};
use crate::{ControlError, contact_feedforward, gravity_feedforward};

/// The stance leg's law: torso damping through the stance hip, and the two srb-mpc-hlip options
/// (see [`SrbStanceConfig`]). `hlip`, the baseline, runs with [`SrbStanceConfig::BASELINE`];
/// srb-mpc-hlip with `[control.srb_stance]`. τ_hip += D (ω_torso − ω_cmd): the hip's reaction on
/// the torso opposes its rotation (yaw relative to the commanded turn).
pub type HlipParams = SrbStanceConfig;

/// The most a lifting swing foot's yaw target jumps toward the heading, rad.
const SWING_YAW_JUMP_RAD: f64 = 0.25;

/// The swing foot's yaw target at `phase` of its step: the heading, except that a foot which lifted
/// off more than SWING_YAW_JUMP_RAD away from it keeps the excess at lift-off and loses it by
/// half the step.
pub fn swing_yaw_target_rad(lift_off_yaw_rad: f64, heading_rad: f64, phase: f64) -> f64 {
    let offset = wrap_angle(lift_off_yaw_rad - heading_rad);
    let left_over = (offset.abs() - SWING_YAW_JUMP_RAD).max(0.0) * (1.0 - 2.0 * phase).clamp(0.0, 1.0);
    heading_rad + offset.signum() * left_over
}

/// `a` wrapped into (−π, π].
fn wrap_angle(a: f64) -> f64 {
    let a = a.rem_euclid(std::f64::consts::TAU);
    if a > std::f64::consts::PI { a - std::f64::consts::TAU } else { a }
}

pub struct HlipController {
    model: Arc<RobotModel>,
    /// The stance leg's law under hlip (the baseline) and under srb-mpc-hlip.
    params: HlipParams,
    srb_params: HlipParams,
    legs: [Leg; 2],
    nominal_q: Vec<f64>,
    kp: Vec<f64>,
    kd: Vec<f64>,
    base_height_m: f64,
    /// The measured configuration (the estimator's base pose and the joints) of the last command.
    qpos: Vec<f64>,
    /// Its kinematics, for what runs after the command on the same tick (the recovery's arm).
    kin_measured: Option<Kinematics>,
    /// The swing foot's yaw when it lifted off, rad (and the stance foot of that step).
    lift_off_yaw: Option<(i32, f64)>,
}

/// The estimate's and the plan's parts a walking command reads, checked.
struct TickInputs<'a> {
    joints: &'a brace_core::msg::JointState,
    orientation: brace_core::msg::Quat,
    base: Vector3<f64>,
    feet: [Vector3<f64>; 2],
    swing_des: Vector3<f64>,
    stance: usize,
    swing: usize,
    wz_command: f64,
}

impl<'a> TickInputs<'a> {
    fn of(state: &'a BaseState, plan: &StepPlan, joint_count: usize) -> Result<Self, ControlError> {
        let joints = state.joints.as_ref().ok_or(ControlError::Missing("joints"))?;
        crate::check_len("joints.position_rad", &joints.position_rad, joint_count)?;
        crate::check_len("joints.velocity_rad_s", &joints.velocity_rad_s, joint_count)?;
        let orientation = state.orientation_world_wxyz.ok_or(ControlError::Missing("orientation_world_wxyz"))?;
        let base = state.base_position_world_m.ok_or(ControlError::Missing("base_position_world_m"))?.to_vector();
        let feet = [
            state.left_foot_world_m.ok_or(ControlError::Missing("left_foot_world_m"))?.to_vector(),
            state.right_foot_world_m.ok_or(ControlError::Missing("right_foot_world_m"))?.to_vector(),
        ];
        let swing_des =
            plan.swing_reference_world_m.ok_or(ControlError::Missing("plan.swing_reference_world_m"))?.to_vector();
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        if !finite(&base) || !finite(&swing_des) || !plan.heading_rad.is_finite() {
            return Err(ControlError::NotFinite { field: "base_position_world_m or plan" });
        }
        let stance = if plan.stance_foot == Foot::Left as i32 { 0 } else { 1 };
        let wz_command = plan.command.map(|c| c.wz_rad_s).unwrap_or(0.0);
        Ok(TickInputs { joints, orientation, base, feet, swing_des, stance, swing: 1 - stance, wz_command })
    }
}

impl HlipController {
    /// `params` is the stance leg's law under both controllers until [`Self::with_srb_params`].
    pub fn new(model: Arc<RobotModel>, kp: Vec<f64>, kd: Vec<f64>, params: HlipParams) -> anyhow::Result<Self> {
        let key = model.keyframe("nominal")?;
        let nominal_q: Vec<f64> = model.joints.iter().map(|j| key.qpos[j.qpos_index]).collect();
        let legs = [Leg::new(&model, "left_foot")?, Leg::new(&model, "right_foot")?];
        let base_height_m = -brace_core::kinematics::NominalStance::of(&model)?.sole_z_m;
        let qpos = key.qpos.clone();
        Ok(HlipController {
            model,
            params,
            srb_params: params,
            legs,
            nominal_q,
            kp,
            kd,
            base_height_m,
            qpos,
            kin_measured: None,
            lift_off_yaw: None,
        })
    }

    /// The stance leg's law under srb-mpc-hlip (`hlip` keeps the one given to [`Self::new`]).
    pub fn with_srb_params(mut self, srb_params: HlipParams) -> Self {
        self.srb_params = srb_params;
        self
    }

    /// The measured configuration and its kinematics of the last successful command.
    pub fn measured(&self) -> Option<(&[f64], &Kinematics)> {
        self.kin_measured.as_ref().map(|k| (self.qpos.as_slice(), k))
    }

    /// Joint command for `state` following `plan` (the plan of the same tick).
    pub fn step(&mut self, state: &BaseState, plan: &StepPlan, out: &mut JointCommand) -> Result<(), ControlError> {
        self.command(state, plan, None, Controller::Hlip, false, out)
    }

    /// The same under `srb-mpc-hlip`: the stance foot's feed-forward from a contact wrench (F, M) on
    /// the robot, world frame (the MPC's first input) instead of the HLIP stance law's static weight;
    /// without one (a failed solve, a stance switch between MPC ticks) the HLIP stance law.
    /// `recovering`: the recovery mode is not walking (its state of the tick before is soon enough),
    /// where `baseline_law_while_recovering` runs the baseline law.
    pub fn step_with_wrench(
        &mut self,
        state: &BaseState,
        plan: &StepPlan,
        stance_wrench: Option<(Vector3<f64>, Vector3<f64>)>,
        recovering: bool,
        out: &mut JointCommand,
    ) -> Result<(), ControlError> {
        self.command(state, plan, stance_wrench, Controller::SrbMpcHlip, recovering, out)
    }

    fn command(
        &mut self,
        state: &BaseState,
        plan: &StepPlan,
        stance_wrench: Option<(Vector3<f64>, Vector3<f64>)>,
        controller: Controller,
        recovering: bool,
        out: &mut JointCommand,
    ) -> Result<(), ControlError> {
        let model = self.model.clone();
        let model = &*model;
        let params = self.stance_law(controller, recovering);
        let inp = TickInputs::of(state, plan, model.joints.len())?;
        // Joint targets: start from the measured joints.
        self.qpos[3..7].copy_from_slice(&[inp.orientation.w, inp.orientation.x, inp.orientation.y, inp.orientation.z]);
        self.qpos[0..3].copy_from_slice(inp.base.as_slice());
        for (j, joint) in model.joints.iter().enumerate() {
            self.qpos[joint.qpos_index] = inp.joints.position_rad[j];
        }
        self.kin_measured = None;
        let kin_measured = Kinematics::new(model, &self.qpos);
        let new_run = state.header.is_some_and(|h| h.tick == 0);
        let q_swing = self.swing_leg_ik(model, &kin_measured, plan, &inp, new_run);
        let q_stance = self.stance_leg_ik(model, &kin_measured, plan, &inp);

        crate::start_command(out, state, controller, &self.nominal_q, &self.kp, &self.kd);
        for &j in &self.legs[inp.swing].joints {
            out.q_des_rad[j] = q_swing[model.joints[j].qpos_index];
        }
        for &j in &self.legs[inp.stance].joints {
            out.q_des_rad[j] = q_stance[model.joints[j].qpos_index];
        }
        self.velocity_targets(model, &params, state, plan, &inp, (&q_swing, &q_stance), out);
        let legs = [&self.legs[0], &self.legs[1]];
        match stance_wrench {
            Some(w) => {
                let mut wrenches = [None, None];
                wrenches[inp.stance] = Some(w);
                contact_feedforward(model, &kin_measured, legs, wrenches, &mut out.tau_ff_nm);
            }
            None => {
                let mut loads = [0.0; 2];
                loads[inp.stance] = 1.0;
                gravity_feedforward(model, &kin_measured, legs, loads, &mut out.tau_ff_nm);
            }
        }
        self.torso_damping(model, &params, state, plan, &inp, out);
        self.kin_measured = Some(kin_measured);
        Ok(())
    }

    /// The stance law in force: srb-mpc-hlip's own, or the baseline's while it recovers (with
    /// `baseline_law_while_recovering`); hlip always runs its own (the baseline).
    fn stance_law(&self, controller: Controller, recovering: bool) -> HlipParams {
        match controller {
            Controller::SrbMpcHlip if recovering && self.srb_params.baseline_law_while_recovering => {
                HlipParams::BASELINE
            }
            Controller::SrbMpcHlip => self.srb_params,
            Controller::Hlip | Controller::Stand => self.params,
        }
    }

    /// Swing leg: IK at the estimated base pose, the foot facing the heading. A foot that lifts off
    /// turned further than SWING_YAW_JUMP_RAD from the heading (a push spins the robot) turns the rest
    /// over the first half of the swing: asked to face the heading at once, its hip yaw swings by up
    /// to a radian while the foot is still on the ground, and that leg kicks the robot off it.
    /// (Smaller offsets are corrected at once: that is much of the gait's yaw control.)
    fn swing_leg_ik(
        &mut self,
        model: &RobotModel,
        kin_measured: &Kinematics,
        plan: &StepPlan,
        inp: &TickInputs<'_>,
        new_run: bool,
    ) -> Vec<f64> {
        if new_run || self.lift_off_yaw.is_none_or(|(foot, _)| foot != plan.stance_foot) {
            let site = &model.sites[self.legs[inp.swing].site];
            let own = kin_measured.body_rot_world[site.body].column(0);
            self.lift_off_yaw = Some((plan.stance_foot, own.y.atan2(own.x)));
        }
        let lift_off_yaw = self.lift_off_yaw.map(|(_, yaw)| yaw).unwrap_or(plan.heading_rad);
        let swing_yaw = swing_yaw_target_rad(lift_off_yaw, plan.heading_rad, plan.phase);
        let swing_axis = Vector3::new(swing_yaw.cos(), swing_yaw.sin(), 0.0);
        let mut q_swing = self.qpos.clone();
        solve_leg(model, &mut q_swing, &self.legs[inp.swing], &inp.swing_des, &swing_axis, 4);
        q_swing
    }

    /// Stance leg: IK at the desired base pose (current x, y; nominal height; level, heading yaw),
    /// keeping the stance foot where it is, flat, with its own yaw.
    fn stance_leg_ik(
        &self,
        model: &RobotModel,
        kin_measured: &Kinematics,
        plan: &StepPlan,
        inp: &TickInputs<'_>,
    ) -> Vec<f64> {
        let stance = inp.stance;
        let stance_site = &model.sites[self.legs[stance].site];
        let foot_axis = kin_measured.body_rot_world[stance_site.body].column(0).into_owned();
        let foot_axis = Vector3::new(foot_axis.x, foot_axis.y, 0.0);
        let mut q_stance = self.qpos.clone();
        let level = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), plan.heading_rad);
        q_stance[0..3].copy_from_slice(&[inp.base.x, inp.base.y, inp.feet[stance].z + self.base_height_m]);
        q_stance[3..7].copy_from_slice(&[level.w, level.i, level.j, level.k]);
        solve_leg(model, &mut q_stance, &self.legs[stance], &inp.feet[stance], &foot_axis, 4);
        q_stance
    }

    /// The legs' joint velocity targets, where the law asks for them (zero otherwise).
    #[allow(clippy::too_many_arguments)]
    fn velocity_targets(
        &self,
        model: &RobotModel,
        params: &HlipParams,
        state: &BaseState,
        plan: &StepPlan,
        inp: &TickInputs<'_>,
        (q_swing, q_stance): (&[f64], &[f64]),
        out: &mut JointCommand,
    ) {
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        // The base as the stance IK wants it: level at its height, at the estimated horizontal
        // velocity, turning at the commanded rate.
        let stance = state.base_velocity_world_m_s.filter(|_| params.stance_joint_velocity_targets).map(|v| {
            let v = Vector3::new(v.x, v.y, 0.0);
            let w = Vector3::new(0.0, 0.0, inp.wz_command);
            crate::ik::stance_joint_velocities(model, q_stance, &self.legs[inp.stance], &v, &w)
        });
        // The swing IK's base is the estimated one, so its estimated motion carries the foot. The
        // foot's yaw target follows the heading, which turns at the commanded rate (a catch-up after
        // a push, swing_yaw_target_rad's, is left to the position gains).
        let swing = match (
            params.swing_joint_velocity_targets,
            state.base_velocity_world_m_s,
            state.angular_velocity_world_rad_s,
            plan.swing_reference_velocity_world_m_s,
        ) {
            (true, Some(v), Some(w), Some(foot_v)) => {
                let (v, w, foot_v) = (v.to_vector(), w.to_vector(), foot_v.to_vector());
                (finite(&v) && finite(&w) && finite(&foot_v) && inp.wz_command.is_finite()).then(|| {
                    let leg = &self.legs[inp.swing];
                    crate::ik::leg_joint_velocities(model, q_swing, leg, &v, &w, &foot_v, inp.wz_command)
                })
            }
            _ => None,
        };
        for (leg, qd) in [(inp.stance, stance), (inp.swing, swing)] {
            for (qd, &j) in qd.iter().flat_map(|qd| qd.iter()).zip(&self.legs[leg].joints) {
                out.qd_des_rad_s[j] = *qd;
            }
        }
    }

    /// Torso damping through the stance hip (roll, pitch, and yaw against the commanded turn rate).
    /// Both hips' roll torques act on the torso (their reactions): with cancel_swing_hip_roll the
    /// stance hip takes the swing hip's off it. The swing hip's torque is the simulator's PD law on
    /// this command.
    fn torso_damping(
        &self,
        model: &RobotModel,
        params: &HlipParams,
        state: &BaseState,
        plan: &StepPlan,
        inp: &TickInputs<'_>,
        out: &mut JointCommand,
    ) {
        let joints = inp.joints;
        let (hip_swing, hip_roll_slot) = (self.legs[inp.swing].joints[1], 1);
        let swing_hip_roll_nm = if params.cancel_swing_hip_roll {
            out.tau_ff_nm[hip_swing]
                + out.kp_nm_per_rad[hip_swing] * (out.q_des_rad[hip_swing] - joints.position_rad[hip_swing])
                + out.kd_nm_s_per_rad[hip_swing] * (out.qd_des_rad_s[hip_swing] - joints.velocity_rad_s[hip_swing])
        } else {
            0.0
        };
        if let Some(w) = state.angular_velocity_world_rad_s {
            let heading = Rotation3::from_axis_angle(&Vector3::z_axis(), plan.heading_rad);
            let w_heading = heading.inverse() * w.to_vector();
            let stance_joints = &self.legs[inp.stance].joints;
            // Leg joints are hip yaw, hip roll, hip pitch, knee, ankle.
            let d = params.torso_damping_nm_s_per_rad;
            let rates = [(1, w_heading.x, d[0]), (2, w_heading.y, d[1]), (0, w_heading.z - inp.wz_command, d[2])];
            for (slot, rate, gain) in rates {
                let j = stance_joints[slot];
                let limit = model.joints[j].torque_limit_nm;
                let cancel = if slot == hip_roll_slot { swing_hip_roll_nm } else { 0.0 };
                out.tau_ff_nm[j] = (out.tau_ff_nm[j] + gain * rate - cancel).clamp(-limit, limit);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::{ContactSensors, Header, JointState, Quat, Vec3};
    use brace_stepping::planner::{StepParams, StepPlanner};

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

    fn controller() -> (Arc<RobotModel>, StepPlanner, HlipController) {
        let model = Arc::new(
            RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap(),
        );
        let n = model.joints.len();
        let c = HlipController::new(model.clone(), vec![100.0; n], vec![1.0; n], HlipParams::BASELINE).unwrap();
        let p = StepPlanner::new(model.clone(), StepParams::default()).unwrap();
        (model, p, c)
    }

    #[test]
    fn commands_follow_the_plan_are_finite_and_within_limits() {
        let (model, mut planner, mut c) = controller();
        let mut out = JointCommand::default();
        let mut plan = StepPlan::default();
        let left_knee = model.joint_index("left_knee").unwrap();
        let right_knee = model.joint_index("right_knee").unwrap();
        for k in 0..400 {
            let t = k as f64 * 0.002;
            let state = nominal_state(&model, t);
            planner.step(&state, [0.3, 0.0, 0.0], &mut plan).unwrap();
            c.step(&state, &plan, &mut out).unwrap();
            assert!(out.q_des_rad.iter().chain(&out.tau_ff_nm).all(|v| v.is_finite()));
            for (j, joint) in model.joints.iter().enumerate() {
                assert!(out.tau_ff_nm[j].abs() <= joint.torque_limit_nm + 1e-9);
            }
            // The loaded (stance) knee carries the gravity feed-forward, the swing knee hardly.
            let (stance_knee, swing_knee) =
                if plan.stance_foot == Foot::Left as i32 { (left_knee, right_knee) } else { (right_knee, left_knee) };
            assert!(out.tau_ff_nm[stance_knee].abs() > out.tau_ff_nm[swing_knee].abs(), "tick {k}");
        }
    }

    #[test]
    fn a_swing_foot_turned_far_from_the_heading_turns_gradually_and_a_near_one_at_once() {
        let heading = 0.3;
        // Within the jump: the heading from lift-off on.
        assert!((swing_yaw_target_rad(heading + 0.2, heading, 0.0) - heading).abs() < 1e-12);
        // 1 rad off (either side, across ±π too): 0.75 rad kept at lift-off, none by half the step.
        for (lift_off, sign) in [(heading + 1.0, 1.0), (heading - 1.0, -1.0)] {
            let at = |phase| swing_yaw_target_rad(lift_off, heading, phase);
            assert!((at(0.0) - (heading + sign * 0.75)).abs() < 1e-12, "{}", at(0.0));
            assert!((at(0.25) - (heading + sign * 0.375)).abs() < 1e-12);
            assert!((at(0.5) - heading).abs() < 1e-12 && (at(1.0) - heading).abs() < 1e-12);
        }
        // −3 and 3 rad are 2π − 6 = 0.28 rad apart (across ±π), not 6.
        let across = swing_yaw_target_rad(-3.0, 3.0, 0.0);
        assert!((across - (3.0 + std::f64::consts::TAU - 6.0 - SWING_YAW_JUMP_RAD)).abs() < 1e-9, "{across}");
    }

    #[test]
    fn the_srb_stance_law_changes_only_srb_mpc_hlip_commands_by_what_it_names() {
        let (model, mut planner, _) = controller();
        let n = model.joints.len();
        let on = HlipParams {
            torso_damping_nm_s_per_rad: [150.0, 25.0, 5.0],
            stance_joint_velocity_targets: true,
            cancel_swing_hip_roll: true,
            swing_joint_velocity_targets: false,
            baseline_law_while_recovering: false,
        };
        let build = |srb| {
            HlipController::new(model.clone(), vec![100.0; n], vec![1.0; n], HlipParams::BASELINE)
                .unwrap()
                .with_srb_params(srb)
        };
        let mut state = nominal_state(&model, 0.5);
        state.base_velocity_world_m_s = Some(Vec3 { x: 0.3, y: 0.05, z: 0.0 });
        state.angular_velocity_world_rad_s = Some(Vec3 { x: 0.02, y: 0.0, z: 0.0 });
        let mut plan = StepPlan::default();
        for k in 0..=250 {
            planner.step(&nominal_state(&model, k as f64 * 0.002), [0.3, 0.0, 0.0], &mut plan).unwrap();
        }
        let plan = plan;
        let stance = if plan.stance_foot == Foot::Left as i32 { 0 } else { 1 };
        let (mut default, mut changed) = (build(HlipParams::BASELINE), build(on));
        let command_while = |c: &mut HlipController, srb: bool, recovering: bool| {
            let mut out = JointCommand::default();
            if srb {
                c.step_with_wrench(&state, &plan, None, recovering, &mut out)
            } else {
                c.step(&state, &plan, &mut out)
            }
            .unwrap();
            out
        };
        let command = |c: &mut HlipController, srb: bool| command_while(c, srb, false);
        // hlip, the baseline, ignores the srb law.
        assert_eq!(command(&mut default, false), command(&mut changed, false));
        let (a, b) = (command(&mut default, true), command(&mut changed, true));
        let (stance_legs, swing_legs) = (&changed.legs[stance].joints, &changed.legs[1 - stance].joints);
        assert!(a.qd_des_rad_s.iter().all(|&v| v == 0.0));
        assert!(stance_legs.iter().any(|&j| b.qd_des_rad_s[j].abs() > 0.1), "stance targets follow the base");
        assert!(swing_legs.iter().all(|&j| b.qd_des_rad_s[j] == 0.0));
        // The stance hip roll: the extra damping on the roll rate, less the swing hip's roll torque.
        let (hip_stance, hip_swing) = (stance_legs[1], swing_legs[1]);
        let q = &state.joints.as_ref().unwrap();
        let tau_swing = b.tau_ff_nm[hip_swing]
            + b.kp_nm_per_rad[hip_swing] * (b.q_des_rad[hip_swing] - q.position_rad[hip_swing])
            - b.kd_nm_s_per_rad[hip_swing] * q.velocity_rad_s[hip_swing];
        let expected = a.tau_ff_nm[hip_stance] + (150.0 - 25.0) * 0.02 - tau_swing;
        assert!((b.tau_ff_nm[hip_stance] - expected).abs() < 1e-9, "{} vs {expected}", b.tau_ff_nm[hip_stance]);
        assert!(tau_swing.abs() > 1e-3, "the test exercises the cancellation");
        // The swing leg's velocity targets follow its reference (mid-swing, so it moves), the
        // stance leg's stay as they were; hlip still ignores it.
        let swing_on = HlipParams { swing_joint_velocity_targets: true, ..on };
        let mut swinging = build(swing_on);
        let c = command(&mut swinging, true);
        assert_eq!(command(&mut default, false), command(&mut swinging, false));
        let v = plan.swing_reference_velocity_world_m_s.unwrap();
        assert!(v.x.hypot(v.z) > 0.05, "mid-swing: {v:?}");
        assert!(swing_legs.iter().any(|&j| c.qd_des_rad_s[j].abs() > 0.1), "{:?}", c.qd_des_rad_s);
        assert!(stance_legs.iter().all(|&j| c.qd_des_rad_s[j] == b.qd_des_rad_s[j]));
        // Without the plan's velocity (an older stepping service) the targets stay zero.
        let older = StepPlan { swing_reference_velocity_world_m_s: None, ..plan.clone() };
        let mut c = JointCommand::default();
        swinging.step_with_wrench(&state, &older, None, false, &mut c).unwrap();
        assert!(swing_legs.iter().all(|&j| c.qd_des_rad_s[j] == 0.0));
        // baseline_law_while_recovering: during a recovery the baseline law, else the keys' law.
        let mut switching = build(HlipParams { baseline_law_while_recovering: true, ..on });
        assert_eq!(command(&mut switching, true), b, "walking: the steadier law");
        assert_eq!(command_while(&mut switching, true, true), a, "recovering: the baseline law");
        assert_eq!(command_while(&mut changed, true, true), b, "without the key a recovery changes nothing");
        assert_eq!(command(&mut switching, true), b);
    }

    #[test]
    fn missing_estimates_or_plans_are_errors_not_nan() {
        let (model, mut planner, mut c) = controller();
        let mut out = JointCommand::default();
        let mut plan = StepPlan::default();
        planner.step(&nominal_state(&model, 0.0), [0.0; 3], &mut plan).unwrap();
        let mut s = nominal_state(&model, 0.0);
        s.base_position_world_m = None;
        assert_eq!(c.step(&s, &plan, &mut out), Err(ControlError::Missing("base_position_world_m")));
        let mut s = nominal_state(&model, 0.0);
        s.joints.as_mut().unwrap().position_rad[3] = f64::NAN;
        assert!(matches!(c.step(&s, &plan, &mut out), Err(ControlError::NotFinite { .. })));
        let s = nominal_state(&model, 0.0);
        assert!(c.step(&s, &StepPlan::default(), &mut out).is_err(), "an empty plan is no plan");
        let mut bad = plan.clone();
        bad.heading_rad = f64::NAN;
        assert!(matches!(c.step(&s, &bad, &mut out), Err(ControlError::NotFinite { .. })));
    }
}
