//! The MPC service's Zenoh node: estimator/state and stepping/plan in, mpc/solution out. It answers
//! every `every_ticks`-th tick k once it holds tick k's state and plan (inside the callback of
//! whichever arrives second), so a lockstep run stays deterministic; a re-sent tick gets the same
//! answer. A failed solve is published too (ok = false, with the error), counted, and logged: the
//! controller falls back to its HLIP stance law, never to garbage. It solves only while a controller
//! that reads its answers is in force (the start controller, then cmd/controller).

use std::sync::{Arc, Mutex};

use anyhow::Result;
use brace_core::RobotModel;
use brace_core::config::MpcConfig;
use brace_core::keys::Keys;
use brace_core::msg::{self, BaseState, StepPlan, Vec3};
use brace_core::node::{
    TickAction, TickReplay, TickSlot, decode, mpc_answers_tick, stay_alive_until_shutdown, tick_of, tick_publisher,
};
use nalgebra::Vector3;
use prost::Message;
use tokio::sync::watch;
use zenoh::{Session, Wait};

use crate::{Formulation, Mpc, ProblemBuilder, detection};

/// The service's pure core: one answer per MPC tick.
pub struct MpcService {
    builder: ProblemBuilder,
    mpc: Mpc,
    every_ticks: u64,
    solve_on_stance_switch: bool,
    /// The tick and the plan's stance foot of the last answer.
    last_answer: Option<(u64, i32)>,
    solves: u64,
    failed: u64,
}

fn v3(v: &Vector3<f64>) -> Vec3 {
    Vec3 { x: v.x, y: v.y, z: v.z }
}

impl MpcService {
    /// `lockstep`: no solver time bound (answers must not depend on the machine's load).
    pub fn new(model: Arc<RobotModel>, config: MpcConfig, lockstep: bool) -> Result<Self> {
        // Two hand slots (left, right): a hand is in the problem only while it braces on a wall.
        let mut mpc = Mpc::new(config.clone(), Formulation::Auto, 2).map_err(anyhow::Error::msg)?;
        mpc.deterministic = lockstep;
        let every_ticks = u64::from(config.every_ticks);
        let solve_on_stance_switch = config.solve_on_stance_switch;
        Ok(MpcService {
            builder: ProblemBuilder::new(model, config)?,
            mpc,
            every_ticks,
            solve_on_stance_switch,
            last_answer: None,
            solves: 0,
            failed: 0,
        })
    }

    /// Whether `tick` (with its step plan) gets an answer: every `every_ticks`-th tick, and with
    /// `solve_on_stance_switch` a tick whose plan has another stance foot than the last answer's
    /// (and that tick again when it is re-sent).
    pub fn is_mpc_tick(&self, tick: u64, plan: &StepPlan) -> bool {
        let last = self.last_answer;
        mpc_answers_tick(tick, self.every_ticks, self.solve_on_stance_switch, Some(plan.stance_foot), last.map(|a| a.1))
            || (self.solve_on_stance_switch && last.is_some_and(|(t, _)| t == tick))
    }

    /// The answer for `state` and `plan` (the same tick) with the hands that brace on walls (slot 0
    /// left, 1 right).
    pub fn solve_with_hands(
        &mut self,
        state: &BaseState,
        plan: &StepPlan,
        hands: &[Option<crate::HandContact>; 2],
    ) -> msg::MpcSolution {
        self.solves += 1;
        let tick = tick_of(state.header);
        self.last_answer = Some((tick, plan.stance_foot));
        let mut out = msg::MpcSolution {
            header: state.header,
            horizon_dt_s: self.mpc.config.dt_s,
            stance_foot: plan.stance_foot,
            ..Default::default()
        };
        let result = self
            .builder
            .build(state, plan, hands)
            .map_err(anyhow::Error::from)
            .and_then(|p| self.mpc.solve(&p).map(|s| (p, s)).map_err(anyhow::Error::from));
        match result {
            Ok((problem, sol)) => {
                out.ok = true;
                out.left_foot_force_world_n = Some(v3(&sol.foot_force_world_n[0]));
                out.left_foot_moment_world_nm = Some(v3(&sol.foot_moment_world_nm[0]));
                out.right_foot_force_world_n = Some(v3(&sol.foot_force_world_n[1]));
                out.right_foot_moment_world_nm = Some(v3(&sol.foot_moment_world_nm[1]));
                if hands[0].is_some() {
                    out.left_hand_force_world_n = sol.hand_force_world_n.first().map(v3);
                }
                if hands[1].is_some() {
                    out.right_hand_force_world_n = sol.hand_force_world_n.get(1).map(v3);
                }
                for x in &sol.predicted {
                    out.predicted_com_velocity_world_m_s.push(v3(&Vector3::new(x[9], x[10], x[11])));
                    out.predicted_angular_velocity_world_rad_s.push(v3(&Vector3::new(x[6], x[7], x[8])));
                }
                let config = &self.mpc.config;
                let orbit = config.orbit_deviation_reference.then(|| {
                    detection::orbit_velocity_reference(
                        plan,
                        state.header.map(|h| h.sim_time_s).unwrap_or(0.0),
                        config.dt_s,
                        sol.predicted.len(),
                        self.builder.com_height_m(),
                        -problem.gravity_m_s2.z,
                    )
                });
                let d = detection::deviations(
                    &sol.predicted,
                    &problem.reference,
                    orbit.as_deref(),
                    config.deviation_min_steps,
                );
                out.max_velocity_deviation_m_s = d.velocity_m_s;
                out.max_angular_velocity_deviation_rad_s = d.angular_velocity_rad_s;
                out.max_horizontal_velocity_deviation_m_s = d.horizontal_velocity_m_s;
                out.max_tilt_rate_deviation_rad_s = d.tilt_rate_rad_s;
                out.solve_us = sol.solve_us;
                out.iterations = sol.iterations;
            }
            Err(e) => {
                self.failed += 1;
                out.ok = false;
                out.error = format!("{e:#}");
                tracing::warn!(tick = state.header.map(|h| h.tick), failed = self.failed, "MPC solve failed: {e:#}");
            }
        }
        out.solves = self.solves;
        out.failed_solves = self.failed;
        out
    }
}

