//! The stepping service's Zenoh node: estimator/state in, stepping/plan out, in the subscriber's
//! callback (tick k's plan from tick k's estimate; control waits for both). A re-sent tick gets the
//! same plan again, an older tick is ignored, a tick 0 after a later one is a new run; a bad state
//! gets no plan (in lockstep the simulator then reports control's silence).
//!
//! Inputs besides the estimate: cmd/velocity (replaces the scenario's schedule; bad values are refused
//! and counted in every plan), control/gait (the recovery's gait requests, stamped: request k applies
//! from tick k + 1, in lockstep waited for), cmd/gait (a tool's request, from the next tick on) and
//! cmd/controller (the
//! forward speed feedback acts only under `[stepping] speed_feedback_controllers`, and the swing apex
//! is `srb_mpc_hlip_swing_apex_m` under srb-mpc-hlip).

use std::sync::{Arc, Mutex};

use anyhow::Result;
use brace_core::config::SteppingConfig;
use brace_core::keys::Keys;
use brace_core::msg::{BaseState, ControllerCommand, GaitCommand, ScheduledVelocity, StepPlan, VelocityCommand};
use brace_core::node::{TickAction, TickReplay, TickSlot, decode, stay_alive_until_shutdown, tick_of, tick_publisher};
use brace_core::{Controller, RobotModel};
use nalgebra::Vector3;
use prost::Message;
use tokio::sync::watch;
use zenoh::{Session, Wait};

use crate::command::CommandSource;
use crate::planner::{StepParams, StepPlanner};

/// A gait request (control/gait or cmd/gait) as the planner takes it.
#[derive(Debug, Clone)]
struct PendingGait {
    fast_steps: bool,
    wide_steps: bool,
    hold_still: bool,
    /// A point on a wall's face, its unit normal toward the robot (world) and the margin, m.
    clearances: Vec<(Vector3<f64>, Vector3<f64>, f64)>,
    hand_force_world_n: Vector3<f64>,
}

impl PendingGait {
    /// The request's usable parts: clearances and a hand force that are not finite are dropped.
    fn of(g: &GaitCommand) -> Self {
        let clearances = g
            .clearances
            .iter()
            .filter_map(|c| Some((c.point_world_m?.to_vector(), c.normal_world?.to_vector(), c.margin_m)))
            .filter(|(p, n, m)| p.iter().chain(n.iter()).all(|v| v.is_finite()) && m.is_finite())
            .collect();
        let hand_force_world_n =
            g.hand_force_world_n.map(|f| f.to_vector()).filter(|f| f.iter().all(|v| v.is_finite())).unwrap_or_default();
        PendingGait {
            fast_steps: g.fast_steps,
            wide_steps: g.wide_steps,
            hold_still: g.hold_still,
            clearances,
            hand_force_world_n,
        }
    }

    fn apply_to(self, planner: &mut StepPlanner) {
        planner.fast_steps = self.fast_steps;
        planner.wide_steps = self.wide_steps;
        planner.hold_still = self.hold_still;
        planner.clearances = self.clearances;
        planner.hand_force_world_n = self.hand_force_world_n;
    }
}

/// The stepping's per-tick join: tick k + 1's plan takes the estimate of tick k + 1 and, under a
/// controller whose recovery steers the gait (srb-mpc-hlip), control's gait request of tick k. In
/// lockstep the plan waits for that request, so it applies from the same tick whatever the arrival
/// order; in real time the newest request up to tick k applies.
struct TickState {
    planner: StepPlanner,
    plan: StepPlan,
    replay: TickReplay,
    rejected_states: u64,
    lockstep: bool,
    /// control/gait, by the tick each request answers.
    requests: TickSlot<PendingGait>,
    /// cmd/gait (tools, unstamped): applied at the next tick planned.
    external: Option<PendingGait>,
    /// An estimate waiting for the gait request of the tick before (lockstep).
    parked: Option<BaseState>,
    /// The tick of the last control/gait request handed to the planner.
    last_request_applied: Option<u64>,
    /// The controller in force steers the gait through control/gait.
    requests_expected: bool,
    /// What the gait takes from the controller in force, not yet handed to the planner (the start
    /// controller's, then cmd/controller's).
    controller_gait: Option<ControllerGait>,
    commands: Arc<Mutex<CommandSource>>,
    key: String,
}

