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
//! and the HLIP stance law otherwise.
//!
//! cmd/controller switches the controller at run time (the gateway drives it); an unknown name is
//! refused and logged. The switch needs the services the new controller reads (`brace up` runs them
//! all).

use std::sync::{Arc, Mutex};

use anyhow::Result;
use brace_core::RobotModel;
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{self, BaseState, JointCommand, StepPlan};
use brace_core::node::{TickAction, TickReplay, TickSlot, decode, stay_alive_until_shutdown, tick_publisher};
use prost::Message;
use tokio::sync::watch;
use zenoh::{Session, Wait};

use crate::StandController;
use crate::hlip::{HlipController, HlipParams};

/// The controller in force; every one is built at start so a switch (cmd/controller) is instant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Active {
    Stand,
    Hlip,
    /// HLIP stepping and swing, the stance foot's feed-forward from the MPC (every `every_ticks`).
    SrbMpcHlip,
}

impl Active {
    fn from_name(name: &str) -> Option<Self> {
        match name {
            "stand" => Some(Active::Stand),
            "hlip" => Some(Active::Hlip),
            "srb-mpc-hlip" => Some(Active::SrbMpcHlip),
            _ => None,
        }
    }
    fn needs_plan(self) -> bool {
        self != Active::Stand
    }
}

struct Controllers {
    active: Active,
    stand: StandController,
    hlip: Box<HlipController>,
    every_ticks: u64,
    /// Lockstep: wait for each MPC tick's answer (determinism); real time: use the newest.
    lockstep: bool,
}

/// Real time: an MPC answer this many ticks past its successor's due tick is too old to apply.
const REALTIME_MPC_MAX_AGE_TICKS: u64 = 4;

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

fn tick_of(header: Option<brace_core::msg::Header>) -> u64 {
    header.map(|h| h.tick).unwrap_or(0)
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
}

impl TickState {
    fn on_state(&mut self, state: BaseState) -> Option<Vec<u8>> {
        let tick = tick_of(state.header);
        self.state.offer(tick, state);
        self.answer(tick)
    }

    fn on_plan(&mut self, plan: StepPlan) -> Option<Vec<u8>> {
        let tick = tick_of(plan.header);
        self.plan.offer(tick, plan);
        self.answer(tick)
    }

    fn on_mpc(&mut self, solution: msg::MpcSolution) -> Option<Vec<u8>> {
        let tick = tick_of(solution.header);
        self.mpc.offer(tick, solution);
        self.answer(tick)
    }

    /// The answer for `tick` once every input of that tick is here.
    fn answer(&mut self, tick: u64) -> Option<Vec<u8>> {
        let state = self.state.at(tick)?;
        let plan = self.plan.at(tick);
        let active = self.controller.active;
        if active.needs_plan() && plan.is_none() {
            return None;
        }
        // Lockstep: on an MPC tick wait for its answer; between, use the newest one (at most every − 1
        // old). Real time: never wait; the newest answer up to REALTIME_MPC_MAX_AGE_TICKS old, else the
        // HLIP stance law (a slow solve must not delay the joint command).
        let mpc = match active {
            Active::SrbMpcHlip => {
                let every = self.controller.every_ticks;
                if self.controller.lockstep && tick.is_multiple_of(every) {
                    Some(self.mpc.at(tick)?)
                } else {
                    let max_age = if self.controller.lockstep { every } else { every + REALTIME_MPC_MAX_AGE_TICKS };
                    self.mpc.latest_up_to(tick).filter(|(t, _)| tick - t < max_age).map(|(_, m)| m)
                }
            }
            _ => None,
        };
        match self.replay.check(tick) {
            TickAction::Replay(bytes) => return Some(bytes),
            TickAction::Ignore => return None,
            TickAction::Compute => {}
        }
        let c = &mut self.controller;
        let result = match active {
            Active::Stand => c.stand.step(state, &mut self.out),
            Active::Hlip => c.hlip.step(state, plan.expect("checked above"), &mut self.out),
            Active::SrbMpcHlip => {
                let plan = plan.expect("checked above");
                let wrench = mpc.and_then(|m| stance_wrench(m, plan));
                c.hlip.step_with_wrench(state, plan, wrench, &mut self.out)
            }
        };
        if let Err(e) = result {
            self.rejected += 1;
            tracing::warn!(tick, rejected = self.rejected, "no joint command for this tick: {e}");
            return None;
        }
        let bytes = self.out.encode_to_vec();
        self.replay.store(tick, &bytes);
        Some(bytes)
    }
}

