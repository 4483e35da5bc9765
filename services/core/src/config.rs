//! Typed configuration (`config/brace.toml`). Each service reads its own section; defaults work out
//! of the box, and unknown keys are errors (a misspelt key must not fall back silently).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::Controller;

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BraceConfig {
    pub robot_id: String,
    pub zenoh: ZenohConfig,
    /// The simulator's section, validated by the simulator itself (sim/brace_sim/config.py).
    pub sim: toml::Table,
    pub control: ControlConfig,
    pub stepping: SteppingConfig,
    pub mpc: MpcConfig,
    pub run: RunConfig,
    pub gateway: GatewayConfig,
    pub estimator: EstimatorConfig,
    pub perception: PerceptionConfig,
}

/// The `[sim]` defaults as config/brace.toml states them (the simulator's own defaults are
/// sim/brace_sim/config.py's, which a test ties to that file).
const SHIPPED: &str = include_str!("../../../config/brace.toml");

impl BraceConfig {
    /// A number of the simulator's section: the configured value, else the shipped default.
    pub fn sim_number(&self, key: &str) -> Option<f64> {
        let number = |v: &toml::Value| v.as_float().or(v.as_integer().map(|i| i as f64));
        static SHIPPED_SIM: std::sync::OnceLock<toml::Table> = std::sync::OnceLock::new();
        let shipped = SHIPPED_SIM.get_or_init(|| {
            let file: toml::Table = toml::from_str(SHIPPED).unwrap_or_default();
            file.get("sim").and_then(|s| s.as_table()).cloned().unwrap_or_default()
        });
        self.sim.get(key).and_then(number).or_else(|| shipped.get(key).and_then(number))
    }
}

impl BraceConfig {
    /// The configuration as TOML: every key with its value (what `brace config` prints).
    pub fn to_toml(&self) -> anyhow::Result<String> {
        Ok(toml::to_string(self)?)
    }
}

impl Default for BraceConfig {
    fn default() -> Self {
        BraceConfig {
            robot_id: "brace".into(),
            zenoh: ZenohConfig::default(),
            sim: toml::Table::new(),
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

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    /// The launcher listens here; the simulator and standalone services connect here.
    pub endpoint: String,
    /// "peer" or "client".
    pub mode: String,
    /// Extra endpoints to connect to (e.g. a router).
    pub connect: Vec<String>,
    /// Extra endpoints to listen on.
    pub listen: Vec<String>,
    /// Optional zenoh JSON5 file applied before the keys above.
    pub config_file: String,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        ZenohConfig {
            endpoint: "tcp/127.0.0.1:7447".into(),
            mode: "peer".into(),
            connect: vec![],
            listen: vec![],
            config_file: String::new(),
        }
    }
}

/// The stepping service's step limits and forward speed feedback (services/stepping/src/planner.rs,
/// `StepParams`). Lateral distances are between the feet, in the heading frame.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SteppingConfig {
    /// Nominal lateral distance between the feet, m.
    pub step_width_m: f64,
    /// A step's lateral distance from the stance foot at least (the swing foot never crosses in
    /// front of the stance foot's leg) and at most, m.
    pub min_step_lateral_m: f64,
    pub max_step_lateral_m: f64,
    /// The same maximum while the gait steps fast (the recovery mode, from a detected push until it
    /// walks again), m: a sideways push on open ground needs wider steps than walking does.
    pub fast_step_max_lateral_m: f64,
    /// A step's forward (or backward) distance from the stance foot at most, m.
    pub max_step_forward_m: f64,
    /// Per step, the fraction of the step's relative forward speed error added to the correction of
    /// HLIP's orbit speed (0 = pure HLIP, which walks about a third slower than commanded).
    pub speed_feedback_gain: f64,
    /// The controllers under which the speed feedback acts (the one in force: the start controller,
    /// then cmd/controller); under any other the gait is pure HLIP and the correction is reset.
    /// Default `["srb-mpc-hlip"]`: the `hlip` baseline stays the paper's pure HLIP.
    pub speed_feedback_controllers: Vec<Controller>,
    /// The correction (orbit speed over the command, minus 1) stays within ± this.
    pub speed_correction_max: f64,
    /// Steps with a larger mean speed error (pushes), fast or held-still steps and commands slower
    /// than `speed_feedback_min_command_m_s` leave the correction alone, m/s.
    pub speed_feedback_max_error_m_s: f64,
    pub speed_feedback_min_command_m_s: f64,
    /// The swing foot's apex above the ground, m (its 7-point vertical Bézier peaks there at
    /// mid-swing): under `hlip` (the paper's baseline) and `stand`.
    pub swing_apex_m: f64,
    /// The same under srb-mpc-hlip. The swing foot meets the ground with a vertical speed
    /// proportional to the apex (about 0.26 m/s at 0.07), and that impact rolls the torso.
    pub srb_mpc_hlip_swing_apex_m: f64,
    /// Path keeping: the gait walks back to the line its followed command traces from the start
    /// (heading frame, lateral only): HLIP's lateral orbit is planned for the commanded vy minus
    /// this gain times the CoM's mean lateral offset from that line over the last two steps, 1/s
    /// (0, the default: off; pure HLIP keeps no position and the first step from standing leaves
    /// the robot about 0.14 m toward the first swing foot's side, nearer one wall of a corridor than
    /// the other). The line starts again where a recovery ends.
    pub path_keeping_gain_per_s: f64,
    /// The path keeping's velocity at most, m/s.
    pub path_keeping_max_m_s: f64,
    /// The controllers under which the path keeping acts (the one in force).
    pub path_keeping_controllers: Vec<Controller>,
    /// The foot that takes the gait's first step: "left" or "right" (`brace run --mirror` starts
    /// on the other one, so a mirrored scenario's whole run is the mirror image).
    pub first_swing_foot: String,
    /// The step period, s (the paper's 1/3 s), and the recovery's fast steps' (1/5 s).
    pub step_period_s: f64,
    pub fast_step_period_s: f64,
    /// The followed command's rate limit: m/s² for vx and vy, rad/s² for wz.
    pub command_accel_limits: [f64; 3],
    /// While holding still (a brace) the followed command goes to zero this fast: m/s², m/s², rad/s².
    pub hold_still_decel: [f64; 3],
    /// A swing foot that lands after this fraction of its step ends the step there (the stance
    /// switches at touchdown, not at the clock). > 1 disables it.
    pub early_touchdown_phase: f64,
    /// A swing foot still in the air at its step's end keeps the old stance up to this fraction of
    /// the period longer, its reference sinking at `late_touchdown_descent_m_s` below the foothold.
    /// 0 disables it.
    pub late_touchdown_max_fraction: f64,
    pub late_touchdown_descent_m_s: f64,
}