impl TickState {
    /// The plan bytes to publish for `estimate`, once its tick's inputs are here.
    fn plan_for(&mut self, estimate: BaseState) -> Option<Vec<u8>> {
        let tick = tick_of(estimate.header);
        match self.replay.check(tick) {
            TickAction::Replay(bytes) => return Some(bytes),
            TickAction::Ignore => return None,
            TickAction::Compute => {}
        }
        // Each request applies once (from the tick after the one it answers): a later tool's cmd/gait
        // is not undone by an old request.
        let fresh = |t: u64| self.last_request_applied != Some(t);
        let request = match tick {
            0 => None,
            _ if self.lockstep && self.requests_expected => match self.requests.at(tick - 1) {
                Some(r) => fresh(tick - 1).then(|| (tick - 1, r.clone())),
                None => {
                    self.parked = Some(estimate);
                    return None;
                }
            },
            _ => self.requests.latest_up_to(tick - 1).filter(|(t, _)| fresh(*t)).map(|(t, r)| (t, r.clone())),
        };
        self.parked = None;
        if tick == 0 {
            // A new run starts on the plain gait.
            self.planner.reset();
            PendingGait::of(&GaitCommand::default()).apply_to(&mut self.planner);
            self.last_request_applied = None;
        }
        let request = request.map(|(t, r)| {
            self.last_request_applied = Some(t);
            r
        });
        let t = estimate.header.map(|h| h.sim_time_s).unwrap_or(0.0);
        let (command, rejected) = self.commands.lock().map(|c| (c.at(t), c.rejected)).unwrap_or(([0.0; 3], 0));
        if let Some(g) = self.external.take().or(request) {
            g.apply_to(&mut self.planner);
        }
        if let Some(c) = self.controller_gait.take() {
            self.planner.set_speed_feedback(c.speed_feedback);
            self.planner.path_keeping_on = c.path_keeping;
            self.planner.params.swing_apex_m = c.swing_apex_m;
        }
        if let Err(e) = self.planner.step(&estimate, command, &mut self.plan) {
            self.rejected_states += 1;
            tracing::warn!(key = %self.key, tick, rejected = self.rejected_states, "rejected estimator state: {e}");
            return None;
        }
        self.plan.rejected_velocity_commands = rejected;
        let bytes = self.plan.encode_to_vec();
        self.replay.store(tick, &bytes);
        Some(bytes)
    }

    /// A gait request from control: the parked estimate's plan, if it was waiting for this one.
    fn on_request(&mut self, request: &GaitCommand) -> Option<Vec<u8>> {
        let tick = tick_of(request.header);
        self.requests.offer(tick, PendingGait::of(request));
        let parked = self.parked.take()?;
        self.plan_for(parked)
    }
}

/// What the gait takes from the controller in force.
#[derive(Debug, Clone, Copy)]
struct ControllerGait {
    /// The forward speed feedback acts (`[stepping] speed_feedback_controllers`).
    speed_feedback: bool,
    /// The path keeping acts (`[stepping] path_keeping_controllers`).
    path_keeping: bool,
    swing_apex_m: f64,
}

impl ControllerGait {
    fn of(config: &SteppingConfig, controller: Controller) -> Self {
        ControllerGait {
            speed_feedback: config.speed_feedback_controllers.contains(&controller),
            path_keeping: config.path_keeping_controllers.contains(&controller),
            swing_apex_m: config.swing_apex_under(controller),
        }
    }
}

