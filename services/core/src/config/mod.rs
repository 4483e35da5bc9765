//! Typed configuration (`config/brace.toml`). Each service reads its own section; defaults work out
//! of the box, and unknown keys are errors (a misspelt key must not fall back silently).
//!
//! Every key is declared once, in its section's [`config_section!`]: its doc, type, default and
//! range. config/brace.toml is that declaration rendered ([`documented_toml`], `brace config
//! --defaults`), and a test holds the two equal.

#[macro_use]
pub mod section;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use section::{KeyDoc, Section};

use crate::Controller;

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BraceConfig {
    /// See [`ROOT_KEYS`].
    pub robot_id: String,
    pub zenoh: ZenohConfig,
    pub sim: SimConfig,
    pub control: ControlConfig,
    pub stepping: SteppingConfig,
    pub mpc: MpcConfig,
    pub run: RunConfig,
    pub gateway: GatewayConfig,
    pub estimator: EstimatorConfig,
    pub perception: PerceptionConfig,
}

/// The keys outside every section.
pub const ROOT_KEYS: &[KeyDoc] = &[KeyDoc {
    key: "robot_id",
    doc: &[" Every key expression is brace/<robot_id>/... (one robot per id on a Zenoh network)."],
    range: None,
}];

/// config/brace.toml's header: what the file is and how to change it.
const HEADER: &[&str] = &[
    " brace configuration: one file for `brace up`, `brace run`, `brace service`, containers and tests.",
    " Every key below is at its default: `brace config --defaults` prints this file, from the one place",
    " each key is declared (services/core/src/config). Pass another file with `--config FILE` (or",
    " BRACE_CONFIG); it may `extends = \"brace.toml\"` and set only what it changes. An unknown key is",
    " an error.",
];

impl Default for BraceConfig {
    fn default() -> Self {
        BraceConfig {
            robot_id: "brace".into(),
            zenoh: ZenohConfig::default(),
            sim: SimConfig::default(),
            control: ControlConfig::default(),
            stepping: SteppingConfig::default(),
            mpc: MpcConfig::default(),
            run: RunConfig::default(),
            gateway: GatewayConfig::default(),
            estimator: EstimatorConfig::default(),
            perception: PerceptionConfig::default(),
        }
    }
}

