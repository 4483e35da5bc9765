//! The step planner: the gait clock, HLIP stepping on the estimated state and the swing reference,
//! one [`StepPlan`] per control tick (the stepping service's core: no I/O, no clock).
//!
//! Gait: single support only (T_DSP = 0), the stance foot switches every T_SSP (1/3 s, or 1/5 s with
//! fast steps; a switch takes effect at the next step). The step of each plane is u = u* + K (x⁻ − x*)
//! with x⁻ the pre-impact state predicted from the current one, K the deadbeat gain (eq. 23), clipped
//! to what the legs reach. The swing reference blends from where the swing foot is now to the foothold
//! (eqs. 24-25). A swing foot that lands before its step's end (in its last 30 %; the estimator's
//! contact flag) ends the step there, and HLIP's step time follows how long the steps have lately
//! lasted (walking, the foot meets the ground at about 94 % of the swing; planned for the full
//! period, the steps overshoot and the robot walks 14 % slower than commanded at 0.5 m/s). A swing
//! foot still in the air at its step's end is waited for (up to a quarter of the period) and driven
//! down. While holding still (the recovery mode's brace) the gait follows a zero command.

use std::sync::Arc;

use brace_core::RobotModel;
use brace_core::config::SteppingConfig;
use brace_core::msg::{BaseState, ContactWindow, Foot, StepPlan, Vec3, VelocityCommand};
use nalgebra::{Quaternion, Rotation3, UnitQuaternion, Vector2, Vector3};

use crate::bezier;
use crate::hlip::Hlip;

/// How many single-support windows the plan's contact schedule covers (the current one included).
pub const STEPS_AHEAD: usize = 4;

/// Weight of the last step in the running average of the steps' touchdown fraction.
const TOUCHDOWN_AVERAGING: f64 = 0.3;

#[derive(Debug, Clone)]
pub struct StepParams {
    pub t_ssp_s: f64,
    pub t_ssp_fast_s: f64,
    /// The swing apex in force, m (`[stepping]`'s for the controller in force: the node sets it).
    pub swing_apex_m: f64,
    /// The command the gait follows changes at most this fast: m/s² for vx and vy, rad/s² for wz.
    pub max_accel: [f64; 3],
    /// A swing foot that touches the ground after this fraction of its step ends the step there
    /// (the stance switches at touchdown, not at the clock): a foot that lands early and is still
    /// driven along its swing path shoves the body back. > 1 disables it.
    pub early_touchdown_phase: f64,
    /// A swing foot still in the air at its step's end keeps the old stance up to this fraction of
    /// the period longer while its reference sinks at `late_touchdown_descent_m_s` below the
    /// foothold: switching onto a foot in the air leaves the robot on no foot at all (a flight, the
    /// new stance leg's feed-forward flinging that foot back). 0 disables it.
    pub late_touchdown_max_fraction: f64,
    pub late_touchdown_descent_m_s: f64,
    /// While holding still (the recovery mode's brace) the command the gait follows goes to zero
    /// this fast: m/s² for vx and vy, rad/s² for wz.
    pub hold_still_decel: [f64; 3],
    /// The step limits and the forward speed feedback: config/brace.toml's `[stepping]`. With the
    /// feedback on, HLIP's orbit is planned for the followed forward command times
    /// (1 + `speed_correction`), and after each steady step `speed_correction` grows by
    /// `speed_feedback_gain` times the step's relative speed error (command minus the torso CoM's
    /// mean forward velocity, over the command): relative, so a brace's standstill plans for zero.
    pub stepping: SteppingConfig,
}

impl Default for StepParams {
    /// The step limits and speed feedback are the shipped `[stepping]` section's (one set, not two).
    fn default() -> Self {
        StepParams::with_config(&SteppingConfig::default())
    }
}

impl StepParams {
    /// The built-in gait with the step limits and speed feedback of `[stepping]`.
    pub fn with_config(stepping: &SteppingConfig) -> Self {
        StepParams {
            t_ssp_s: stepping.step_period_s,
            t_ssp_fast_s: stepping.fast_step_period_s,
            swing_apex_m: stepping.swing_apex_m,
            max_accel: stepping.command_accel_limits,
            early_touchdown_phase: stepping.early_touchdown_phase,
            late_touchdown_max_fraction: stepping.late_touchdown_max_fraction,
            late_touchdown_descent_m_s: stepping.late_touchdown_descent_m_s,
            hold_still_decel: stepping.hold_still_decel,
            stepping: stepping.clone(),
        }
    }

    /// The stance of the gait's first step (0 left, 1 right): the other foot than
    /// `first_swing_foot`.
    pub fn initial_stance(&self) -> usize {
        if self.stepping.first_swing_foot == "right" { 0 } else { 1 }
    }
}

