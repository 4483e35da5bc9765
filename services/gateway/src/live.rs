//! The gateway's view of the robot: the newest message of each key, folded into the JSON of
//! `GET /api/v1/state` and of the telemetry frames. Pure: the node feeds it decoded messages and the
//! wall clock's readings.

use std::collections::{BTreeMap, BTreeSet};

use brace_core::Controller;
use brace_core::config::RunConfig;
use brace_core::msg::{
    self, BaseState, GroundTruth, JointCommand, LidarScan, MpcSolution, Scenario, SimStatus, StepPlan, Vec3,
};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use prost::Message;
use serde_json::{Value, json};

/// A contact sensor reading above this counts as contact in the dashboard's view, N.
pub const CONTACT_THRESHOLD_N: f64 = 5.0;

/// Why the run counts as fallen (the evaluation's criteria, from ground truth: display only).
#[derive(Debug, Clone, PartialEq)]
pub struct Fall {
    pub t_s: f64,
    pub reason: &'static str,
}

/// The catalogue entries (proto/keys.toml) the gateway reads, one [`Inbox`] slot each: what it
/// subscribes to, the names a telemetry frame's `source_ticks` uses, and what a replay of the frames
/// feeds back (the graph's gateway node reads exactly these).
pub const SOURCES: [&str; 9] = [
    "sim_truth",
    "sim_status",
    "sim_lidar",
    "estimator_state",
    "step_plan",
    "mpc_solution",
    "perception_walls",
    "joint_cmd",
    "control_recovery",
];

/// The newest raw payload of each key, as the Zenoh callbacks leave them: a callback holds this lock
/// only to swap a buffer in (it runs on the thread that also delivers the control loop's messages, so
/// it must never wait on JSON being built). [`Live::absorb`] decodes them when a reader needs them.
#[derive(Debug, Default)]
pub struct Inbox {
    pub truth: Option<(Vec<u8>, f64)>,
    pub estimate: Option<Vec<u8>>,
    pub plan: Option<Vec<u8>>,
    pub mpc: Option<Vec<u8>>,
    pub status: Option<Vec<u8>>,
    pub lidar: Option<Vec<u8>>,
    pub joint_cmd: Option<Vec<u8>>,
    pub walls: Option<Vec<u8>>,
    pub recovery: Option<Vec<u8>>,
}

impl Inbox {
    /// Parks the newest payload of catalogue entry `source`, received at `arrived_s` (s on the
    /// node's monotonic clock); false for an entry that is not one of [`SOURCES`].
    pub fn park(&mut self, source: &str, bytes: Vec<u8>, arrived_s: f64) -> bool {
        let slot = match source {
            "sim_truth" => {
                self.truth = Some((bytes, arrived_s));
                return true;
            }
            "sim_status" => &mut self.status,
            "sim_lidar" => &mut self.lidar,
            "estimator_state" => &mut self.estimate,
            "step_plan" => &mut self.plan,
            "mpc_solution" => &mut self.mpc,
            "perception_walls" => &mut self.walls,
            "joint_cmd" => &mut self.joint_cmd,
            "control_recovery" => &mut self.recovery,
            _ => return false,
        };
        *slot = Some(bytes);
        true
    }
}

#[derive(Debug, Default)]
pub struct Live {
    pub estimate: Option<BaseState>,
    pub truth: Option<GroundTruth>,
    pub plan: Option<StepPlan>,
    pub mpc: Option<MpcSolution>,
    pub status: Option<SimStatus>,
    pub lidar: Option<LidarScan>,
    /// The newest walls from perception (the robot's own view).
    pub detected: Option<msg::WallList>,
    /// The control's recovery mode (srb-mpc-hlip): mode, hand target, contact.
    pub recovery: Option<msg::RecoveryState>,
    /// The controller named in the newest joint command (the one in force).
    pub controller: Option<String>,
    /// The controller this gateway last commanded (a switch, or a reset's), until the joint commands
    /// name it: a reset right after a switch keeps the switched one, not the one still in force.
    commanded_controller: Option<String>,
    pub scene: Option<Scenario>,
    /// The velocity command sent over REST since the last reset (a live command lasts until then).
    pub velocity_commanded: Option<msg::VelocityCommand>,
    /// The scene may have changed (a new run started): the node asks the simulator for it.
    pub scene_stale: bool,
    pub fallen: Option<Fall>,
    first_com_z_m: Option<f64>,
    last_truth_tick: Option<u64>,
    /// LiDAR tick already sent in a telemetry frame.
    lidar_sent_tick: Option<u64>,
    /// Services with a liveliness token now.
    pub alive: BTreeSet<String>,
    /// Accepted pushes so far.
    pub pushes_sent: u64,
    pub viewer_url: Option<String>,
    /// When the newest truth arrived, s on the node's monotonic clock.
    pub last_truth_wall_s: Option<f64>,
    /// The tick of the message held from each of [`SOURCES`]: what a frame was built from.
    source_ticks: BTreeMap<&'static str, u64>,
}