/// Runs the stepping service until `shutdown` turns true; `controller` is the one in force at start.
/// `lockstep`: each plan waits for the gait request it takes (see [`TickState`]).
#[allow(clippy::too_many_arguments)]
pub async fn run(
    session: Session,
    keys: Keys,
    model: Arc<RobotModel>,
    schedule: Vec<ScheduledVelocity>,
    config: SteppingConfig,
    controller: Controller,
    lockstep: bool,
    shutdown: watch::Receiver<bool>,
) -> Result<()> {
    let planner = StepPlanner::new(model, StepParams::with_config(&config))?;
    let commands = Arc::new(Mutex::new(CommandSource::new(schedule)));
    let publisher = Arc::new(tick_publisher(&session, &keys.step_plan).await?);
    let state = Arc::new(Mutex::new(TickState {
        planner,
        plan: StepPlan::default(),
        replay: TickReplay::default(),
        rejected_states: 0,
        lockstep,
        requests: TickSlot::default(),
        external: None,
        parked: None,
        last_request_applied: None,
        requests_expected: controller.braces(),
        controller_gait: Some(ControllerGait::of(&config, controller)),
        commands: commands.clone(),
        key: keys.estimator_state.clone(),
    }));
    let publish = {
        let publisher = publisher.clone();
        move |bytes: Option<Vec<u8>>| {
            let Some(bytes) = bytes else { return };
            brace_core::node::hold_answer();
            if let Err(e) = publisher.put(bytes).wait() {
                tracing::error!("publish step plan: {e}");
            }
        }
    };
    let (key, estimate_state, estimate_publish) = (keys.estimator_state.clone(), state.clone(), publish.clone());
    let subscriber = session
        .declare_subscriber(keys.estimator_state.clone())
        .callback(move |sample| {
            let Ok(mut s) = estimate_state.lock() else { return };
            let estimate: BaseState = match decode(&sample) {
                Ok(e) => e,
                Err(e) => {
                    s.rejected_states += 1;
                    tracing::warn!(key = %key, rejected = s.rejected_states, "rejected estimator state: {e:#}");
                    return;
                }
            };
            let bytes = s.plan_for(estimate);
            drop(s);
            estimate_publish(bytes);
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.estimator_state))?;
    let (request_key, request_state) = (keys.control_gait.clone(), state.clone());
    let request_sub = session
        .declare_subscriber(keys.control_gait.clone())
        .callback(move |sample| match decode::<GaitCommand>(&sample) {
            Ok(g) => {
                let bytes = request_state.lock().ok().and_then(|mut s| s.on_request(&g));
                publish(bytes);
            }
            Err(e) => tracing::warn!(key = %request_key, "rejected gait request: {e:#}"),
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.control_gait))?;
    let scene_commands = commands.clone();
    let scene_sub = session
        .declare_subscriber(keys.sim_scene.clone())
        .callback(move |sample| {
            if let Ok(scene) = decode::<brace_core::msg::Scenario>(&sample)
                && let Ok(mut c) = scene_commands.lock()
            {
                c.set_schedule(scene.commands);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.sim_scene))?;
    let velocity_key = keys.cmd_velocity.clone();
    let velocity_sub = session
        .declare_subscriber(keys.cmd_velocity.clone())
        .callback(move |sample| {
            let result = decode::<VelocityCommand>(&sample)
                .map_err(|e| format!("{e:#}"))
                .and_then(|cmd| commands.lock().map_err(|e| e.to_string())?.offer(&cmd));
            if let Err(e) = result {
                tracing::warn!(key = %velocity_key, "rejected velocity command: {e}");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.cmd_velocity))?;
    let (gait_key, gait_state) = (keys.cmd_gait.clone(), state.clone());
    let gait_sub = session
        .declare_subscriber(keys.cmd_gait.clone())
        .callback(move |sample| match decode::<GaitCommand>(&sample) {
            Ok(g) => {
                tracing::debug!(key = %gait_key, fast_steps = g.fast_steps, hold_still = g.hold_still, clearances = g.clearances.len(), "gait command");
                if let Ok(mut s) = gait_state.lock() {
                    s.external = Some(PendingGait::of(&g));
                }
            }
            Err(e) => tracing::warn!(key = %gait_key, "rejected gait command: {e:#}"),
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.cmd_gait))?;
    let (controller_key, controller_state) = (keys.cmd_controller.clone(), state.clone());
    let controller_sub = session
        .declare_subscriber(keys.cmd_controller.clone())
        .callback(move |sample| {
            // control refuses (and logs) unknown names; the gait keeps its feedback then too.
            if let Ok(c) = decode::<ControllerCommand>(&sample)
                && let Ok(controller) = c.name.parse::<Controller>()
            {
                let gait = ControllerGait::of(&config, controller);
                let gain = if gait.speed_feedback { config.speed_feedback_gain } else { 0.0 };
                tracing::info!(key = %controller_key, speed_feedback_gain = gain, "controller {}", c.name);
                if let Ok(mut s) = controller_state.lock() {
                    s.controller_gait = Some(gait);
                    s.requests_expected = controller.braces();
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.cmd_controller))?;
    stay_alive_until_shutdown(&session, &keys, "stepping", shutdown).await?;
    let _ = controller_sub.undeclare().await;
    let _ = gait_sub.undeclare().await;
    let _ = request_sub.undeclare().await;
    let _ = scene_sub.undeclare().await;
    let _ = velocity_sub.undeclare().await;
    let _ = subscriber.undeclare().await;
    Ok(())
}