impl BraceConfig {
    /// Every section with its path, in config/brace.toml's order.
    pub fn sections(&self) -> [(&'static str, &dyn Section); 11] {
        [
            ("zenoh", &self.zenoh),
            ("sim", &self.sim),
            ("control.stand", &self.control.stand),
            ("control.recovery", &self.control.recovery),
            ("control.srb_stance", &self.control.srb_stance),
            ("stepping", &self.stepping),
            ("mpc", &self.mpc),
            ("run", &self.run),
            ("gateway", &self.gateway),
            ("estimator", &self.estimator),
            ("perception", &self.perception),
        ]
    }

    /// Every section's range check, then the checks that tie keys together.
    pub fn validate(&self) -> Result<(), String> {
        for (path, section) in self.sections() {
            section.check_ranges(path)?;
        }
        self.control.recovery.relations()?;
        self.stepping.relations()?;
        self.mpc.relations()
    }
}

/// The configuration as documented TOML: the header, then every key with its doc, its range and
/// its value in `config` (config/brace.toml is this for the defaults).
pub fn documented_toml(config: &BraceConfig) -> Result<String, String> {
    let mut out = String::new();
    for line in HEADER {
        out.push_str(&format!("#{line}\n"));
    }
    let root_values = toml::Table::from_iter([("robot_id".to_string(), config.robot_id.clone().into())]);
    out.push('\n');
    section::render_keys(&mut out, ROOT_KEYS, &root_values)?;
    for (path, s) in config.sections() {
        section::render_section(&mut out, path, s)?;
    }
    Ok(out)
}

config_section! {
    /// The launcher (`brace up`, `brace run`) listens on `endpoint`; the simulator and every
    /// `brace service NAME` connect to it. Peer mode on loopback, no multicast scouting: no router
    /// needed. For a deployment with a router: mode = "client" and connect = ["tcp/router:7447"].
    pub struct ZenohConfig {
        /// The endpoint the launcher listens on and the simulator and standalone services connect to.
        pub endpoint: String = "tcp/127.0.0.1:7447".into();
        /// "peer" or "client".
        pub mode: String = "peer".into();
        /// Further endpoints to connect to (a router, say).
        pub connect: Vec<String> = vec![];
        /// Further endpoints to listen on.
        pub listen: Vec<String> = vec![];
        /// A zenoh JSON5 config file applied first ("" none); the keys above override it.
        pub config_file: String = String::new();
    }
}

config_section! {
    /// The MuJoCo simulator (sim/brace_sim, which reads its defaults from this file and checks the
    /// values' bounds). Physics runs at 1 kHz, the MJCF's timestep.
    pub struct SimConfig {
        /// The controllers run every this many physics steps (1: 1 kHz, 2: 500 Hz; 1, 2, 4, 5 or 10).
        pub control_decimation: u32 = 2;
        /// LiDAR scans per second.
        pub lidar_rate_hz: f64 = 20.0;
        /// Beams per scan, evenly spaced over 360°.
        pub lidar_beams: u32 = 360;
        /// The LiDAR's shortest range, m.
        pub lidar_range_min_m: f64 = 0.1;
        /// The LiDAR's longest range, m.
        pub lidar_range_max_m: f64 = 8.0;
        /// The LiDAR's range noise, standard deviation, m.
        pub lidar_range_noise_std_m: f64 = 0.005;
        /// The fraction of beams that return nothing, at random.
        pub lidar_dropout_fraction: f64 = 0.0;
        /// Gyro noise, standard deviation, rad/s.
        pub imu_gyro_noise_std_rad_s: f64 = 0.002;
        /// The gyro's constant bias (x, y, z), rad/s.
        pub imu_gyro_bias_rad_s: [f64; 3] = [0.0, 0.0, 0.0];
        /// Accelerometer noise, standard deviation, m/s².
        pub imu_accel_noise_std_m_s2: f64 = 0.02;
        /// The accelerometer's constant bias (x, y, z), m/s².
        pub imu_accel_bias_m_s2: [f64; 3] = [0.0, 0.0, 0.0];
        /// Orientation error of the IMU's attitude estimate, rad (std of a small random rotation).
        pub imu_orientation_noise_std_rad: f64 = 0.001;
        /// Joint position noise, standard deviation, rad.
        pub joint_position_noise_std_rad: f64 = 0.0;
        /// Joint velocity noise, standard deviation, rad/s.
        pub joint_velocity_noise_std_rad_s: f64 = 0.0;
        /// Lockstep: a service silent this long ends the run with an error naming it, s.
        pub lockstep_timeout_s: f64 = 10.0;
        /// Lockstep: sensors are re-sent at this interval while waiting (covers subscription races), s.
        pub lockstep_resend_s: f64 = 0.2;
        /// Lockstep: poll for the joint command this long (yielding the core) before blocking, µs;
        /// polling halves the round trip, 0 always blocks.
        pub lockstep_spin_us: f64 = 1000.0;
        /// Real time: a joint command older than this makes the motor drivers apply damping only, s.
        pub realtime_command_deadline_s: f64 = 0.02;
        /// The motor drivers' damping without a fresh command, N m s/rad.
        pub realtime_damping_nm_s_per_rad: f64 = 2.0;
        /// The simulator publishes its status this often, s.
        pub status_period_s: f64 = 1.0;
    }
}

config_section! {
    /// Joint PD gains toward the nominal pose (the MJCF keyframe `nominal`), per joint group; the
    /// walking controllers use the same gains toward their own targets. Legs in the order hip yaw,
    /// hip roll, hip pitch, knee, ankle; arms shoulder pitch, roll, yaw, elbow.
    pub struct StandConfig {
        /// The legs' stiffness, N m/rad.
        pub kp_leg: [f64; 5] = [800.0, 800.0, 800.0, 900.0, 250.0], range(0.0, 10000.0);
        /// The legs' damping, N m s/rad. It absorbs a foot's impact: much less and a leg on the
        /// ground rings like a spring, so a hard landing after a push bounces the robot off its feet
        /// (docs/design.md).
        pub kd_leg: [f64; 5] = [30.0, 30.0, 30.0, 30.0, 4.0], range(0.0, 1000.0);
        /// The arms' stiffness, N m/rad.
        pub kp_arm: [f64; 4] = [60.0, 60.0, 30.0, 40.0], range(0.0, 10000.0);
        /// The arms' damping, N m s/rad.
        pub kd_arm: [f64; 4] = [1.0, 1.0, 0.5, 0.8], range(0.0, 1000.0);
        /// Feed-forward −Jᵀ F holding the body weight on the feet (the SRB model: the torso carries
        /// the mass).
        pub gravity_compensation: bool = true;
    }
}

config_section! {
    /// The recovery mode under srb-mpc-hlip (the paper's III-G; services/control/src/recovery.rs):
    /// a push is detected when the MPC's predicted horizontal CoM velocity or tilt (roll, pitch)
    /// rates deviate from the reference by more than the thresholds below; then, with a wall within
    /// reach_m of the shoulder on the fall side, the hand reaches for it, braces (the MPC adds its
    /// force), and lets go once the state is back near the reference. `brace run --json` reports the
    /// deviations a run reached.
    pub struct RecoveryConfig {
        /// The recovery mode on (false: the MPC without hands, config/no-hands.toml).
        pub enabled: bool = true;
        /// Push detection: the predicted CoM velocity's deviation, m/s (the paper's 0.4, in
        /// config/paper-detection.toml, reads this robot's walking sway as a push).
        pub velocity_deviation_m_s: f64 = 0.7, range(0.0, 10.0);
        /// Push detection: the predicted tilt rates' deviation, rad/s (the paper's 0.2).
        pub angular_deviation_rad_s: f64 = 0.5, range(0.0, 50.0);
        /// A wall is in reach when the shoulder is at most this far from it, m.
        pub reach_m: f64 = 0.65, range(0.0, 2.0);
        /// While reaching, the hand aims this far beyond the wall's face (a firm touch), m.
        pub press_m: f64 = 0.03, range(0.0, 0.2);
        /// The reach's target lies this far ahead of the shoulder along the gait's heading, m.
        pub reach_ahead_m: f64 = 0.05, range(-0.5, 0.5);
        /// A hand touches a wall when its contact sensor reads more than this, N.
        pub contact_force_n: f64 = 5.0, range(0.1, 100.0);
        /// While bracing, the arm's PD holds the hand where it is at this fraction of its gains: the
        /// force on the wall is then the MPC's (τ = −Jᵀ F_h), and a body moving off the wall is not
        /// pushed further.
        pub brace_arm_gain_scale: f64 = 0.2, range(0.0, 1.0);
        /// The stepping strategy: 1/5 s steps from the push until walking again.
        pub fast_steps: bool = true;
        /// Stand still while the hand reaches and braces, then walk on at the commanded speed (a
        /// hand dragged along the wall by a walking body yaws it with the wall's friction).
        pub hold_still: bool = true;
        /// Hold still from the push (true), or only once the hand touches the wall (false: the hand
        /// reaches while the gait walks on; with thresholds that detect small pushes, holding still
        /// from the push brakes a body the steps alone would have caught).
        pub hold_still_while_reaching: bool = true;
        /// From the push until walking again, footholds keep this far from the faces of the walls
        /// perception sees, m (0: unlimited).
        pub foothold_wall_margin_m: f64 = 0.0, range(0.0, 1.0);
        /// A reach that touches nothing this long after the push gives up, s.
        pub reach_timeout_s: f64 = 0.8, range(0.0, 10.0);
        /// Bracing lasts at least this long, s.
        pub min_hold_s: f64 = 0.5, range(0.0, 60.0);
        /// Bracing lasts at most this long, s.
        pub max_hold_s: f64 = 3.0, range(0.0, 60.0);
        /// Bracing ends once the MPC's velocity deviation stays under this, m/s, ...
        pub settle_velocity_m_s: f64 = 0.15, range(0.0, 10.0);
        /// ... and its tilt-rate deviation under this, rad/s, ...
        pub settle_angular_rad_s: f64 = 0.1, range(0.0, 50.0);
        /// ... for this long, s.
        pub settle_s: f64 = 0.3, range(0.0, 60.0);
        /// The letting-go hand returns to the nominal pose over this long, still at fast steps, s.
        pub release_s: f64 = 0.4, range(0.0, 10.0);
        /// A bracing hand that feels under 5 N this long has left the wall (the body moved off it)
        /// and lets go, s. Too short, and a body rebounding off the wall drops the hand it needs.
        pub contact_lost_s: f64 = 0.1, range(0.0, 10.0);
        /// While bracing, the hand counts as on the wall (the MPC plans its force, the arm applies
        /// it) only while its sensor felt the wall within this, s; in a longer gap the arm reaches
        /// again, the MPC plans without the hand, and a push detected toward the other wall (the body
        /// rebounding) sends the other hand. At contact_lost_s or above it never binds.
        pub contact_felt_within_s: f64 = 0.1, range(0.0, 10.0);
        /// While a hand braces, the stepping's HLIP predicts the pre-impact state with the wall's
        /// force on the robot (the MPC's hand force), so the steps take only the share of the push
        /// the hand does not (false: both correct the whole push).
        pub hand_force_in_steps: bool = false;
        /// A push detected with no wall in reach of the fall side's hand (open ground, or only a
        /// wall on the other side) recovers by stepping alone: fast steps and the recovery's stance
        /// law, no hand, until calm (as a brace settles) or max_hold_s. False: the gait walks on.
        pub step_without_wall: bool = true;
        /// A hand reaches only while the CoM approaches the wall at most this fast (heading-frame
        /// lateral speed), m/s; a push detected with the body faster is met by stepping alone, and
        /// the hand reaches once the steps have slowed it, if it is still pushed (an arm held out
        /// into a wall the body meets fast is struck back). 10: no limit.
        pub reach_max_approach_m_s: f64 = 10.0, range(0.0, 10.0);
        /// A push detected within this long of a hand touching a wall while walking is the wall's
        /// (in a narrow corridor the hand brushes the wall and the body rolls over the thresholds):
        /// it is met by stepping, and no hand reaches until the window has passed, s (0: off).
        pub wall_touch_window_s: f64 = 1.0, range(0.0, 10.0);
        /// A shoulder touches a wall while walking (and opens wall_touch_window_s as a hand's touch
        /// does) when its sphere comes within this of the face perception sees and the CoM
        /// accelerates away from that wall faster than shoulder_touch_accel_m_s2: a wall leaning in
        /// meets the shoulder in the gait's sway before any hand, and the bump is no push, m
        /// (perception sees a face at the LiDAR's height, 0.1 m under the shoulders: a wall leaning
        /// in 10 degrees is 0.018 m nearer there; 0: off).
        pub shoulder_touch_clearance_m: f64 = 0.03, range(0.0, 0.2);
        /// The CoM's lateral acceleration away from the wall (over the last 20 ms) that makes a
        /// shoulder near it a touch, m/s²: the gait's own sway turns back from a wall at about
        /// 1.5 m/s², a push toward it accelerates the body the other way.
        pub shoulder_touch_accel_m_s2: f64 = 4.0, range(0.0, 100.0);
        /// A push detected while the CoM accelerates sideways faster than this (over the last
        /// 20 ms) is too strong for the hand: it is met by the recovery's steps alone until walking
        /// again, m/s² (a 100 N push 0.1 m above the CoM gives about 8 m/s² on this robot, 120 N
        /// about 9.2: an arm held out into a wall the body meets at over 1 m/s is struck back and
        /// yaws the body, where a step catches it; 100: no limit).
        pub reach_max_lateral_accel_m_s2: f64 = 8.4, range(0.0, 100.0);
        /// A push detected within this long of walking again after a recovery (a brace released,
        /// or steps alone ended) is met by stepping, and no hand reaches until it has passed: the
        /// gait's return from fast steps to the walking period leaves the body off the orbit the
        /// MPC's reference follows, and the deviation reads as a push (walking 0.5 m/s between
        /// walls tilted 8 degrees in, a shoulder's touch sets off 3 s of steps, and the first
        /// walking step after them crosses the threshold), s (0: off).
        pub walking_again_window_s: f64 = 0.0, range(0.0, 10.0);
        /// Real time: walls scanned longer ago than this are stale (perception is lost): no wall
        /// is in reach, so a push is met by steps, until a scan's walls come again, s (4 LiDAR
        /// periods at 20 Hz; lockstep waits for each scan's walls instead).
        pub walls_max_age_s: f64 = 0.2, range(0.01, 10.0);
    }
}

impl RecoveryConfig {
    /// Its ranges and the checks that tie its keys together.
    pub fn validate(&self) -> Result<(), String> {
        self.check_ranges("control.recovery")?;
        self.relations()
    }

