//! The recovery mode's state machine (the paper's section III-G), pure: per tick, the MPC's predicted
//! deviations, the walls perception found, the hands' contact sensors and positions in; the mode, the
//! hand's target and contact, and the step period out.
//!
//! walking --push detected and a wall in reach on the fall side--> reaching (stepping if the CoM
//!     already moves sideways faster than reach_max_approach_m_s)
//! reaching --hand contact--> bracing          reaching --no contact in reach_timeout_s--> releasing
//! bracing --state back near the reference for settle_s, after min_hold_s (or max_hold_s)--> releasing
//! bracing --no hand force for contact_lost_s (the body moved off the wall)--> releasing
//! bracing --no hand force for contact_felt_within_s, a push toward the other wall--> reaching (that hand)
//! releasing --release_s--> walking
//! walking --push detected, no wall in reach on the fall side--> stepping (with `step_without_wall`)
//! walking --push detected within wall_touch_window_s of a hand or a shoulder touching a wall while
//!     walking or stepping--> stepping
//! walking --push detected within walking_again_window_s of walking again after a recovery-->
//!     stepping
//! walking --push detected while the CoM accelerates sideways past reach_max_lateral_accel_m_s2-->
//!     stepping (no reach until walking again)
//! stepping --still pushed toward a wall in reach, sideways under reach_max_approach_m_s, out of
//!     wall_touch_window_s and walking_again_window_s--> reaching
//! stepping --calm for settle_s after min_hold_s, or max_hold_s--> walking
//!
//! Fast steps from the push until walking again; the gait holds still while reaching (unless
//! `hold_still_while_reaching` is off) and bracing; with `hand_force_in_steps` the steps are
//! planned with the bracing hand's wall force.
//!
//! A push is detected when the predicted CoM velocity deviates from the reference by more than
//! `velocity_deviation_m_s` or the angular velocity by more than `angular_deviation_rad_s` (the
//! MPC publishes both), except during the gait's first step from standing (the plan's
//! `starting_step`: a transient off the walking orbit, not a push). The fall side is the side the
//! CoM moves toward (heading frame y velocity).

use brace_core::msg::{WallEstimate, WallSide};
use nalgebra::{Vector2, Vector3};

#[derive(Debug, Clone, PartialEq)]
pub struct RecoveryParams {
    pub velocity_deviation_m_s: f64,
    pub angular_deviation_rad_s: f64,
    /// A wall is in reach when the shoulder's horizontal distance to it is at most this, m.
    pub reach_m: f64,
    /// The hand aims this far beyond the wall's face (a firm contact), m.
    pub press_m: f64,
    /// The hand's target lies this far ahead of the shoulder along the wall, m.
    pub target_ahead_m: f64,
    pub contact_force_n: f64,
    /// A bracing hand whose force stays under `contact_force_n` this long has left the wall (the
    /// body moved off it): the hand lets go, s.
    pub contact_lost_s: f64,
    /// While bracing, the hand counts as on the wall (`Output::in_contact`) while its force was over
    /// `contact_force_n` within this, s.
    pub contact_felt_within_s: f64,
    pub reach_timeout_s: f64,
    pub min_hold_s: f64,
    pub max_hold_s: f64,
    /// Back near the reference: deviations under these for settle_s.
    pub settle_velocity_m_s: f64,
    pub settle_angular_rad_s: f64,
    pub settle_s: f64,
    pub release_s: f64,
    /// Step at the fast period (1/5 s) from the push until walking again.
    pub fast_steps: bool,
    /// Stand still (the gait's command at zero) while the hand reaches and braces: a hand dragged
    /// along the wall by a walking body yaws it with the wall's friction and stretches the arm.
    pub hold_still: bool,
    /// Hold still from the push (true) or only from the hand's contact (false).
    pub hold_still_while_reaching: bool,
    /// From the push until walking again the footholds keep this far from the faces of the walls
    /// perception sees, m (0: not limited).
    pub foothold_wall_margin_m: f64,
    /// The stepping predicts with the bracing hand's wall force (`Output::hand_force_world_n`).
    pub hand_force_in_steps: bool,
    /// A push with no wall in reach recovers by stepping alone (`Mode::Stepping`).
    pub step_without_wall: bool,
    /// A hand reaches only while the CoM approaches the wall at most this fast, m/s.
    pub reach_max_approach_m_s: f64,
    /// A push detected within this long after a hand touched a wall while walking is the wall's:
    /// stepping, no reach, s (0: off).
    pub wall_touch_window_s: f64,
    /// A push detected within this long of walking again after a recovery is met by stepping, no
    /// reach, s (0: off).
    pub walking_again_window_s: f64,
    /// A push detected while the CoM accelerates sideways faster than this is met by steps alone
    /// until walking again, m/s².
    pub reach_max_lateral_accel_m_s2: f64,
    /// A shoulder within this of a wall's face, the CoM accelerating away from it faster than
    /// `shoulder_touch_accel_m_s2`, touches it (as a hand that feels it), m (0: off).
    pub shoulder_touch_clearance_m: f64,
    pub shoulder_touch_accel_m_s2: f64,
    /// The shoulders' collision spheres' radius, m: the node sets the model's (0 from the config
    /// alone: clearances from the spheres' centres).
    pub shoulder_radius_m: f64,
}

impl Default for RecoveryParams {
    /// The shipped configuration's values (`RecoveryConfig::default()`).
    fn default() -> Self {
        RecoveryParams::from_config(&brace_core::config::RecoveryConfig::default())
    }
}

