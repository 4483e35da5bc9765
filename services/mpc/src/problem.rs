//! From the estimator's state and the stepping service's plan to one MPC problem: x₀ from the estimate,
//! I_G from the MJCF at the measured joints, the reference from the plan's command and heading, and
//! the contact of every horizon step from the plan's schedule (the current stance foot where it
//! stands, the swing foot at its planned foothold, later steps extrapolated at the command).

use std::sync::Arc;

use brace_core::msg::{BaseState, StepPlan};
use brace_core::{Kinematics, RobotModel};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use crate::qp::{MpcConfig, MpcProblem, StepContacts};
use crate::srb::{Body, Contact, StateVec};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ProblemError {
    #[error("{0} is missing")]
    Missing(&'static str),
    #[error("{0} is not finite")]
    NotFinite(&'static str),
}

/// A hand touching a wall: where, and the wall's normal (unit, from the wall to the robot).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandContact {
    pub point_world_m: Vector3<f64>,
    pub normal_world: Vector3<f64>,
}

pub struct ProblemBuilder {
    model: Arc<RobotModel>,
    pub config: MpcConfig,
    /// Nominal CoM height above the soles, m.
    com_height_m: f64,
    qpos: Vec<f64>,
}

fn vec3(v: Option<brace_core::msg::Vec3>, name: &'static str) -> Result<Vector3<f64>, ProblemError> {
    let v = v.ok_or(ProblemError::Missing(name))?.to_vector();
    if v.iter().all(|x| x.is_finite()) { Ok(v) } else { Err(ProblemError::NotFinite(name)) }
}

impl ProblemBuilder {
    pub fn new(model: Arc<RobotModel>, config: MpcConfig) -> anyhow::Result<Self> {
        let com_height_m = brace_core::kinematics::NominalStance::of(&model)?.com_above_soles_m;
        let qpos = model.keyframe("nominal")?.qpos.clone();
        Ok(ProblemBuilder { model, config, com_height_m, qpos })
    }

    /// Nominal CoM height above the soles, m (the HLIP's z0).
    pub fn com_height_m(&self) -> f64 {
        self.com_height_m
    }

    /// The MPC problem of `state` under `plan`, with `hands` (one entry per hand slot of the solver).
    pub fn build(
        &mut self,
        state: &BaseState,
        plan: &StepPlan,
        hands: &[Option<HandContact>],
    ) -> Result<MpcProblem, ProblemError> {
        let model = &*self.model;
        let rpy = vec3(state.rpy_rad, "rpy_rad")?;
        let com = vec3(state.com_position_world_m, "com_position_world_m")?;
        let omega = vec3(state.angular_velocity_world_rad_s, "angular_velocity_world_rad_s")?;
        let com_v = vec3(state.com_velocity_world_m_s, "com_velocity_world_m_s")?;
        let feet = [
            vec3(state.left_foot_world_m, "left_foot_world_m")?,
            vec3(state.right_foot_world_m, "right_foot_world_m")?,
        ];
        let q = state.orientation_world_wxyz.ok_or(ProblemError::Missing("orientation_world_wxyz"))?;
        let joints = state.joints.as_ref().ok_or(ProblemError::Missing("joints"))?;
        if joints.position_rad.len() != model.joints.len() || !joints.position_rad.iter().all(|v| v.is_finite()) {
            return Err(ProblemError::NotFinite("joints.position_rad"));
        }
        let orientation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        self.qpos[0..3].copy_from_slice(com.as_slice());
        self.qpos[3..7].copy_from_slice(&[orientation.w, orientation.i, orientation.j, orientation.k]);
        for (j, joint) in model.joints.iter().enumerate() {
            self.qpos[joint.qpos_index] = joints.position_rad[j];
        }
        let kin = Kinematics::new(model, &self.qpos);
        let body =
            Body { mass_kg: model.total_mass_kg(), inertia_world_kg_m2: kin.composite_inertia_world_kg_m2(model) };

        let mut x0 = StateVec::zeros();
        x0.fixed_rows_mut::<3>(0).copy_from(&rpy);
        x0.fixed_rows_mut::<3>(3).copy_from(&com);
        x0.fixed_rows_mut::<3>(6).copy_from(&omega);
        x0.fixed_rows_mut::<3>(9).copy_from(&com_v);

        // Reference: the plan's command at the plan's heading, level torso, nominal height.
        let command = plan.command.unwrap_or_default();
        let heading = if plan.header.is_some() { plan.heading_rad } else { rpy.z };
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), heading);
        let v_world = rot * Vector3::new(command.vx_m_s, command.vy_m_s, 0.0);
        let wz = command.wz_rad_s;
        // Flat ground under the lower foot (the stance foot while walking).
        let ground_z = feet[0].z.min(feet[1].z);
        let n = self.config.horizon;
        let dt = self.config.dt_s;
        let reference = (1..=n)
            .map(|k| {
                let t = k as f64 * dt;
                let mut x = StateVec::zeros();
                x[2] = heading + wz * t;
                x[3] = com.x + v_world.x * t;
                x[4] = com.y + v_world.y * t;
                x[5] = ground_z + self.com_height_m;
                x[8] = wz;
                x[9] = v_world.x;
                x[10] = v_world.y;
                x
            })
            .collect();

        // Contacts of each horizon step from the plan's schedule at the step's midpoint; with
        // `first_step_current_stance` the first step, whose input is the one applied now, gets the
        // plan's current stance (window 0, which a late touchdown extends) instead.
        let t_now = state.header.map(|h| h.sim_time_s).unwrap_or(0.0);
        let stance_left = plan.stance_foot == brace_core::msg::Foot::Left as i32;
        let stance_now = if stance_left { feet[0] } else { feet[1] };
        let foothold =
            plan.foothold_world_m.map(|f| f.to_vector()).unwrap_or(if stance_left { feet[1] } else { feet[0] });
        let two_steps = v_world * (2.0 * plan.step_period_s.max(0.0));
        let hand_contacts: Vec<Option<Contact>> =
            hands.iter().map(|h| h.map(|h| Contact::hand_on_wall(h.point_world_m, h.normal_world))).collect();
        // Window i's stance foot: the current one (0), the foothold (1), then each two steps later
        // at the command.
        let window_point = |i: usize| match i {
            0 => stance_now,
            _ if i % 2 == 1 => foothold + two_steps * ((i / 2) as f64),
            _ => stance_now + two_steps * ((i / 2) as f64),
        };
        // With `split_switching_steps`, a later step (k ≥ 1) in which the schedule switches stance:
        // the window it starts in and that window's share of the step.
        let switch_inside = |k: usize| -> Option<(usize, f64)> {
            if k == 0 || !self.config.split_switching_steps {
                return None;
            }
            let (t_start, t_end) = (t_now + k as f64 * dt, t_now + (k + 1) as f64 * dt);
            let i = plan.schedule.iter().position(|w| t_start < w.t_end_s)?;
            let end = plan.schedule[i].t_end_s;
            (i + 1 < plan.schedule.len() && end < t_end).then(|| (i, ((end - t_start) / dt).clamp(0.0, 1.0)))
        };
        // Window i's feet into `step`, their wrenches scaled by `duty`, the window's share of the step.
        let place = |step: &mut StepContacts, i: usize, yaw: f64, duty: f64| {
            let w = &plan.schedule[i];
            let mut foot = Contact::line_foot(window_point(i), yaw);
            if duty != 1.0 {
                foot.wrench_map *= duty;
            }
            for (slot, on) in [w.left_foot, w.right_foot].into_iter().enumerate() {
                if on && step.feet[slot].is_none() {
                    step.feet[slot] = Some(foot.clone());
                }
            }
        };
        let steps = (0..n)
            .map(|k| {
                let t_mid = t_now + (k as f64 + 0.5) * dt;
                let window = if k == 0 && self.config.first_step_current_stance {
                    (!plan.schedule.is_empty()).then_some(0)
                } else {
                    plan.schedule.iter().position(|w| t_mid < w.t_end_s)
                };
                let mut step = StepContacts { feet: [None, None], hands: hand_contacts.clone() };
                let yaw = heading + wz * (t_mid - t_now);
                match (window, switch_inside(k)) {
                    (Some(_), Some((i, share))) => {
                        place(&mut step, i, yaw, share);
                        place(&mut step, i + 1, yaw, 1.0 - share);
                    }
                    (Some(i), None) => place(&mut step, i, yaw, 1.0),
                    (None, _) => {
                        // No plan (standing) or past its end: both feet where they are.
                        step.feet =
                            [Some(Contact::line_foot(feet[0], heading)), Some(Contact::line_foot(feet[1], heading))];
                    }
                }
                step
            })
            .collect();
        Ok(MpcProblem { x0, yaw_rad: rpy.z, reference, body, gravity_m_s2: model.gravity_m_s2, steps })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::{ContactWindow, Foot, Header, JointState, Quat, Vec3, VelocityCommand};

    fn model() -> Arc<RobotModel> {
        Arc::new(RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap())
    }

    fn state(model: &RobotModel) -> BaseState {
        let key = model.keyframe("nominal").unwrap();
        let v = |x: f64, y: f64, z: f64| Some(Vec3 { x, y, z });
        BaseState {
            header: Some(Header { tick: 100, sim_time_s: 0.2 }),
            orientation_world_wxyz: Some(Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }),
            rpy_rad: v(0.0, 0.0, 0.0),
            angular_velocity_world_rad_s: v(0.0, 0.0, 0.0),
            com_position_world_m: v(0.03, 0.0, 0.69),
            com_velocity_world_m_s: v(0.3, 0.0, 0.0),
            left_foot_world_m: v(0.0, 0.1, 0.04),
            right_foot_world_m: v(0.03, -0.1, 0.0),
            joints: Some(JointState {
                position_rad: model.joints.iter().map(|j| key.qpos[j.qpos_index]).collect(),
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    /// Right stance until 0.3 s, then the left foot at its foothold, then the right foot again.
    fn plan() -> StepPlan {
        let w =
            |a: f64, b: f64, left: bool| ContactWindow { t_start_s: a, t_end_s: b, left_foot: left, right_foot: !left };
        StepPlan {
            header: Some(Header { tick: 100, sim_time_s: 0.2 }),
            stance_foot: Foot::Right as i32,
            step_period_s: 1.0 / 3.0,
            foothold_world_m: Some(Vec3 { x: 0.2, y: 0.1, z: 0.0 }),
            schedule: vec![w(0.2, 0.3, false), w(0.3, 0.633, true), w(0.633, 0.967, false)],
            command: Some(VelocityCommand { vx_m_s: 0.3, ..Default::default() }),
            ..Default::default()
        }
    }

    #[test]
    fn the_horizon_follows_the_plans_contact_schedule_and_footholds() {
        let model = model();
        let mut b = ProblemBuilder::new(model.clone(), MpcConfig::default()).unwrap();
        let p = b.build(&state(&model), &plan(), &[]).unwrap();
        // dt 0.04: steps 0 and 1 (midpoints 0.22, 0.26 s) in right stance, 2.. (0.30 s on) on the left.
        let stance: Vec<[bool; 2]> = p.steps.iter().map(|s| [s.feet[0].is_some(), s.feet[1].is_some()]).collect();
        assert_eq!(&stance[..3], &[[false, true], [false, true], [true, false]]);
        assert_eq!(stance[9], [true, false], "0.58 s is still the left step");
        let left = p.steps[2].feet[0].as_ref().unwrap();
        assert_eq!(left.point_world_m, Vector3::new(0.2, 0.1, 0.0), "the swing foot lands at the foothold");
        let right = p.steps[0].feet[1].as_ref().unwrap();
        assert_eq!(right.point_world_m, Vector3::new(0.03, -0.1, 0.0), "the stance foot where it stands");
        // The reference moves at the command from the current CoM, at the nominal height above the ground.
        assert!((p.reference[9][3] - (0.03 + 0.3 * 0.4)).abs() < 1e-12);
        assert!((p.reference[0][5] - 0.697).abs() < 0.01);
        assert!((p.body.mass_kg - 20.0).abs() < 0.5);
    }

    #[test]
    fn the_first_horizon_step_keeps_the_current_stance_foot_to_the_end_of_its_step() {
        let model = model();
        let config = MpcConfig { first_step_current_stance: true, ..MpcConfig::default() };
        let mut b = ProblemBuilder::new(model.clone(), config).unwrap();
        let stance = |p: &MpcProblem, k: usize| [p.steps[k].feet[0].is_some(), p.steps[k].feet[1].is_some()];
        // 10 ms before the switch at 0.3 s the first step's midpoint (0.31 s) lies in the left step,
        // but its input is applied now, while the right foot carries the robot.
        let mut s = state(&model);
        s.header = Some(Header { tick: 145, sim_time_s: 0.29 });
        let p = b.build(&s, &plan(), &[]).unwrap();
        assert_eq!(stance(&p, 0), [false, true]);
        assert_eq!(stance(&p, 1), [true, false]);
        // A late touchdown: the step's end (window 0) is now; the right foot still carries the robot.
        s.header = Some(Header { tick: 150, sim_time_s: 0.3 });
        let p = b.build(&s, &plan(), &[]).unwrap();
        assert_eq!(stance(&p, 0), [false, true]);
        assert_eq!(stance(&p, 1), [true, false]);
        // Off: the first step is the left foot's from 20 ms before the
        // switch on.
        let off = MpcConfig { first_step_current_stance: false, ..MpcConfig::default() };
        let mut midpoint = ProblemBuilder::new(model.clone(), off).unwrap();
        s.header = Some(Header { tick: 145, sim_time_s: 0.29 });
        assert_eq!(stance(&midpoint.build(&s, &plan(), &[]).unwrap(), 0), [true, false]);
    }

    #[test]
    fn a_later_step_with_a_switch_inside_gets_both_feet_for_their_shares_of_it() {
        let model = model();
        let config = MpcConfig { split_switching_steps: true, ..MpcConfig::default() };
        let mut b = ProblemBuilder::new(model.clone(), config).unwrap();
        // Now 0.2 s, switch at 0.3 s: step 2 covers 0.28..0.32 s, half right stance, half left.
        let p = b.build(&state(&model), &plan(), &[]).unwrap();
        let duty = |k: usize, slot: usize| p.steps[k].feet[slot].as_ref().map(|c| c.wrench_map[(2, 2)]);
        assert_eq!((duty(1, 0), duty(1, 1)), (None, Some(1.0)));
        let (left, right) = (duty(2, 0).unwrap(), duty(2, 1).unwrap());
        assert!((left - 0.5).abs() < 1e-9 && (right - 0.5).abs() < 1e-9, "{left} {right}");
        assert_eq!(p.steps[2].feet[0].as_ref().unwrap().point_world_m, Vector3::new(0.2, 0.1, 0.0));
        assert_eq!(p.steps[2].feet[1].as_ref().unwrap().point_world_m, Vector3::new(0.03, -0.1, 0.0));
        assert_eq!((duty(3, 0), duty(3, 1)), (Some(1.0), None));
        // 10 ms later the share moves with the clock (no jump at the step's midpoint).
        let mut s = state(&model);
        s.header = Some(Header { tick: 105, sim_time_s: 0.21 });
        let p = b.build(&s, &plan(), &[]).unwrap();
        let right = p.steps[2].feet[1].as_ref().unwrap().wrench_map[(2, 2)];
        assert!((right - 0.25).abs() < 1e-9, "{right}");
        // The first step is never split: its input is the one applied now.
        s.header = Some(Header { tick: 140, sim_time_s: 0.28 });
        let p = b.build(&s, &plan(), &[]).unwrap();
        assert!(p.steps[0].feet.iter().filter(|f| f.is_some()).count() == 1);
    }

    #[test]
    fn without_a_schedule_both_feet_stand_and_bad_estimates_are_errors() {
        let model = model();
        let mut b = ProblemBuilder::new(model.clone(), MpcConfig::default()).unwrap();
        let p = b.build(&state(&model), &StepPlan::default(), &[]).unwrap();
        assert!(p.steps.iter().all(|s| s.feet[0].is_some() && s.feet[1].is_some()));
        let mut s = state(&model);
        s.com_velocity_world_m_s = Some(Vec3 { x: f64::NAN, y: 0.0, z: 0.0 });
        assert_eq!(b.build(&s, &plan(), &[]).unwrap_err(), ProblemError::NotFinite("com_velocity_world_m_s"));
        s.com_velocity_world_m_s = None;
        assert_eq!(b.build(&s, &plan(), &[]).unwrap_err(), ProblemError::Missing("com_velocity_world_m_s"));
    }
}