/// The velocity command in the heading frame: vx, vy (m/s), wz (rad/s).
pub type Velocity = [f64; 3];

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("base state has no {0}")]
    Missing(&'static str),
    #[error("base state field {0} is not finite")]
    NotFinite(&'static str),
}

pub struct StepPlanner {
    model: Arc<RobotModel>,
    pub params: StepParams,
    /// HLIP height: the nominal CoM above the soles, m.
    z0_m: f64,
    /// The robot's mass, kg (a bracing hand's force over it is the CoM's acceleration).
    mass_kg: f64,
    /// Gait state: 0 = left stance, 1 = right stance.
    stance: usize,
    step_start_s: f64,
    /// The step period of the current step (a fast-steps switch waits for the next step).
    step_period_s: f64,
    /// The fraction of its period a step lasts, averaged over the last steps (a foot touching down
    /// early ends its step there): HLIP predicts the pre-impact state at the touchdown expected.
    pub touchdown_fraction: f64,
    heading_rad: f64,
    last_time_s: Option<f64>,
    /// Step fast (1/5 s) from the next step on (with `wide_steps` and `fast_step_cut_current_min_s`,
    /// from the step under way).
    pub fast_steps: bool,
    /// Both `fast_steps` and `wide_steps` were on the tick before (their start cuts the step under
    /// way).
    wide_fast_steps_before: bool,
    /// Fast steps may land up to `fast_step_max_lateral_m` to the side (the recovery without a hand).
    pub wide_steps: bool,
    /// Since when the stance foot has been off the ground with the swing foot on it, s.
    stance_lifted_since_s: Option<f64>,
    /// Follow a zero command (at `hold_still_decel`) instead of the given one.
    pub hold_still: bool,
    /// Wall faces the footholds keep clear of: a point, the unit normal toward the robot (world,
    /// horizontal) and the margin, m.
    pub clearances: Vec<(Vector3<f64>, Vector3<f64>, f64)>,
    /// The force a bracing hand's wall exerts on the robot (world, N; zero: none): HLIP's pre-impact
    /// prediction includes it.
    pub hand_force_world_n: Vector3<f64>,
    /// The rate-limited command the gait follows.
    pub command_followed: Velocity,
    /// Last step lengths (heading frame), m.
    pub last_step_m: [f64; 2],
    /// HLIP's orbit speed over the followed forward command, minus 1 (`speed_feedback_gain`).
    pub speed_correction: f64,
    /// The speed feedback acts (the controller in force is one of `speed_feedback_controllers`);
    /// set with `set_speed_feedback`.
    speed_feedback_on: bool,
    /// The current step's sum of the torso CoM's forward velocity (heading frame) and its samples.
    step_speed_sum: (f64, u32),
    /// The followed command changed during the current step (a ramp is no steady error).
    step_command_changed: bool,
    /// The gait's first step from standing (until the first stance switch).
    starting_step: bool,
    /// The path keeping acts (the controller in force is one of `path_keeping_controllers`).
    pub path_keeping_on: bool,
    /// Where the line the followed command traces is now (world, horizontal; None before the first
    /// tick).
    path_point_world_m: Option<Vector2<f64>>,
    /// The CoM's lateral offset from the path line (heading frame, m) summed over the current step
    /// and the one before, with their sample counts.
    path_offset_sums: [(f64, u32); 2],
    /// The lateral velocity the path keeping adds to the command this step, m/s.
    pub path_correction_m_s: f64,
}

/// The path keeping's lateral velocity for a mean lateral offset `offset_m` from the path line:
/// back toward it at `gain_per_s` times the offset, at most `max_m_s`.
pub fn path_keeping_velocity(offset_m: f64, gain_per_s: f64, max_m_s: f64) -> f64 {
    (-gain_per_s * offset_m).clamp(-max_m_s, max_m_s)
}

/// The estimate's parts the planner reads, checked finite.
struct Measured {
    t_s: f64,
    com: Vector3<f64>,
    base_v: Vector3<f64>,
    omega: Vector3<f64>,
    feet: [Vector3<f64>; 2],
    orientation: UnitQuaternion<f64>,
}

impl Measured {
    fn of(state: &BaseState) -> Result<Self, PlanError> {
        let get = |v: Option<Vec3>, name: &'static str| -> Result<Vector3<f64>, PlanError> {
            let v = v.ok_or(PlanError::Missing(name))?.to_vector();
            if v.iter().all(|x| x.is_finite()) { Ok(v) } else { Err(PlanError::NotFinite(name)) }
        };
        let com = get(state.com_position_world_m, "com_position_world_m")?;
        let base_v = get(state.base_velocity_world_m_s, "base_velocity_world_m_s")?;
        let omega = get(state.angular_velocity_world_rad_s, "angular_velocity_world_rad_s")?;
        let feet =
            [get(state.left_foot_world_m, "left_foot_world_m")?, get(state.right_foot_world_m, "right_foot_world_m")?];
        let q = state.orientation_world_wxyz.ok_or(PlanError::Missing("orientation_world_wxyz"))?;
        if ![q.w, q.x, q.y, q.z].iter().all(|v| v.is_finite()) {
            return Err(PlanError::NotFinite("orientation_world_wxyz"));
        }
        let orientation = UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z));
        let t_s = state.header.map(|h| h.sim_time_s).unwrap_or(0.0);
        Ok(Measured { t_s, com, base_v, omega, feet, orientation })
    }
}

/// The forward speed feedback after a steady step: the correction c of HLIP's orbit speed grows by
/// the gain times the step's relative speed error (the followed command minus the step's mean
/// forward speed, over the command), within ± `speed_correction_max`. A step whose error exceeds
/// `speed_feedback_max_error_m_s` (a push), or a command under `speed_feedback_min_command_m_s`,
/// leaves it alone.
pub fn speed_correction_after_step(correction: f64, command_vx: f64, mean_vx: f64, p: &SteppingConfig) -> f64 {
    let error = command_vx - mean_vx;
    if error.abs() <= p.speed_feedback_max_error_m_s && command_vx.abs() >= p.speed_feedback_min_command_m_s {
        let max = p.speed_correction_max;
        (correction + p.speed_feedback_gain * error / command_vx).clamp(-max, max)
    } else {
        correction
    }
}

impl StepPlanner {
    pub fn new(model: Arc<RobotModel>, params: StepParams) -> anyhow::Result<Self> {
        let z0_m = brace_core::kinematics::NominalStance::of(&model)?.com_above_soles_m;
        let mass_kg = model.total_mass_kg();
        let step_period_s = params.t_ssp_s;
        let stance = params.initial_stance();
        Ok(StepPlanner {
            model,
            params,
            z0_m,
            mass_kg,
            stance,
            step_start_s: 0.0,
            step_period_s,
            touchdown_fraction: 1.0,
            heading_rad: 0.0,
            last_time_s: None,
            fast_steps: false,
            wide_fast_steps_before: false,
            wide_steps: false,
            stance_lifted_since_s: None,
            hold_still: false,
            clearances: Vec::new(),
            hand_force_world_n: Vector3::zeros(),
            command_followed: [0.0; 3],
            last_step_m: [0.0; 2],
            speed_correction: 0.0,
            speed_feedback_on: true,
            step_speed_sum: (0.0, 0),
            step_command_changed: false,
            starting_step: true,
            path_keeping_on: true,
            path_point_world_m: None,
            path_offset_sums: [(0.0, 0); 2],
            path_correction_m_s: 0.0,
        })
    }

    /// Turns the forward speed feedback on or off (the controller in force changed). Off, the gait is
    /// pure HLIP: the correction goes back to zero and stays there.
    pub fn set_speed_feedback(&mut self, on: bool) {
        self.speed_feedback_on = on;
        if !on {
            self.speed_correction = 0.0;
        }
    }

    /// A new run: the first swing is `[stepping] first_swing_foot` again.
    pub fn reset(&mut self) {
        self.last_time_s = None;
        self.command_followed = [0.0; 3];
        self.stance = self.params.initial_stance();
        self.step_start_s = 0.0;
        self.step_period_s = self.params.t_ssp_s;
        self.touchdown_fraction = 1.0;
        self.speed_correction = 0.0;
        self.step_speed_sum = (0.0, 0);
        self.step_command_changed = false;
        self.path_point_world_m = None;
        self.path_offset_sums = [(0.0, 0); 2];
        self.path_correction_m_s = 0.0;
        self.wide_fast_steps_before = false;
        self.stance_lifted_since_s = None;
    }

    /// The current stance foot (0 left, 1 right) and the phase of the step in [0, 1].
    pub fn gait(&self, t_s: f64) -> (usize, f64) {
        (self.stance, ((t_s - self.step_start_s) / self.step_period_s).clamp(0.0, 1.0))
    }

    /// Plans the tick of `state` under the velocity `command` into `plan` (every field rewritten).
    pub fn step(&mut self, state: &BaseState, command: Velocity, plan: &mut StepPlan) -> Result<(), PlanError> {
        let m = Measured::of(state)?;
        let dt = self.advance_time(m.t_s, &m.orientation);
        let command = self.follow_command(command, dt);
        self.heading_rad += command[2] * dt;
        let recovering = self.fast_steps || self.hold_still;
        self.cut_the_step_when_wide_fast_steps_begin(m.t_s);
        let path_offset_m = self.path_offset_m(&m.com, command, dt, recovering);
        let contacts = [state.left_foot_contact, state.right_foot_contact];
        let (stance_contact, swing_contact) = (contacts[self.stance], contacts[1 - self.stance]);
        let weight_on_swing_foot = self.weight_on_the_swing_foot(m.t_s, stance_contact, swing_contact);
        self.advance_gait_clock(m.t_s, swing_contact, weight_on_swing_foot, command[0], recovering);
        let foothold = self.foothold(&m, command, path_offset_m);
        self.fill_plan(plan, state, &m, command, foothold);
        Ok(())
    }