fn arr(v: &Option<Vec3>) -> [f64; 3] {
    v.map(|v| [v.x, v.y, v.z]).unwrap_or([0.0; 3])
}

fn rot(q: &Option<msg::Quat>) -> UnitQuaternion<f64> {
    match q {
        Some(q) if (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z) > 1e-12 => {
            UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z))
        }
        _ => UnitQuaternion::identity(),
    }
}

/// `v` (world) in the frame turned by `yaw` about z.
fn to_heading(v: [f64; 3], yaw: f64) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]
}

fn round(x: f64, digits: i32) -> f64 {
    let p = 10f64.powi(digits);
    (x * p).round() / p
}

fn r3(v: [f64; 3]) -> [f64; 3] {
    [round(v[0], 5), round(v[1], 5), round(v[2], 5)]
}

/// The face line of a wall at floor level in world x-y (scenarios/README.md geometry): from the
/// wall's start (x = -1 m) to its end.
pub fn wall_segment(w: &msg::Wall) -> [[f64; 2]; 2] {
    let sign = if w.side == msg::WallSide::Left as i32 { 1.0 } else { -1.0 };
    let yaw = -sign * w.yaw_deg.to_radians();
    let (s, c) = yaw.sin_cos();
    let pivot = [0.0, sign * w.distance_m];
    let at = |x: f64| [pivot[0] + c * x, pivot[1] + s * x];
    [at(-1.0), at(w.length_m - 1.0)]
}

fn side_name(side: i32) -> &'static str {
    if side == msg::WallSide::Left as i32 { "left" } else { "right" }
}

fn walls_json(scene: &Option<Scenario>) -> Value {
    let walls = scene.as_ref().map(|s| s.walls.as_slice()).unwrap_or(&[]);
    Value::Array(
        walls
            .iter()
            .map(|w| {
                let side = side_name(w.side);
                json!({
                    "side": side, "distance_m": w.distance_m, "yaw_deg": w.yaw_deg, "tilt_deg": w.tilt_deg,
                    "length_m": w.length_m, "height_m": w.height_m, "segment_world_xy_m": wall_segment(w),
                })
            })
            .collect(),
    )
}

fn take<M: prost::Message + Default>(slot: &mut Option<Vec<u8>>) -> Option<M> {
    slot.take().and_then(|b| M::decode(b.as_slice()).ok())
}

fn detected_json(list: &Option<msg::WallList>) -> Value {
    let walls = list.as_ref().map(|l| l.walls.as_slice()).unwrap_or(&[]);
    Value::Array(
        walls
            .iter()
            .map(|w| {
                let side = side_name(w.side);
                let (a, b) = (w.start_world_m.unwrap_or_default(), w.end_world_m.unwrap_or_default());
                json!({
                    "side": side, "distance_m": round(w.distance_m, 4), "length_m": round(w.length_m, 3),
                    "normal_angle_world_rad": round(w.normal_angle_world_rad, 5),
                    "offset_std_m": round(w.var_offset_m2.sqrt(), 5), "angle_std_rad": round(w.var_angle_rad2.sqrt(), 6),
                    "points": w.points,
                    "segment_world_xy_m": [[round(a.x, 3), round(a.y, 3)], [round(b.x, 3), round(b.y, 3)]],
                })
            })
            .collect(),
    )
}