impl RecoveryParams {
    /// The recovery's parameters as `[control.recovery]` sets them.
    pub fn from_config(c: &brace_core::config::RecoveryConfig) -> Self {
        RecoveryParams {
            velocity_deviation_m_s: c.velocity_deviation_m_s,
            angular_deviation_rad_s: c.angular_deviation_rad_s,
            reach_m: c.reach_m,
            press_m: c.press_m,
            target_ahead_m: c.reach_ahead_m,
            contact_force_n: c.contact_force_n,
            contact_lost_s: c.contact_lost_s,
            contact_felt_within_s: c.contact_felt_within_s,
            reach_timeout_s: c.reach_timeout_s,
            min_hold_s: c.min_hold_s,
            max_hold_s: c.max_hold_s,
            settle_velocity_m_s: c.settle_velocity_m_s,
            settle_angular_rad_s: c.settle_angular_rad_s,
            settle_s: c.settle_s,
            release_s: c.release_s,
            fast_steps: c.fast_steps,
            hold_still: c.hold_still,
            hold_still_while_reaching: c.hold_still_while_reaching,
            foothold_wall_margin_m: c.foothold_wall_margin_m,
            hand_force_in_steps: c.hand_force_in_steps,
            step_without_wall: c.step_without_wall,
            reach_max_approach_m_s: c.reach_max_approach_m_s,
            wall_touch_window_s: c.wall_touch_window_s,
            walking_again_window_s: c.walking_again_window_s,
            reach_max_lateral_accel_m_s2: c.reach_max_lateral_accel_m_s2,
            shoulder_touch_clearance_m: c.shoulder_touch_clearance_m,
            shoulder_touch_accel_m_s2: c.shoulder_touch_accel_m_s2,
            shoulder_radius_m: 0.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    Walking,
    Reaching {
        since_s: f64,
    },
    Bracing {
        since_s: f64,
        settled_since_s: Option<f64>,
        touched_s: f64,
    },
    Releasing {
        since_s: f64,
    },
    /// A push with no wall in reach: fast steps, no hand.
    Stepping {
        since_s: f64,
        settled_since_s: Option<f64>,
    },
}

impl Mode {
    pub fn name(&self) -> &'static str {
        match self {
            Mode::Walking => "walking",
            Mode::Reaching { .. } => "reaching",
            Mode::Bracing { .. } => "bracing",
            Mode::Releasing { .. } => "releasing",
            Mode::Stepping { .. } => "stepping",
        }
    }
}

/// 0 left, 1 right (the hand slots of the MPC and the arms of the model).
pub type Side = usize;

/// The perception side (`WallSide`, as on the wire) of the walls a side's hand and shoulder meet.
fn wall_side(side: Side) -> i32 {
    (if side == 0 { WallSide::Left } else { WallSide::Right }) as i32
}

/// `t` lies at most `window_s` after `since_s` (a window of 0 is off), s.
fn within_window(since_s: Option<f64>, window_s: f64, t: f64) -> bool {
    window_s > 0.0 && since_s.is_some_and(|s0| t - s0 <= window_s)
}

/// What the robot knows this tick.
pub struct Inputs<'a> {
    pub t_s: f64,
    pub velocity_deviation_m_s: f64,
    pub angular_deviation_rad_s: f64,
    /// The gait's first step from standing (the plan's `starting_step`): no push detection.
    pub gait_starting: bool,
    /// CoM velocity in the heading frame (x ahead, y left), m/s.
    pub com_velocity_heading_m_s: Vector2<f64>,
    pub heading_rad: f64,
    pub walls: &'a [WallEstimate],
    /// Shoulders and hands, world frame.
    pub shoulders_world_m: [Vector3<f64>; 2],
    pub hands_world_m: [Vector3<f64>; 2],
    pub hand_forces_n: [f64; 2],
    /// The MPC's hand forces this tick, the wall's force on the robot (world, N; zero: none).
    pub planned_hand_forces_world_n: [Vector3<f64>; 2],
}

/// The wall a hand braces on: a point on its face and its normal toward the robot (world).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Brace {
    pub side: Side,
    pub target_world_m: Vector3<f64>,
    pub wall_point_world_m: Vector3<f64>,
    pub normal_world: Vector3<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub mode: Mode,
    pub brace: Option<Brace>,
    /// Bracing, and the hand felt its wall within `contact_felt_within_s`: the MPC takes its force
    /// and the arm braces; bracing without it, the arm reaches for the wall again.
    pub in_contact: bool,
    pub fast_steps: bool,
    /// The fast steps may land wide (`[stepping] fast_step_max_lateral_m`): stepping with no hand.
    pub wide_steps: bool,
    /// The gait should stand still (reaching or bracing).
    pub hold_still: bool,
    /// Wall faces the footholds keep clear of (world: a point, the unit normal toward the robot,
    /// the margin, m); empty while walking or without a margin.
    pub foothold_clearances: Vec<(Vector3<f64>, Vector3<f64>, f64)>,
    /// The force the wall exerts on the robot through the bracing hand, horizontal, world, N, for the
    /// stepping's HLIP: the MPC's (what the arm applies and the MPC's prediction assumes; the hand's
    /// sensor bounces between 0 and 200 N as the hand strikes the wall). None while not bracing or
    /// without `hand_force_in_steps`.
    pub hand_force_world_n: Option<Vector3<f64>>,
}

pub struct Recovery {
    pub params: RecoveryParams,
    mode: Mode,
    brace: Option<Brace>,
    /// Completed recoveries (bracing reached), this run.
    pub recoveries: u64,
    /// Reaches started (a push detected with a wall in reach), this run.
    pub reaches: u64,
    /// Pushes detected with no wall in reach, met by stepping alone, this run.
    pub steps_without_wall: u64,
    /// When a hand or a shoulder last touched a wall while no hand was planned for one (walking or
    /// stepping), s.
    passive_touch_s: Option<f64>,
    /// When the gait last walked again after a recovery (stepping or releasing ended), s.
    walking_again_s: Option<f64>,
    /// The CoM's heading-frame lateral velocity over the last LATERAL_ACCEL_WINDOW_S: (t s, m/s).
    lateral_velocity_history: std::collections::VecDeque<(f64, f64)>,
    /// This recovery began with a push too strong for the hand: steps alone until walking again.
    too_strong_for_the_hand: bool,
}

/// The lateral acceleration is the velocity's change over this window, s.
const LATERAL_ACCEL_WINDOW_S: f64 = 0.02;

/// The wall's unit normal toward the robot, world frame, as perception gives it (else, from an
/// older perception, the heading-frame normal turned back with `heading_rad`).
fn wall_normal_world(w: &WallEstimate, heading_rad: f64) -> Option<Vector3<f64>> {
    if let Some(n) = w.normal_toward_robot_world {
        let n = Vector3::new(n.x, n.y, 0.0);
        return (n.norm() > 0.5).then(|| n.normalize());
    }
    wall_normal_turned_by_gait_heading(w, heading_rad)
}

/// Perception's heading-frame normal turned back with the gait's heading. That frame is the
/// estimated yaw's, so this is skewed by the yaw between the two: up to 0.57 rad late in a pushed
/// run, when it moved foothold clearances (through the wall's start point, metres along the wall)
/// through the wall. The brace still plans with it: there it is taken once, at the push, when the
/// skew is small, and the world normal there flipped the recovery test's 100 N push into a fall.
fn wall_normal_turned_by_gait_heading(w: &WallEstimate, heading_rad: f64) -> Option<Vector3<f64>> {
    let n = w.normal_toward_robot_heading?;
    let (s, c) = heading_rad.sin_cos();
    Some(Vector3::new(c * n.x - s * n.y, s * n.x + c * n.y, 0.0))
}

impl Recovery {
    pub fn new(params: RecoveryParams) -> Self {
        Recovery {
            params,
            mode: Mode::Walking,
            brace: None,
            recoveries: 0,
            reaches: 0,
            steps_without_wall: 0,
            passive_touch_s: None,
            walking_again_s: None,
            lateral_velocity_history: std::collections::VecDeque::new(),
            too_strong_for_the_hand: false,
        }
    }

    /// A new run: walking, no brace, the counts at zero.
    pub fn reset(&mut self) {
        self.mode = Mode::Walking;
        self.brace = None;
        self.recoveries = 0;
        self.reaches = 0;
        self.steps_without_wall = 0;
        self.passive_touch_s = None;
        self.walking_again_s = None;
        self.lateral_velocity_history.clear();
        self.too_strong_for_the_hand = false;
    }

