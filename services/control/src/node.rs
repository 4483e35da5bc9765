//! The control service's Zenoh node: estimator/state (and, for the stepping controllers,
//! stepping/plan) in, control/joint_cmd out, one answer per tick. Lockstep answers tick k from tick k's
//! estimate and tick k's plan: whichever of the two arrives second triggers the answer, computed and
//! published inside that subscriber's callback (no queue, no task hop on the control path). A tick
//! seen again (the simulator re-sends while waiting) gets the same answer again; an older tick is
//! ignored; a bad state or plan gets no answer (in lockstep the simulator then reports the silence).
//! In real time a plan lagging behind the newest state is waited for the same way: the answer goes
//! out when the plan of that tick arrives. Under `srb-mpc-hlip` a lockstep MPC tick (every
//! `mpc.every_ticks`) also waits for mpc/solution of that tick, and the ticks between use the newest;
//! in real time control never waits for the MPC: it applies the newest answer if it is recent enough
//! and the HLIP stance law otherwise, and stale walls count as none; a lost MPC or perception is
//! counted and reported on control/recovery ([`crate::fallback`]).
//!
//! cmd/controller switches the controller at run time (the gateway drives it); an unknown name is
//! refused and logged. The switch needs the services the new controller reads (`brace up` runs them
//! all).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Result;
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{self, BaseState, JointCommand, StepPlan};
use brace_core::node::{
    TickAction, TickReplay, TickSlot, decode, mpc_answers_tick, stay_alive_until_shutdown, tick_of, tick_publisher,
};
use brace_core::{Controller, RobotModel};
use prost::Message;
use tokio::sync::watch;
use zenoh::{Session, Wait};

use crate::StandController;
use crate::bracing::Bracing;
use crate::fallback::Change;
use crate::hlip::{HlipController, HlipParams};
use crate::recovery::Mode;

/// Every controller, built at start so that a switch (cmd/controller) is instant.
struct Controllers {
    /// The controller in force.
    active: Controller,
    stand: StandController,
    hlip: Box<HlipController>,
    every_ticks: u64,
    /// `[mpc] solve_on_stance_switch`: the MPC also answers a tick whose plan has another stance
    /// foot than its last answer's, and in lockstep that tick waits for it.
    solve_on_stance_switch: bool,
    /// Lockstep: wait for each MPC tick's answer (determinism); real time: use the newest.
    lockstep: bool,
}

/// Real time: an MPC answer this many ticks past its successor's due tick is too old to apply.
const REALTIME_MPC_MAX_AGE_TICKS: u64 = 4;

/// Real time: the oldest MPC answer control applies, ticks (past it the MPC is lost).
fn realtime_mpc_max_age_ticks(every_ticks: u64) -> u64 {
    every_ticks + REALTIME_MPC_MAX_AGE_TICKS
}

/// The stance foot's wrench from an MPC answer, if it is usable: solved, and the MPC had this foot
/// in stance (a stance switch between two MPC ticks leaves the HLIP stance law for those ticks).
fn stance_wrench(
    solution: &msg::MpcSolution,
    plan: &StepPlan,
) -> Option<(nalgebra::Vector3<f64>, nalgebra::Vector3<f64>)> {
    if !solution.ok {
        return None;
    }
    let (f, m) = if plan.stance_foot == msg::Foot::Left as i32 {
        (solution.left_foot_force_world_n, solution.left_foot_moment_world_nm)
    } else {
        (solution.right_foot_force_world_n, solution.right_foot_moment_world_nm)
    };
    let (f, m) = (f?.to_vector(), m?.to_vector());
    (f.z > 1.0 && f.iter().chain(m.iter()).all(|v| v.is_finite())).then_some((f, m))
}

/// The join of the two inputs and the answer of each tick.
struct TickState {
    controller: Controllers,
    state: TickSlot<BaseState>,
    plan: TickSlot<StepPlan>,
    mpc: TickSlot<msg::MpcSolution>,
    out: JointCommand,
    replay: TickReplay,
    rejected: u64,
    bracing: Bracing,
}

/// What one tick publishes: the recovery state and the gait request first (the MPC and the stepping
/// read them for the next tick), then the joint command.
struct Answer {
    tick: u64,
    joint: Vec<u8>,
    recovery: Option<Vec<u8>>,
    gait: Option<Vec<u8>>,
}