    /// Stepping with no hand, the steps are the whole recovery: when wide fast steps begin, the step
    /// under way ends at the fast period, or `fast_step_cut_current_min_s` from now if it is past it
    /// (0: no cut). A bracing hand's fast steps keep the walking step's rhythm.
    fn cut_the_step_when_wide_fast_steps_begin(&mut self, t_s: f64) {
        let cut = self.params.stepping.fast_step_cut_current_min_s;
        let wide_fast_steps = self.fast_steps && self.wide_steps;
        if wide_fast_steps && !self.wide_fast_steps_before && cut > 0.0 {
            let elapsed = t_s - self.step_start_s;
            self.step_period_s = self.step_period_s.min(self.params.t_ssp_fast_s.max(elapsed + cut));
        }
        self.wide_fast_steps_before = wide_fast_steps;
    }

    /// The stance foot has been off the ground with the swing foot on it for `stance_lifted_switch_s`
    /// (0: never): the body's weight is on the swing foot, and the step should end now.
    fn weight_on_the_swing_foot(&mut self, t_s: f64, stance_contact: bool, swing_contact: bool) -> bool {
        let hold_s = self.params.stepping.stance_lifted_switch_s;
        self.stance_lifted_since_s =
            (swing_contact && !stance_contact).then(|| self.stance_lifted_since_s.unwrap_or(t_s));
        hold_s > 0.0 && self.stance_lifted_since_s.is_some_and(|s0| t_s - s0 >= hold_s - 1e-9)
    }

    /// The tick's time step, s (0 on the run's first tick, which also starts the first step and
    /// takes the heading from the estimate).
    fn advance_time(&mut self, t: f64, orientation: &UnitQuaternion<f64>) -> f64 {
        let dt = match self.last_time_s {
            None => {
                self.step_start_s = t;
                self.starting_step = true;
                self.heading_rad = orientation.euler_angles().2;
                0.0
            }
            Some(last) => (t - last).max(0.0),
        };
        self.last_time_s = Some(t);
        dt
    }

    /// The command the gait follows: `command` (zero while holding still) through the rate limit.
    fn follow_command(&mut self, command: Velocity, dt: f64) -> Velocity {
        let (command, accel) =
            if self.hold_still { ([0.0; 3], self.params.hold_still_decel) } else { (command, self.params.max_accel) };
        for ((followed, wanted), accel) in self.command_followed.iter_mut().zip(command).zip(accel) {
            let change = (wanted - *followed).clamp(-accel * dt, accel * dt);
            *followed += change;
            self.step_command_changed |= change != 0.0;
        }
        self.command_followed
    }

    /// The CoM's lateral offset from the line the followed command traces, m (heading frame). The
    /// line starts where the CoM is at the run's first tick and, unless
    /// `path_keeping_after_recovery_back_to_line`, again where it is when a recovery ends (the gait
    /// then keeps to its new line rather than walk back across a corridor).
    fn path_offset_m(&mut self, com: &Vector3<f64>, command: Velocity, dt: f64, recovering: bool) -> f64 {
        let (sh, ch) = self.heading_rad.sin_cos();
        if recovering {
            if !self.params.stepping.path_keeping_after_recovery_back_to_line {
                self.path_point_world_m = None;
            }
            self.path_offset_sums = [(0.0, 0); 2];
        }
        let path_point = self.path_point_world_m.get_or_insert(com.xy());
        *path_point += Vector2::new(ch * command[0] - sh * command[1], sh * command[0] + ch * command[1]) * dt;
        -sh * (com.x - path_point.x) + ch * (com.y - path_point.y)
    }

    /// The gait clock: the stance switches at the end of each single-support phase, or at an early
    /// touchdown; a step that ends updates the touchdown fraction, the speed feedback (`command_vx`
    /// is the followed forward command) and the path keeping.
    fn advance_gait_clock(
        &mut self,
        t: f64,
        swing_contact: bool,
        weight_on_swing_foot: bool,
        command_vx: f64,
        recovering: bool,
    ) {
        let elapsed = t - self.step_start_s;
        let early_touchdown = swing_contact && elapsed >= self.params.early_touchdown_phase * self.step_period_s;
        let late_wait =
            !swing_contact && elapsed < self.step_period_s * (1.0 + self.params.late_touchdown_max_fraction);
        let landed_or_due = (elapsed >= self.step_period_s - 1e-9 && !late_wait) || early_touchdown;
        if !(landed_or_due || weight_on_swing_foot) {
            return;
        }
        // A step cut short by its stance foot lifting says nothing of when the feet land.
        if landed_or_due {
            let longest = 1.0 + self.params.late_touchdown_max_fraction;
            let fraction = (elapsed / self.step_period_s).clamp(self.params.early_touchdown_phase, longest);
            self.touchdown_fraction += TOUCHDOWN_AVERAGING * (fraction - self.touchdown_fraction);
        }
        let steady = !self.fast_steps
            && !self.hold_still
            && !self.step_command_changed
            && self.step_period_s == self.params.t_ssp_s;
        if let (true, true, (sum, n @ 1..)) = (steady, self.speed_feedback_on, self.step_speed_sum) {
            let mean_vx = sum / f64::from(n);
            self.speed_correction =
                speed_correction_after_step(self.speed_correction, command_vx, mean_vx, &self.params.stepping);
        }
        self.step_speed_sum = (0.0, 0);
        self.step_command_changed = false;
        // Over two steps the CoM's sway between the feet averages out.
        let [(s0, n0), (s1, n1)] = self.path_offset_sums;
        self.path_correction_m_s = if self.path_keeping_on && !recovering && n0 + n1 > 0 {
            let mean = (s0 + s1) / f64::from(n0 + n1);
            let p = &self.params.stepping;
            path_keeping_velocity(mean, p.path_keeping_gain_per_s, p.path_keeping_max_m_s)
        } else {
            0.0
        };
        self.path_offset_sums = [self.path_offset_sums[1], (0.0, 0)];
        self.stance = 1 - self.stance;
        self.stance_lifted_since_s = None;
        self.starting_step = false;
        self.step_start_s = t;
        self.step_period_s = if self.fast_steps { self.params.t_ssp_fast_s } else { self.params.t_ssp_s };
    }

