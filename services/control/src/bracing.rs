//! The recovery mode's part of the control service under srb-mpc-hlip, without I/O: it runs
//! [`Recovery`] on each tick's estimate, plan, MPC answer and walls, moves the bracing arm (the reach
//! by IK, the brace by τ = −Jᵀ F_h at reduced PD gains), and builds the stamped recovery state and
//! gait request that the node publishes.

use std::collections::VecDeque;
use std::sync::Arc;

use brace_core::config::BraceConfig;
use brace_core::msg::{self, BaseState, JointCommand, StepPlan};
use brace_core::node::tick_of;
use brace_core::{Kinematics, RobotModel};
use nalgebra::{Vector2, Vector3};
use prost::Message;

use crate::fallback::Fallback;
use crate::ik::{Arm, solve_arm};
use crate::recovery::{Inputs, Mode, Recovery, RecoveryParams};

/// Lockstep: control at tick k braces with the walls of the newest scan at or before k − this, and
/// waits for them (perception answers a scan after its tick's estimate): deterministic walls.
const WALLS_LAG_TICKS: u64 = 10;

/// The recovery mode's part of the control service (under srb-mpc-hlip).
pub(crate) struct Bracing {
    model: Arc<RobotModel>,
    pub(crate) recovery: Recovery,
    arms: [Arm; 2],
    walls: VecDeque<msg::WallList>,
    /// Ticks between LiDAR scans (scans fall on multiples of it).
    scan_period_ticks: u64,
    /// The gait request last sent (control/gait): a controller taking over from srb-mpc-hlip sends
    /// a plain one once if this was not.
    gait_sent: msg::GaitCommand,
    /// control.recovery.enabled: off, the arms stay at the nominal pose and no walls are waited for.
    pub(crate) enabled: bool,
    /// Fraction of the arm's PD gains while its hand braces.
    brace_arm_gain_scale: f64,
    /// The last tick of this run whose plan was on the gait's first step from standing.
    last_starting_tick: Option<u64>,
    /// Real time: the MPC's answers and perception's walls, each lost once too old (the node
    /// tracks them; the recovery state reports them).
    pub(crate) mpc_fallback: Fallback,
    pub(crate) walls_fallback: Fallback,
    /// Walls older than this many ticks are lost (control.recovery.walls_max_age_s).
    pub(crate) walls_max_age_ticks: u64,
}

/// Whether push detection skips this tick: the gait is on its first step from standing (a transient
/// off the walking orbit, not a push), or the MPC answer read was solved on such a step's plan.
/// Between MPC ticks control reads the newest answer, which can predate the first stance switch: at
/// 0.1 m/s the first touchdown fell on the tick after a solve, and that solve's starting-step
/// deviation raised a hand in an empty corridor.
fn detection_paused(plan_starting: bool, mpc_tick: Option<u64>, last_starting_tick: Option<u64>) -> bool {
    plan_starting || matches!((mpc_tick, last_starting_tick), (Some(solved), Some(last)) if solved <= last)
}

impl Bracing {
    pub(crate) fn new(model: Arc<RobotModel>, config: &BraceConfig) -> anyhow::Result<Self> {
        let arms = [Arm::new(&model, "left_hand", "left_shoulder")?, Arm::new(&model, "right_hand", "right_shoulder")?];
        let shoulder_radius_m = ["left_shoulder_geom", "right_shoulder_geom"]
            .iter()
            .map(|g| model.contact_sphere_index(g).map(|i| model.contact_spheres[i].radius_m))
            .collect::<Result<Vec<_>, _>>()?
            .into_iter()
            .fold(0.0, f64::max);
        let params = RecoveryParams { shoulder_radius_m, ..RecoveryParams::from_config(&config.control.recovery) };
        Ok(Bracing {
            recovery: Recovery::new(params),
            brace_arm_gain_scale: config.control.recovery.brace_arm_gain_scale,
            enabled: config.control.recovery.enabled,
            arms,
            walls: VecDeque::new(),
            scan_period_ticks: scan_period_ticks(config, &model),
            gait_sent: msg::GaitCommand::default(),
            last_starting_tick: None,
            mpc_fallback: Fallback::default(),
            walls_fallback: Fallback::default(),
            walls_max_age_ticks: ticks_of(config, &model, config.control.recovery.walls_max_age_s),
            model,
        })
    }

    pub(crate) fn walls_for(&self, tick: u64, lockstep: bool) -> Option<Option<&msg::WallList>> {
        if !self.enabled {
            return Some(None);
        }
        if !lockstep {
            return Some(self.walls.back().filter(|_| !self.walls_fallback.lost));
        }
        if tick < WALLS_LAG_TICKS {
            return Some(None);
        }
        let want = (tick - WALLS_LAG_TICKS) / self.scan_period_ticks * self.scan_period_ticks;
        // None: wait for that scan's walls.
        self.walls.iter().find(|w| tick_of(w.header) == want).map(Some)
    }

    /// The tick of the newest walls held (None: none this run).
    pub(crate) fn newest_walls_tick(&self) -> Option<u64> {
        self.walls.back().map(|w| tick_of(w.header))
    }