impl Live {
    /// Decodes what arrived since the last call (the newest of each key; older ones were replaced).
    /// The fall check runs on the truths it sees: a fall is a lasting state, so sampling finds it.
    pub fn absorb(&mut self, inbox: &mut Inbox, run: &RunConfig) {
        if let Some((bytes, arrived_s)) = inbox.truth.take()
            && let Ok(t) = GroundTruth::decode(bytes.as_slice())
        {
            self.on_truth(t, run);
            self.last_truth_wall_s = Some(arrived_s);
        }
        if let Some(m) = take::<BaseState>(&mut inbox.estimate) {
            self.hold("estimator_state", m.header);
            self.estimate = Some(m);
        }
        if let Some(m) = take::<StepPlan>(&mut inbox.plan) {
            self.hold("step_plan", m.header);
            self.plan = Some(m);
        }
        if let Some(m) = take::<MpcSolution>(&mut inbox.mpc) {
            self.hold("mpc_solution", m.header);
            self.mpc = Some(m);
        }
        if let Some(m) = take::<SimStatus>(&mut inbox.status) {
            self.hold("sim_status", m.header);
            self.status = Some(m);
        }
        if let Some(m) = take::<LidarScan>(&mut inbox.lidar) {
            self.hold("sim_lidar", m.header);
            self.lidar = Some(m);
        }
        if let Some(m) = take::<JointCommand>(&mut inbox.joint_cmd) {
            self.hold("joint_cmd", m.header);
            self.on_joint_command(&m);
        }
        if let Some(m) = take::<msg::WallList>(&mut inbox.walls) {
            self.hold("perception_walls", m.header);
            self.detected = Some(m);
        }
        if let Some(m) = take::<msg::RecoveryState>(&mut inbox.recovery) {
            self.hold("control_recovery", m.header);
            self.recovery = Some(m);
        }
    }

    /// Notes the tick of the message now held from `source` (none: a message without a header).
    fn hold(&mut self, source: &'static str, header: Option<msg::Header>) {
        match header {
            Some(h) => self.source_ticks.insert(source, h.tick),
            None => self.source_ticks.remove(source),
        };
    }

    pub fn on_truth(&mut self, t: GroundTruth, run: &RunConfig) {
        let h = t.header.unwrap_or_default();
        if self.last_truth_tick.is_some_and(|last| h.tick < last) || self.last_truth_tick.is_none() {
            // A new run (the simulator restarted at tick 0), or the first one we see.
            self.fallen = None;
            self.first_com_z_m = None;
            self.scene_stale = true;
            self.lidar = None;
            self.lidar_sent_tick = None;
            self.detected = None;
            self.recovery = None;
            for dropped in ["sim_lidar", "perception_walls", "control_recovery"] {
                self.source_ticks.remove(dropped);
            }
        }
        self.last_truth_tick = Some(h.tick);
        self.hold("sim_truth", t.header);
        let com_z = t.com_position_world_m.map(|p| p.z).unwrap_or(0.0);
        let first = *self.first_com_z_m.get_or_insert(com_z);
        if self.fallen.is_none() {
            let (roll, pitch, _) = rot(&t.base_orientation_world_wxyz).euler_angles();
            let c = t.contacts.unwrap_or_default();
            let reason =
                run.instant_failure(c.torso_ground || c.torso_wall, roll, pitch, first - com_z).map(|f| f.name());
            if let Some(reason) = reason {
                self.fallen = Some(Fall { t_s: h.sim_time_s, reason });
            }
        }
        self.truth = Some(t);
    }

    pub fn on_joint_command(&mut self, c: &JointCommand) {
        if self.controller.as_deref() != Some(c.controller.as_str()) {
            self.controller = Some(c.controller.clone());
            if self.commanded_controller.as_deref() == Some(c.controller.as_str()) {
                self.commanded_controller = None;
            }
        }
    }

    /// The gateway sent `name` on cmd/controller.
    pub fn on_controller_commanded(&mut self, name: &str) {
        self.commanded_controller = (self.controller.as_deref() != Some(name)).then(|| name.to_string());
    }

    /// The controller a reset keeps when its request names none: the one last commanded here while
    /// it has not yet taken over, else the one in force.
    pub fn controller_to_keep(&self) -> Option<String> {
        self.commanded_controller.clone().or_else(|| self.controller.clone())
    }