    /// The swing foot's foothold (world): HLIP's deadbeat step from the predicted pre-impact state,
    /// clipped to the step limits and moved clear of the walls' faces. Also takes this tick into the
    /// step's mean forward speed and the path offsets.
    fn foothold(&mut self, m: &Measured, command: Velocity, path_offset_m: f64) -> Vector3<f64> {
        let t_ssp = self.step_period_s;
        let swing = 1 - self.stance;
        // HLIP's step lasts as long as the steps have lately lasted.
        let t_hlip = t_ssp * self.touchdown_fraction;
        let remaining = (t_hlip - (m.t_s - self.step_start_s)).max(0.0);
        // HLIP in the heading frame, relative to the stance foot.
        let heading = Rotation3::from_axis_angle(&Vector3::z_axis(), self.heading_rad);
        let rel = heading.inverse() * (m.com - m.feet[self.stance]);
        // The torso's CoM velocity, not the whole-body CoM's: the swing leg's momentum would otherwise
        // feed back into the step it is taking (the torso carries 55 % of the mass). Not the base
        // origin's either: it sits 0.16 m above the torso's CoM and sways with every step's roll.
        let torso_com_v = m.base_v + m.omega.cross(&(m.orientation * self.model.bodies[0].com_in_body_m)); // body 0: the torso
        let vel = heading.inverse() * torso_com_v;
        self.step_speed_sum.0 += vel.x;
        self.step_speed_sum.1 += 1;
        self.path_offset_sums[1].0 += path_offset_m;
        self.path_offset_sums[1].1 += 1;
        let hlip = Hlip::new(self.z0_m, -self.model.gravity_m_s2.z, t_hlip, 0.0).expect("valid HLIP parameters");
        let gain = hlip.deadbeat_gain();
        // A bracing hand's wall force takes its share of the push: the LIP predicts with it.
        let hand_accel = heading.inverse() * self.hand_force_world_n / self.mass_kg;
        let x_pre = hlip.predict_pre_impact_with_accel(Vector2::new(rel.x, vel.x), remaining, hand_accel.x);
        let sagittal = hlip.period1_orbit(command[0] * (1.0 + self.speed_correction));
        let mut u_x = hlip.step_length(x_pre, &sagittal, &gain);
        let y_pre = hlip.predict_pre_impact_with_accel(Vector2::new(rel.y, vel.y), remaining, hand_accel.y);
        // Left swing (right stance) steps to +y: u_L = w + vy T; right swing: u_R = −w + vy T.
        let limits = &self.params.stepping;
        let lateral = hlip.lateral_orbit(command[1] + self.path_correction_m_s, limits.step_width_m, swing == 0);
        let mut u_y = hlip.step_length(y_pre, &lateral, &gain);
        u_x = u_x.clamp(-limits.max_step_forward_m, limits.max_step_forward_m);
        let max_lateral =
            if self.fast_steps && self.wide_steps { limits.fast_step_max_lateral_m } else { limits.max_step_lateral_m };
        u_y = if swing == 0 {
            u_y.clamp(limits.min_step_lateral_m, max_lateral)
        } else {
            u_y.clamp(-max_lateral, -limits.min_step_lateral_m)
        };
        self.last_step_m = [u_x, u_y];
        tracing::trace!(
            t = m.t_s,
            stance = self.stance,
            rel_x = rel.x,
            rel_y = rel.y,
            vx = vel.x,
            vy = vel.y,
            u_x,
            u_y
        );
        let mut foothold = m.feet[self.stance] + heading * Vector3::new(u_x, u_y, 0.0);
        for (point, normal, margin) in &self.clearances {
            let short = margin - (foothold - point).dot(normal);
            if short > 0.0 {
                foothold += normal * short;
            }
        }
        foothold
    }