impl Default for SteppingConfig {
    fn default() -> Self {
        SteppingConfig {
            step_width_m: 0.20,
            min_step_lateral_m: 0.10,
            max_step_lateral_m: 0.4,
            fast_step_max_lateral_m: 0.6,
            max_step_forward_m: 0.5,
            speed_feedback_gain: 0.3,
            speed_feedback_controllers: vec![Controller::SrbMpcHlip],
            speed_correction_max: 0.6,
            speed_feedback_max_error_m_s: 0.25,
            speed_feedback_min_command_m_s: 0.1,
            swing_apex_m: 0.07,
            srb_mpc_hlip_swing_apex_m: 0.07,
            path_keeping_gain_per_s: 0.0,
            path_keeping_max_m_s: 0.1,
            path_keeping_controllers: vec![Controller::SrbMpcHlip],
            first_swing_foot: "left".to_string(),
            step_period_s: 1.0 / 3.0,
            fast_step_period_s: 1.0 / 5.0,
            command_accel_limits: [0.4, 0.4, 1.0],
            hold_still_decel: [1.5, 1.5, 2.0],
            early_touchdown_phase: 0.7,
            late_touchdown_max_fraction: 0.25,
            late_touchdown_descent_m_s: 0.5,
        }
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

    pub fn validate(&self) -> Result<(), String> {
        let values = [
            ("step_width_m", self.step_width_m, 0.05, 0.5),
            ("min_step_lateral_m", self.min_step_lateral_m, 0.0, 0.5),
            ("max_step_lateral_m", self.max_step_lateral_m, 0.05, 0.8),
            ("fast_step_max_lateral_m", self.fast_step_max_lateral_m, 0.05, 0.8),
            ("max_step_forward_m", self.max_step_forward_m, 0.05, 1.0),
            ("speed_feedback_gain", self.speed_feedback_gain, 0.0, 1.0),
            ("speed_correction_max", self.speed_correction_max, 0.0, 1.0),
            ("speed_feedback_max_error_m_s", self.speed_feedback_max_error_m_s, 0.0, 2.0),
            ("speed_feedback_min_command_m_s", self.speed_feedback_min_command_m_s, 0.01, 2.0),
            ("swing_apex_m", self.swing_apex_m, 0.02, 0.2),
            ("srb_mpc_hlip_swing_apex_m", self.srb_mpc_hlip_swing_apex_m, 0.02, 0.2),
            ("path_keeping_gain_per_s", self.path_keeping_gain_per_s, 0.0, 10.0),
            ("path_keeping_max_m_s", self.path_keeping_max_m_s, 0.0, 0.5),
            ("step_period_s", self.step_period_s, 0.1, 1.0),
            ("fast_step_period_s", self.fast_step_period_s, 0.1, 1.0),
            ("command_accel_limits[0]", self.command_accel_limits[0], 0.01, 10.0),
            ("command_accel_limits[1]", self.command_accel_limits[1], 0.01, 10.0),
            ("command_accel_limits[2]", self.command_accel_limits[2], 0.01, 20.0),
            ("hold_still_decel[0]", self.hold_still_decel[0], 0.01, 10.0),
            ("hold_still_decel[1]", self.hold_still_decel[1], 0.01, 10.0),
            ("hold_still_decel[2]", self.hold_still_decel[2], 0.01, 20.0),
            ("early_touchdown_phase", self.early_touchdown_phase, 0.3, 2.0),
            ("late_touchdown_max_fraction", self.late_touchdown_max_fraction, 0.0, 1.0),
            ("late_touchdown_descent_m_s", self.late_touchdown_descent_m_s, 0.0, 2.0),
        ];
        check_ranges("stepping", &values)?;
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

/// Each (key, value, lo, hi) of `section` must be finite and within [lo, hi].
fn check_ranges(section: &str, checks: &[(&str, f64, f64, f64)]) -> Result<(), String> {
    for &(name, v, lo, hi) in checks {
        if !(v.is_finite() && (lo..=hi).contains(&v)) {
            return Err(format!("{section}.{name} = {v} must be in [{lo}, {hi}]"));
        }
    }
    Ok(())
}

#[derive(Debug, Clone, Deserialize, Serialize, Default, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    pub stand: StandConfig,
    pub recovery: RecoveryConfig,
    pub srb_stance: SrbStanceConfig,
}

/// The stance leg's joint level under srb-mpc-hlip (services/control/src/hlip.rs). `hlip`, the
/// paper's baseline, runs [`SrbStanceConfig::BASELINE`] whatever this says. The default is
/// [`SrbStanceConfig::STEADY`].
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SrbStanceConfig {
    /// Torso damping through the stance hip (roll, pitch, yaw), N m s/rad.
    pub torso_damping_nm_s_per_rad: [f64; 3],
    /// The stance leg's joint velocity targets are those that keep the foot still while the base
    /// moves at its estimated velocity, level (false: zero, so the joint damping resists the body
    /// riding over the foot).
    pub stance_joint_velocity_targets: bool,
    /// The stance hip's roll torque also cancels the swing hip's (its reaction on the torso).
    pub cancel_swing_hip_roll: bool,
    /// The swing leg's joint velocity targets are those that move the foot at the plan's swing
    /// reference velocity, turning with the heading, while the base moves at its estimate (false:
    /// zero, so the joint damping drags the foot behind its reference and it lands late, still
    /// reaching for the ground).
    pub swing_joint_velocity_targets: bool,
    /// While the recovery mode is not walking (a hand reaching, bracing or letting go), the legs run
    /// [`SrbStanceConfig::BASELINE`] instead of the keys above: the steadier walking law without the
    /// recovery losing the pushes it was tuned for at the baseline law.
    pub baseline_law_while_recovering: bool,
}

impl Default for SrbStanceConfig {
    fn default() -> Self {
        Self::STEADY
    }
}

impl SrbStanceConfig {
    /// The law of `hlip`, the paper's baseline: the
    /// stance hip's torso damping only, zero joint velocity targets, the swing hip's roll torque left
    /// on the torso.
    pub const BASELINE: SrbStanceConfig = SrbStanceConfig {
        torso_damping_nm_s_per_rad: [25.0, 25.0, 5.0],
        stance_joint_velocity_targets: false,
        cancel_swing_hip_roll: false,
        swing_joint_velocity_targets: false,
        baseline_law_while_recovering: false,
    };

    /// srb-mpc-hlip's default: the stance leg follows the body riding over the foot, takes the swing
    /// hip's roll torque off the torso and damps its roll at 150, while walking; from a detected push
    /// until the recovery walks again it runs [`SrbStanceConfig::BASELINE`], the law the recovery was
    /// tuned with. The swing leg's targets stay the baseline's.
    pub const STEADY: SrbStanceConfig = SrbStanceConfig {
        torso_damping_nm_s_per_rad: [150.0, 25.0, 5.0],
        stance_joint_velocity_targets: true,
        cancel_swing_hip_roll: true,
        baseline_law_while_recovering: true,
        ..Self::BASELINE
    };

    pub fn validate(&self) -> Result<(), String> {
        let [roll, pitch, yaw] = self.torso_damping_nm_s_per_rad;
        let checks = [
            ("torso_damping_nm_s_per_rad[0]", roll, 0.0, 1000.0),
            ("torso_damping_nm_s_per_rad[1]", pitch, 0.0, 1000.0),
            ("torso_damping_nm_s_per_rad[2]", yaw, 0.0, 1000.0),
        ];
        check_ranges("control.srb_stance", &checks)
    }
}

/// The recovery mode under srb-mpc-hlip (services/control/src/recovery.rs).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RecoveryConfig {
    pub enabled: bool,
    /// Push detection: the MPC's predicted horizontal CoM velocity / tilt (roll, pitch) rates
    /// deviate from the reference by more than these.
    pub velocity_deviation_m_s: f64,
    pub angular_deviation_rad_s: f64,
    /// A wall is in reach when the shoulder is at most this far from it, m.
    pub reach_m: f64,
    /// While reaching, the hand aims this far beyond the wall's face (a firm touch), m.
    pub press_m: f64,
    /// The reach's target lies this far ahead of the shoulder along the gait's heading, m.
    pub reach_ahead_m: f64,
    /// A hand touches a wall when its sensor reads more than this, N.
    pub contact_force_n: f64,
    /// While bracing, the arm's PD holds the contact point at this fraction of its stiffness and
    /// damping: the hand's force is then mostly the MPC's (τ = −Jᵀ F_h), not the PD's.
    pub brace_arm_gain_scale: f64,
    /// Step at 1/5 s from the push until walking again (the paper's stepping strategy).
    pub fast_steps: bool,
    /// Stand still while the hand reaches and braces, walk on after it lets go.
    pub hold_still: bool,
    /// Hold still from the push (true) or only once the hand touches the wall (false): the reach
    /// then happens at walking speed, and only a hand on the wall stops the gait.
    pub hold_still_while_reaching: bool,
    /// From the push until walking again, footholds keep this far from the walls' faces, m (0: off).
    pub foothold_wall_margin_m: f64,
    /// A hand that touches nothing this long after the push gives up, s.
    pub reach_timeout_s: f64,
    /// Bracing lasts at least min_hold_s, at most max_hold_s, and ends once the MPC's deviations
    /// stay under the settle thresholds for settle_s; the hand then lets go over release_s.
    pub min_hold_s: f64,
    pub max_hold_s: f64,
    pub settle_velocity_m_s: f64,
    pub settle_angular_rad_s: f64,
    pub settle_s: f64,
    pub release_s: f64,
    /// A bracing hand that feels under 5 N this long has left the wall (the body moved off it) and
    /// lets go, s. Too short, and a body rebounding off the wall drops the hand it still needs.
    pub contact_lost_s: f64,
    /// While bracing, the hand counts as on the wall (the MPC's hand input and its friction cone,
    /// the arm's τ = −Jᵀ F_h at reduced gains) only while its sensor felt the wall within this, s;
    /// in a longer gap the arm reaches for the wall again and the MPC plans without the hand, so no
    /// wall force is planned that the wall does not give, and a push detected toward the other wall
    /// (the body rebounding) sends that side's hand. At or above contact_lost_s (the default 0.1,
    /// the same) it never binds: the hand counts as on the wall until it lets go.
    pub contact_felt_within_s: f64,
    /// While a hand braces, the stepping's HLIP predicts the pre-impact state with the wall's force
    /// on the robot (the MPC's hand force): the steps take the share of the push the hand does not,
    /// instead of the whole of it.
    pub hand_force_in_steps: bool,
    /// A push detected with no wall in reach of the fall side's hand recovers by stepping alone:
    /// fast steps and the recovery's stance law, no hand, until calm (as a brace settles) or
    /// `max_hold_s`. Off, such a push leaves the gait as it walks.
    pub step_without_wall: bool,
    /// A hand reaches for a wall only while the CoM approaches it (its heading-frame lateral
    /// speed) at most this fast, m/s. A push detected with the body already moving faster is met by
    /// stepping alone (`step_without_wall`'s mode), and the hand reaches if the body is still pushed
    /// toward the wall once the steps have slowed it under this. An arm held out into a wall the
    /// body meets at speed strikes it, and the wall's friction on the hand yaws the body.
    pub reach_max_approach_m_s: f64,
    /// A push detected within this long after a hand touched a wall while walking is the wall's
    /// (a hand brushing the wall of a narrow corridor rolls the body over the detection
    /// thresholds): it is met by stepping, and no hand reaches until the window has passed, s
    /// (0: off).
    pub wall_touch_window_s: f64,
    /// A push detected while the CoM accelerates sideways faster than this (over the last 20 ms;
    /// 100 N at 0.1 m above the CoM gives about 8 m/s² on this robot, 120 N about 9) is too strong
    /// for the hand: it is met by steps alone until walking again, m/s² (100: no limit).
    pub reach_max_lateral_accel_m_s2: f64,
}

impl Default for RecoveryConfig {
    fn default() -> Self {
        RecoveryConfig {
            enabled: true,
            velocity_deviation_m_s: 0.7,
            angular_deviation_rad_s: 0.5,
            reach_m: 0.65,
            press_m: 0.03,
            reach_ahead_m: 0.05,
            contact_force_n: 5.0,
            brace_arm_gain_scale: 0.2,
            fast_steps: true,
            hold_still: true,
            hold_still_while_reaching: true,
            foothold_wall_margin_m: 0.0,
            reach_timeout_s: 0.8,
            min_hold_s: 0.5,
            max_hold_s: 3.0,
            settle_velocity_m_s: 0.15,
            settle_angular_rad_s: 0.1,
            settle_s: 0.3,
            release_s: 0.4,
            contact_lost_s: 0.1,
            contact_felt_within_s: 0.1,
            hand_force_in_steps: false,
            step_without_wall: true,
            reach_max_approach_m_s: 10.0,
            wall_touch_window_s: 1.0,
            reach_max_lateral_accel_m_s2: 100.0,
        }
    }
}

impl RecoveryConfig {
    pub fn validate(&self) -> Result<(), String> {
        let checks = [
            ("velocity_deviation_m_s", self.velocity_deviation_m_s, 0.0, 10.0),
            ("angular_deviation_rad_s", self.angular_deviation_rad_s, 0.0, 50.0),
            ("reach_m", self.reach_m, 0.0, 2.0),
            ("press_m", self.press_m, 0.0, 0.2),
            ("reach_ahead_m", self.reach_ahead_m, -0.5, 0.5),
            ("contact_force_n", self.contact_force_n, 0.1, 100.0),
            ("brace_arm_gain_scale", self.brace_arm_gain_scale, 0.0, 1.0),
            ("foothold_wall_margin_m", self.foothold_wall_margin_m, 0.0, 1.0),
            ("reach_timeout_s", self.reach_timeout_s, 0.0, 10.0),
            ("min_hold_s", self.min_hold_s, 0.0, 60.0),
            ("max_hold_s", self.max_hold_s, 0.0, 60.0),
            ("settle_velocity_m_s", self.settle_velocity_m_s, 0.0, 10.0),
            ("settle_angular_rad_s", self.settle_angular_rad_s, 0.0, 50.0),
            ("settle_s", self.settle_s, 0.0, 60.0),
            ("release_s", self.release_s, 0.0, 10.0),
            ("contact_lost_s", self.contact_lost_s, 0.0, 10.0),
            ("contact_felt_within_s", self.contact_felt_within_s, 0.0, 10.0),
            ("reach_max_approach_m_s", self.reach_max_approach_m_s, 0.0, 10.0),
            ("wall_touch_window_s", self.wall_touch_window_s, 0.0, 10.0),
            ("reach_max_lateral_accel_m_s2", self.reach_max_lateral_accel_m_s2, 0.0, 100.0),
        ];
        check_ranges("control.recovery", &checks)?;
        if self.min_hold_s > self.max_hold_s {
            return Err(format!(
                "control.recovery.min_hold_s = {} must not exceed max_hold_s = {}",
                self.min_hold_s, self.max_hold_s
            ));
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StandConfig {
    pub kp_leg: [f64; 5],
    pub kd_leg: [f64; 5],
    pub kp_arm: [f64; 4],
    pub kd_arm: [f64; 4],
    pub gravity_compensation: bool,
}

impl Default for StandConfig {
    fn default() -> Self {
        StandConfig {
            kp_leg: [800.0, 800.0, 800.0, 900.0, 250.0],
            kd_leg: [30.0, 30.0, 30.0, 30.0, 4.0],
            kp_arm: [60.0, 60.0, 30.0, 40.0],
            kd_arm: [1.0, 1.0, 0.5, 0.8],
            gravity_compensation: true,
        }
    }
}

/// The MPC's tunables; every one is in config/brace.toml under [mpc].
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcConfig {
    /// Horizon length, steps.
    pub horizon: usize,
    /// Step of the horizon, s.
    pub dt_s: f64,
    /// Move blocking: the horizon's steps in consecutive blocks that share one input vector (the
    /// lengths sum to `horizon`; empty = every step its own inputs). A block is split further where
    /// the contacts change inside it. Fewer inputs make a smaller QP; the states and the contact
    /// timing keep the full resolution.
    pub input_blocks: Vec<usize>,
    /// State weights: θ (roll, pitch, yaw), p_c (x, y, z), ω (x, y, z), ṗ_c (x, y, z).
    pub q: [f64; 12],
    /// Input weight on forces (N⁻²) and on moments ((N m)⁻²).
    pub r_force: f64,
    pub r_moment: f64,
    /// Friction coefficients used by the MPC (below the simulator's 1.0: a margin).
    pub mu_foot: f64,
    pub mu_hand: f64,
    /// Largest normal force of a stance foot, N.
    pub foot_force_max_n: f64,
    /// Centre of pressure limits ahead of and behind the sole point, m (toe and heel spheres are
    /// 0.054 m from it; a margin keeps the foot from rolling).
    pub cop_toe_m: f64,
    pub cop_heel_m: f64,
    /// Yaw moment of a foot at most this times its normal force, m.
    pub yaw_moment_per_normal_force_m: f64,
    /// Hand normal force bounds while in contact, N.
    pub hand_force_min_n: f64,
    pub hand_force_max_n: f64,
    /// Hand roll moment at most this times its normal force, m.
    pub hand_moment_per_normal_force_m: f64,
    /// Solver bounds: iterations and wall time per solve (the time bound applies in real time only:
    /// a lockstep run must not depend on how busy the machine is).
    pub max_iterations: u32,
    pub time_limit_s: f64,
    /// Solve every this many control ticks (2 at 500 Hz control: 250 Hz, the paper's rate).
    pub every_ticks: u32,
    /// Also solve on a tick between those whose step plan has another stance foot than the last
    /// answer was solved for (the tick a swing foot touches down), and in lockstep the controller
    /// waits for that answer. Off, a touchdown on such a tick meets the new stance leg with the last
    /// answer, which has no wrench for it: for that tick the leg runs the HLIP stance law, and the
    /// torso rolls at up to 0.09 rad/s for 2-4 ms (the band's extremes at 0.5 m/s).
    pub solve_on_stance_switch: bool,
    /// The first horizon step's contacts: the plan's current stance (true)
    /// or the schedule's at the step's midpoint (false). At its midpoint the last 20 ms of each step
    /// hand the load to the swing foot still in the air, and the torso rolls away unsupported (the
    /// roll-rate spikes).
    pub first_step_current_stance: bool,
    /// A later horizon step (k ≥ 1) in which the schedule switches stance gets both feet, each
    /// acting for its share of the step (its wrench scaled by that fraction), instead of the contacts
    /// at its midpoint: as the touchdown nears, the plan then changes smoothly rather than jumping
    /// each time the switch crosses a step's midpoint (every 40 ms, a roll-rate step each time).
    pub split_switching_steps: bool,
    /// Push detection's reference for the predicted CoM velocity: the gait's HLIP orbit at each
    /// horizon step (true: its lateral sway between the feet and its sagittal pendulum, at the
    /// plan's command, step times and nominal width) or the constant command (false, shipped). The
    /// QP's own reference is the command either way. Walking without a push, the sway alone made the
    /// predicted velocity deviate 0.43-0.51 m/s from the command, more than the paper's 0.4.
    pub orbit_deviation_reference: bool,
    /// A deviation counts for push detection only where it lasts this many consecutive horizon steps
    /// (1: every step, shipped). The prediction's tilt rate spikes for one step at a stance switch
    /// (0.2-0.33 rad/s walking without a push, against the paper's 0.2 threshold); a push's lasts.
    pub deviation_min_steps: usize,
}

impl Default for MpcConfig {
    fn default() -> Self {
        MpcConfig {
            horizon: 10,
            dt_s: 0.04,
            input_blocks: vec![1, 1, 3, 5],
            q: [100.0, 100.0, 0.0, 0.0, 0.0, 300.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
            r_force: 1e-4,
            r_moment: 1e-2,
            mu_foot: 0.5,
            mu_hand: 0.5,
            foot_force_max_n: 500.0,
            cop_toe_m: 0.04,
            cop_heel_m: 0.04,
            yaw_moment_per_normal_force_m: 0.02,
            hand_force_min_n: 5.0,
            hand_force_max_n: 150.0,
            hand_moment_per_normal_force_m: 0.02,
            max_iterations: 50,
            time_limit_s: 0.004,
            every_ticks: 2,
            solve_on_stance_switch: true,
            first_step_current_stance: true,
            split_switching_steps: false,
            orbit_deviation_reference: false,
            deviation_min_steps: 1,
        }
    }
}

impl MpcConfig {
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("dt_s", self.dt_s),
            ("r_force", self.r_force),
            ("r_moment", self.r_moment),
            ("mu_foot", self.mu_foot),
            ("mu_hand", self.mu_hand),
            ("foot_force_max_n", self.foot_force_max_n),
            ("hand_force_max_n", self.hand_force_max_n),
            ("time_limit_s", self.time_limit_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("mpc.{name} = {v} must be finite and > 0"));
            }
        }
        if self.every_ticks == 0 {
            return Err("mpc.every_ticks must be >= 1".into());
        }
        if self.horizon == 0 || self.horizon > 50 {
            return Err(format!("mpc.horizon = {} must be 1..50", self.horizon));
        }
        if !self.input_blocks.is_empty()
            && (self.input_blocks.contains(&0) || self.input_blocks.iter().sum::<usize>() != self.horizon)
        {
            return Err(format!(
                "mpc.input_blocks = {:?}: every block >= 1 step, summing to mpc.horizon = {}",
                self.input_blocks, self.horizon
            ));
        }
        if self.deviation_min_steps == 0 || self.deviation_min_steps > self.horizon {
            return Err(format!(
                "mpc.deviation_min_steps = {} must be 1..mpc.horizon ({})",
                self.deviation_min_steps, self.horizon
            ));
        }
        if self.q.iter().any(|w| !(w.is_finite() && *w >= 0.0)) {
            return Err("mpc.q: every weight must be finite and >= 0".into());
        }
        if !(0.0..=self.hand_force_max_n).contains(&self.hand_force_min_n) {
            return Err("mpc.hand_force_min_n must be in [0, hand_force_max_n]".into());
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub max_abs_tilt_rad: f64,
    pub max_com_drop_m: f64,
    pub shoulder_contact_limit_s: f64,
    pub tracking_settle_s: f64,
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

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig { max_abs_tilt_rad: 0.3, max_com_drop_m: 0.1, shoulder_contact_limit_s: 0.5, tracking_settle_s: 2.0 }
    }
}

/// The gateway (services/gateway): REST, WebSocket telemetry and the dashboard.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GatewayConfig {
    /// Address to bind. Anything but loopback needs a bearer token (`token` or BRACE_GATEWAY_TOKEN).
    pub bind: String,
    /// Port; `brace up --port` overrides it. 0 picks a free one.
    pub port: u16,
    /// Bearer token the mutating endpoints require when set (BRACE_GATEWAY_TOKEN overrides).
    pub token: String,
    /// Largest push the REST API forwards: |F|, N, and duration, s.
    pub max_push_force_n: f64,
    pub max_push_duration_s: f64,
    /// Push rate limit: a bucket of `push_burst` pushes refilled at `push_rate_per_s`.
    pub push_rate_per_s: f64,
    pub push_burst: u32,
    /// WebSocket telemetry frames per second (decimated from the 500 Hz ticks).
    pub telemetry_rate_hz: f64,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// The 3D view (viser) asks for this port first and takes the next free one if it is taken.
    pub viewer_port: u16,
}

impl Default for GatewayConfig {
    fn default() -> Self {
        GatewayConfig {
            bind: "127.0.0.1".into(),
            port: 8080,
            token: String::new(),
            max_push_force_n: 300.0,
            max_push_duration_s: 1.0,
            push_rate_per_s: 2.0,
            push_burst: 5,
            telemetry_rate_hz: 50.0,
            max_body_bytes: 16 * 1024,
            viewer_port: 8081,
        }
    }
}

impl GatewayConfig {
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("max_push_force_n", self.max_push_force_n),
            ("max_push_duration_s", self.max_push_duration_s),
            ("push_rate_per_s", self.push_rate_per_s),
            ("telemetry_rate_hz", self.telemetry_rate_hz),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("gateway.{name} = {v} must be finite and > 0"));
            }
        }
        if self.push_burst == 0 {
            return Err("gateway.push_burst must be >= 1".into());
        }
        if !(1.0..=500.0).contains(&self.telemetry_rate_hz) {
            return Err(format!("gateway.telemetry_rate_hz = {} must be 1..500", self.telemetry_rate_hz));
        }
        if self.max_body_bytes < 256 {
            return Err("gateway.max_body_bytes must be >= 256".into());
        }
        Ok(())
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
        config.mpc.validate().map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
        config.stepping.validate().map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
        config.control.recovery.validate().map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
        config.control.srb_stance.validate().map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
        config.gateway.validate().map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
        config.estimator.validate().map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
        config.perception.validate().map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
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