struct Join {
    core: MpcService,
    /// Solve only while a controller that reads the answers is in force (cmd/controller).
    enabled: bool,
    state: TickSlot<BaseState>,
    plan: TickSlot<StepPlan>,
    replay: TickReplay,
    /// The control's recovery state, by the tick it answers: the bracing hands' contacts. Tick k is
    /// solved with tick k - 1's (lockstep waits for it; real time takes the newest).
    hands: TickSlot<[Option<crate::HandContact>; 2]>,
    lockstep: bool,
}

impl Join {
    fn answer(&mut self, tick: u64) -> Option<Vec<u8>> {
        if !self.enabled {
            return None;
        }
        let (state, plan) = (self.state.at(tick)?, self.plan.at(tick)?);
        if !self.core.is_mpc_tick(tick, plan) {
            return None;
        }
        let hands = match (self.lockstep, tick) {
            (_, 0) => [None, None],
            (true, _) => *self.hands.at(tick - 1)?,
            (false, _) => self.hands.latest_up_to(u64::MAX).map(|(_, h)| *h).unwrap_or_default(),
        };
        match self.replay.check(tick) {
            TickAction::Replay(bytes) => Some(bytes),
            TickAction::Ignore => None,
            TickAction::Compute => {
                let bytes = self.core.solve_with_hands(state, plan, &hands).encode_to_vec();
                self.replay.store(tick, &bytes);
                Some(bytes)
            }
        }
    }
}

/// Takes one input of `tick` into the join and publishes the answer if that completed the tick.
fn offer_and_answer(
    join: &Mutex<Join>,
    publisher: &zenoh::pubsub::Publisher<'static>,
    tick: u64,
    offer: impl FnOnce(&mut Join),
) {
    let bytes = join.lock().ok().and_then(|mut j| {
        offer(&mut j);
        j.answer(tick)
    });
    let Some(b) = bytes else { return };
    brace_core::node::hold_answer();
    if let Err(e) = publisher.put(b).wait() {
        tracing::error!("publish MPC solution: {e}");
    }
}