    fn relations(&self) -> Result<(), String> {
        if self.min_hold_s > self.max_hold_s {
            return Err(format!(
                "control.recovery.min_hold_s = {} must not exceed max_hold_s = {}",
                self.min_hold_s, self.max_hold_s
            ));
        }
        Ok(())
    }
}

config_section! {
    /// srb-mpc-hlip's stance and swing legs at the joint level (services/control/src/hlip.rs).
    /// `hlip`, the paper's baseline, always runs the baseline law (`SrbStanceConfig::BASELINE`):
    /// torso damping [25, 25, 5] and false for the four switches.
    #[derive(Copy)]
    pub struct SrbStanceConfig {
        /// Torso damping through the stance hip (roll, pitch, yaw), N m s/rad: the roll damping
        /// narrows the walking roll-rate band.
        pub torso_damping_nm_s_per_rad: [f64; 3] = [150.0, 25.0, 5.0], range(0.0, 1000.0);
        /// The stance joints' velocity targets: those that keep the foot still while the base
        /// moves at its estimate, level (true), or zero (false: the joint damping brakes the leg's
        /// natural swing under the body, and that torque rolls the torso).
        pub stance_joint_velocity_targets: bool = true;
        /// The stance hip's roll torque also takes the swing hip's (its reaction) off the torso.
        pub cancel_swing_hip_roll: bool = true;
        /// The swing joints' velocity targets: those that move the foot at the plan's swing
        /// reference velocity while the base moves at its estimate (true), or zero (false: the joint
        /// damping drags the foot behind its reference, so it lands late). True narrows the
        /// roll-rate band but loses pushes (config/paper-roll-band.toml turns it on).
        pub swing_joint_velocity_targets: bool = false;
        /// While the recovery mode is not walking (a hand reaching, bracing or letting go, or
        /// stepping), the legs run the baseline law instead: the recovery was tuned with it.
        pub baseline_law_while_recovering: bool = true;
    }
}

impl SrbStanceConfig {
    /// The law of `hlip`, the paper's baseline: the stance hip's torso damping only, zero joint
    /// velocity targets, the swing hip's roll torque left on the torso.
    pub const BASELINE: SrbStanceConfig = SrbStanceConfig {
        torso_damping_nm_s_per_rad: [25.0, 25.0, 5.0],
        stance_joint_velocity_targets: false,
        cancel_swing_hip_roll: false,
        swing_joint_velocity_targets: false,
        baseline_law_while_recovering: false,
    };
}

#[derive(Debug, Clone, Deserialize, Serialize, Default, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    pub stand: StandConfig,
    pub recovery: RecoveryConfig,
    pub srb_stance: SrbStanceConfig,
}