    /// The controller left srb-mpc-hlip: walking, no brace (a hand on the wall is let go at once),
    /// the run's counts kept. Whether there was anything to drop.
    pub fn abandon(&mut self) -> bool {
        let dropped = self.mode != Mode::Walking || self.brace.is_some();
        self.mode = Mode::Walking;
        self.brace = None;
        dropped
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// A push detected (the deviations over the thresholds, not on the gait's first step) toward a
    /// wall in reach of the fall side's hand: that hand's brace. The fall side is where the CoM is
    /// heading sideways.
    fn push_toward_a_wall(&self, inp: &Inputs) -> Option<Brace> {
        self.pushed(inp)
            .then(|| self.plan_brace(self.fall_side(inp), inp))
            .flatten()
            .filter(|_| self.hand_may_reach(inp))
    }

    /// A hand may reach for a wall now: the body moves sideways slowly enough, no hand or shoulder
    /// touched a wall while walking or stepping within the window, the gait has not just walked
    /// again after a recovery, and this recovery did not begin too strong for it.
    fn hand_may_reach(&self, inp: &Inputs) -> bool {
        let p = &self.params;
        self.slow_enough(inp)
            && !within_window(self.passive_touch_s, p.wall_touch_window_s, inp.t_s)
            && !within_window(self.walking_again_s, p.walking_again_window_s, inp.t_s)
            && !self.too_strong_for_the_hand
    }

    /// The CoM's lateral acceleration over the last LATERAL_ACCEL_WINDOW_S (0 until it is filled).
    fn lateral_accel_m_s2(&self) -> f64 {
        match (self.lateral_velocity_history.front(), self.lateral_velocity_history.back()) {
            (Some(&(t0, v0)), Some(&(t1, v1))) if t1 - t0 >= 0.5 * LATERAL_ACCEL_WINDOW_S => (v1 - v0) / (t1 - t0),
            _ => 0.0,
        }
    }

    /// The CoM moves sideways (toward the fall side's wall) at most `reach_max_approach_m_s`.
    fn slow_enough(&self, inp: &Inputs) -> bool {
        inp.com_velocity_heading_m_s.y.abs() <= self.params.reach_max_approach_m_s
    }

    /// The deviations are over the thresholds, not on the gait's first step.
    fn pushed(&self, inp: &Inputs) -> bool {
        let p = &self.params;
        !inp.gait_starting
            && (inp.velocity_deviation_m_s > p.velocity_deviation_m_s
                || inp.angular_deviation_rad_s > p.angular_deviation_rad_s)
    }

    /// The side the CoM moves toward (heading frame y velocity): 0 left, 1 right.
    fn fall_side(&self, inp: &Inputs) -> Side {
        if inp.com_velocity_heading_m_s.y >= 0.0 { 0 } else { 1 }
    }

    /// Back near the reference: both deviations under the settle thresholds.
    fn settled(&self, inp: &Inputs) -> bool {
        inp.velocity_deviation_m_s < self.params.settle_velocity_m_s
            && inp.angular_deviation_rad_s < self.params.settle_angular_rad_s
    }

    /// The hand's target on the nearest wall of `side` in reach, if any.
    fn plan_brace(&self, side: Side, inp: &Inputs) -> Option<Brace> {
        let shoulder = inp.shoulders_world_m[side];
        inp.walls
            .iter()
            .filter(|w| w.side == wall_side(side))
            .filter_map(|w| {
                let n = wall_normal_turned_by_gait_heading(w, inp.heading_rad)?;
                // The wall's face through its start point; the shoulder's distance to it.
                let a = w.start_world_m?.to_vector();
                let d = (shoulder - a).dot(&n);
                (d > 0.0 && d <= self.params.reach_m).then_some((d, a, n))
            })
            .min_by(|x, y| x.0.total_cmp(&y.0))
            .map(|(d, _a, n)| {
                let ahead = Vector3::new(inp.heading_rad.cos(), inp.heading_rad.sin(), 0.0);
                // Level with the shoulder: a horizontal arm holds a horizontal wall force along its
                // links (the shoulder roll's 12 N m would hold 25 N across a 0.48 m arm).
                let on_wall = shoulder - n * d + ahead * self.params.target_ahead_m;
                Brace {
                    side,
                    target_world_m: on_wall - n * self.params.press_m,
                    wall_point_world_m: on_wall,
                    normal_world: n,
                }
            })
    }

    /// A shoulder's sphere lies within `shoulder_touch_clearance_m` of the face of a wall on its
    /// side, and the CoM accelerates away from that wall faster than `shoulder_touch_accel_m_s2`:
    /// the wall stops the body (a push toward the wall accelerates it the other way).
    fn a_shoulder_touches_a_wall(&self, inp: &Inputs) -> bool {
        let p = &self.params;
        if p.shoulder_touch_clearance_m <= 0.0 {
            return false;
        }
        let accel_y = self.lateral_accel_m_s2();
        let (sh, ch) = inp.heading_rad.sin_cos();
        (0..2).any(|side| {
            inp.walls.iter().filter(|w| w.side == wall_side(side)).any(|w| {
                // The world normal: the shoulder may be metres along the wall from its start point.
                let (Some(n), Some(a)) = (wall_normal_world(w, inp.heading_rad), w.start_world_m) else {
                    return false;
                };
                let clearance = (inp.shoulders_world_m[side] - a.to_vector()).dot(&n) - p.shoulder_radius_m;
                let away_y = -sh * n.x + ch * n.y; // the normal's heading-frame y
                clearance <= p.shoulder_touch_clearance_m && accel_y * away_y >= p.shoulder_touch_accel_m_s2
            })
        })
    }

    pub fn step(&mut self, inp: &Inputs) -> Output {
        let t = inp.t_s;
        let history = &mut self.lateral_velocity_history;
        history.push_back((t, inp.com_velocity_heading_m_s.y));
        while history.front().is_some_and(|&(t0, _)| t - t0 > LATERAL_ACCEL_WINDOW_S) {
            history.pop_front();
        }
        if matches!(self.mode, Mode::Walking | Mode::Stepping { .. })
            && (inp.hand_forces_n.iter().any(|&f| f > self.params.contact_force_n)
                || self.a_shoulder_touches_a_wall(inp))
        {
            self.passive_touch_s = Some(t);
        }
        if self.mode == Mode::Walking {
            self.too_strong_for_the_hand = false;
        }
        let p = &self.params;
        let before = self.mode;
        self.mode = match self.mode {
            Mode::Walking if self.pushed(inp) => match self.plan_brace(self.fall_side(inp), inp) {
                Some(_) if self.lateral_accel_m_s2().abs() > p.reach_max_lateral_accel_m_s2 => {
                    self.too_strong_for_the_hand = true;
                    Mode::Stepping { since_s: t, settled_since_s: None }
                }
                Some(_) if !self.hand_may_reach(inp) => Mode::Stepping { since_s: t, settled_since_s: None },
                Some(b) => {
                    self.brace = Some(b);
                    self.reaches += 1;
                    Mode::Reaching { since_s: t }
                }
                None if p.step_without_wall => {
                    self.steps_without_wall += 1;
                    Mode::Stepping { since_s: t, settled_since_s: None }
                }
                None => Mode::Walking,
            },
            Mode::Walking => Mode::Walking,
            Mode::Stepping { since_s, settled_since_s } => {
                let settled_since_s = if self.settled(inp) { settled_since_s.or(Some(t)) } else { None };
                let calm = settled_since_s.is_some_and(|s0| t - s0 >= p.settle_s);
                let held = t - since_s;
                if let Some(b) = self.push_toward_a_wall(inp) {
                    self.brace = Some(b);
                    self.reaches += 1;
                    Mode::Reaching { since_s: t }
                } else if (held >= p.min_hold_s && calm) || held >= p.max_hold_s {
                    Mode::Walking
                } else {
                    Mode::Stepping { since_s, settled_since_s }
                }
            }
            Mode::Reaching { since_s } => {
                let side = self.brace.map(|b| b.side).unwrap_or(0);
                if inp.hand_forces_n[side] > p.contact_force_n {
                    self.recoveries += 1;
                    // The contact is where the hand is now, on the wall's face.
                    if let Some(b) = self.brace.as_mut() {
                        let hand = inp.hands_world_m[side];
                        b.wall_point_world_m =
                            hand - b.normal_world * (hand - b.wall_point_world_m).dot(&b.normal_world);
                    }
                    Mode::Bracing { since_s: t, settled_since_s: None, touched_s: t }
                } else if t - since_s > p.reach_timeout_s {
                    Mode::Releasing { since_s: t }
                } else {
                    Mode::Reaching { since_s }
                }
            }
            Mode::Bracing { since_s, settled_since_s, touched_s } => {
                // The contact is where the hand is (it may slide): the MPC's contact point and the
                // arm's hold point follow it on the wall's face.
                if let Some(b) = self.brace.as_mut() {
                    let hand = inp.hands_world_m[b.side];
                    b.wall_point_world_m = hand - b.normal_world * (hand - b.wall_point_world_m).dot(&b.normal_world);
                }
                let settled_since_s = if self.settled(inp) { settled_since_s.or(Some(t)) } else { None };
                let held = t - since_s;
                let calm = settled_since_s.is_some_and(|s0| t - s0 >= p.settle_s);
                let side = self.brace.map(|b| b.side).unwrap_or(0);
                let touched_s = if inp.hand_forces_n[side] > p.contact_force_n { t } else { touched_s };
                let off_the_wall_s = t - touched_s;
                // Off the wall past contact_felt_within_s (and not yet contact_lost_s: never with
                // the defaults, where the two are equal), the body rebounding toward the other
                // wall: that side's hand reaches (this one could only hold the body back from
                // behind), as after a release, without waiting out contact_lost_s.
                let rebound = || {
                    (off_the_wall_s >= p.contact_felt_within_s)
                        .then(|| self.push_toward_a_wall(inp))
                        .flatten()
                        .filter(|b| b.side != side)
                };
                if (held >= p.min_hold_s && calm) || held >= p.max_hold_s || off_the_wall_s >= p.contact_lost_s {
                    Mode::Releasing { since_s: t }
                } else if let Some(b) = rebound() {
                    self.brace = Some(b);
                    self.reaches += 1;
                    Mode::Reaching { since_s: t }
                } else {
                    Mode::Bracing { since_s, settled_since_s, touched_s }
                }
            }
            Mode::Releasing { since_s } => {
                if t - since_s >= p.release_s {
                    self.brace = None;
                    Mode::Walking
                } else {
                    Mode::Releasing { since_s }
                }
            }
        };
        if before != Mode::Walking && self.mode == Mode::Walking {
            self.walking_again_s = Some(t);
        }
        let in_contact = match self.mode {
            Mode::Bracing { touched_s, .. } => t - touched_s < self.params.contact_felt_within_s,
            _ => false,
        };
        let margin = self.params.foothold_wall_margin_m;
        let foothold_clearances = if margin > 0.0 && !matches!(self.mode, Mode::Walking) {
            inp.walls
                .iter()
                .filter_map(|w| Some((w.start_world_m?.to_vector(), wall_normal_world(w, inp.heading_rad)?, margin)))
                .collect()
        } else {
            Vec::new()
        };
        let hand_force_world_n = self.brace.filter(|_| self.params.hand_force_in_steps && in_contact).map(|b| {
            let f = inp.planned_hand_forces_world_n[b.side];
            Vector3::new(f.x, f.y, 0.0)
        });
        Output {
            mode: self.mode,
            brace: self.brace.filter(|_| matches!(self.mode, Mode::Reaching { .. } | Mode::Bracing { .. })),
            in_contact,
            fast_steps: self.params.fast_steps && !matches!(self.mode, Mode::Walking),
            wide_steps: matches!(self.mode, Mode::Stepping { .. }),
            hold_still: self.params.hold_still
                && match self.mode {
                    Mode::Reaching { .. } => self.params.hold_still_while_reaching,
                    Mode::Bracing { .. } => true,
                    Mode::Walking | Mode::Releasing { .. } | Mode::Stepping { .. } => false,
                },
            foothold_clearances,
            hand_force_world_n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::Vec3;

    fn left_wall(distance: f64) -> WallEstimate {
        WallEstimate {
            side: WallSide::Left as i32,
            distance_m: distance,
            normal_toward_robot_heading: Some(Vec3 { x: 0.0, y: -1.0, z: 0.0 }),
            normal_toward_robot_world: Some(Vec3 { x: 0.0, y: -1.0, z: 0.0 }),
            start_world_m: Some(Vec3 { x: -1.0, y: distance, z: 0.86 }),
            end_world_m: Some(Vec3 { x: 3.0, y: distance, z: 0.86 }),
            ..Default::default()
        }
    }

    fn inputs<'a>(t: f64, dev: f64, vy: f64, walls: &'a [WallEstimate], force_left: f64) -> Inputs<'a> {
        Inputs {
            t_s: t,
            velocity_deviation_m_s: dev,
            angular_deviation_rad_s: 0.0,
            gait_starting: false,
            com_velocity_heading_m_s: Vector2::new(0.3, vy),
            heading_rad: 0.0,
            walls,
            shoulders_world_m: [Vector3::new(0.0, 0.12, 1.1), Vector3::new(0.0, -0.12, 1.1)],
            hands_world_m: [Vector3::new(0.0, 0.45, 0.9), Vector3::new(0.0, -0.2, 0.8)],
            hand_forces_n: [force_left, 0.0],
            planned_hand_forces_world_n: [Vector3::new(0.0, -0.8 * force_left, 3.0), Vector3::zeros()],
        }
    }

    #[test]
    fn a_push_toward_a_wall_in_reach_goes_through_every_mode_and_back() {
        let walls = [left_wall(0.5)];
        let mut r = Recovery::new(RecoveryParams::default());
        assert_eq!(r.step(&inputs(0.0, 0.1, 0.2, &walls, 0.0)).mode, Mode::Walking, "no push");
        let o = r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Reaching { .. }) && o.fast_steps && !o.in_contact && !o.wide_steps);
        let b = o.brace.unwrap();
        assert_eq!(b.side, 0);
        assert!((b.wall_point_world_m.y - 0.5).abs() < 1e-9 && (b.target_world_m.y - 0.53).abs() < 1e-9, "{b:?}");
        assert!((b.normal_world - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-9);
        let o = r.step(&inputs(1.2, 0.9, 0.3, &walls, 12.0));
        assert!(matches!(o.mode, Mode::Bracing { .. }) && o.in_contact && r.recoveries == 1 && !o.wide_steps);
        // Calm at once, but held at least min_hold_s.
        assert!(matches!(r.step(&inputs(1.3, 0.05, 0.0, &walls, 12.0)).mode, Mode::Bracing { .. }));
        assert!(matches!(r.step(&inputs(1.65, 0.05, 0.0, &walls, 12.0)).mode, Mode::Bracing { .. }));
        let o = r.step(&inputs(1.75, 0.05, 0.0, &walls, 12.0));
        assert!(matches!(o.mode, Mode::Releasing { .. }) && o.brace.is_none() && o.fast_steps, "{o:?}");
        assert!(matches!(r.step(&inputs(2.0, 0.05, 0.0, &walls, 0.0)).mode, Mode::Releasing { .. }));
        let o = r.step(&inputs(2.2, 0.05, 0.0, &walls, 0.0));
        assert_eq!((o.mode, o.fast_steps), (Mode::Walking, false));
    }