impl TickState {
    fn on_walls(&mut self, list: msg::WallList) -> Option<Answer> {
        self.bracing.offer_walls(list);
        let tick = self.state.latest_up_to(u64::MAX).map(|(t, _)| t)?;
        self.answer(tick, false)
    }

    fn on_state(&mut self, state: BaseState) -> Option<Answer> {
        let tick = tick_of(state.header);
        self.state.offer(tick, state);
        self.answer(tick, true)
    }

    fn on_plan(&mut self, plan: StepPlan) -> Option<Answer> {
        let tick = tick_of(plan.header);
        self.plan.offer(tick, plan);
        self.answer(tick, false)
    }

    fn on_mpc(&mut self, solution: msg::MpcSolution) -> Option<Answer> {
        let tick = tick_of(solution.header);
        self.mpc.offer(tick, solution);
        self.answer(tick, false)
    }

    /// The answer for `tick` once every input of that tick is here. A tick answered already is sent
    /// again only for `resend` (a re-sent state: the simulator asking again); another input of that
    /// tick coming after its answer (a scan's walls, say) sends nothing, so a lockstep run's traffic
    /// does not depend on arrival order.
    fn answer(&mut self, tick: u64, resend: bool) -> Option<Answer> {
        let state = self.state.at(tick)?;
        let plan = self.plan.at(tick);
        let active = self.controller.active;
        if active.steps() && plan.is_none() {
            return None;
        }
        // Lockstep: on an MPC tick wait for its answer; between, use the newest one (at most every − 1
        // old). Real time: never wait; the newest answer up to REALTIME_MPC_MAX_AGE_TICKS old, else the
        // HLIP stance law (a slow solve must not delay the joint command).
        let mpc = match active {
            Controller::SrbMpcHlip => {
                let every = self.controller.every_ticks;
                let newest_stance = self.mpc.latest_up_to(tick).map(|(_, m)| m.stance_foot);
                let plan_stance = plan.map(|p| p.stance_foot);
                if self.controller.lockstep
                    && mpc_answers_tick(tick, every, self.controller.solve_on_stance_switch, plan_stance, newest_stance)
                {
                    Some(self.mpc.at(tick)?)
                } else {
                    let max_age = if self.controller.lockstep { every } else { realtime_mpc_max_age_ticks(every) };
                    self.mpc.latest_up_to(tick).filter(|(t, _)| tick - t < max_age).map(|(_, m)| m)
                }
            }
            _ => None,
        };
        match self.replay.check(tick) {
            TickAction::Replay(bytes) => {
                return resend.then_some(Answer { tick, joint: bytes, recovery: None, gait: None });
            }
            TickAction::Ignore => return None,
            TickAction::Compute => {}
        }
        if !self.controller.lockstep {
            track_fallbacks(&mut self.bracing, &self.mpc, self.controller.every_ticks, tick, active);
        }
        let walls = match active {
            Controller::SrbMpcHlip => self.bracing.walls_for(tick, self.controller.lockstep)?.cloned(),
            _ => None,
        };
        let mut extra = (None, None);
        if active != Controller::SrbMpcHlip {
            extra = self.bracing.stand_down(state.header);
        }
        let c = &mut self.controller;
        let result = match active {
            Controller::Stand => c.stand.step(state, &mut self.out),
            Controller::Hlip => c.hlip.step(state, plan.expect("checked above"), &mut self.out),
            Controller::SrbMpcHlip => {
                let plan = plan.expect("checked above");
                let wrench = mpc.and_then(|m| stance_wrench(m, plan));
                let recovering = self.bracing.enabled && self.bracing.recovery.mode() != Mode::Walking;
                let r = c.hlip.step_with_wrench(state, plan, wrench, recovering, &mut self.out);
                if let (Ok(()), true, Some(measured)) = (&r, self.bracing.enabled, c.hlip.measured()) {
                    let (rec, gait) = self.bracing.apply(state, plan, mpc, walls.as_ref(), measured, &mut self.out);
                    extra = (Some(rec), Some(gait));
                } else if r.is_ok() {
                    let (rec, gait) = self.bracing.idle(state.header);
                    extra = (Some(rec), Some(gait));
                }
                r
            }
        };
        if let Err(e) = result {
            self.rejected += 1;
            tracing::warn!(tick, rejected = self.rejected, "no joint command for this tick: {e}");
            return None;
        }
        let bytes = self.out.encode_to_vec();
        self.replay.store(tick, &bytes);
        Some(Answer { tick, joint: bytes, recovery: extra.0, gait: extra.1 })
    }
}