config_section! {
    /// The stepping service (services/stepping): HLIP's step placement, its limits, its forward
    /// speed feedback and the touchdown rules. Lateral distances are between the feet, in the
    /// heading frame.
    pub struct SteppingConfig {
        /// Nominal lateral distance between the feet, m.
        pub step_width_m: f64 = 0.20, range(0.05, 0.5);
        /// A step's lateral distance from the stance foot at least, m (the swing foot never crosses
        /// the stance leg; a larger minimum lets the inner foot, stepping first after a sideways
        /// push, land too far out for the outer foot's step to catch the CoM).
        pub min_step_lateral_m: f64 = 0.10, range(0.0, 0.5);
        /// A step's lateral distance from the stance foot at most, m.
        pub max_step_lateral_m: f64 = 0.4, range(0.05, 0.8);
        /// The same maximum while the recovery steps fast with no hand (its `stepping` mode, until it
        /// walks again), m: a sideways push on open ground needs wider steps than walking does. While
        /// a hand reaches or braces the steps keep to max_step_lateral_m: a wider step toward the
        /// wall, then the rebound across that wide stance, dropped paper-grid pushes of 30-100 N.
        pub fast_step_max_lateral_m: f64 = 0.6, range(0.05, 0.8);
        /// A step's forward (or backward) distance from the stance foot at most, m.
        pub max_step_forward_m: f64 = 0.5, range(0.05, 1.0);
        /// Forward speed feedback on HLIP: the orbit is planned for the followed command times
        /// (1 + c), and after each step c grows by this gain times the step's relative speed error
        /// (0: pure HLIP, which walks about a third slower than commanded).
        pub speed_feedback_gain: f64 = 0.3, range(0.0, 1.0);
        /// The controllers under which the speed feedback acts (the one in force: the start
        /// controller, then cmd/controller); under the others the gait is pure HLIP and c is reset.
        /// The hlip baseline stays the paper's pure HLIP; add "hlip" to give it the feedback.
        pub speed_feedback_controllers: Vec<Controller> = vec![Controller::SrbMpcHlip];
        /// |c| at most.
        pub speed_correction_max: f64 = 0.6, range(0.0, 1.0);
        /// Steps with a larger mean speed error (a push), fast or held-still steps, and commands
        /// under speed_feedback_min_command_m_s leave c alone, m/s.
        pub speed_feedback_max_error_m_s: f64 = 0.25, range(0.0, 2.0);
        /// Commands slower than this leave c alone, m/s.
        pub speed_feedback_min_command_m_s: f64 = 0.1, range(0.01, 2.0);
        /// The swing foot's apex above the ground under hlip (the paper's baseline) and stand, m
        /// (its 7-point vertical Bézier peaks there at mid-swing).
        pub swing_apex_m: f64 = 0.07, range(0.02, 0.2);
        /// The same under srb-mpc-hlip, m. The foot meets the ground with a vertical speed
        /// proportional to the apex (about 0.26 m/s at 0.07), and that impact rolls the torso.
        pub srb_mpc_hlip_swing_apex_m: f64 = 0.07, range(0.02, 0.2);
        /// Path keeping: HLIP's lateral orbit is planned for the commanded vy minus this gain times
        /// the CoM's mean lateral offset, over the last two steps, from the line the followed command
        /// traces from the start (see path_keeping_after_recovery_back_to_line), 1/s; not during a
        /// recovery.
        /// 0: off (the first step from standing then leaves the robot about 0.14 m toward the first
        /// swing foot's side for good: between walls, nearer one than the other).
        pub path_keeping_gain_per_s: f64 = 0.0, range(0.0, 10.0);
        /// The path keeping's velocity at most, m/s.
        pub path_keeping_max_m_s: f64 = 0.1, range(0.0, 0.5);
        /// After a recovery the path keeping walks back to the line the run started on (true) or
        /// keeps to a new line from where the recovery ended (false): between walls the first
        /// keeps the body midway, where a later push finds the most room to either wall.
        pub path_keeping_after_recovery_back_to_line: bool = false;
        /// The controllers under which the path keeping acts (the one in force).
        pub path_keeping_controllers: Vec<Controller> = vec![Controller::SrbMpcHlip];
        /// The foot that takes the gait's first step, "left" or "right" (`brace run --mirror`
        /// starts on the other one, so a mirrored scenario's whole run is the mirror image).
        pub first_swing_foot: String = "left".into();
        /// The step period, s (the paper's 1/3 s).
        pub step_period_s: f64 = 1.0 / 3.0, range(0.1, 1.0);
        /// The recovery's fast steps' period, s (the paper's 1/5 s).
        pub fast_step_period_s: f64 = 1.0 / 5.0, range(0.1, 1.0);
        /// When the recovery's wide fast steps (its `stepping` mode, no hand) begin mid-step, the
        /// step under way ends at the fast period, or this long from then if it is already past
        /// it, s (0: it keeps its period and the fast steps begin at the next; a bracing hand's
        /// fast steps always begin at the next).
        pub fast_step_cut_current_min_s: f64 = 0.0, range(0.0, 1.0);
        /// The followed command's rate limit: m/s² for vx and vy, rad/s² for wz.
        pub command_accel_limits: [f64; 3] = [0.4, 0.4, 1.0], range(0.01, 20.0);
        /// While holding still (a brace) the followed command goes to zero this fast: m/s², m/s²,
        /// rad/s².
        pub hold_still_decel: [f64; 3] = [1.5, 1.5, 2.0], range(0.01, 20.0);
        /// A swing foot that lands after this fraction of its step ends the step there (the stance
        /// switches at touchdown, not at the clock; > 1: never; docs/design.md).
        pub early_touchdown_phase: f64 = 0.7, range(0.3, 2.0);
        /// A swing foot still in the air at its step's end keeps the old stance up to this fraction
        /// of the period longer (0: never).
        pub late_touchdown_max_fraction: f64 = 0.25, range(0.0, 1.0);
        /// Meanwhile its reference sinks below the foothold this fast, m/s.
        pub late_touchdown_descent_m_s: f64 = 0.5, range(0.0, 2.0);
        /// The stance foot off the ground and the swing foot on it this long ends the step at any
        /// phase: the body's weight went over to the swing foot (a swing from a wide stance scuffs
        /// the ground and the stance leg, driven by a force it can no longer push with, flings its
        /// foot), so the feet swap roles now, s (0: off; the step ends at touchdown or the clock).
        pub stance_lifted_switch_s: f64 = 0.0, range(0.0, 1.0);
    }
}

impl SteppingConfig {
    /// The other foot takes the first step.
    pub fn mirror_first_swing_foot(&mut self) {
        self.first_swing_foot = if self.first_swing_foot == "left" { "right" } else { "left" }.to_string();
    }

    /// The swing apex under `controller`, m: `srb_mpc_hlip_swing_apex_m` under srb-mpc-hlip,
    /// `swing_apex_m` under the others (`hlip`, the paper's baseline, and `stand`).
    pub fn swing_apex_under(&self, controller: Controller) -> f64 {
        if controller == Controller::SrbMpcHlip { self.srb_mpc_hlip_swing_apex_m } else { self.swing_apex_m }
    }

    /// Its ranges and the checks that tie its keys together.
    pub fn validate(&self) -> Result<(), String> {
        self.check_ranges("stepping")?;
        self.relations()
    }

    fn relations(&self) -> Result<(), String> {
        if !matches!(self.first_swing_foot.as_str(), "left" | "right") {
            return Err(format!(
                "stepping.first_swing_foot = {:?} must be \"left\" or \"right\"",
                self.first_swing_foot
            ));
        }
        if self.fast_step_max_lateral_m < self.min_step_lateral_m {
            return Err("stepping: fast_step_max_lateral_m must be >= min_step_lateral_m".into());
        }
        if !(self.min_step_lateral_m <= self.step_width_m && self.step_width_m <= self.max_step_lateral_m) {
            return Err(format!(
                "stepping: min_step_lateral_m ({}) <= step_width_m ({}) <= max_step_lateral_m ({}) does not hold",
                self.min_step_lateral_m, self.step_width_m, self.max_step_lateral_m
            ));
        }
        Ok(())
    }
}