/// The estimator's Kalman filter noise, standard deviations (services/estimator).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// Accelerometer (after bias), m/s².
    pub accel_noise_m_s2: f64,
    /// Drift of a foot in contact, m/√s.
    pub foot_contact_drift_m_sqrt_s: f64,
    /// Motion of a foot in swing, m/√s.
    pub foot_swing_motion_m_sqrt_s: f64,
    /// Leg kinematics measurement (encoders, model), m.
    pub kinematics_noise_m: f64,
    /// Foot height on the ground while in contact, m.
    pub ground_height_noise_m: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            accel_noise_m_s2: 0.5,
            foot_contact_drift_m_sqrt_s: 0.002,
            foot_swing_motion_m_sqrt_s: 2.0,
            kinematics_noise_m: 0.003,
            ground_height_noise_m: 0.005,
        }
    }
}

impl EstimatorConfig {
    pub fn validate(&self) -> Result<(), String> {
        let values = [
            ("accel_noise_m_s2", self.accel_noise_m_s2, 1e-6, 100.0),
            ("foot_contact_drift_m_sqrt_s", self.foot_contact_drift_m_sqrt_s, 1e-6, 10.0),
            ("foot_swing_motion_m_sqrt_s", self.foot_swing_motion_m_sqrt_s, 1e-6, 100.0),
            ("kinematics_noise_m", self.kinematics_noise_m, 1e-6, 1.0),
            ("ground_height_noise_m", self.ground_height_noise_m, 1e-6, 1.0),
        ];
        check_ranges("estimator", &values)
    }
}