/// Runs the MPC service until `shutdown` turns true.
pub async fn run(
    session: Session,
    keys: Keys,
    model: Arc<RobotModel>,
    config: MpcConfig,
    lockstep: bool,
    enabled: bool,
    shutdown: watch::Receiver<bool>,
) -> Result<()> {
    let core = MpcService::new(model, config, lockstep)?;
    let join = Arc::new(Mutex::new(Join {
        core,
        enabled,
        state: TickSlot::default(),
        plan: TickSlot::default(),
        replay: TickReplay::default(),
        hands: TickSlot::default(),
        lockstep,
    }));
    let publisher = Arc::new(tick_publisher(&session, &keys.mpc_solution).await?);
    let (j1, p1, k1) = (join.clone(), publisher.clone(), keys.estimator_state.clone());
    let state_sub = session
        .declare_subscriber(keys.estimator_state.clone())
        .callback(move |sample| {
            let Ok(state) = decode::<BaseState>(&sample).inspect_err(|e| tracing::warn!(key = %k1, "{e:#}")) else {
                return;
            };
            let tick = tick_of(state.header);
            offer_and_answer(&j1, &p1, tick, |j| j.state.offer(tick, state));
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.estimator_state))?;
    let (k2, switch_join, recovery_join) = (keys.step_plan.clone(), join.clone(), join.clone());
    let recovery_publisher = publisher.clone();
    let plan_sub = session
        .declare_subscriber(keys.step_plan.clone())
        .callback(move |sample| {
            let Ok(plan) = decode::<StepPlan>(&sample).inspect_err(|e| tracing::warn!(key = %k2, "{e:#}")) else {
                return;
            };
            let tick = tick_of(plan.header);
            offer_and_answer(&join, &publisher, tick, |j| j.plan.offer(tick, plan));
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.step_plan))?;
    let recovery_sub = session
        .declare_subscriber(keys.control_recovery.clone())
        .callback(move |sample| {
            let Ok(r) = decode::<msg::RecoveryState>(&sample) else { return };
            let mut hands = [None, None];
            if r.in_contact
                && let (Some(p), Some(n)) = (r.contact_point_world_m, r.contact_normal_world)
                && (r.hand as usize) < 2
            {
                hands[r.hand as usize] =
                    Some(crate::HandContact { point_world_m: p.to_vector(), normal_world: n.to_vector() });
            }
            // The answer this completes, if any: the next tick's.
            let tick = tick_of(r.header);
            offer_and_answer(&recovery_join, &recovery_publisher, tick + 1, |j| j.hands.offer(tick, hands));
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.control_recovery))?;
    let switch_key = keys.cmd_controller.clone();
    let switch_sub = session
        .declare_subscriber(keys.cmd_controller.clone())
        .callback(move |sample| {
            if let Ok(c) = decode::<msg::ControllerCommand>(&sample)
                && let Ok(mut j) = switch_join.lock()
                && let Ok(controller) = c.name.parse::<brace_core::Controller>()
            {
                j.enabled = controller.uses_mpc();
                tracing::info!(key = %switch_key, enabled = j.enabled, "controller {}", c.name);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.cmd_controller))?;
    stay_alive_until_shutdown(&session, &keys, "mpc", shutdown).await?;
    let _ = recovery_sub.undeclare().await;
    let _ = switch_sub.undeclare().await;
    let _ = plan_sub.undeclare().await;
    let _ = state_sub.undeclare().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_estimate_is_answered_with_ok_false_and_counted() {
        let model = Arc::new(
            RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap(),
        );
        let mut service = MpcService::new(model, MpcConfig::default(), true).unwrap();
        let plan = StepPlan::default();
        assert!(service.is_mpc_tick(0, &plan) && !service.is_mpc_tick(1, &plan) && service.is_mpc_tick(2, &plan));
        let answer = service.solve_with_hands(&BaseState::default(), &StepPlan::default(), &[None, None]);
        assert!(!answer.ok && answer.error.contains("missing"), "{answer:?}");
        assert_eq!((answer.solves, answer.failed_solves), (1, 1));
        assert!(answer.left_foot_force_world_n.is_none(), "no wrench to apply");
    }

    fn header(tick: u64) -> Option<msg::Header> {
        Some(msg::Header { tick, sim_time_s: tick as f64 * 0.002 })
    }

    #[test]
    fn a_stance_switch_between_mpc_ticks_gets_its_own_answer_only_when_asked() {
        let model = Arc::new(
            RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap(),
        );
        let left = StepPlan { stance_foot: msg::Foot::Left as i32, ..Default::default() };
        let right = StepPlan { stance_foot: msg::Foot::Right as i32, ..Default::default() };
        for on in [false, true] {
            let config = MpcConfig { solve_on_stance_switch: on, ..MpcConfig::default() };
            let mut service = MpcService::new(model.clone(), config, true).unwrap();
            let answer =
                service.solve_with_hands(&BaseState { header: header(10), ..Default::default() }, &left, &[None, None]);
            assert_eq!(answer.stance_foot, msg::Foot::Left as i32, "the answer names the stance it was solved for");
            assert!(!service.is_mpc_tick(11, &left), "the same stance waits for the next MPC tick");
            assert_eq!(service.is_mpc_tick(11, &right), on, "a touchdown on tick 11 (solve_on_stance_switch = {on})");
            assert!(service.is_mpc_tick(12, &right));
            if on {
                service.solve_with_hands(
                    &BaseState { header: header(11), ..Default::default() },
                    &right,
                    &[None, None],
                );
                assert!(service.is_mpc_tick(11, &right), "a re-sent tick is answered again (the replay's)");
                assert!(!service.is_mpc_tick(13, &right));
            }
        }
    }
}