/// Real time, once per computed tick: whether the MPC's answers and perception's walls are lost
/// (see [`crate::fallback`]), logged as they go and come back.
fn track_fallbacks(b: &mut Bracing, mpc: &TickSlot<msg::MpcSolution>, every_ticks: u64, tick: u64, active: Controller) {
    if active != Controller::SrbMpcHlip {
        b.mpc_fallback.not_read();
        b.walls_fallback.not_read();
        return;
    }
    let newest_mpc = mpc.latest_up_to(tick).map(|(t, _)| t);
    let change = b.mpc_fallback.observe(tick, newest_mpc, realtime_mpc_max_age_ticks(every_ticks));
    log_fallback("MPC", "the HLIP stance law", tick, change);
    if b.enabled {
        let newest_walls = b.newest_walls_tick().filter(|&t| t <= tick);
        let change = b.walls_fallback.observe(tick, newest_walls, b.walls_max_age_ticks);
        log_fallback("perception", "no wall in reach, no hand", tick, change);
    }
}

fn log_fallback(input: &str, instead: &str, tick: u64, change: Change) {
    match change {
        Change::Lost => tracing::warn!(tick, "{input} lost: {instead} until it answers again"),
        Change::Back(ticks) => tracing::info!(tick, "{input} back after {ticks} ticks without it"),
        Change::None => {}
    }
}

/// Publishes one tick's answer: recovery and gait first, then the joint command.
struct Outputs {
    joint: Arc<zenoh::pubsub::Publisher<'static>>,
    recovery: Arc<zenoh::pubsub::Publisher<'static>>,
    gait: Arc<zenoh::pubsub::Publisher<'static>>,
    /// Fault injection (`BRACE_FAULT_FEEDBACK_DELAY_US`): the recovery state and the gait request
    /// leave up to this late, each by its own amount, so they reach their readers after the next
    /// tick's inputs and out of order. 0: off.
    feedback_delay_max_us: u64,
}

/// `BRACE_FAULT_FEEDBACK_DELAY_US`: see [`Outputs::feedback_delay_max_us`]. For tests of the
/// stamped feedback; never set in a deployment.
fn feedback_delay_max_us() -> u64 {
    std::env::var("BRACE_FAULT_FEEDBACK_DELAY_US").ok().and_then(|v| v.parse().ok()).unwrap_or(0)
}

impl Outputs {
    fn send(&self, a: Answer) {
        let delayed = |salt: u64| {
            // A fixed spread over ticks (not random: the test compares two runs' hashes, and the
            // delays themselves must not matter).
            (self.feedback_delay_max_us > 0).then(|| {
                let h = (a.tick.wrapping_add(salt)).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
                Duration::from_micros(h % (self.feedback_delay_max_us + 1))
            })
        };
        for (payload, publisher, what, salt) in
            [(a.recovery, &self.recovery, "recovery state", 1), (a.gait, &self.gait, "gait request", 2)]
        {
            let Some(bytes) = payload else { continue };
            match delayed(salt) {
                Some(delay) => {
                    let publisher = publisher.clone();
                    std::thread::spawn(move || {
                        std::thread::sleep(delay);
                        if let Err(e) = publisher.put(bytes).wait() {
                            tracing::error!("publish {what}: {e}");
                        }
                    });
                }
                None => {
                    if let Err(e) = publisher.put(bytes).wait() {
                        tracing::error!("publish {what}: {e}");
                    }
                }
            }
        }
        brace_core::node::hold_answer();
        if let Err(e) = self.joint.put(a.joint).wait() {
            tracing::error!("publish joint command: {e}");
        }
    }
}

/// Subscribes `on` to `key`: each decoded message goes into the join, and the tick's answer it
/// completes (if any) is published, inside the callback.
async fn answer_on<M: Message + Default + 'static>(
    session: &Session,
    key: &str,
    join: &Arc<Mutex<TickState>>,
    outputs: &Arc<Outputs>,
    what: &'static str,
    on: fn(&mut TickState, M) -> Option<Answer>,
) -> Result<zenoh::pubsub::Subscriber<()>> {
    let (join, outputs, name) = (join.clone(), outputs.clone(), key.to_string());
    session
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            let message: M = match decode(&sample) {
                Ok(m) => m,
                Err(e) => {
                    tracing::warn!(key = %name, "rejected {what}: {e:#}");
                    return;
                }
            };
            let Some(a) = join.lock().ok().and_then(|mut j| on(&mut j, message)) else { return };
            outputs.send(a);
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {key}: {e}"))
}