/// Wall extraction from the LiDAR scans (services/perception): split-and-merge, then Pfister's
/// weighted line fit.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    /// A segment splits where a point lies farther than this from its chord, m.
    pub min_split_dist_m: f64,
    /// Points farther than this from the fitted line are dropped and the fit repeated, m.
    pub outlier_dist_m: f64,
    /// Consecutive points farther apart than this start a new segment, m.
    pub max_line_gap_m: f64,
    /// A wall needs at least this length and this many points.
    pub min_line_length_m: f64,
    pub min_line_points: usize,
    /// Sensor noise for the fit's weights: range std, m; bearing std, rad.
    pub range_std_m: f64,
    pub bearing_std_rad: f64,
    /// The iterated fit stops when the line's angle and offset change less than this.
    pub fit_tolerance: f64,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        PerceptionConfig {
            min_split_dist_m: 0.05,
            outlier_dist_m: 0.05,
            max_line_gap_m: 0.4,
            min_line_length_m: 0.5,
            min_line_points: 9,
            range_std_m: 0.005,
            bearing_std_rad: 0.001,
            fit_tolerance: 1e-4,
        }
    }
}

impl PerceptionConfig {
    pub fn validate(&self) -> Result<(), String> {
        let values = [
            ("min_split_dist_m", self.min_split_dist_m, 1e-4, 1.0),
            ("outlier_dist_m", self.outlier_dist_m, 1e-4, 1.0),
            ("max_line_gap_m", self.max_line_gap_m, 1e-3, 5.0),
            ("min_line_length_m", self.min_line_length_m, 0.0, 20.0),
            ("min_line_points", self.min_line_points as f64, 2.0, 1000.0),
            ("range_std_m", self.range_std_m, 1e-6, 1.0),
            ("bearing_std_rad", self.bearing_std_rad, 1e-6, 1.0),
            ("fit_tolerance", self.fit_tolerance, 1e-12, 1.0),
        ];
        check_ranges("perception", &values)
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
        // Every section in full; [sim] is the simulator's (sim/brace_sim/config.py checks it).
        assert_eq!((&c.robot_id, &c.zenoh), (&d.robot_id, &d.zenoh), "[zenoh] matches the defaults");
        assert_eq!(c.control.stand, d.control.stand, "[control.stand] matches the defaults");
        assert_eq!(c.run, d.run, "[run] matches the defaults");
        assert_eq!(c.mpc, d.mpc, "config/brace.toml's [mpc] matches the built-in defaults");
        assert_eq!(c.stepping, d.stepping, "config/brace.toml's [stepping] matches the built-in defaults");
        assert_eq!(c.gateway, d.gateway, "config/brace.toml's [gateway] matches the built-in defaults");
        assert_eq!(c.control.recovery, d.control.recovery, "[control.recovery] matches the defaults");
        assert_eq!(c.control.srb_stance, d.control.srb_stance, "[control.srb_stance] matches the defaults");
        assert_eq!(BraceConfig { sim: toml::Table::new(), ..c }, d, "no section left out above");
    }