    #[test]
    fn no_wall_in_reach_or_on_the_fall_side_means_no_reach() {
        let mut r = Recovery::new(RecoveryParams { step_without_wall: false, ..RecoveryParams::default() });
        assert_eq!(r.step(&inputs(0.0, 0.9, 0.5, &[], 0.0)).mode, Mode::Walking, "no wall");
        let far = [left_wall(0.9)];
        assert_eq!(r.step(&inputs(0.0, 0.9, 0.5, &far, 0.0)).mode, Mode::Walking, "out of reach");
        let near = [left_wall(0.5)];
        assert_eq!(r.step(&inputs(0.0, 0.9, -0.5, &near, 0.0)).mode, Mode::Walking, "falling away from it");
        assert_eq!(r.step(&inputs(0.0, 0.6, 0.5, &near, 0.0)).mode, Mode::Walking, "below the threshold");
        let starting = Inputs { gait_starting: true, ..inputs(0.0, 0.9, 0.5, &near, 0.0) };
        assert_eq!(r.step(&starting).mode, Mode::Walking, "the gait's first step");
        assert_eq!(r.reaches, 0, "no hand raised");
    }

    #[test]
    fn a_push_with_no_wall_in_reach_is_met_by_stepping_alone_until_calm() {
        let mut r = Recovery::new(RecoveryParams::default());
        let o = r.step(&inputs(1.0, 0.9, 0.5, &[], 0.0));
        assert!(matches!(o.mode, Mode::Stepping { .. }) && o.fast_steps && !o.hold_still && o.brace.is_none(), "{o:?}");
        assert!(o.wide_steps, "no hand to lean on: the steps may land wide");
        assert_eq!((r.reaches, r.steps_without_wall), (0, 1));
        // Calm at once, but stepping at least min_hold_s, then settle_s calm.
        assert!(matches!(r.step(&inputs(1.1, 0.05, 0.0, &[], 0.0)).mode, Mode::Stepping { .. }));
        assert!(matches!(r.step(&inputs(1.45, 0.05, 0.0, &[], 0.0)).mode, Mode::Stepping { .. }));
        let o = r.step(&inputs(1.5, 0.05, 0.0, &[], 0.0));
        assert_eq!((o.mode, o.fast_steps), (Mode::Walking, false));
        // A wall only on the other side: stepping; then a push toward a wall in reach: that hand.
        let walls = [left_wall(0.5)];
        assert!(matches!(r.step(&inputs(2.0, 0.9, -0.5, &walls, 0.0)).mode, Mode::Stepping { .. }));
        let o = r.step(&inputs(2.1, 0.9, 0.5, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Reaching { .. }) && o.brace.is_some_and(|b| b.side == 0), "{o:?}");
        assert_eq!((r.reaches, r.steps_without_wall), (1, 2));
        // Off, such a push leaves the gait walking.
        let mut off = Recovery::new(RecoveryParams { step_without_wall: false, ..RecoveryParams::default() });
        assert_eq!(off.step(&inputs(1.0, 0.9, 0.5, &[], 0.0)).mode, Mode::Walking);
    }