    /// Whether the data is a recording played back (`brace replay --to-stack` says so in its status).
    pub fn is_replay(&self) -> bool {
        self.status.as_ref().is_some_and(|s| s.mode == msg::TimingMode::Replay as i32)
    }

    /// Newest tick seen on sim/truth.
    pub fn tick(&self) -> Option<u64> {
        self.last_truth_tick
    }

    /// standing | walking | fallen | idle (no run) | finished | stopped | error.
    pub fn mode(&self) -> &'static str {
        let state = self.status.as_ref().map(|s| s.state).unwrap_or(msg::SimState::Unspecified as i32);
        if self.fallen.is_some() {
            return "fallen";
        }
        match msg::SimState::try_from(state).unwrap_or(msg::SimState::Unspecified) {
            msg::SimState::Finished => "finished",
            msg::SimState::Stopped => "stopped",
            msg::SimState::Error => "error",
            msg::SimState::Idle => "idle",
            _ if self.truth.is_none() => "idle",
            _ => match self.controller.as_deref() {
                Some(c) if c.parse::<Controller>().is_ok_and(Controller::steps) => "walking",
                _ => "standing",
            },
        }
    }

    fn heading(&self) -> f64 {
        match (&self.plan, &self.estimate) {
            (Some(p), _) => p.heading_rad,
            (None, Some(e)) => e.rpy_rad.map(|r| r.z).unwrap_or(0.0),
            _ => 0.0,
        }
    }

    fn command(&self) -> [f64; 3] {
        self.plan.as_ref().and_then(|p| p.command).map(|c| [c.vx_m_s, c.vy_m_s, c.wz_rad_s]).unwrap_or([0.0; 3])
    }

    fn forces(&self) -> Value {
        let c = self.estimate.as_ref().and_then(|e| e.contacts).unwrap_or_default();
        json!({
            "left_foot_n": round(c.left_foot_normal_force_n, 2),
            "right_foot_n": round(c.right_foot_normal_force_n, 2),
            "left_hand_n": round(c.left_hand_normal_force_n, 2),
            "right_hand_n": round(c.right_hand_normal_force_n, 2),
        })
    }

    fn estimate_json(&self) -> Value {
        let Some(e) = &self.estimate else { return Value::Null };
        let yaw = self.heading();
        json!({
            "tick": e.header.map(|h| h.tick),
            "rpy_rad": r3(arr(&e.rpy_rad)),
            "angular_velocity_world_rad_s": r3(arr(&e.angular_velocity_world_rad_s)),
            "com_world_m": r3(arr(&e.com_position_world_m)),
            "com_velocity_world_m_s": r3(arr(&e.com_velocity_world_m_s)),
            "com_velocity_heading_m_s": r3(to_heading(arr(&e.com_velocity_world_m_s), yaw)),
            "base_world_m": r3(arr(&e.base_position_world_m)),
            "left_foot_world_m": r3(arr(&e.left_foot_world_m)),
            "right_foot_world_m": r3(arr(&e.right_foot_world_m)),
            "left_foot_contact": e.left_foot_contact,
            "right_foot_contact": e.right_foot_contact,
        })
    }

    fn truth_json(&self) -> Value {
        let Some(t) = &self.truth else { return Value::Null };
        let (roll, pitch, yaw) = rot(&t.base_orientation_world_wxyz).euler_angles();
        let w = arr(&t.base_angular_velocity_world_rad_s);
        let c = t.contacts.unwrap_or_default();
        json!({
            "note": "simulator ground truth: for display and evaluation only, never fed to a controller",
            "rpy_rad": r3([roll, pitch, yaw]),
            "angular_velocity_heading_rad_s": r3(to_heading(w, yaw)),
            "com_world_m": r3(arr(&t.com_position_world_m)),
            "com_velocity_heading_m_s": r3(to_heading(arr(&t.com_velocity_world_m_s), self.heading())),
            "push_force_world_n": r3(arr(&t.push_force_world_n)),
            "contacts": {
                "torso_ground": c.torso_ground, "torso_wall": c.torso_wall,
                "left_shoulder_wall": c.left_shoulder_wall, "right_shoulder_wall": c.right_shoulder_wall,
                "left_hand_wall": c.left_hand_wall, "right_hand_wall": c.right_hand_wall,
                "left_foot_ground": c.left_foot_ground, "right_foot_ground": c.right_foot_ground,
            },
        })
    }

    fn mpc_json(&self) -> Value {
        let Some(m) = &self.mpc else { return Value::Null };
        json!({
            "tick": m.header.map(|h| h.tick), "ok": m.ok, "error": m.error, "solve_us": round(m.solve_us, 1),
            "iterations": m.iterations, "solves": m.solves, "failed_solves": m.failed_solves,
            "max_velocity_deviation_m_s": round(m.max_velocity_deviation_m_s, 4),
            "max_angular_velocity_deviation_rad_s": round(m.max_angular_velocity_deviation_rad_s, 4),
        })
    }

    fn sim_json(&self) -> Value {
        let Some(s) = &self.status else { return Value::Null };
        let state = msg::SimState::try_from(s.state).unwrap_or(msg::SimState::Unspecified);
        let rtt = s.command_round_trip.unwrap_or_default();
        json!({
            "state": format!("{state:?}").to_lowercase(),
            "error": s.error,
            "deadline_misses": s.deadline_misses,
            "rejected_commands": s.rejected_commands,
            "pushes_applied": s.pushes_applied,
            "command_round_trip_p50_us": round(rtt.p50_us, 1),
            "command_round_trip_p99_us": round(rtt.p99_us, 1),
        })
    }

    /// The recovery mode as the control publishes it; null before its first message.
    fn recovery_json(&self) -> Value {
        let Some(r) = &self.recovery else { return Value::Null };
        let point = |v: &Option<Vec3>, on: bool| if on { json!(r3(arr(v))) } else { Value::Null };
        json!({
            "mode": r.mode,
            "hand": if r.hand == 0 { "left" } else { "right" },
            "hand_target_world_m": point(&r.hand_target_world_m, r.has_target),
            "in_contact": r.in_contact,
            "contact_point_world_m": point(&r.contact_point_world_m, r.in_contact),
            "contact_normal_world": point(&r.contact_normal_world, r.in_contact),
            "fast_steps": r.fast_steps,
            "reaches": r.reaches,
            "recoveries": r.recoveries,
            "steps_without_wall": r.steps_without_wall,
            "mpc_lost": r.mpc_lost,
            "mpc_fallbacks": r.mpc_fallbacks,
            "mpc_fallback_ticks": r.mpc_fallback_ticks,
            "walls_lost": r.walls_lost,
            "walls_fallbacks": r.walls_fallbacks,
            "walls_fallback_ticks": r.walls_fallback_ticks,
        })
    }

    /// The body of `GET /api/v1/state`.
    pub fn state_json(&self) -> Value {
        let h = self.truth.as_ref().and_then(|t| t.header).unwrap_or_default();
        let plan = self.plan.as_ref().map(|p| {
            json!({
                "stance_foot": match msg::Foot::try_from(p.stance_foot) {
                    Ok(msg::Foot::Left) => "left", Ok(msg::Foot::Right) => "right", _ => "none" },
                "step_period_s": p.step_period_s, "phase": round(p.phase, 4), "fast_steps": p.fast_steps,
                "heading_rad": round(p.heading_rad, 5), "foothold_world_m": r3(arr(&p.foothold_world_m)),
                "rejected_velocity_commands": p.rejected_velocity_commands,
            })
        });
        let c = self.estimate.as_ref().and_then(|e| e.contacts).unwrap_or_default();
        json!({
            "tick": self.last_truth_tick,
            "t_s": h.sim_time_s,
            "mode": self.mode(),
            "controller": self.controller,
            "scenario": self.scene.as_ref().map(|s| s.name.clone()),
            "fallen": self.fallen.as_ref().map(|f| json!({"t_s": f.t_s, "reason": f.reason})),
            "command": {"vx": self.command()[0], "vy": self.command()[1], "wz": self.command()[2]},
            "estimate": self.estimate_json(),
            "truth": self.truth_json(),
            "contacts": {
                "left_foot": c.left_foot_normal_force_n > CONTACT_THRESHOLD_N,
                "right_foot": c.right_foot_normal_force_n > CONTACT_THRESHOLD_N,
                "left_hand": c.left_hand_normal_force_n > CONTACT_THRESHOLD_N,
                "right_hand": c.right_hand_normal_force_n > CONTACT_THRESHOLD_N,
                "forces_n": self.forces(),
            },
            "walls": walls_json(&self.scene),
            "detected_walls": detected_json(&self.detected),
            "plan": plan,
            "mpc": self.mpc_json(),
            "recovery": self.recovery_json(),
            "sim": self.sim_json(),
        })
    }

    /// LiDAR hits in world x-y, from the scan and the estimator's pose (the robot's own view).
    fn lidar_points(&self, scan: &LidarScan) -> Vec<[f64; 2]> {
        let Some(e) = &self.estimate else { return vec![] };
        let r = rot(&e.orientation_world_wxyz);
        let base = Vector3::from(arr(&e.base_position_world_m));
        let sensor = Vector3::from(arr(&scan.sensor_position_body_m));
        scan.ranges_m
            .iter()
            .enumerate()
            .filter(|(_, d)| d.is_finite())
            .map(|(i, d)| {
                let a = scan.angle_min_rad + i as f64 * scan.angle_increment_rad;
                let p = base + r * (sensor + Vector3::new(d * a.cos(), d * a.sin(), 0.0));
                [round(p.x, 3), round(p.y, 3)]
            })
            .collect()
    }

    /// One telemetry frame (the WebSocket's unit): decimated state, forces, mode, and the LiDAR points
    /// when a scan arrived since the previous frame.
    pub fn telemetry_frame(&mut self) -> Value {
        let h = self.truth.as_ref().and_then(|t| t.header).unwrap_or_default();
        let mut frame = json!({
            "tick": self.last_truth_tick,
            "t_s": h.sim_time_s,
            "publish_unix_time_s": self.truth.as_ref().map(|t| t.publish_unix_time_s),
            "mode": self.mode(),
            "replay": self.is_replay(),
            "controller": self.controller,
            "fallen": self.fallen.is_some(),
            "fallen_reason": self.fallen.as_ref().map(|f| f.reason),
            "scenario": self.scene.as_ref().map(|s| s.name.clone()),
            "command": self.command(),
            "estimate": self.estimate_json(),
            "truth": self.truth_json(),
            "forces": self.forces(),
            "mpc": self.mpc_json(),
            "walls": walls_json(&self.scene),
            "detected_walls": detected_json(&self.detected),
            "recovery": self.recovery_json(),
            "hand_target_world_m": self
                .recovery
                .as_ref()
                .filter(|r| r.has_target)
                .map(|r| r3(arr(&r.hand_target_world_m))),
            "source_ticks": self.source_ticks,
        });
        if let Some(scan) = &self.lidar {
            let tick = scan.header.map(|h| h.tick);
            if tick != self.lidar_sent_tick {
                self.lidar_sent_tick = tick;
                frame["lidar_points_world_xy_m"] = json!(self.lidar_points(scan));
            }
        }
        frame
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::{Header, Quat};

    fn truth(tick: u64, com_z: f64, roll: f64) -> GroundTruth {
        let q = UnitQuaternion::from_euler_angles(roll, 0.0, 0.0);
        GroundTruth {
            header: Some(Header { tick, sim_time_s: tick as f64 * 0.002 }),
            base_orientation_world_wxyz: Some(Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
            com_position_world_m: Some(Vec3 { x: 0.0, y: 0.0, z: com_z }),
            ..Default::default()
        }
    }

    #[test]
    fn a_fall_latches_until_a_new_run_starts() {
        let run = RunConfig::default();
        let mut live = Live::default();
        live.on_truth(truth(0, 0.7, 0.0), &run);
        assert!(live.scene_stale, "the first run asks for its scene");
        live.scene_stale = false;
        live.on_truth(truth(1, 0.7, 0.1), &run);
        assert!(live.fallen.is_none());
        live.on_truth(truth(2, 0.7, 0.35), &run);
        assert_eq!(live.fallen.as_ref().unwrap().reason, "roll");
        live.on_truth(truth(3, 0.7, 0.0), &run);
        assert_eq!(live.mode(), "fallen");
        live.on_truth(truth(4, 0.55, 0.0), &run);
        assert_eq!(live.fallen.as_ref().unwrap().reason, "roll", "the first cause stays");
        live.on_truth(truth(0, 0.7, 0.0), &run);
        assert!(live.fallen.is_none() && live.scene_stale, "tick 0 again: a new run");
        live.on_truth(truth(1, 0.58, 0.0), &run);
        assert_eq!(live.fallen.as_ref().unwrap().reason, "com_drop");
    }

    #[test]
    fn the_sources_are_what_the_graph_says_the_gateway_reads_and_each_has_a_slot() {
        let graph = brace_core::graph::Graph::get();
        let reads: BTreeSet<&str> = graph.node("gateway").unwrap().reads.iter().map(String::as_str).collect();
        assert_eq!(reads, SOURCES.into_iter().collect());
        let mut inbox = Inbox::default();
        for source in SOURCES {
            assert!(inbox.park(source, vec![1], 0.0), "{source}");
        }
        assert!(inbox.truth.is_some() && inbox.recovery.is_some() && inbox.walls.is_some());
        assert!(!inbox.park("cmd_push", vec![1], 0.0), "not read by the gateway");
    }

    #[test]
    fn absorb_decodes_only_the_newest_payload_of_each_key() {
        let mut inbox = Inbox {
            truth: Some((truth(7, 0.7, 0.0).encode_to_vec(), 1.5)),
            joint_cmd: Some(JointCommand { controller: "stand".into(), ..Default::default() }.encode_to_vec()),
            status: Some(b"not protobuf \xff".to_vec()),
            ..Default::default()
        };
        let mut live = Live::default();
        live.absorb(&mut inbox, &RunConfig::default());
        assert_eq!(
            (live.tick(), live.last_truth_wall_s, live.controller.as_deref()),
            (Some(7), Some(1.5), Some("stand"))
        );
        assert!(live.status.is_none(), "an undecodable payload is dropped");
        assert_eq!(live.telemetry_frame()["source_ticks"], json!({"sim_truth": 7}), "a command without a header");
        assert!(inbox.truth.is_none() && inbox.joint_cmd.is_none() && inbox.status.is_none());
        live.absorb(&mut inbox, &RunConfig::default());
        assert_eq!(live.tick(), Some(7), "nothing new: nothing changes");
    }

    #[test]
    fn walls_become_floor_segments_and_lidar_points_land_on_them() {
        let wall = msg::Wall {
            side: msg::WallSide::Left as i32,
            distance_m: 0.5,
            length_m: 20.0,
            height_m: 1.2,
            ..Default::default()
        };
        let seg = wall_segment(&wall);
        assert_eq!(seg, [[-1.0, 0.5], [19.0, 0.5]]);
        let turned = msg::Wall { yaw_deg: 90.0, ..wall };
        let [_, end] = wall_segment(&turned);
        assert!((end[0]).abs() < 1e-9 && (end[1] - (0.5 - 19.0)).abs() < 1e-9, "far end turned toward the robot");

        let mut live = Live {
            estimate: Some(BaseState {
                orientation_world_wxyz: Some(Quat { w: 1.0, ..Default::default() }),
                base_position_world_m: Some(Vec3 { x: 1.0, y: 0.0, z: 0.7 }),
                ..Default::default()
            }),
            lidar: Some(LidarScan {
                header: Some(Header { tick: 10, sim_time_s: 0.02 }),
                angle_min_rad: std::f64::consts::FRAC_PI_2,
                angle_increment_rad: 0.1,
                ranges_m: vec![0.5, f64::INFINITY],
                sensor_position_body_m: Some(Vec3::default()),
                ..Default::default()
            }),
            ..Default::default()
        };
        let f = live.telemetry_frame();
        let pts = f["lidar_points_world_xy_m"].as_array().unwrap();
        assert_eq!(pts.len(), 1, "beams without a hit are left out");
        assert!((pts[0][0].as_f64().unwrap() - 1.0).abs() < 1e-3 && (pts[0][1].as_f64().unwrap() - 0.5).abs() < 1e-3);
        assert!(live.telemetry_frame().get("lidar_points_world_xy_m").is_none(), "each scan is sent once");
    }

    #[test]
    fn a_frame_is_marked_as_a_replay_only_while_the_status_says_so() {
        let mut live = Live::default();
        live.on_truth(truth(5, 0.7, 0.0), &RunConfig::default());
        let status = |mode: msg::TimingMode| SimStatus {
            state: msg::SimState::Running as i32,
            mode: mode as i32,
            ..Default::default()
        };
        live.status = Some(status(msg::TimingMode::RealTime));
        assert_eq!(live.telemetry_frame()["replay"], false);
        live.status = Some(status(msg::TimingMode::Replay));
        assert_eq!(live.telemetry_frame()["replay"], true);
    }

    #[test]
    fn state_marks_truth_and_reports_mode_controller_and_contacts() {
        let mut live = Live::default();
        assert_eq!(live.mode(), "idle");
        live.on_truth(truth(5, 0.7, 0.0), &RunConfig::default());
        live.status = Some(SimStatus { state: msg::SimState::Running as i32, ..Default::default() });
        live.on_joint_command(&JointCommand { controller: "hlip".into(), ..Default::default() });
        live.estimate = Some(BaseState {
            contacts: Some(msg::ContactSensors { left_foot_normal_force_n: 150.0, ..Default::default() }),
            ..Default::default()
        });
        let s = live.state_json();
        assert_eq!(s["mode"], "walking");
        assert_eq!(s["controller"], "hlip");
        assert_eq!(s["tick"], 5);
        assert!(s["truth"]["note"].as_str().unwrap().contains("ground truth"));
        assert_eq!(s["contacts"]["left_foot"], true);
        assert_eq!(s["contacts"]["right_foot"], false);
        assert_eq!(s["sim"]["state"], "running");
        assert_eq!(s["recovery"], Value::Null, "no recovery state yet");
    }

    #[test]
    fn a_reset_keeps_the_controller_just_switched_to_before_the_joint_commands_name_it() {
        let mut live = Live::default();
        let joint = |name: &str| JointCommand { controller: name.into(), ..Default::default() };
        assert_eq!(live.controller_to_keep(), None);
        live.on_joint_command(&joint("stand"));
        assert_eq!(live.controller_to_keep().as_deref(), Some("stand"));
        // Switched, and the joint commands still come from the old controller: the switch stays.
        live.on_controller_commanded("srb-mpc-hlip");
        live.on_joint_command(&joint("stand"));
        assert_eq!(live.controller_to_keep().as_deref(), Some("srb-mpc-hlip"));
        live.on_joint_command(&joint("srb-mpc-hlip"));
        assert_eq!(live.controller_to_keep().as_deref(), Some("srb-mpc-hlip"));
        // Once it has taken over, a change made elsewhere (not through this gateway) is the newest.
        live.on_joint_command(&joint("hlip"));
        assert_eq!(live.controller_to_keep().as_deref(), Some("hlip"));
        // A switch to the controller already in force leaves nothing pending.
        live.on_controller_commanded("hlip");
        live.on_joint_command(&joint("stand"));
        assert_eq!(live.controller_to_keep().as_deref(), Some("stand"));
    }

    #[test]
    fn the_recovery_state_and_hand_target_reach_state_and_telemetry_until_a_new_run() {
        let mut live = Live::default();
        live.on_truth(truth(5, 0.7, 0.0), &RunConfig::default());
        let mut inbox = Inbox {
            recovery: Some(
                msg::RecoveryState {
                    mode: "reaching".into(),
                    hand: 1,
                    has_target: true,
                    hand_target_world_m: Some(Vec3 { x: 0.1, y: -0.53, z: 1.0 }),
                    reaches: 1,
                    ..Default::default()
                }
                .encode_to_vec(),
            ),
            ..Default::default()
        };
        live.absorb(&mut inbox, &RunConfig::default());
        let s = live.state_json();
        assert_eq!(s["recovery"]["mode"], "reaching");
        assert_eq!(s["recovery"]["hand"], "right");
        assert_eq!(s["recovery"]["contact_point_world_m"], Value::Null, "not in contact yet");
        assert_eq!(s["recovery"]["reaches"], 1);
        let f = live.telemetry_frame();
        assert_eq!(f["hand_target_world_m"], json!([0.1, -0.53, 1.0]));
        live.on_truth(truth(0, 0.7, 0.0), &RunConfig::default());
        assert_eq!(live.telemetry_frame()["hand_target_world_m"], Value::Null, "a new run starts without one");
    }
}