    #[test]
    fn the_configuration_printed_as_toml_reads_back_the_same() {
        let root = crate::repo_root();
        for file in ["config/brace.toml", "config/paper-roll-band.toml"] {
            let (c, _) = BraceConfig::load(Some(&root.join(file)), &root).unwrap();
            let back: BraceConfig = toml::from_str(&c.to_toml().unwrap()).unwrap();
            assert_eq!(back, c, "{file}");
        }
        let text = BraceConfig::default().to_toml().unwrap();
        assert!(
            text.contains("[control.recovery]") && text.contains("speed_feedback_controllers = [\"srb-mpc-hlip\"]")
        );
    }

    #[test]
    fn the_simulators_numbers_fall_back_on_the_shipped_defaults() {
        let d = BraceConfig::default();
        assert_eq!((d.sim_number("lidar_rate_hz"), d.sim_number("control_decimation")), (Some(20.0), Some(2.0)));
        let mut c = BraceConfig::default();
        c.sim.insert("lidar_rate_hz".into(), toml::Value::Integer(10));
        assert_eq!(c.sim_number("lidar_rate_hz"), Some(10.0));
        assert_eq!(d.sim_number("no_such_key"), None);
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
        assert!(SrbStanceConfig::default().validate().is_ok());
        let negative = SrbStanceConfig { torso_damping_nm_s_per_rad: [-1.0, 25.0, 5.0], ..Default::default() };
        assert!(negative.validate().unwrap_err().contains("torso_damping_nm_s_per_rad[0]"));
        let nan = SrbStanceConfig { torso_damping_nm_s_per_rad: [25.0, 25.0, f64::NAN], ..Default::default() };
        assert!(nan.validate().unwrap_err().contains("torso_damping_nm_s_per_rad[2]"));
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
        assert!(EstimatorConfig::default().validate().is_ok() && PerceptionConfig::default().validate().is_ok());
        let deaf = EstimatorConfig { kinematics_noise_m: 0.0, ..EstimatorConfig::default() };
        assert!(deaf.validate().unwrap_err().contains("estimator.kinematics_noise_m"));
        let lone = PerceptionConfig { min_line_points: 1, ..PerceptionConfig::default() };
        assert!(lone.validate().unwrap_err().contains("perception.min_line_points"));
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