    /// The plan of this tick: the step, the swing reference toward `foothold` (a horizontal Bézier
    /// from the current swing foot, the vertical 7-point profile) and the contact schedule ahead.
    fn fill_plan(
        &self,
        plan: &mut StepPlan,
        state: &BaseState,
        m: &Measured,
        command: Velocity,
        foothold: Vector3<f64>,
    ) {
        let p = &self.params;
        let t = m.t_s;
        let t_ssp = self.step_period_s;
        let swing = 1 - self.stance;
        let tau = ((t - self.step_start_s) / t_ssp).clamp(0.0, 1.0);
        let feet = &m.feet;
        let b = bezier::bezier(&bezier::HORIZONTAL_BLEND, tau);
        let mut swing_reference = feet[swing] * (1.0 - b) + foothold * b;
        // A late foot (past its step's end, no contact yet) is driven down onto the ground.
        let overdue_s = (t - self.step_start_s - t_ssp).max(0.0);
        swing_reference.z = bezier::swing_height_m(p.swing_apex_m, tau) - p.late_touchdown_descent_m_s * overdue_s;
        // Its rate with the blend's start (the swing foot itself) held: what the foot should move at.
        // The phase stops at 1 for a late foot, which then only sinks.
        let tau_rate = if tau < 1.0 { 1.0 / t_ssp } else { 0.0 };
        let b_rate = bezier::bezier_derivative(&bezier::HORIZONTAL_BLEND, tau) * tau_rate;
        let mut swing_velocity = (foothold - feet[swing]) * b_rate;
        swing_velocity.z = bezier::swing_height_rate_m(p.swing_apex_m, tau) * tau_rate
            - if overdue_s > 0.0 { p.late_touchdown_descent_m_s } else { 0.0 };

        let v3 = |p: &Vector3<f64>| Vec3 { x: p.x, y: p.y, z: p.z };
        // A late foot is expected at once.
        let touchdown = (self.step_start_s + t_ssp).max(t);
        // Steps after this one take the period in force when they start.
        let later_period = if self.fast_steps { p.t_ssp_fast_s } else { p.t_ssp_s };
        plan.header = state.header;
        plan.stance_foot = if self.stance == 0 { Foot::Left } else { Foot::Right } as i32;
        plan.step_period_s = t_ssp;
        plan.phase = tau;
        plan.touchdown_time_s = touchdown;
        plan.foothold_world_m = Some(v3(&foothold));
        plan.swing_reference_world_m = Some(v3(&swing_reference));
        plan.swing_reference_velocity_world_m_s = Some(v3(&swing_velocity));
        plan.stance_foot_world_m = Some(v3(&feet[self.stance]));
        plan.command = Some(VelocityCommand { vx_m_s: command[0], vy_m_s: command[1], wz_rad_s: command[2] });
        plan.heading_rad = self.heading_rad;
        plan.fast_steps = self.fast_steps;
        plan.nominal_step_width_m = p.stepping.step_width_m;
        plan.starting_step = self.starting_step;
        plan.schedule.clear();
        for k in 0..STEPS_AHEAD {
            let stance_left = (self.stance == 0) == (k % 2 == 0);
            let start = if k == 0 { t } else { touchdown + (k - 1) as f64 * later_period };
            plan.schedule.push(ContactWindow {
                t_start_s: start,
                t_end_s: touchdown + k as f64 * later_period,
                left_foot: stance_left,
                right_foot: !stance_left,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_speed_feedback_grows_with_the_relative_error_and_leaves_pushed_steps_alone() {
        let p = SteppingConfig::default(); // gain 0.3, |c| <= 0.6, error <= 0.25 m/s, command >= 0.1 m/s
        // 0.3 m/s commanded, 0.2 walked: c grows by 0.3 * 0.1 / 0.3.
        assert!((speed_correction_after_step(0.0, 0.3, 0.2, &p) - 0.1).abs() < 1e-12);
        // Too fast: c shrinks; bounded at 0.6.
        assert!(speed_correction_after_step(0.0, 0.3, 0.4, &p) < 0.0);
        assert_eq!(speed_correction_after_step(0.59, 0.2, 0.0, &p), 0.6);
        // A push (error 0.3 m/s) and a slow command leave it alone.
        assert_eq!(speed_correction_after_step(0.2, 0.5, 0.2, &p), 0.2);
        assert_eq!(speed_correction_after_step(0.2, 0.05, 0.0, &p), 0.2);
    }

    #[test]
    fn the_gait_timing_comes_from_the_stepping_config() {
        let config = SteppingConfig {
            step_period_s: 0.4,
            fast_step_period_s: 0.25,
            command_accel_limits: [0.3, 0.2, 0.5],
            early_touchdown_phase: 0.8,
            ..SteppingConfig::default()
        };
        let p = StepParams::with_config(&config);
        assert_eq!(
            (p.t_ssp_s, p.t_ssp_fast_s, p.max_accel, p.early_touchdown_phase),
            (0.4, 0.25, [0.3, 0.2, 0.5], 0.8)
        );
        let d = StepParams::default();
        assert_eq!((d.t_ssp_s, d.t_ssp_fast_s), (1.0 / 3.0, 0.2), "the paper's 1/3 s and the fast 1/5 s");
    }

    #[test]
    fn path_keeping_walks_back_toward_the_line_at_a_bounded_speed() {
        assert_eq!(path_keeping_velocity(0.05, 1.0, 0.1), -0.05, "left of the line: toward -y");
        assert_eq!(path_keeping_velocity(-0.05, 1.0, 0.1), 0.05);
        assert_eq!(path_keeping_velocity(0.3, 1.0, 0.1), -0.1, "bounded");
        assert_eq!(path_keeping_velocity(0.3, 0.0, 0.1), 0.0, "off");
    }
    use brace_core::Kinematics;
    use brace_core::msg::{Header, Quat};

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
            angular_velocity_world_rad_s: Some(Vec3::default()),
            com_position_world_m: Some(v(kin.com_world_m(model))),
            com_velocity_world_m_s: Some(Vec3::default()),
            base_position_world_m: Some(Vec3 { x: 0.0, y: 0.0, z: lift }),
            base_velocity_world_m_s: Some(Vec3::default()),
            left_foot_world_m: Some(v(sole[0])),
            right_foot_world_m: Some(v(sole[1])),
            left_foot_contact: true,
            right_foot_contact: true,
            ..Default::default()
        }
    }

    /// `state` with the swing foot of `plan` in the air until the plan's touchdown time (before the
    /// first plan: both feet down).
    fn on_stance_foot(mut state: BaseState, plan: &StepPlan) -> BaseState {
        let t = state.header.unwrap().sim_time_s;
        let landed = t >= plan.touchdown_time_s - 1e-9;
        state.left_foot_contact = plan.stance_foot != Foot::Right as i32 || landed;
        state.right_foot_contact = plan.stance_foot != Foot::Left as i32 || landed;
        state
    }

    /// Appends `t` to `switches` when the plan's stance foot differs from the last tick's.
    fn note_switch(last: &mut Option<i32>, plan: &StepPlan, t: f64, switches: &mut Vec<f64>) {
        if last.is_some_and(|s| s != plan.stance_foot) {
            switches.push(t);
        }
        *last = Some(plan.stance_foot);
    }

    fn planner() -> (Arc<RobotModel>, StepPlanner) {
        let model = Arc::new(
            RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap(),
        );
        let p = StepPlanner::new(model.clone(), StepParams::default()).unwrap();
        (model, p)
    }

    #[test]
    fn after_a_recovery_the_path_line_starts_afresh_or_is_the_runs_own() {
        // Standing still (no command): the line stays where the run's first tick put it, y = 0.
        let offset_after_a_push = |back_to_line: bool| {
            let (model, _) = planner();
            let stepping =
                SteppingConfig { path_keeping_after_recovery_back_to_line: back_to_line, ..SteppingConfig::default() };
            let mut p = StepPlanner::new(model, StepParams::with_config(&stepping)).unwrap();
            let still: Velocity = [0.0; 3];
            assert_eq!(p.path_offset_m(&Vector3::new(0.0, 0.0, 0.7), still, 0.0, false), 0.0);
            // A push carries the CoM 0.2 m to the left during the recovery, and it walks on there.
            p.path_offset_m(&Vector3::new(0.0, 0.2, 0.7), still, 0.002, true);
            p.path_offset_m(&Vector3::new(0.0, 0.2, 0.7), still, 0.002, false)
        };
        assert_eq!(offset_after_a_push(false), 0.0, "a new line from where the recovery ended");
        assert!((offset_after_a_push(true) - 0.2).abs() < 1e-12, "0.2 m left of the run's line");
    }

    #[test]
    fn stance_alternates_every_step_and_the_schedule_chains() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        let mut stances = Vec::new();
        for k in 0..400 {
            let t = k as f64 * 0.002;
            p.step(&on_stance_foot(nominal_state(&model, t), &plan), [0.3, 0.0, 0.0], &mut plan).unwrap();
            // Only the first step, from standing, is the starting one.
            assert_eq!(
                plan.starting_step,
                stances.iter().all(|&s| s == Foot::Right as i32) && plan.stance_foot == Foot::Right as i32,
                "t {t}"
            );
            assert_eq!(plan.nominal_step_width_m, 0.2);
            stances.push(plan.stance_foot);
            let f = plan.foothold_world_m.unwrap();
            assert!(f.x.is_finite() && f.y.is_finite());
        }
        assert_eq!(stances[0], Foot::Right as i32, "the first swing is the left foot");
        assert_eq!(stances.windows(2).filter(|w| w[0] != w[1]).count(), 2, "0.8 s at 1/3 s per step");
        assert_eq!(plan.schedule.len(), STEPS_AHEAD);
        // Steps start at the first control tick at or after the period ends (2 ms ticks): 0, 0.334, 0.668.
        assert!((plan.touchdown_time_s - 1.0).abs() < 0.005, "third step lands at 1.0 s: {}", plan.touchdown_time_s);
        assert!(plan.schedule.windows(2).all(|w| (w[0].t_end_s - w[1].t_start_s).abs() < 1e-12));
        assert!(plan.schedule.windows(2).all(|w| w[0].left_foot != w[1].left_foot));
        // A left swing (right stance) steps to the left of the stance foot, and the forward command
        // (ramping up) moves the foothold ahead.
        let left_swing = plan.stance_foot == Foot::Right as i32;
        let (fh, st) = (plan.foothold_world_m.unwrap(), plan.stance_foot_world_m.unwrap());
        assert_eq!(fh.y > st.y, left_swing);
        assert!(plan.command.unwrap().vx_m_s > 0.0 && plan.command.unwrap().vx_m_s <= 0.3);
        // A new run starts from standing again.
        p.reset();
        p.step(&on_stance_foot(nominal_state(&model, 0.0), &plan), [0.3, 0.0, 0.0], &mut plan).unwrap();
        assert!(plan.starting_step);
    }

    /// Walks the planner for `seconds` on a state whose torso moves forward at `speed_m_s` (the
    /// planner's own feet), and returns the last plan's forward step length.
    fn walk_at(model: &RobotModel, p: &mut StepPlanner, command: f64, speed_m_s: f64, seconds: f64) -> f64 {
        let mut plan = StepPlan::default();
        for k in 0..(seconds / 0.002) as usize {
            let t = k as f64 * 0.002;
            let mut s = on_stance_foot(nominal_state(model, t), &plan);
            s.base_velocity_world_m_s = Some(Vec3 { x: speed_m_s, y: 0.0, z: 0.0 });
            p.step(&s, [command, 0.0, 0.0], &mut plan).unwrap();
        }
        p.last_step_m[0]
    }

    #[test]
    fn speed_feedback_corrects_a_slow_gait_but_not_a_push_or_a_brace() {
        let (model, _) = planner();
        let feedback =
            StepParams::with_config(&SteppingConfig { speed_feedback_gain: 0.3, ..SteppingConfig::default() });
        let pure_hlip =
            StepParams::with_config(&SteppingConfig { speed_feedback_gain: 0.0, ..SteppingConfig::default() });
        // The robot keeps walking at 0.2 m/s under a 0.3 m/s command: the orbit's speed grows, step
        // by step, to its limit (the state never speeds up here), and HLIP speeds the robot up the
        // way it does: with a shorter step, the CoM then further ahead of the new stance foot.
        let mut slow = StepPlanner::new(model.clone(), feedback.clone()).unwrap();
        let mut pure = StepPlanner::new(model.clone(), pure_hlip).unwrap();
        let corrected = walk_at(&model, &mut slow, 0.3, 0.2, 6.0);
        let uncorrected = walk_at(&model, &mut pure, 0.3, 0.2, 6.0);
        assert!((slow.speed_correction - 0.6).abs() < 1e-9, "{}", slow.speed_correction);
        assert_eq!(pure.speed_correction, 0.0);
        assert!(corrected < uncorrected - 0.02, "{corrected} vs {uncorrected}");
        // At the command: no correction.
        let mut on = StepPlanner::new(model.clone(), feedback.clone()).unwrap();
        walk_at(&model, &mut on, 0.3, 0.3, 6.0);
        assert!(on.speed_correction.abs() < 0.02, "{}", on.speed_correction);
        // A push's error (0.5 m/s off), a brace's standstill or fast steps leave it alone.
        let mut pushed = StepPlanner::new(model.clone(), feedback.clone()).unwrap();
        walk_at(&model, &mut pushed, 0.3, -0.2, 6.0);
        assert_eq!(pushed.speed_correction, 0.0);
        for hold in [true, false] {
            let mut p = StepPlanner::new(model.clone(), feedback.clone()).unwrap();
            (p.hold_still, p.fast_steps) = (hold, !hold);
            walk_at(&model, &mut p, 0.3, 0.2, 6.0);
            assert_eq!(p.speed_correction, 0.0);
        }
        // Off (a controller outside speed_feedback_controllers took over), the gait is pure HLIP:
        // the correction drops to zero and no longer grows; on again, it grows from zero.
        slow.set_speed_feedback(false);
        assert_eq!(slow.speed_correction, 0.0);
        slow.reset();
        let off = walk_at(&model, &mut slow, 0.3, 0.2, 6.0);
        assert_eq!((slow.speed_correction, off), (0.0, uncorrected));
        slow.set_speed_feedback(true);
        slow.reset();
        walk_at(&model, &mut slow, 0.3, 0.2, 6.0);
        assert!((slow.speed_correction - 0.6).abs() < 1e-9, "{}", slow.speed_correction);
    }

    #[test]
    fn fast_steps_take_effect_at_the_next_step() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        let mut switches = Vec::new();
        let mut last = None;
        for k in 0..300 {
            let t = k as f64 * 0.002;
            if k == 50 {
                p.fast_steps = true; // mid-step: this step keeps 1/3 s
            }
            p.step(&on_stance_foot(nominal_state(&model, t), &plan), [0.0; 3], &mut plan).unwrap();
            note_switch(&mut last, &plan, t, &mut switches);
        }
        assert!(plan.fast_steps && plan.step_period_s == 0.2);
        // Switches at 0.334, then every 0.2 s (rounded up to the 2 ms tick).
        assert!((switches[0] - 0.334).abs() < 0.003, "{switches:?}");
        assert!(switches.windows(2).all(|w| (w[1] - w[0] - 0.2).abs() < 0.003), "{switches:?}");
        assert!(plan.schedule.iter().skip(1).all(|w| (w.t_end_s - w.t_start_s - 0.2).abs() < 1e-9));
    }