config_section! {
    /// The SRB-MPC (services/mpc; controller srb-mpc-hlip): its horizon, weights, contact limits,
    /// solver bounds, and the push detection's reference.
    pub struct MpcConfig {
        /// Horizon length, steps.
        pub horizon: usize = 10, range(1, 50);
        /// Step of the horizon, s.
        pub dt_s: f64 = 0.04, range(0.001, 1.0);
        /// Move blocking: the horizon's steps in consecutive blocks that share one input vector
        /// (the lengths sum to horizon; [] = every step its own). A block is split where the contacts
        /// change inside it; the states and the contact timing keep the full resolution, and fewer
        /// inputs make a smaller QP (`brace bench mpc`).
        pub input_blocks: Vec<usize> = vec![1, 1, 3, 5];
        /// State weights: roll, pitch, yaw; CoM x, y, z; angular velocity x, y, z; CoM velocity x,
        /// y, z. Yaw is left to the stepping's heading and the stance hip's yaw damping; the
        /// horizontal CoM position to the stepping (a weight on it makes the stance foot brake the
        /// CoM's lateral swing, so HLIP's steps land too wide).
        pub q: [f64; 12] = [100.0, 100.0, 0.0, 0.0, 0.0, 300.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], range(0.0, 1e6);
        /// Input weight on forces, N⁻².
        pub r_force: f64 = 1e-4, range(1e-12, 1e3);
        /// Input weight on moments, (N m)⁻².
        pub r_moment: f64 = 1e-2, range(1e-12, 1e3);
        /// The feet's friction coefficient the MPC assumes (the simulator's is 1.0: a margin).
        pub mu_foot: f64 = 0.5, range(0.01, 2.0);
        /// The hands' friction coefficient the MPC assumes.
        pub mu_hand: f64 = 0.5, range(0.01, 2.0);
        /// A stance foot's normal force at most, N.
        pub foot_force_max_n: f64 = 500.0, range(1.0, 10000.0);
        /// Centre of pressure limit ahead of the sole point, m (the toe sphere is 0.054 m from it; a
        /// margin keeps the foot from rolling).
        pub cop_toe_m: f64 = 0.04, range(0.0, 0.2);
        /// Centre of pressure limit behind the sole point, m (the heel sphere is 0.054 m from it).
        pub cop_heel_m: f64 = 0.04, range(0.0, 0.2);
        /// A foot's yaw moment at most this times its normal force, m.
        pub yaw_moment_per_normal_force_m: f64 = 0.02, range(0.0, 0.2);
        /// A hand's normal force at least, while it touches a wall, N.
        pub hand_force_min_n: f64 = 5.0, range(0.0, 10000.0);
        /// A hand's normal force at most, N.
        pub hand_force_max_n: f64 = 150.0, range(0.001, 10000.0);
        /// A hand's roll moment at most this times its normal force, m.
        pub hand_moment_per_normal_force_m: f64 = 0.02, range(0.0, 0.2);
        /// Solver iterations per solve at most: a solve over it is a failure, answered with the
        /// fallback.
        pub max_iterations: u32 = 50, range(1, 100000);
        /// Wall time per solve at most, s; in real time only (a lockstep run must not depend on how
        /// busy the machine is).
        pub time_limit_s: f64 = 0.004, range(1e-5, 10.0);
        /// Solve every this many control ticks (2 at 500 Hz control: 250 Hz, the paper's rate).
        pub every_ticks: u32 = 2, range(1, 100);
        /// Also solve on a tick between those whose plan has another stance foot than the last
        /// answer was solved for (a touchdown), and in lockstep the controller waits for that answer.
        /// Off, the new stance leg's first tick meets the last answer, which has no wrench for it, and
        /// runs the HLIP stance law: the torso rolls for 2-4 ms.
        pub solve_on_stance_switch: bool = true;
        /// The first horizon step's contacts: the plan's current stance (true) or the schedule's at
        /// the step's midpoint (false: the last 20 ms of each step then hand the load to the swing
        /// foot still in the air, and the torso rolls away unsupported).
        pub first_step_current_stance: bool = true;
        /// A later horizon step in which the stance switches gets both feet, each for its share of
        /// the step (true), or the contacts at its midpoint (false: the plan jumps each time the
        /// touchdown crosses one, every 40 ms, a roll-rate step each time). True narrows the band but
        /// loses pushes (config/paper-roll-band.toml turns it on).
        pub split_switching_steps: bool = false;
        /// Push detection compares the predicted CoM velocity with the gait's HLIP orbit (true: the
        /// lateral sway between the feet and the sagittal pendulum at the plan's command, step times
        /// and nominal width) or with the constant command (false). The QP's own reference is the
        /// command either way (config/paper-detection.toml uses the orbit).
        pub orbit_deviation_reference: bool = false;
        /// A deviation counts for push detection where it lasts this many consecutive horizon steps
        /// (at most horizon): the prediction's tilt rate spikes for one step at each stance switch,
        /// a push's deviation lasts.
        pub deviation_min_steps: usize = 1, range(1, 50);
    }
}

impl MpcConfig {
    /// Its ranges and the checks that tie its keys together.
    pub fn validate(&self) -> Result<(), String> {
        self.check_ranges("mpc")?;
        self.relations()
    }

    fn relations(&self) -> Result<(), String> {
        if !self.input_blocks.is_empty()
            && (self.input_blocks.contains(&0) || self.input_blocks.iter().sum::<usize>() != self.horizon)
        {
            return Err(format!(
                "mpc.input_blocks = {:?}: every block >= 1 step, summing to mpc.horizon = {}",
                self.input_blocks, self.horizon
            ));
        }
        if self.deviation_min_steps > self.horizon {
            return Err(format!(
                "mpc.deviation_min_steps = {} must be 1..mpc.horizon ({})",
                self.deviation_min_steps, self.horizon
            ));
        }
        if self.hand_force_min_n > self.hand_force_max_n {
            return Err("mpc.hand_force_min_n must be in [0, hand_force_max_n]".into());
        }
        Ok(())
    }
}

config_section! {
    /// The paper's failure criteria, and when `brace run` starts measuring tracking.
    pub struct RunConfig {
        /// A run fails when |roll| or |pitch| exceeds this, rad.
        pub max_abs_tilt_rad: f64 = 0.3, range(0.01, 1.6);
        /// A run fails when the CoM is more than this below its nominal height, m.
        pub max_com_drop_m: f64 = 0.1, range(0.01, 1.0);
        /// A run fails when a shoulder touches a wall for longer than this, s.
        pub shoulder_contact_limit_s: f64 = 0.5, range(0.0, 60.0);
        /// Tracking errors (vx, vy, wz RMSE) are measured after this long, s.
        pub tracking_settle_s: f64 = 2.0, range(0.0, 3600.0);
    }
}

/// The paper's failure criteria that hold at an instant (the shoulder-contact one needs a duration).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InstantFailure {
    TorsoContact,
    Roll,
    Pitch,
    ComDrop,
}

impl InstantFailure {
    pub fn name(self) -> &'static str {
        match self {
            InstantFailure::TorsoContact => "torso_contact",
            InstantFailure::Roll => "roll",
            InstantFailure::Pitch => "pitch",
            InstantFailure::ComDrop => "com_drop",
        }
    }
}

impl RunConfig {
    /// The first instant failure criterion met, in the paper's order: the torso touching the ground
    /// or a wall, |roll| or |pitch| beyond the limit, the CoM `com_drop_m` below its nominal height.
    pub fn instant_failure(
        &self,
        torso_contact: bool,
        roll: f64,
        pitch: f64,
        com_drop_m: f64,
    ) -> Option<InstantFailure> {
        if torso_contact {
            Some(InstantFailure::TorsoContact)
        } else if roll.abs() > self.max_abs_tilt_rad {
            Some(InstantFailure::Roll)
        } else if pitch.abs() > self.max_abs_tilt_rad {
            Some(InstantFailure::Pitch)
        } else if com_drop_m > self.max_com_drop_m {
            Some(InstantFailure::ComDrop)
        } else {
            None
        }
    }
}