    pub(crate) fn offer_walls(&mut self, list: msg::WallList) {
        if self.walls.back().is_some_and(|w| tick_of(w.header) > tick_of(list.header)) {
            self.walls.clear(); // a new run
        }
        self.walls.push_back(list);
        while self.walls.len() > 8 {
            self.walls.pop_front();
        }
    }

    /// Another controller took over (hlip, stand): a recovery in progress ends, and the gait's fast
    /// steps, hold-still and clearances, which only srb-mpc-hlip's recovery sends and clears, go back
    /// to the plain gait. The recovery state (walking) and the gait request to publish, once.
    pub(crate) fn stand_down(&mut self, header: Option<msg::Header>) -> (Option<Vec<u8>>, Option<Vec<u8>>) {
        let rec = self.recovery.abandon().then(|| self.state_message(header, Mode::Walking, false).encode_to_vec());
        let plain = msg::GaitCommand::default();
        let gait = (self.gait_sent != plain).then(|| self.gait_request(header, plain));
        (rec, gait)
    }

    /// Under srb-mpc-hlip with the recovery mode off: the state (walking) and a plain gait request,
    /// every tick, as the MPC and the stepping wait for them in lockstep.
    pub(crate) fn idle(&mut self, header: Option<msg::Header>) -> (Vec<u8>, Vec<u8>) {
        let rec = self.state_message(header, Mode::Walking, false).encode_to_vec();
        (rec, self.gait_request(header, msg::GaitCommand::default()))
    }

    /// The recovery state's mode, fast steps and this run's counts (no brace yet).
    fn state_message(&self, header: Option<msg::Header>, mode: Mode, fast_steps: bool) -> msg::RecoveryState {
        msg::RecoveryState {
            header,
            mode: mode.name().into(),
            fast_steps,
            recoveries: self.recovery.recoveries,
            reaches: self.recovery.reaches,
            steps_without_wall: self.recovery.steps_without_wall,
            mpc_lost: self.mpc_fallback.lost,
            mpc_fallbacks: self.mpc_fallback.episodes,
            mpc_fallback_ticks: self.mpc_fallback.ticks,
            walls_lost: self.walls_fallback.lost,
            walls_fallbacks: self.walls_fallback.episodes,
            walls_fallback_ticks: self.walls_fallback.ticks,
            ..Default::default()
        }
    }

    /// `wanted`, stamped with the tick it answers, to publish on control/gait.
    fn gait_request(&mut self, header: Option<msg::Header>, mut wanted: msg::GaitCommand) -> Vec<u8> {
        wanted.header = header;
        let bytes = wanted.encode_to_vec();
        wanted.header = None;
        self.gait_sent = wanted;
        bytes
    }