    #[test]
    fn with_a_cut_the_fast_steps_also_shorten_the_step_under_way() {
        // Switches of a walk whose fast steps (wide: with no hand) begin at `on_s`, with `cut_s`.
        let switches_with = |cut_s: f64, on_s: f64, wide: bool| {
            let (model, _) = planner();
            let stepping = SteppingConfig { fast_step_cut_current_min_s: cut_s, ..SteppingConfig::default() };
            let mut p = StepPlanner::new(model.clone(), StepParams::with_config(&stepping)).unwrap();
            let mut plan = StepPlan::default();
            let (mut switches, mut last) = (Vec::new(), None);
            for k in 0..300 {
                let t = k as f64 * 0.002;
                (p.fast_steps, p.wide_steps) = (t >= on_s, wide);
                p.step(&on_stance_foot(nominal_state(&model, t), &plan), [0.0; 3], &mut plan).unwrap();
                note_switch(&mut last, &plan, t, &mut switches);
            }
            switches
        };
        let near = |a: f64, b: f64| (a - b).abs() < 0.003;
        // Early in the step: it ends at the fast period.
        let s = switches_with(0.05, 0.1, true);
        assert!(near(s[0], 0.2) && s.windows(2).all(|w| near(w[1] - w[0], 0.2)), "{s:?}");
        // Past the fast period: the cut's minimum from then, not later than the step's own end.
        let s = switches_with(0.05, 0.25, true);
        assert!(near(s[0], 0.3), "{s:?}");
        let s = switches_with(0.05, 0.31, true);
        assert!(near(s[0], 0.334), "{s:?}");
        // No cut, or fast steps beside a bracing hand: the step under way keeps its 1/3 s.
        let s = switches_with(0.0, 0.1, true);
        assert!(near(s[0], 0.334), "{s:?}");
        let s = switches_with(0.05, 0.1, false);
        assert!(near(s[0], 0.334), "{s:?}");
    }

    #[test]
    fn fast_steps_land_wide_only_when_asked_to() {
        let (model, _) = planner();
        let limits = SteppingConfig::default();
        // Thrown sideways toward the swing foot's side (the left foot swings first, to +y): HLIP
        // wants a step far past either limit.
        let thrown = |t: f64| {
            let mut s = nominal_state(&model, t);
            s.com_velocity_world_m_s = Some(Vec3 { x: 0.0, y: 2.0, z: 0.0 });
            s.base_velocity_world_m_s = Some(Vec3 { x: 0.0, y: 2.0, z: 0.0 });
            s
        };
        let step_y = |wide: bool| {
            let (_, mut p) = planner();
            (p.fast_steps, p.wide_steps) = (true, wide);
            let mut plan = StepPlan::default();
            for k in 0..5 {
                p.step(&on_stance_foot(thrown(k as f64 * 0.002), &plan), [0.0; 3], &mut plan).unwrap();
            }
            p.last_step_m[1]
        };
        assert_eq!(step_y(false), limits.max_step_lateral_m);
        assert_eq!(step_y(true), limits.fast_step_max_lateral_m);
    }