config_section! {
    /// The gateway (services/gateway): REST API, WebSocket telemetry and the dashboard. Bound to
    /// any address but loopback it refuses to start without a bearer token, and the mutating
    /// endpoints (push, velocity, controller, reset) then require `Authorization: Bearer <token>`.
    pub struct GatewayConfig {
        /// The address to bind.
        pub bind: String = "127.0.0.1".into();
        /// The port (`brace up --port P` overrides it; 0 picks a free one).
        pub port: u16 = 8080;
        /// The bearer token the mutating endpoints require ("": none; BRACE_GATEWAY_TOKEN
        /// overrides it).
        pub token: String = String::new();
        /// The largest push the API forwards, |F|, N.
        pub max_push_force_n: f64 = 300.0, range(0.001, 100000.0);
        /// The longest push the API forwards, s.
        pub max_push_duration_s: f64 = 1.0, range(0.001, 3600.0);
        /// Push rate limit: the bucket refills at this many pushes per second (429 when empty).
        pub push_rate_per_s: f64 = 2.0, range(0.001, 100000.0);
        /// Push rate limit: the bucket holds this many pushes.
        pub push_burst: u32 = 5, range(1, 100000);
        /// WebSocket telemetry frames per second, decimated from the 500 Hz control ticks.
        pub telemetry_rate_hz: f64 = 50.0, range(1, 500);
        /// The largest request body, bytes (413 beyond).
        pub max_body_bytes: usize = 16 * 1024, range(256, 1073741824);
        /// The 3D view (viser) asks for this port first and takes the next free one if it is taken.
        pub viewer_port: u16 = 8081;
    }
}

config_section! {
    /// The estimator's Kalman filter (services/estimator): its noise, standard deviations.
    #[derive(Copy)]
    pub struct EstimatorConfig {
        /// The accelerometer after its bias, m/s².
        pub accel_noise_m_s2: f64 = 0.5, range(1e-6, 100.0);
        /// A foot's drift in contact, m/√s.
        pub foot_contact_drift_m_sqrt_s: f64 = 0.002, range(1e-6, 10.0);
        /// A foot's motion in swing, m/√s.
        pub foot_swing_motion_m_sqrt_s: f64 = 2.0, range(1e-6, 100.0);
        /// The leg kinematics measurement (encoders, model), m.
        pub kinematics_noise_m: f64 = 0.003, range(1e-6, 1.0);
        /// A foot's height on the ground while in contact, m.
        pub ground_height_noise_m: f64 = 0.005, range(1e-6, 1.0);
    }
}

config_section! {
    /// Walls from the LiDAR (services/perception): split-and-merge, then Pfister's weighted line
    /// fit.
    pub struct PerceptionConfig {
        /// A segment splits where a point lies farther than this from its chord, m.
        pub min_split_dist_m: f64 = 0.05, range(1e-4, 1.0);
        /// Points farther than this from the fitted line are dropped and the fit repeated, m.
        pub outlier_dist_m: f64 = 0.05, range(1e-4, 1.0);
        /// Consecutive points farther apart than this start a new segment, m.
        pub max_line_gap_m: f64 = 0.4, range(1e-3, 5.0);
        /// A wall is at least this long, m (a shorter segment is not a wall).
        pub min_line_length_m: f64 = 0.5, range(0.0, 20.0);
        /// A wall has at least this many points.
        pub min_line_points: usize = 9, range(2, 1000);
        /// The range noise the fit's weights assume, standard deviation, m.
        pub range_std_m: f64 = 0.005, range(1e-6, 1.0);
        /// The bearing noise the fit's weights assume, standard deviation, rad.
        pub bearing_std_rad: f64 = 0.001, range(1e-6, 1.0);
        /// The iterated fit stops when the line's angle and offset change less than this.
        pub fit_tolerance: f64 = 1e-4, range(1e-12, 1.0);
    }
}

impl BraceConfig {
    /// Reads `path`, or `BRACE_CONFIG`, or `<root>/config/brace.toml`, or the built-in defaults.
    pub fn load(path: Option<&Path>, root: &Path) -> anyhow::Result<(Self, Option<PathBuf>)> {
        let path = path
            .map(Path::to_path_buf)
            .or_else(|| std::env::var_os("BRACE_CONFIG").map(PathBuf::from))
            .or_else(|| Some(root.join("config/brace.toml")).filter(|p| p.is_file()));
        let Some(path) = path else {
            return Ok((BraceConfig::default(), None));
        };
        let (text, table) = read_table(&path)?;
        // Without `extends` straight from the text, so an error names its line.
        let config: BraceConfig = if table.contains_key("extends") {
            let merged = read_extended(&path, table, 0)?;
            toml::Value::Table(merged).try_into().map_err(|e: toml::de::Error| {
                anyhow::anyhow!("config {} (with the files it extends): {}", path.display(), e.message())
            })?
        } else {
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("config {}: {}", path.display(), e.message()))?
        };
        config.validate().map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
        Ok((config, Some(path)))
    }
}

/// How many files an `extends` chain may hold (a loop ends here too).
const MAX_EXTENDS_DEPTH: usize = 8;

/// `table` (read from `path`) over the file its top-level `extends` names, relative to `path`'s
/// directory, and so on down the chain: a key set in a file overrides its base's, section by section.
fn read_extended(path: &Path, mut table: toml::Table, depth: usize) -> anyhow::Result<toml::Table> {
    let Some(base) = table.remove("extends") else {
        return Ok(table);
    };
    let toml::Value::String(base) = base else {
        anyhow::bail!("config {}: extends must be a file name (a string)", path.display());
    };
    if depth + 1 >= MAX_EXTENDS_DEPTH {
        anyhow::bail!("config {}: extends chains more than {MAX_EXTENDS_DEPTH} files (a loop?)", path.display());
    }
    let base_path = path.parent().unwrap_or(Path::new(".")).join(&base);
    let (_, base_table) =
        read_table(&base_path).map_err(|e| anyhow::anyhow!("config {}: extends = {base:?}: {e}", path.display()))?;
    let mut merged = read_extended(&base_path, base_table, depth + 1)?;
    merge_tables(&mut merged, table);
    Ok(merged)
}

/// A config file's text and its table.
fn read_table(path: &Path) -> anyhow::Result<(String, toml::Table)> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("cannot read config {}: {e}", path.display()))?;
    let table = toml::from_str(&text).map_err(|e| anyhow::anyhow!("config {}: {}", path.display(), e.message()))?;
    Ok((text, table))
}