    #[test]
    fn a_push_detected_with_the_body_already_fast_is_met_by_steps_and_the_hand_reaches_once_slower() {
        let walls = [left_wall(0.5)];
        let params = RecoveryParams { reach_max_approach_m_s: 0.5, ..RecoveryParams::default() };
        let mut r = Recovery::new(params.clone());
        let o = r.step(&inputs(1.0, 0.9, 0.8, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Stepping { .. }) && o.fast_steps && o.brace.is_none(), "{o:?}");
        assert!(matches!(r.step(&inputs(1.1, 0.9, 0.6, &walls, 0.0)).mode, Mode::Stepping { .. }), "still fast");
        let o = r.step(&inputs(1.2, 0.9, 0.4, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Reaching { .. }) && o.brace.is_some_and(|b| b.side == 0), "{o:?}");
        assert_eq!((r.reaches, r.steps_without_wall), (1, 0), "a wall was in reach: not a push without one");
        // Slow at the push: the hand reaches at once.
        let mut r = Recovery::new(params.clone());
        assert!(matches!(r.step(&inputs(1.0, 0.9, 0.3, &walls, 0.0)).mode, Mode::Reaching { .. }));
        // The steps alone caught the body: no hand, walking again once calm.
        let mut r = Recovery::new(params);
        r.step(&inputs(1.0, 0.9, 0.8, &walls, 0.0));
        for t in [1.1, 1.2, 1.4] {
            assert!(matches!(r.step(&inputs(t, 0.05, 0.0, &walls, 0.0)).mode, Mode::Stepping { .. }), "{t}");
        }
        assert_eq!(r.step(&inputs(1.55, 0.05, 0.0, &walls, 0.0)).mode, Mode::Walking);
        assert_eq!(r.reaches, 0);
    }

    #[test]
    fn a_push_detected_soon_after_walking_again_is_met_by_steps_and_the_hand_reaches_once_past_the_window() {
        let near = [left_wall(0.5)];
        let params = RecoveryParams { walking_again_window_s: 1.0, ..RecoveryParams::default() };
        // Steps alone (no wall seen), calm, walking again at 1.5 s.
        let walk_again = |r: &mut Recovery| {
            assert!(matches!(r.step(&inputs(1.0, 0.9, 0.5, &[], 0.0)).mode, Mode::Stepping { .. }));
            r.step(&inputs(1.1, 0.05, 0.0, &[], 0.0));
            assert_eq!(r.step(&inputs(1.5, 0.05, 0.0, &[], 0.0)).mode, Mode::Walking);
        };
        let mut r = Recovery::new(params.clone());
        walk_again(&mut r);
        // 0.4 s later the deviation crosses the threshold toward a wall in reach: steps, no hand.
        let o = r.step(&inputs(1.9, 0.9, 0.5, &near, 0.0));
        assert!(matches!(o.mode, Mode::Stepping { .. }) && o.brace.is_none(), "{o:?}");
        assert!(matches!(r.step(&inputs(2.45, 0.9, 0.5, &near, 0.0)).mode, Mode::Stepping { .. }), "in the window");
        // Past it, still pushed toward the wall: the hand reaches.
        assert!(matches!(r.step(&inputs(2.55, 0.9, 0.5, &near, 0.0)).mode, Mode::Reaching { .. }));
        assert_eq!(r.reaches, 1);
        // A push past the window, or with the window off: the hand reaches at once.
        let mut r = Recovery::new(params);
        walk_again(&mut r);
        assert!(matches!(r.step(&inputs(2.6, 0.9, 0.5, &near, 0.0)).mode, Mode::Reaching { .. }));
        let mut off = Recovery::new(RecoveryParams::default());
        walk_again(&mut off);
        assert!(matches!(off.step(&inputs(1.9, 0.9, 0.5, &near, 0.0)).mode, Mode::Reaching { .. }), "off");
        // A run's first walking (no recovery before it) opens no window.
        let mut fresh = Recovery::new(RecoveryParams { walking_again_window_s: 1.0, ..RecoveryParams::default() });
        assert!(matches!(fresh.step(&inputs(0.5, 0.9, 0.5, &near, 0.0)).mode, Mode::Reaching { .. }));
    }