    /// Runs the recovery for this tick and adds the arm's command to `out`. `measured` is the
    /// configuration and kinematics the walking controller built for this tick's command.
    pub(crate) fn apply(
        &mut self,
        state: &BaseState,
        plan: &StepPlan,
        mpc: Option<&msg::MpcSolution>,
        walls: Option<&msg::WallList>,
        (qpos, kin): (&[f64], &Kinematics),
        out: &mut JointCommand,
    ) -> (Vec<u8>, Vec<u8>) {
        let model = self.model.clone();
        let model = &*model;
        let h = state.header.unwrap_or_default();
        if h.tick == 0 {
            self.recovery.reset();
            self.last_starting_tick = None;
        }
        if plan.starting_step {
            self.last_starting_tick = Some(h.tick);
        }
        let site = |s: usize| kin.site_pos_world_m(model, s);
        let mpc = mpc.filter(|m| m.ok);
        let gait_starting =
            detection_paused(plan.starting_step, mpc.map(|m| tick_of(m.header)), self.last_starting_tick);
        let v = state.com_velocity_world_m_s.map(|v| v.to_vector()).unwrap_or_default();
        let (sh, ch) = plan.heading_rad.sin_cos();
        let contacts = state.contacts.unwrap_or_default();
        let empty = Vec::new();
        let inputs = Inputs {
            t_s: h.sim_time_s,
            velocity_deviation_m_s: mpc.map(|m| m.max_horizontal_velocity_deviation_m_s).unwrap_or(0.0),
            angular_deviation_rad_s: mpc.map(|m| m.max_tilt_rate_deviation_rad_s).unwrap_or(0.0),
            gait_starting,
            com_velocity_heading_m_s: Vector2::new(ch * v.x + sh * v.y, -sh * v.x + ch * v.y),
            heading_rad: plan.heading_rad,
            walls: walls.map(|w| &w.walls).unwrap_or(&empty),
            shoulders_world_m: [site(self.arms[0].shoulder_site), site(self.arms[1].shoulder_site)],
            hands_world_m: [site(self.arms[0].hand_site), site(self.arms[1].hand_site)],
            hand_forces_n: [contacts.left_hand_normal_force_n, contacts.right_hand_normal_force_n],
            planned_hand_forces_world_n: [
                mpc.and_then(|m| m.left_hand_force_world_n).map(|f| f.to_vector()).unwrap_or_default(),
                mpc.and_then(|m| m.right_hand_force_world_n).map(|f| f.to_vector()).unwrap_or_default(),
            ],
        };
        let before = self.recovery.mode().name();
        let o = self.recovery.step(&inputs);
        if o.mode.name() != before {
            tracing::debug!(t_s = h.sim_time_s, tick = h.tick, "recovery: {before} -> {}", o.mode.name());
        }
        let v3 = |v: &Vector3<f64>| msg::Vec3 { x: v.x, y: v.y, z: v.z };
        let mut rec = self.state_message(state.header, o.mode, o.fast_steps);
        if let Some(brace) = o.brace {
            let arm = &self.arms[brace.side];
            // Reach: the arm's joint targets from IK toward the point just beyond the wall. Brace:
            // toward where the hand is, at the reach's height, at reduced gains: the arm's PD only
            // holds the hand up, and the force on the wall is the MPC's (below). A PD pulling the
            // hand onto the wall's face kept pushing the body away from the wall after the push was
            // spent, across the corridor into the other wall.
            let hand = site(arm.hand_site);
            let target =
                if o.in_contact { Vector3::new(hand.x, hand.y, brace.target_world_m.z) } else { brace.target_world_m };
            let mut q_arm = qpos.to_vec();
            solve_arm(model, &mut q_arm, arm, &target, 3);
            for &ji in &arm.joints {
                out.q_des_rad[ji] = q_arm[model.joints[ji].qpos_index];
                out.qd_des_rad_s[ji] = 0.0;
                if o.in_contact {
                    out.kp_nm_per_rad[ji] *= self.brace_arm_gain_scale;
                    out.kd_nm_s_per_rad[ji] *= self.brace_arm_gain_scale;
                }
            }
            // Brace: the arm makes the wall push back with the MPC's hand force, τ = −Jᵀ F_h.
            if o.in_contact
                && let Some(f) = mpc
                    .and_then(|m| if brace.side == 0 { m.left_hand_force_world_n } else { m.right_hand_force_world_n })
            {
                let jac = kin.site_jacobian(model, arm.hand_site);
                let t = jac.jacp.transpose() * f.to_vector();
                for &ji in &arm.joints {
                    let joint = &model.joints[ji];
                    let limit = joint.torque_limit_nm;
                    out.tau_ff_nm[ji] = (out.tau_ff_nm[ji] - t[joint.dof_index]).clamp(-limit, limit);
                }
            }
            rec.hand = brace.side as u32;
            rec.has_target = true;
            rec.hand_target_world_m = Some(v3(&brace.target_world_m));
            rec.in_contact = o.in_contact;
            rec.contact_point_world_m = Some(v3(&brace.wall_point_world_m));
            rec.contact_normal_world = Some(v3(&brace.normal_world));
        }
        let clearances = o
            .foothold_clearances
            .iter()
            .map(|(point, normal, margin)| msg::FootholdClearance {
                point_world_m: Some(v3(point)),
                normal_world: Some(v3(normal)),
                margin_m: *margin,
            })
            .collect();
        let wanted = msg::GaitCommand {
            fast_steps: o.fast_steps,
            wide_steps: o.wide_steps,
            hold_still: o.hold_still,
            clearances,
            hand_force_world_n: o.hand_force_world_n.as_ref().map(v3),
            header: None,
        };
        (rec.encode_to_vec(), self.gait_request(state.header, wanted))
    }
}

/// Control ticks in `seconds` (at least 1).
fn ticks_of(config: &BraceConfig, model: &RobotModel, seconds: f64) -> u64 {
    let tick_s = model.timestep_s * f64::from(config.sim.control_decimation.max(1));
    ((seconds / tick_s).round() as u64).max(1)
}

/// Control ticks between LiDAR scans: the simulator scans every round(1 / (rate dt)) physics steps.
fn scan_period_ticks(config: &BraceConfig, model: &RobotModel) -> u64 {
    let rate_hz = config.sim.lidar_rate_hz;
    let decimation = f64::from(config.sim.control_decimation);
    let steps = (1.0 / (rate_hz * model.timestep_s)).round().max(1.0);
    ((steps / decimation.max(1.0)).round() as u64).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detection_waits_for_an_answer_solved_after_the_first_step_from_standing() {
        // The first step ends at tick 171: its plans up to 170 were starting.
        assert!(detection_paused(true, Some(170), Some(170)));
        // Tick 171, past the touchdown, still reads the answer solved at 170 on the starting plan.
        assert!(detection_paused(false, Some(170), Some(170)));
        // From the first answer solved after it, detection runs.
        assert!(!detection_paused(false, Some(172), Some(170)));
        // No answer, or a run that started walking (or standing) without a starting step seen.
        assert!(!detection_paused(false, None, Some(170)));
        assert!(!detection_paused(false, Some(10), None));
    }

    #[test]
    fn a_scan_every_50_physics_steps_is_one_every_25_control_ticks() {
        let model = RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap();
        let config = BraceConfig::default();
        // 20 Hz on 1 kHz physics, control every 2 steps.
        assert_eq!(scan_period_ticks(&config, &model), 25);
    }
}