/// Sets every key of `over` in `base`, descending into the tables both have.
fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_parses_and_matches_the_defaults() {
        let root = crate::repo_root();
        let (c, path) = BraceConfig::load(None, &root).unwrap();
        assert!(path.is_some());
        let d = BraceConfig::default();
        // Every section in full.
        assert_eq!((&c.robot_id, &c.zenoh), (&d.robot_id, &d.zenoh), "[zenoh] matches the defaults");
        assert_eq!(c.control.stand, d.control.stand, "[control.stand] matches the defaults");
        assert_eq!(c.run, d.run, "[run] matches the defaults");
        assert_eq!(c.mpc, d.mpc, "config/brace.toml's [mpc] matches the built-in defaults");
        assert_eq!(c.stepping, d.stepping, "config/brace.toml's [stepping] matches the built-in defaults");
        assert_eq!(c.gateway, d.gateway, "config/brace.toml's [gateway] matches the built-in defaults");
        assert_eq!(c.control.recovery, d.control.recovery, "[control.recovery] matches the defaults");
        assert_eq!(c.control.srb_stance, d.control.srb_stance, "[control.srb_stance] matches the defaults");
        assert_eq!(c.sim, d.sim, "[sim] matches the defaults");
        assert_eq!((&c.estimator, &c.perception), (&d.estimator, &d.perception));
        assert_eq!(c, d, "no section left out above");
    }

    #[test]
    fn the_configuration_printed_as_toml_reads_back_the_same() {
        let root = crate::repo_root();
        for file in ["config/brace.toml", "config/paper-roll-band.toml"] {
            let (c, _) = BraceConfig::load(Some(&root.join(file)), &root).unwrap();
            let back: BraceConfig = toml::from_str(&documented_toml(&c).unwrap()).unwrap();
            assert_eq!(back, c, "{file}");
        }
        let text = documented_toml(&BraceConfig::default()).unwrap();
        assert!(
            text.contains("[control.recovery]") && text.contains("speed_feedback_controllers = [\"srb-mpc-hlip\"]")
        );
    }

    #[test]
    fn config_brace_toml_is_the_documented_defaults() {
        let shipped = std::fs::read_to_string(crate::repo_root().join("config/brace.toml")).unwrap();
        let documented = documented_toml(&BraceConfig::default()).unwrap();
        if let Some((n, (a, b))) = shipped.lines().zip(documented.lines()).enumerate().find(|(_, (a, b))| a != b) {
            panic!(
                "config/brace.toml line {} differs from the declared defaults:\n  file: {a}\n  code: {b}\n\
                 regenerate it with `./brace config --defaults > config/brace.toml`",
                n + 1
            );
        }
        assert_eq!(shipped, documented, "config/brace.toml: `./brace config --defaults > config/brace.toml`");
    }

    #[test]
    fn every_key_is_documented_once_with_a_range_that_holds_its_default() {
        let defaults = BraceConfig::default();
        let mut all = Vec::new();
        for (path, s) in defaults.sections() {
            let table = s.to_table().unwrap();
            assert_eq!(table.len(), s.keys().len(), "[{path}]: every key declared once");
            for key in s.keys() {
                assert!(table.contains_key(key.key), "[{path}] {}", key.key);
                assert!(!key.doc.is_empty() && key.doc.iter().all(|l| l.starts_with(' ') && l.len() <= 100));
                if let Some((lo, hi)) = key.range {
                    assert!(lo <= hi, "[{path}] {}", key.key);
                }
            }
            assert!(s.check_ranges(path).is_ok(), "[{path}]'s defaults are within their ranges");
            all.extend(s.keys().iter().map(|k| format!("{path}.{}", k.key)));
        }
        // Every key of the configuration is rendered: the printed defaults read back equal.
        let printed = documented_toml(&defaults).unwrap();
        assert_eq!(toml::from_str::<BraceConfig>(&printed).unwrap(), defaults);
        assert!(all.len() > 100, "{}", all.len());
    }

    #[test]
    fn a_range_names_the_key_and_the_element_out_of_it() {
        let stand = StandConfig { kd_leg: [30.0, 30.0, -1.0, 30.0, 4.0], ..StandConfig::default() };
        let err = BraceConfig { control: ControlConfig { stand, ..Default::default() }, ..Default::default() }
            .validate()
            .unwrap_err();
        assert_eq!(err, "control.stand.kd_leg[2] = -1 must be in [0, 1000]");
        let slow = GatewayConfig { telemetry_rate_hz: 0.5, ..GatewayConfig::default() };
        assert!(slow.check_ranges("gateway").unwrap_err().contains("gateway.telemetry_rate_hz"));
    }

    #[test]
    fn the_simulators_section_is_typed_and_an_integer_reads_as_a_number() {
        let c: BraceConfig = toml::from_str("[sim]\nlidar_rate_hz = 10\ncontrol_decimation = 1\n").unwrap();
        assert_eq!((c.sim.lidar_rate_hz, c.sim.control_decimation), (10.0, 1));
        let typo = toml::from_str::<BraceConfig>("[sim]\nlidar_rate = 10\n").unwrap_err().to_string();
        assert!(typo.contains("lidar_rate"), "{typo}");
    }

    #[test]
    fn every_config_file_shipped_in_config_or_experiments_loads_and_validates() {
        let root = crate::repo_root();
        let mut loaded = Vec::new();
        for dir in ["config", "experiments"] {
            for entry in std::fs::read_dir(root.join(dir)).into_iter().flatten() {
                let path = entry.unwrap().path();
                if path.extension().is_some_and(|e| e == "toml") {
                    BraceConfig::load(Some(&path), &root).unwrap_or_else(|e| panic!("{}: {e:?}", path.display()));
                    loaded.push(path);
                }
            }
        }
        assert!(loaded.len() >= 4, "{loaded:?}");
        let presets = loaded.iter().filter(|p| p.parent().is_some_and(|d| d.ends_with("config"))).count();
        assert!(presets <= 5, "config/ holds the defaults and a few presets; experiments go to experiments/");
    }

    #[test]
    fn the_paper_roll_band_config_changes_only_what_srb_mpc_hlip_reads() {
        let root = crate::repo_root();
        let (c, _) = BraceConfig::load(Some(&root.join("config/paper-roll-band.toml")), &root).unwrap();
        let d = BraceConfig::default();
        assert!(c.mpc.split_switching_steps && c.mpc.q[6] == 10.0 && c.control.srb_stance.swing_joint_velocity_targets);
        let mpc = MpcConfig { split_switching_steps: d.mpc.split_switching_steps, q: d.mpc.q, ..c.mpc.clone() };
        assert_eq!(mpc, d.mpc);
        // hlip's and stand's swing stays the paper's; srb-mpc-hlip's is lower.
        let c_stepping = c.stepping.clone();
        let apex = |c: Controller| c_stepping.swing_apex_under(c);
        assert_eq!((apex(Controller::Hlip), apex(Controller::SrbMpcHlip)), (0.07, 0.05));
        let stepping = SteppingConfig { srb_mpc_hlip_swing_apex_m: d.stepping.srb_mpc_hlip_swing_apex_m, ..c.stepping };
        assert_eq!((stepping, &c.control.recovery), (d.stepping.clone(), &d.control.recovery));
    }

    #[test]
    fn the_paper_detection_config_sets_the_papers_thresholds_on_the_gait_they_were_validated_with() {
        let root = crate::repo_root();
        let (c, _) = BraceConfig::load(Some(&root.join("config/paper-detection.toml")), &root).unwrap();
        let d = BraceConfig::default();
        let r = &c.control.recovery;
        assert_eq!((r.velocity_deviation_m_s, r.angular_deviation_rad_s), (0.4, 0.2), "the paper's thresholds");
        assert!(c.mpc.orbit_deviation_reference && c.mpc.deviation_min_steps == 2 && !r.hold_still_while_reaching);
        assert!(!c.mpc.solve_on_stance_switch && c.mpc.input_blocks.len() == 5);
        assert!(!c.control.srb_stance.baseline_law_while_recovering);
        let recovery = RecoveryConfig {
            velocity_deviation_m_s: d.control.recovery.velocity_deviation_m_s,
            angular_deviation_rad_s: d.control.recovery.angular_deviation_rad_s,
            hold_still_while_reaching: true,
            ..r.clone()
        };
        assert_eq!((recovery, &c.stepping), (d.control.recovery.clone(), &d.stepping));
    }

    #[test]
    fn srb_stance_damping_out_of_range_is_an_error() {
        let check = |c: SrbStanceConfig| c.check_ranges("control.srb_stance");
        assert!(check(SrbStanceConfig::default()).is_ok() && check(SrbStanceConfig::BASELINE).is_ok());
        let negative = SrbStanceConfig { torso_damping_nm_s_per_rad: [-1.0, 25.0, 5.0], ..Default::default() };
        assert!(check(negative).unwrap_err().contains("torso_damping_nm_s_per_rad[0]"));
        let nan = SrbStanceConfig { torso_damping_nm_s_per_rad: [25.0, 25.0, f64::NAN], ..Default::default() };
        assert!(check(nan).unwrap_err().contains("torso_damping_nm_s_per_rad[2]"));
    }

    #[test]
    fn a_config_extends_its_base_key_by_key_and_a_loop_is_refused() {
        let dir = std::env::temp_dir().join(format!("brace-extends-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.join(name), text).unwrap();
        write("base.toml", "[mpc]\nmu_foot = 0.5\ndt_s = 0.05\n[control.recovery]\nreach_m = 0.6\n");
        write("sub/over.toml", "extends = \"../base.toml\"\n[mpc]\ndt_s = 0.03\n");
        let (c, _) = BraceConfig::load(Some(&dir.join("sub/over.toml")), &dir).unwrap();
        let d = BraceConfig::default();
        // The overlay's key wins, the base's other keys stay, and what neither sets is the default.
        assert_eq!((c.mpc.dt_s, c.mpc.mu_foot, c.control.recovery.reach_m), (0.03, 0.5, 0.6));
        assert_eq!((c.mpc.q, c.stepping), (d.mpc.q, d.stepping));
        write("loop.toml", "extends = \"loop.toml\"\n");
        let err = BraceConfig::load(Some(&dir.join("loop.toml")), &dir).unwrap_err().to_string();
        assert!(err.contains("a loop?"), "{err}");
        write("missing.toml", "extends = \"nowhere.toml\"\n");
        let err = BraceConfig::load(Some(&dir.join("missing.toml")), &dir).unwrap_err().to_string();
        assert!(err.contains("nowhere.toml"), "{err}");
        write("typo.toml", "extends = \"base.toml\"\n[mpc]\nhorizn = 8\n");
        let err = BraceConfig::load(Some(&dir.join("typo.toml")), &dir).unwrap_err().to_string();
        assert!(err.contains("horizn"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_no_hands_config_is_the_shipped_one_with_the_recovery_mode_off() {
        let root = crate::repo_root();
        let (c, _) = BraceConfig::load(Some(&root.join("config/no-hands.toml")), &root).unwrap();
        let d = BraceConfig::default();
        assert!(d.control.recovery.enabled && !c.control.recovery.enabled);
        let on = RecoveryConfig { enabled: true, ..c.control.recovery.clone() };
        assert_eq!(on, d.control.recovery);
        assert_eq!((c.mpc, c.control.stand.kd_leg), (d.mpc, d.control.stand.kd_leg));
    }

    #[test]
    fn estimator_and_perception_values_out_of_range_are_errors() {
        let deaf = EstimatorConfig { kinematics_noise_m: 0.0, ..EstimatorConfig::default() };
        assert!(deaf.check_ranges("estimator").unwrap_err().contains("estimator.kinematics_noise_m"));
        let lone = PerceptionConfig { min_line_points: 1, ..PerceptionConfig::default() };
        assert!(lone.check_ranges("perception").unwrap_err().contains("perception.min_line_points"));
    }

    #[test]
    fn recovery_values_out_of_range_are_errors() {
        let short = RecoveryConfig { min_hold_s: 4.0, max_hold_s: 3.0, ..RecoveryConfig::default() };
        assert!(short.validate().unwrap_err().contains("min_hold_s"));
        assert!(RecoveryConfig::default().validate().is_ok());
        let bad = RecoveryConfig { brace_arm_gain_scale: 1.5, ..RecoveryConfig::default() };
        assert!(bad.validate().unwrap_err().contains("brace_arm_gain_scale"));
        let nan = RecoveryConfig { velocity_deviation_m_s: f64::NAN, ..RecoveryConfig::default() };
        assert!(nan.validate().unwrap_err().contains("velocity_deviation_m_s"));
    }

    #[test]
    fn the_swing_apex_follows_the_controller_and_hlip_keeps_the_papers() {
        let c = SteppingConfig { srb_mpc_hlip_swing_apex_m: 0.05, ..SteppingConfig::default() };
        assert_eq!(
            (
                c.swing_apex_under(Controller::SrbMpcHlip),
                c.swing_apex_under(Controller::Hlip),
                c.swing_apex_under(Controller::Stand)
            ),
            (0.05, 0.07, 0.07)
        );
        assert!(SteppingConfig { srb_mpc_hlip_swing_apex_m: 0.01, ..SteppingConfig::default() }.validate().is_err());
        assert!(SteppingConfig { swing_apex_m: f64::NAN, ..SteppingConfig::default() }.validate().is_err());
    }

    #[test]
    fn stepping_values_out_of_range_are_errors() {
        assert!(SteppingConfig::default().validate().is_ok());
        let on = SteppingConfig { speed_feedback_gain: 0.3, ..SteppingConfig::default() };
        assert!(on.validate().is_ok());
        let bad = SteppingConfig { speed_feedback_gain: 1.5, ..SteppingConfig::default() };
        assert!(bad.validate().unwrap_err().contains("speed_feedback_gain"));
        let typo = toml::from_str::<BraceConfig>("[stepping]\nspeed_feedback_controllers = [\"srb-mpc\"]\n");
        assert!(typo.unwrap_err().to_string().contains("unknown controller \"srb-mpc\""));
        let both = vec![Controller::Hlip, Controller::SrbMpcHlip];
        assert!(SteppingConfig { speed_feedback_controllers: both, ..SteppingConfig::default() }.validate().is_ok());
        let nan = SteppingConfig { speed_correction_max: f64::NAN, ..SteppingConfig::default() };
        assert!(nan.validate().unwrap_err().contains("speed_correction_max"));
        let narrow = SteppingConfig { min_step_lateral_m: 0.25, ..SteppingConfig::default() };
        assert!(narrow.validate().unwrap_err().contains("min_step_lateral_m (0.25) <= step_width_m"));
        let quick = SteppingConfig { step_period_s: 0.05, ..SteppingConfig::default() };
        assert!(quick.validate().unwrap_err().contains("step_period_s"));
        let braking = SteppingConfig { hold_still_decel: [1.5, 0.0, 2.0], ..SteppingConfig::default() };
        assert!(braking.validate().unwrap_err().contains("hold_still_decel[1]"));
        let short = SteppingConfig { max_step_lateral_m: 0.15, ..SteppingConfig::default() };
        assert!(short.validate().unwrap_err().contains("<= max_step_lateral_m (0.15)"));
    }

    #[test]
    fn input_blocks_must_cover_the_horizon() {
        let ok = |blocks: Vec<usize>| MpcConfig { input_blocks: blocks, ..MpcConfig::default() }.validate();
        assert!(ok(vec![]).is_ok() && ok(vec![1; 10]).is_ok() && ok(vec![4, 6]).is_ok());
        let lasting = |n: usize| MpcConfig { deviation_min_steps: n, ..MpcConfig::default() }.validate();
        assert!(lasting(1).is_ok() && lasting(10).is_ok());
        assert!(lasting(0).unwrap_err().contains("deviation_min_steps") && lasting(11).is_err());
        for bad in [vec![1, 2, 3], vec![5, 6], vec![0, 10]] {
            let err = ok(bad.clone()).unwrap_err();
            assert!(err.contains("input_blocks"), "{bad:?}: {err}");
        }
    }

    #[test]
    fn unknown_keys_are_errors() {
        assert!(toml::from_str::<BraceConfig>("[run]\nmax_tilt = 1.0\n").is_err());
    }
}