/// Runs the control service until `shutdown` turns true.
pub async fn run(
    session: Session,
    keys: Keys,
    model: Arc<RobotModel>,
    config: BraceConfig,
    controller: String,
    lockstep: bool,
    shutdown: watch::Receiver<bool>,
) -> Result<()> {
    let active = Active::from_name(&controller).ok_or_else(|| {
        anyhow::anyhow!("unknown controller {controller:?}; known controllers: {}", crate::CONTROLLERS.join(", "))
    })?;
    let stand = StandController::new(model.clone(), &config.control.stand)?;
    let (kp, kd) = stand.gains();
    let hlip = Box::new(HlipController::new(model, kp, kd, HlipParams::default())?);
    let every_ticks = u64::from(config.mpc.every_ticks);
    let controller = Controllers { active, stand, hlip, every_ticks, lockstep };
    let publisher = Arc::new(tick_publisher(&session, &keys.joint_cmd).await?);
    let join = Arc::new(Mutex::new(TickState {
        controller,
        state: TickSlot::default(),
        plan: TickSlot::default(),
        mpc: TickSlot::default(),
        out: JointCommand::default(),
        replay: TickReplay::default(),
        rejected: 0,
    }));
    let (state_key, state_join, state_pub) = (keys.estimator_state.clone(), join.clone(), publisher.clone());
    let state_sub = session
        .declare_subscriber(keys.estimator_state.clone())
        .callback(move |sample| {
            let estimate: BaseState = match decode(&sample) {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!(key = %state_key, "rejected estimator state: {e:#}");
                    return;
                }
            };
            let Some(bytes) = state_join.lock().ok().and_then(|mut j| j.on_state(estimate)) else { return };
            if let Err(e) = state_pub.put(bytes).wait() {
                tracing::error!("publish joint command: {e}");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.estimator_state))?;
    let (mpc_key, mpc_join, mpc_pub) = (keys.mpc_solution.clone(), join.clone(), publisher.clone());
    let mpc_sub = session
        .declare_subscriber(keys.mpc_solution.clone())
        .callback(move |sample| {
            let solution: msg::MpcSolution = match decode(&sample) {
                Ok(m) => m,
                Err(e) => {
                    tracing::warn!(key = %mpc_key, "rejected MPC solution: {e:#}");
                    return;
                }
            };
            let Some(bytes) = mpc_join.lock().ok().and_then(|mut j| j.on_mpc(solution)) else { return };
            if let Err(e) = mpc_pub.put(bytes).wait() {
                tracing::error!("publish joint command: {e}");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.mpc_solution))?;
    let (switch_key, switch_join) = (keys.cmd_controller.clone(), join.clone());
    let switch_sub = session
        .declare_subscriber(keys.cmd_controller.clone())
        .callback(move |sample| {
            let result = decode::<msg::ControllerCommand>(&sample).map_err(|e| format!("{e:#}")).and_then(|c| {
                let active = Active::from_name(&c.name).ok_or_else(|| {
                    format!("unknown controller {:?}; known: {}", c.name, crate::CONTROLLERS.join(", "))
                })?;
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
    let plan_key = keys.step_plan.clone();
    let plan_sub = session
        .declare_subscriber(keys.step_plan.clone())
        .callback(move |sample| {
            let plan: StepPlan = match decode(&sample) {
                Ok(p) => p,
                Err(e) => {
                    tracing::warn!(key = %plan_key, "rejected step plan: {e:#}");
                    return;
                }
            };
            let Some(bytes) = join.lock().ok().and_then(|mut j| j.on_plan(plan)) else { return };
            if let Err(e) = publisher.put(bytes).wait() {
                tracing::error!("publish joint command: {e}");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.step_plan))?;
    stay_alive_until_shutdown(&session, &keys, "control", shutdown).await?;
    let _ = switch_sub.undeclare().await;
    let _ = mpc_sub.undeclare().await;
    let _ = plan_sub.undeclare().await;
    let _ = state_sub.undeclare().await;
    Ok(())
}