    #[test]
    fn a_push_detected_soon_after_a_hand_touched_a_wall_while_walking_is_the_walls_and_raises_no_hand() {
        let walls = [left_wall(0.5)];
        let params = RecoveryParams { wall_touch_window_s: 1.0, ..RecoveryParams::default() };
        let mut r = Recovery::new(params.clone());
        // Walking, the left hand brushes the wall (a narrow corridor); 0.5 s later the body rolls over
        // the thresholds toward it: steps, no hand.
        assert_eq!(r.step(&inputs(1.0, 0.1, 0.2, &walls, 20.0)).mode, Mode::Walking);
        let o = r.step(&inputs(1.5, 0.9, 0.5, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Stepping { .. }) && o.brace.is_none(), "{o:?}");
        assert!(matches!(r.step(&inputs(1.9, 0.9, 0.5, &walls, 0.0)).mode, Mode::Stepping { .. }), "in the window");
        // Past the window, still pushed toward the wall: the hand reaches.
        let o = r.step(&inputs(2.05, 0.9, 0.5, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Reaching { .. }), "{o:?}");
        assert_eq!((r.reaches, r.steps_without_wall), (1, 0));
        // A push long after the touch, or with the window off: the hand reaches at once.
        let mut r = Recovery::new(params);
        r.step(&inputs(1.0, 0.1, 0.2, &walls, 20.0));
        assert!(matches!(r.step(&inputs(2.1, 0.9, 0.5, &walls, 0.0)).mode, Mode::Reaching { .. }));
        let mut off = Recovery::new(RecoveryParams { wall_touch_window_s: 0.0, ..RecoveryParams::default() });
        off.step(&inputs(1.0, 0.1, 0.2, &walls, 20.0));
        assert!(matches!(off.step(&inputs(1.0, 0.9, 0.5, &walls, 20.0)).mode, Mode::Reaching { .. }), "off");
    }

    #[test]
    fn a_shoulder_stopped_by_a_wall_while_walking_opens_the_window_and_a_push_toward_a_wall_does_not() {
        // The left shoulder (y 0.12, a 0.05 m sphere) 0.02 m from a wall at y 0.19.
        let walls = [left_wall(0.19)];
        let params = RecoveryParams { shoulder_radius_m: 0.05, ..RecoveryParams::default() };
        // Walking toward the wall at 0.3 m/s, then the lateral velocity changes by `dv` over 20 ms;
        // 0.3 s later a push is detected toward the wall.
        let after = |dv: f64, walls: &[WallEstimate]| {
            let mut r = Recovery::new(params.clone());
            for i in 0..=10 {
                let t = 1.0 + 0.002 * i as f64;
                assert_eq!(r.step(&inputs(t, 0.1, 0.3 + dv * (t - 1.0) / 0.02, walls, 0.0)).mode, Mode::Walking);
            }
            r.step(&inputs(1.3, 0.9, 0.5, walls, 0.0)).mode
        };
        // Stopped by the wall (15 m/s² away from it): the wall's touch, steps and no hand.
        assert!(matches!(after(-0.3, &walls), Mode::Stepping { .. }));
        // Accelerated toward it (a push) or stopped 0.1 m short of it: the hand reaches.
        assert!(matches!(after(0.3, &walls), Mode::Reaching { .. }));
        assert!(matches!(after(-0.3, &[left_wall(0.29)]), Mode::Reaching { .. }));
        // The gait's own turn back from a wall (1.5 m/s²) is no touch.
        assert!(matches!(after(-0.03, &walls), Mode::Reaching { .. }));
        // Off.
        let off = RecoveryParams { shoulder_touch_clearance_m: 0.0, ..params.clone() };
        let mut r = Recovery::new(off);
        for i in 0..=10 {
            let t = 1.0 + 0.002 * i as f64;
            r.step(&inputs(t, 0.1, 0.3 - 0.3 * (t - 1.0) / 0.02, &walls, 0.0));
        }
        assert!(matches!(r.step(&inputs(1.3, 0.9, 0.5, &walls, 0.0)).mode, Mode::Reaching { .. }));
    }

    #[test]
    fn a_push_that_accelerates_the_body_past_the_limit_is_met_by_steps_alone_until_walking_again() {
        let walls = [left_wall(0.5)];
        let params = RecoveryParams { reach_max_lateral_accel_m_s2: 8.0, ..RecoveryParams::default() };
        // Walking, then the CoM's lateral velocity climbs at `accel` m/s² for 20 ms before detection.
        let pushed_at = |accel: f64| {
            let mut r = Recovery::new(params.clone());
            for i in 0..=10 {
                let t = 1.0 + 0.002 * i as f64;
                assert_eq!(r.step(&inputs(t, 0.1, accel * (t - 1.0), &walls, 0.0)).mode, Mode::Walking);
            }
            let t = 1.022;
            let o = r.step(&inputs(t, 0.9, accel * (t - 1.0), &walls, 0.0));
            (r, o)
        };
        let (_, o) = pushed_at(6.0);
        assert!(matches!(o.mode, Mode::Reaching { .. }), "6 m/s²: the hand reaches: {o:?}");
        let (mut r, o) = pushed_at(10.0);
        assert!(matches!(o.mode, Mode::Stepping { .. }) && o.brace.is_none(), "10 m/s²: steps: {o:?}");
        // Still pushed toward the wall, slower now: still steps alone.
        let o = r.step(&inputs(1.2, 0.9, 0.3, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Stepping { .. }) && r.reaches == 0, "{o:?}");
        // Walking again, a new push at a moderate rate gets the hand.
        for t in [1.3, 1.45, 1.6, 1.8] {
            r.step(&inputs(t, 0.05, 0.0, &walls, 0.0));
        }
        assert_eq!(r.mode(), Mode::Walking);
        let o = r.step(&inputs(2.0, 0.9, 0.0, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Reaching { .. }), "{o:?}");
    }

