//! The stepping service's Zenoh node: estimator/state in, stepping/plan out, in the subscriber's
//! callback (tick k's plan from tick k's estimate; control waits for both). A re-sent tick gets the
//! same plan again, an older tick is ignored, a tick 0 after a later one is a new run; a bad state
//! gets no plan (in lockstep the simulator then reports control's silence).
//!
//! Inputs besides the estimate: cmd/velocity (replaces the scenario's schedule; bad values are refused
//! and counted in every plan), cmd/gait (fast steps from the next step on) and cmd/controller (the
//! forward speed feedback acts only under `[stepping] speed_feedback_controllers`, and the swing apex
//! is `srb_mpc_hlip_swing_apex_m` under srb-mpc-hlip).

use std::sync::{Arc, Mutex};

use anyhow::Result;
use brace_core::config::SteppingConfig;
use brace_core::keys::Keys;
use brace_core::msg::{BaseState, ControllerCommand, GaitCommand, ScheduledVelocity, StepPlan, VelocityCommand};
use brace_core::node::{TickAction, TickReplay, decode, stay_alive_until_shutdown, tick_publisher};
use brace_core::{Controller, RobotModel};
use nalgebra::Vector3;
use prost::Message;
use tokio::sync::watch;
use zenoh::{Session, Wait};

use crate::command::CommandSource;
use crate::planner::{StepParams, StepPlanner};

struct TickState {
    planner: StepPlanner,
    plan: StepPlan,
    replay: TickReplay,
    rejected_states: u64,
}

/// A gait command (cmd/gait) as the planner takes it at its next tick.
struct PendingGait {
    fast_steps: bool,
    hold_still: bool,
    /// A point on a wall's face, its unit normal toward the robot (world) and the margin, m.
    clearances: Vec<(Vector3<f64>, Vector3<f64>, f64)>,
    hand_force_world_n: Vector3<f64>,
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
pub async fn run(
    session: Session,
    keys: Keys,
    model: Arc<RobotModel>,
    schedule: Vec<ScheduledVelocity>,
    config: SteppingConfig,
    controller: Controller,
    shutdown: watch::Receiver<bool>,
) -> Result<()> {
    let planner = StepPlanner::new(model, StepParams::with_config(&config))?;
    // What the gait takes from the controller in force, not yet handed to the planner (the start
    // controller's, then cmd/controller's).
    let controller_gait = Arc::new(Mutex::new(Some(ControllerGait::of(&config, controller))));
    let commands = Arc::new(Mutex::new(CommandSource::new(schedule)));
    // The newest gait command not yet handed to the planner.
    let gait: Arc<Mutex<Option<PendingGait>>> = Arc::new(Mutex::new(None));
    let publisher = Arc::new(tick_publisher(&session, &keys.step_plan).await?);
    let state = Arc::new(Mutex::new(TickState {
        planner,
        plan: StepPlan::default(),
        replay: TickReplay::default(),
        rejected_states: 0,
    }));
    let key = keys.estimator_state.clone();
    let (cb_commands, cb_gait) = (commands.clone(), gait.clone());
    let cb_controller_gait = controller_gait.clone();
    let subscriber = session
        .declare_subscriber(keys.estimator_state.clone())
        .callback(move |sample| {
            let Ok(mut s) = state.lock() else { return };
            let estimate: BaseState = match decode(&sample) {
                Ok(e) => e,
                Err(e) => {
                    s.rejected_states += 1;
                    tracing::warn!(key = %key, rejected = s.rejected_states, "rejected estimator state: {e:#}");
                    return;
                }
            };
            let tick = estimate.header.map(|h| h.tick).unwrap_or(0);
            let bytes = match s.replay.check(tick) {
                TickAction::Replay(bytes) => bytes,
                TickAction::Ignore => return,
                TickAction::Compute => {
                    if tick == 0 {
                        s.planner.reset();
                    }
                    let t = estimate.header.map(|h| h.sim_time_s).unwrap_or(0.0);
                    let (command, rejected) =
                        cb_commands.lock().map(|c| (c.at(t), c.rejected)).unwrap_or(([0.0; 3], 0));
                    if let Ok(mut g) = cb_gait.lock()
                        && let Some(g) = g.take()
                    {
                        s.planner.fast_steps = g.fast_steps;
                        s.planner.hold_still = g.hold_still;
                        s.planner.clearances = g.clearances;
                        s.planner.hand_force_world_n = g.hand_force_world_n;
                    }
                    if let Ok(mut c) = cb_controller_gait.lock()
                        && let Some(c) = c.take()
                    {
                        s.planner.set_speed_feedback(c.speed_feedback);
                        s.planner.path_keeping_on = c.path_keeping;
                        s.planner.params.swing_apex_m = c.swing_apex_m;
                    }
                    let TickState { planner, plan, .. } = &mut *s;
                    if let Err(e) = planner.step(&estimate, command, plan) {
                        s.rejected_states += 1;
                        tracing::warn!(key = %key, tick, rejected = s.rejected_states, "rejected estimator state: {e}");
                        return;
                    }
                    s.plan.rejected_velocity_commands = rejected;
                    let bytes = s.plan.encode_to_vec();
                    s.replay.store(tick, &bytes);
                    bytes
                }
            };
            drop(s);
            if let Err(e) = publisher.put(bytes).wait() {
                tracing::error!("publish step plan: {e}");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.estimator_state))?;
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
    let gait_key = keys.cmd_gait.clone();
    let gait_sub = session
        .declare_subscriber(keys.cmd_gait.clone())
        .callback(move |sample| match decode::<GaitCommand>(&sample) {
            Ok(g) => {
                tracing::debug!(key = %gait_key, fast_steps = g.fast_steps, hold_still = g.hold_still, clearances = g.clearances.len(), "gait command");
                let clearances = g
                    .clearances
                    .iter()
                    .filter_map(|c| Some((c.point_world_m?.to_vector(), c.normal_world?.to_vector(), c.margin_m)))
                    .filter(|(p, n, m)| p.iter().chain(n.iter()).all(|v| v.is_finite()) && m.is_finite())
                    .collect();
                let hand_force_world_n = g
                    .hand_force_world_n
                    .map(|f| f.to_vector())
                    .filter(|f| f.iter().all(|v| v.is_finite()))
                    .unwrap_or_default();
                if let Ok(mut pending) = gait.lock() {
                    *pending =
                        Some(PendingGait { fast_steps: g.fast_steps, hold_still: g.hold_still, clearances, hand_force_world_n });
                }
            }
            Err(e) => tracing::warn!(key = %gait_key, "rejected gait command: {e:#}"),
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.cmd_gait))?;
    let controller_key = keys.cmd_controller.clone();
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
                if let Ok(mut pending) = controller_gait.lock() {
                    *pending = Some(gait);
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.cmd_controller))?;
    stay_alive_until_shutdown(&session, &keys, "stepping", shutdown).await?;
    let _ = controller_sub.undeclare().await;
    let _ = gait_sub.undeclare().await;
    let _ = scene_sub.undeclare().await;
    let _ = velocity_sub.undeclare().await;
    let _ = subscriber.undeclare().await;
    Ok(())
}