    #[test]
    fn a_touchdown_late_in_the_step_ends_it_and_an_early_scuff_does_not() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        let mut switches = Vec::new();
        let mut last = None;
        for k in 0..200 {
            let t = k as f64 * 0.002;
            let mut s = on_stance_foot(nominal_state(&model, t), &plan);
            // The left swing foot scuffs the ground at 30 % of the first step (ignored) and lands at
            // 80 % (0.266 s, before the clock's 0.334 s): the right foot swings from then on.
            if plan.stance_foot == Foot::Right as i32 && ((0.098..0.102).contains(&t) || t > 0.2655) {
                s.left_foot_contact = true;
            }
            p.step(&s, [0.0; 3], &mut plan).unwrap();
            note_switch(&mut last, &plan, t, &mut switches);
        }
        assert_eq!(switches.len(), 1, "{switches:?}");
        assert!((switches[0] - 0.266).abs() < 1e-9, "{switches:?}");
        assert_eq!(plan.stance_foot, Foot::Left as i32);
        assert!((plan.touchdown_time_s - (0.266 + 1.0 / 3.0)).abs() < 1e-9, "the next step gets its full period");
        // HLIP expects the next steps to end early too: the fraction moved from 1 toward 0.8.
        let expected = 1.0 - TOUCHDOWN_AVERAGING * (1.0 - 0.266 / (1.0 / 3.0));
        assert!((p.touchdown_fraction - expected).abs() < 1e-9, "{}", p.touchdown_fraction);
    }

    #[test]
    fn the_weight_going_over_to_the_swing_foot_ends_the_step_once_it_has_lasted() {
        // The first step (right stance, left swing): from 0.1 s (30 % of the step, before any
        // touchdown counts) the left (swing) foot is on the ground and the right (stance) foot off
        // it. Returns the switch times and the touchdown fraction.
        let switches_with = |hold_s: f64, lifted_until_s: f64| {
            let (model, _) = planner();
            let config = SteppingConfig { stance_lifted_switch_s: hold_s, ..SteppingConfig::default() };
            let mut p = StepPlanner::new(model.clone(), StepParams::with_config(&config)).unwrap();
            let (mut plan, mut switches, mut last) = (StepPlan::default(), Vec::new(), None);
            for k in 0..100 {
                let t = k as f64 * 0.002;
                let mut s = nominal_state(&model, t);
                let swapped = (0.1 - 1e-9..lifted_until_s).contains(&t);
                (s.left_foot_contact, s.right_foot_contact) = (swapped, !swapped);
                p.step(&s, [0.0; 3], &mut plan).unwrap();
                note_switch(&mut last, &plan, t, &mut switches);
            }
            (switches, p.touchdown_fraction)
        };
        let (switches, fraction) = switches_with(0.01, 1.0);
        assert_eq!(switches.len(), 1, "{switches:?}");
        assert!((switches[0] - 0.11).abs() < 1e-9, "after 10 ms of it: {switches:?}");
        assert_eq!(fraction, 1.0, "a step cut by its stance foot lifting says nothing of touchdowns");
        assert!(switches_with(0.01, 0.108).0.is_empty(), "shorter than the hold: the step goes on");
        assert!(switches_with(0.0, 1.0).0.is_empty(), "off");
    }

    /// The first step (right stance, left swing) with the left foot touching down at `t_land` (never
    /// with None); returns the switch times and the swing reference's height and the plan's
    /// touchdown time at `probe_s`.
    fn late_first_step(t_land: Option<f64>, probe_s: f64) -> (Vec<f64>, f64, f64) {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        let (mut switches, mut last, mut probe) = (Vec::new(), None, (f64::NAN, f64::NAN));
        for k in 0..250 {
            let t = k as f64 * 0.002;
            let mut s = nominal_state(&model, t);
            s.left_foot_contact = t_land.is_some_and(|t_land| t >= t_land - 1e-9);
            s.right_foot_contact = true;
            p.step(&s, [0.0; 3], &mut plan).unwrap();
            note_switch(&mut last, &plan, t, &mut switches);
            if (t - probe_s).abs() < 1e-9 {
                probe = (plan.swing_reference_world_m.unwrap().z, plan.touchdown_time_s);
            }
        }
        (switches, probe.0, probe.1)
    }

    #[test]
    fn the_swing_references_velocity_is_its_rate_toward_the_foothold_and_a_late_foots_descent() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        let dt = 0.002;
        let mut last: Option<(f64, f64)> = None;
        let mut checked = 0;
        // The first step, in place: the swing foot (the state's own) does not move, so the
        // reference's height changes only with the phase.
        for k in 0..160 {
            let t = k as f64 * dt;
            let mut s = nominal_state(&model, t);
            (s.left_foot_contact, s.right_foot_contact) = (false, true);
            p.step(&s, [0.0; 3], &mut plan).unwrap();
            let (z, v) = (plan.swing_reference_world_m.unwrap(), plan.swing_reference_velocity_world_m_s.unwrap());
            if let Some((z_before, vz_before)) = last {
                let finite_difference = (z.z - z_before) / dt;
                assert!(
                    (finite_difference - 0.5 * (v.z + vz_before)).abs() < 1e-3,
                    "t {t}: dz/dt {finite_difference}, velocity {} .. {}",
                    vz_before,
                    v.z
                );
                checked += 1;
            }
            last = Some((z.z, v.z));
            // Horizontally toward the foothold, from the foot as it is now.
            let (f, foot) = (plan.foothold_world_m.unwrap(), s.left_foot_world_m.unwrap());
            let (to_foothold, vh) = (Vector3::new(f.x - foot.x, f.y - foot.y, 0.0), Vector3::new(v.x, v.y, 0.0));
            let b_rate = bezier::bezier_derivative(&bezier::HORIZONTAL_BLEND, plan.phase) / plan.step_period_s;
            assert!((vh - to_foothold * b_rate).norm() < 1e-9, "t {t}: {vh:?}");
        }
        assert!(checked > 150 && plan.phase > 0.9, "the whole swing was checked (phase {})", plan.phase);
        // A late foot only sinks, at the configured rate.
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        for k in 0..=175 {
            let mut s = nominal_state(&model, k as f64 * dt);
            (s.left_foot_contact, s.right_foot_contact) = (false, true);
            p.step(&s, [0.0; 3], &mut plan).unwrap();
        }
        let v = plan.swing_reference_velocity_world_m_s.unwrap();
        assert_eq!(plan.phase, 1.0);
        assert_eq!((v.x, v.y, v.z), (0.0, 0.0, -0.5));
    }

    #[test]
    fn a_swing_foot_still_in_the_air_at_its_steps_end_is_waited_for_and_driven_down() {
        let period = 1.0 / 3.0;
        // Lands 28 ms late: the stance switches then, not at the clock's end.
        let (switches, z, touchdown) = late_first_step(Some(0.362), 0.35);
        assert!((switches[0] - 0.362).abs() < 1e-9, "{switches:?}");
        // Meanwhile its reference sinks below the ground at 0.5 m/s and the plan expects it now.
        assert!((z + 0.5 * (0.35 - period)).abs() < 1e-9, "{z}");
        assert!((touchdown - 0.35).abs() < 1e-9, "{touchdown}");
        // A foot that never lands is waited for a quarter of the step at most.
        let (switches, _, _) = late_first_step(None, 0.35);
        assert!((switches[0] - 0.418).abs() < 1e-9, "{switches:?} (limit {})", 1.25 * period);
        // On time, nothing changes: the switch at the clock's end.
        let (switches, _, _) = late_first_step(Some(0.334), 0.2);
        assert!((switches[0] - 0.334).abs() < 1e-9, "{switches:?}");
    }

    #[test]
    fn a_bracing_hands_wall_force_shortens_the_step_toward_the_wall() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        // Moving left at 0.5 m/s with the left foot in the air: a wide step to the left.
        let mut state = nominal_state(&model, 0.0);
        state.base_velocity_world_m_s = Some(Vec3 { x: 0.0, y: 0.5, z: 0.0 });
        p.step(&state, [0.0; 3], &mut plan).unwrap();
        let free = plan.foothold_world_m.unwrap().to_vector();
        // The left wall pushes back through the hand with 60 N (toward -y): the LIP is braked by
        // 3 m/s², so the step the pre-impact state asks for is shorter; no force, the same step.
        for (force_y, shorter) in [(-60.0, true), (0.0, false)] {
            p.reset();
            p.hand_force_world_n = Vector3::new(0.0, force_y, 0.0);
            p.step(&state, [0.0; 3], &mut plan).unwrap();
            let braced = plan.foothold_world_m.unwrap().to_vector();
            assert_eq!(braced.y < free.y - 0.02, shorter, "{braced:?} vs {free:?}");
            assert!((braced.x - free.x).abs() < 1e-12, "a force across the heading leaves the forward step alone");
        }
    }

    #[test]
    fn footholds_keep_clear_of_the_walls_they_are_given() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        // The first step: the left foot swings toward +y, about 0.2 m from the right foot at -0.1.
        p.step(&nominal_state(&model, 0.0), [0.0; 3], &mut plan).unwrap();
        let free = plan.foothold_world_m.unwrap().to_vector();
        assert!(free.y > 0.05, "{free:?}");
        // A wall at y = 0.15 (normal toward the robot: -y) with a 0.12 m margin: the foothold moves
        // to y = 0.03, nothing else changes; a wall far away changes nothing.
        let wall = (Vector3::new(-1.0, 0.15, 0.86), Vector3::new(0.0, -1.0, 0.0), 0.12);
        let far = (Vector3::new(-1.0, -2.0, 0.86), Vector3::new(0.0, 1.0, 0.0), 0.12);
        p.reset();
        p.clearances = vec![wall, far];
        p.step(&nominal_state(&model, 0.0), [0.0; 3], &mut plan).unwrap();
        let limited = plan.foothold_world_m.unwrap().to_vector();
        assert!((limited.y - 0.03).abs() < 1e-9 && (limited.x - free.x).abs() < 1e-12, "{limited:?}");
    }

    #[test]
    fn sideways_steps_stay_within_the_configured_lateral_limits() {
        let (model, _) = planner();
        // The first step swings the left foot (right stance). The torso moving at `vy_m_s`: fast
        // toward the stance side, HLIP wants the left foot under or past the right one, and it lands
        // at the configured minimum; fast away from it, at the maximum.
        let lateral_step = |stepping: &SteppingConfig, vy_m_s: f64| {
            let mut p = StepPlanner::new(model.clone(), StepParams::with_config(stepping)).unwrap();
            let mut plan = StepPlan::default();
            let mut s = nominal_state(&model, 0.0);
            s.base_velocity_world_m_s = Some(Vec3 { x: 0.0, y: vy_m_s, z: 0.0 });
            p.step(&s, [0.0; 3], &mut plan).unwrap();
            plan.foothold_world_m.unwrap().y - plan.stance_foot_world_m.unwrap().y
        };
        let shipped = SteppingConfig::default();
        let old = SteppingConfig { min_step_lateral_m: 0.12, ..SteppingConfig::default() };
        assert!((lateral_step(&shipped, -0.8) - 0.10).abs() < 1e-9, "{}", lateral_step(&shipped, -0.8));
        assert!((lateral_step(&old, -0.8) - 0.12).abs() < 1e-9);
        assert!((lateral_step(&shipped, 1.5) - 0.4).abs() < 1e-9, "{}", lateral_step(&shipped, 1.5));
        let nominal = lateral_step(&shipped, 0.0);
        assert!(nominal > 0.12 && nominal < 0.4, "at rest the step is neither limit: {nominal}");
    }

    #[test]
    fn holding_still_brakes_the_followed_command_fast_and_walking_on_ramps_it_back() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        let mut followed_at = |p: &mut StepPlanner, from: usize, to: usize| {
            for k in from..to {
                let t = k as f64 * 0.002;
                p.step(&on_stance_foot(nominal_state(&model, t), &plan), [0.5, 0.0, 0.0], &mut plan).unwrap();
            }
            p.command_followed[0]
        };
        assert!((followed_at(&mut p, 0, 1500) - 0.5).abs() < 1e-9, "3 s at 0.4 m/s² reach 0.5 m/s");
        p.hold_still = true;
        // 0.2 s at 1.5 m/s²: 0.2 m/s (one tick's step at 0.002 s is 0.003 m/s), then zero.
        assert!((followed_at(&mut p, 1500, 1600) - 0.2).abs() < 1e-6);
        assert_eq!(followed_at(&mut p, 1600, 1800), 0.0);
        p.hold_still = false;
        assert!((followed_at(&mut p, 1800, 2050) - 0.2).abs() < 1e-6, "back at the walking rate");
    }

    #[test]
    fn steps_that_end_early_shorten_hlip_s_step_and_full_steps_restore_it() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        let mut step_start = 0.0;
        let period = 1.0 / 3.0;
        let mut fractions = Vec::new();
        for k in 0..3000 {
            let t = k as f64 * 0.002;
            let mut s = on_stance_foot(nominal_state(&model, t), &plan);
            // The first 3 s every swing foot lands at 85 % of its step; later on the clock.
            if t < 3.0 && t - step_start >= 0.85 * period {
                s.left_foot_contact = true;
                s.right_foot_contact = true;
            }
            let before = plan.stance_foot;
            p.step(&s, [0.3, 0.0, 0.0], &mut plan).unwrap();
            if plan.stance_foot != before {
                step_start = t;
                fractions.push((t, p.touchdown_fraction));
            }
        }
        let at_3_s = fractions.iter().rfind(|(t, _)| *t < 3.0).unwrap().1;
        assert!((at_3_s - 0.85).abs() < 0.01, "early steps: {fractions:?}");
        assert!(fractions.last().unwrap().1 > 0.99, "full steps again: {fractions:?}");
        p.reset();
        assert_eq!(p.touchdown_fraction, 1.0);
    }

    #[test]
    fn missing_or_nan_estimates_are_errors_not_plans() {
        let (model, mut p) = planner();
        let mut plan = StepPlan::default();
        let mut s = nominal_state(&model, 0.0);
        s.com_position_world_m = None;
        assert_eq!(p.step(&s, [0.0; 3], &mut plan), Err(PlanError::Missing("com_position_world_m")));
        let mut s = nominal_state(&model, 0.0);
        s.base_velocity_world_m_s = Some(Vec3 { x: f64::NAN, y: 0.0, z: 0.0 });
        assert_eq!(p.step(&s, [0.0; 3], &mut plan), Err(PlanError::NotFinite("base_velocity_world_m_s")));
    }
}