    #[test]
    fn a_tilt_rate_alone_detects_a_push_and_the_contact_follows_the_hand_while_bracing() {
        let walls = [left_wall(0.5)];
        let mut r = Recovery::new(RecoveryParams::default());
        let mut pushed = inputs(0.0, 0.1, 0.5, &walls, 0.0);
        pushed.angular_deviation_rad_s = 0.6;
        assert!(matches!(r.step(&pushed).mode, Mode::Reaching { .. }));
        assert_eq!((r.reaches, r.recoveries), (1, 0));
        let mut touch = inputs(0.1, 0.9, 0.3, &walls, 12.0);
        touch.hands_world_m[0] = Vector3::new(0.02, 0.51, 0.9);
        let o = r.step(&touch);
        assert!(o.in_contact && r.recoveries == 1);
        assert!((o.brace.unwrap().wall_point_world_m - Vector3::new(0.02, 0.5, 0.9)).norm() < 1e-9, "on the face");
        // The hand slides 4 cm along the wall and 2 cm down: the contact goes with it.
        touch.t_s = 0.2;
        touch.hands_world_m[0] = Vector3::new(0.06, 0.5, 0.88);
        let b = r.step(&touch).brace.unwrap();
        assert!((b.wall_point_world_m - Vector3::new(0.06, 0.5, 0.88)).norm() < 1e-9, "{b:?}");
        r.reset();
        assert_eq!((r.reaches, r.recoveries, r.mode()), (0, 0, Mode::Walking), "a new run");
    }