/// Runs the control service until `shutdown` turns true.
pub async fn run(
    session: Session,
    keys: Keys,
    model: Arc<RobotModel>,
    config: BraceConfig,
    active: Controller,
    lockstep: bool,
    shutdown: watch::Receiver<bool>,
) -> Result<()> {
    let stand = StandController::new(model.clone(), &config.control.stand)?;
    let (kp, kd) = stand.gains();
    let hlip = Box::new(
        HlipController::new(model.clone(), kp, kd, HlipParams::BASELINE)?.with_srb_params(config.control.srb_stance),
    );
    let bracing = Bracing::new(model.clone(), &config)?;
    let every_ticks = u64::from(config.mpc.every_ticks);
    let solve_on_stance_switch = config.mpc.solve_on_stance_switch;
    let controller = Controllers { active, stand, hlip, every_ticks, solve_on_stance_switch, lockstep };
    let outputs = Arc::new(Outputs {
        joint: Arc::new(tick_publisher(&session, &keys.joint_cmd).await?),
        recovery: Arc::new(tick_publisher(&session, &keys.control_recovery).await?),
        gait: Arc::new(tick_publisher(&session, &keys.control_gait).await?),
        feedback_delay_max_us: feedback_delay_max_us(),
    });
    let join = Arc::new(Mutex::new(TickState {
        controller,
        state: TickSlot::default(),
        plan: TickSlot::default(),
        mpc: TickSlot::default(),
        out: JointCommand::default(),
        replay: TickReplay::default(),
        rejected: 0,
        bracing,
    }));
    let state_sub =
        answer_on(&session, &keys.estimator_state, &join, &outputs, "estimator state", TickState::on_state).await?;
    let mpc_sub = answer_on(&session, &keys.mpc_solution, &join, &outputs, "MPC solution", TickState::on_mpc).await?;
    let plan_sub = answer_on(&session, &keys.step_plan, &join, &outputs, "step plan", TickState::on_plan).await?;
    let walls_sub = answer_on(&session, &keys.perception_walls, &join, &outputs, "walls", TickState::on_walls).await?;
    let (switch_key, switch_join) = (keys.cmd_controller.clone(), join.clone());
    let switch_sub = session
        .declare_subscriber(keys.cmd_controller.clone())
        .callback(move |sample| {
            let result = decode::<msg::ControllerCommand>(&sample).map_err(|e| format!("{e:#}")).and_then(|c| {
                let active: Controller = c.name.parse().map_err(|e| format!("{e}"))?;
                switch_join.lock().map_err(|e| e.to_string())?.controller.active = active;
                Ok(c.name)
            });
            match result {
                Ok(name) => tracing::info!(key = %switch_key, "controller switched to {name}"),
                Err(e) => tracing::warn!(key = %switch_key, "rejected controller command: {e}"),
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.cmd_controller))?;
    stay_alive_until_shutdown(&session, &keys, "control", shutdown).await?;
    let _ = walls_sub.undeclare().await;
    let _ = switch_sub.undeclare().await;
    let _ = mpc_sub.undeclare().await;
    let _ = plan_sub.undeclare().await;
    let _ = state_sub.undeclare().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{mpc_answers_tick, msg};

    #[test]
    fn lockstep_waits_for_the_answer_of_a_touchdown_between_mpc_ticks_only_when_it_is_solved() {
        let (left, right) = (Some(msg::Foot::Left as i32), Some(msg::Foot::Right as i32));
        assert!(mpc_answers_tick(10, 2, false, right, left), "an MPC tick");
        assert!(!mpc_answers_tick(11, 2, false, right, left), "off: the touchdown tick uses the last answer");
        assert!(mpc_answers_tick(11, 2, true, right, left), "on: the touchdown tick has its own answer");
        assert!(!mpc_answers_tick(11, 2, true, right, right), "that answer is here, or the stance is unchanged");
        assert!(!mpc_answers_tick(11, 2, true, right, None), "no answer yet: nothing switched");
    }
}