    #[test]
    fn the_gait_holds_still_while_the_hand_reaches_and_braces_and_walks_during_the_release() {
        let walls = [left_wall(0.5)];
        let mut r = Recovery::new(RecoveryParams::default());
        assert!(!r.step(&inputs(0.0, 0.1, 0.2, &walls, 0.0)).hold_still, "walking");
        let o = r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        assert!(o.hold_still && o.fast_steps, "reaching");
        assert!(r.step(&inputs(1.1, 0.9, 0.3, &walls, 12.0)).hold_still, "bracing");
        let o = r.step(&inputs(1.7, 0.05, 0.0, &walls, 12.0));
        assert!(matches!(o.mode, Mode::Bracing { .. }) && o.hold_still, "calm, not yet for settle_s");
        let o = r.step(&inputs(2.01, 0.05, 0.0, &walls, 12.0));
        assert!(matches!(o.mode, Mode::Releasing { .. }) && !o.hold_still && o.fast_steps, "{o:?}");
        assert!(o.foothold_clearances.is_empty(), "no margin configured");
        // Both strategies can be switched off.
        let mut r = Recovery::new(RecoveryParams { hold_still: false, fast_steps: false, ..RecoveryParams::default() });
        let o = r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Reaching { .. }) && !o.hold_still && !o.fast_steps);
        // Without hold_still_while_reaching the gait walks on while the hand reaches, and holds
        // still from the touch until the release.
        let mut r = Recovery::new(RecoveryParams { hold_still_while_reaching: false, ..RecoveryParams::default() });
        let o = r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Reaching { .. }) && !o.hold_still && o.fast_steps, "{o:?}");
        assert!(r.step(&inputs(1.1, 0.9, 0.3, &walls, 12.0)).hold_still, "bracing");
        assert!(r.step(&inputs(1.7, 0.05, 0.0, &walls, 12.0)).hold_still, "bracing, calm");
        let o = r.step(&inputs(2.01, 0.05, 0.0, &walls, 12.0));
        assert!(matches!(o.mode, Mode::Releasing { .. }) && !o.hold_still, "{o:?}");
    }

    #[test]
    fn with_a_margin_the_walls_bound_the_footholds_from_the_push_until_walking_again() {
        let walls = [left_wall(0.5)];
        let mut r = Recovery::new(RecoveryParams { foothold_wall_margin_m: 0.15, ..RecoveryParams::default() });
        assert!(r.step(&inputs(0.0, 0.1, 0.2, &walls, 0.0)).foothold_clearances.is_empty(), "walking");
        let o = r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        let [(point, normal, margin)] = o.foothold_clearances[..] else { panic!("{o:?}") };
        assert!((point.y - 0.5).abs() < 1e-12 && (normal - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        assert_eq!(margin, 0.15);
    }

    #[test]
    fn foothold_clearances_stay_in_the_world_frame_when_the_body_yaws_off_the_gait_heading() {
        // Perception's heading frame is the estimated yaw (0.5 rad, after a push), the gait's
        // heading stays 0: the clearance takes the wall's world normal, not one turned by 0.5 rad.
        let (s, c) = 0.5f64.sin_cos();
        let mut yawed = left_wall(0.5);
        yawed.normal_toward_robot_heading = Some(Vec3 { x: -s, y: -c, z: 0.0 });
        let mut r = Recovery::new(RecoveryParams { foothold_wall_margin_m: 0.05, ..RecoveryParams::default() });
        r.step(&inputs(1.0, 0.9, 0.5, &[left_wall(0.5)], 0.0));
        let o = r.step(&inputs(1.1, 0.9, 0.5, std::slice::from_ref(&yawed), 0.0));
        let [(_, normal, _)] = o.foothold_clearances[..] else { panic!("{o:?}") };
        assert!((normal - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12, "{normal:?}");
        // Without the world normal (an older perception) the heading normal is turned back as before.
        yawed.normal_toward_robot_world = None;
        assert!((wall_normal_world(&yawed, 0.0).unwrap() - Vector3::new(-s, -c, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn a_hand_that_feels_no_wall_for_a_while_lets_go_before_the_minimum_hold() {
        let walls = [left_wall(0.5)];
        let mut r = Recovery::new(RecoveryParams::default());
        r.step(&inputs(0.0, 0.9, 0.5, &walls, 0.0));
        assert!(r.step(&inputs(0.1, 0.9, 0.5, &walls, 10.0)).in_contact);
        // A contact that flickers (under 0.1 s without force) is still a brace.
        assert!(r.step(&inputs(0.15, 0.9, 0.5, &walls, 0.0)).in_contact);
        assert!(r.step(&inputs(0.19, 0.9, 0.5, &walls, 0.0)).in_contact);
        assert!(r.step(&inputs(0.2, 0.9, 0.5, &walls, 10.0)).in_contact);
        // The body moved off the wall: 0.1 s without force ends the brace although still pushed.
        assert!(r.step(&inputs(0.25, 0.9, -0.3, &walls, 0.0)).in_contact);
        let o = r.step(&inputs(0.31, 0.9, -0.3, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Releasing { .. }) && !o.in_contact, "{o:?}");
        assert_eq!(r.recoveries, 1);
    }

    #[test]
    fn with_hand_force_in_steps_the_bracing_hands_wall_force_goes_to_the_steps() {
        let walls = [left_wall(0.5)];
        for hand_force_in_steps in [false, true] {
            let mut r = Recovery::new(RecoveryParams { hand_force_in_steps, ..RecoveryParams::default() });
            assert_eq!(r.step(&inputs(0.0, 0.1, 0.2, &walls, 0.0)).hand_force_world_n, None, "walking");
            assert_eq!(r.step(&inputs(0.1, 0.9, 0.5, &walls, 0.0)).hand_force_world_n, None, "reaching");
            // Bracing on the left wall, the MPC's force on the hand 32 N toward -y (and 3 N up): its
            // horizontal part goes to the steps.
            let o = r.step(&inputs(0.2, 0.9, 0.5, &walls, 40.0));
            assert!(o.in_contact);
            if hand_force_in_steps {
                assert!((o.hand_force_world_n.unwrap() - Vector3::new(0.0, -32.0, 0.0)).norm() < 1e-12, "{o:?}");
            } else {
                assert_eq!(o.hand_force_world_n, None);
            }
        }
    }

    #[test]
    fn a_reach_without_contact_gives_up_and_bracing_ends_by_max_hold() {
        let walls = [left_wall(0.5)];
        let mut r = Recovery::new(RecoveryParams::default());
        r.step(&inputs(0.0, 0.9, 0.5, &walls, 0.0));
        assert!(matches!(r.step(&inputs(0.81, 0.9, 0.5, &walls, 0.0)).mode, Mode::Releasing { .. }));
        assert_eq!(r.recoveries, 0);
        let mut r = Recovery::new(RecoveryParams::default());
        r.step(&inputs(0.0, 0.9, 0.5, &walls, 0.0));
        r.step(&inputs(0.1, 0.9, 0.5, &walls, 10.0));
        assert!(matches!(r.step(&inputs(2.9, 0.9, 0.5, &walls, 10.0)).mode, Mode::Bracing { .. }), "still pushed");
        assert!(matches!(r.step(&inputs(3.2, 0.9, 0.5, &walls, 10.0)).mode, Mode::Releasing { .. }), "max hold");
    }

    #[test]
    fn a_hand_that_feels_no_wall_for_contact_lost_s_lets_go_and_a_shorter_gap_keeps_the_brace() {
        let walls = [left_wall(0.5)];
        for (lost_s, released) in [(0.1, true), (0.3, false)] {
            let params = RecoveryParams { contact_lost_s: lost_s, ..RecoveryParams::default() };
            let mut r = Recovery::new(params);
            r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
            assert!(matches!(r.step(&inputs(1.1, 0.9, 0.3, &walls, 12.0)).mode, Mode::Bracing { .. }));
            // The body rebounds off the wall: 0.2 s with under 5 N on the hand, still pushed.
            assert!(matches!(r.step(&inputs(1.2, 0.9, -0.3, &walls, 1.0)).mode, Mode::Bracing { .. }));
            let o = r.step(&inputs(1.3, 0.9, -0.3, &walls, 1.0));
            assert_eq!(matches!(o.mode, Mode::Releasing { .. }), released, "contact_lost_s {lost_s}: {o:?}");
        }
    }

    #[test]
    fn in_a_gap_longer_than_contact_felt_within_s_the_brace_holds_without_a_planned_wall_force() {
        let walls = [left_wall(0.5)];
        let params = RecoveryParams { contact_lost_s: 0.3, contact_felt_within_s: 0.05, ..RecoveryParams::default() };
        let mut r = Recovery::new(params);
        r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        assert!(r.step(&inputs(1.1, 0.9, 0.3, &walls, 12.0)).in_contact);
        assert!(r.step(&inputs(1.14, 0.9, -0.3, &walls, 1.0)).in_contact, "a bounce shorter than 0.05 s");
        let o = r.step(&inputs(1.2, 0.9, -0.3, &walls, 1.0));
        assert!(matches!(o.mode, Mode::Bracing { .. }) && !o.in_contact && o.hold_still, "{o:?}");
        assert!(o.brace.is_some(), "the hand still goes for the wall");
        assert!(r.step(&inputs(1.3, 0.9, 0.3, &walls, 12.0)).in_contact, "back on the wall");
        assert!(matches!(r.step(&inputs(1.61, 0.9, -0.3, &walls, 1.0)).mode, Mode::Releasing { .. }), "lost");
    }

    #[test]
    fn a_body_rebounding_off_one_wall_toward_the_other_hands_the_brace_to_that_side() {
        let right_wall = WallEstimate {
            side: WallSide::Right as i32,
            normal_toward_robot_heading: Some(Vec3 { x: 0.0, y: 1.0, z: 0.0 }),
            normal_toward_robot_world: Some(Vec3 { x: 0.0, y: 1.0, z: 0.0 }),
            start_world_m: Some(Vec3 { x: -1.0, y: -0.5, z: 0.86 }),
            end_world_m: Some(Vec3 { x: 3.0, y: -0.5, z: 0.86 }),
            ..left_wall(0.5)
        };
        let walls = [left_wall(0.5), right_wall];
        let params = RecoveryParams { contact_lost_s: 0.3, contact_felt_within_s: 0.1, ..RecoveryParams::default() };
        let mut r = Recovery::new(params.clone());
        r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        assert!(r.step(&inputs(1.1, 0.9, 0.3, &walls, 12.0)).in_contact);
        // Off the left wall for 0.05 s, heading right and still pushed: the left hand keeps bracing.
        let o = r.step(&inputs(1.15, 0.9, -0.6, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Bracing { .. }) && o.brace.unwrap().side == 0, "{o:?}");
        // Past contact_felt_within_s: the right hand reaches for the right wall.
        let o = r.step(&inputs(1.21, 0.9, -0.6, &walls, 0.0));
        assert!(matches!(o.mode, Mode::Reaching { .. }) && o.brace.unwrap().side == 1, "{o:?}");
        assert_eq!((r.reaches, r.recoveries), (2, 1));
        // Heading back toward the bracing wall, or not pushed, in the same gap: the brace stays.
        for (dev, vy) in [(0.9, 0.6), (0.1, -0.6)] {
            let mut r = Recovery::new(params.clone());
            r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
            r.step(&inputs(1.1, 0.9, 0.3, &walls, 12.0));
            let o = r.step(&inputs(1.21, dev, vy, &walls, 0.0));
            assert!(matches!(o.mode, Mode::Bracing { .. }) && o.brace.unwrap().side == 0, "{dev} {vy}: {o:?}");
        }
        // With the defaults (contact_felt_within_s = contact_lost_s) the hand lets go first.
        let mut r = Recovery::new(RecoveryParams::default());
        r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        r.step(&inputs(1.1, 0.9, 0.3, &walls, 12.0));
        assert!(matches!(r.step(&inputs(1.21, 0.9, -0.6, &walls, 0.0)).mode, Mode::Releasing { .. }));
    }

    #[test]
    fn another_controller_taking_over_drops_the_brace_and_keeps_the_counts() {
        let walls = [left_wall(0.5)];
        let mut r = Recovery::new(RecoveryParams::default());
        assert!(!r.abandon(), "walking: nothing to drop");
        r.step(&inputs(1.0, 0.9, 0.5, &walls, 0.0));
        r.step(&inputs(1.1, 0.9, 0.3, &walls, 12.0));
        assert!(r.abandon(), "bracing");
        assert_eq!((r.mode(), r.reaches, r.recoveries), (Mode::Walking, 1, 1));
        let o = r.step(&inputs(1.2, 0.1, 0.0, &walls, 0.0));
        assert!(o.brace.is_none() && !o.fast_steps && !o.hold_still, "{o:?}");
    }
}
