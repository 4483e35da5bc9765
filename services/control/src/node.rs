//! The control service's Zenoh node: estimator/state in, control/joint_cmd out, one answer per tick
//! (lockstep answers tick k from tick k's estimate). The answer is computed and published inside the
//! subscriber's callback: no queue and no task hop on the control path. A tick seen again (the
//! simulator re-sends while waiting) gets the same answer again; an older tick is ignored; a bad
//! state gets no answer (in lockstep the simulator then reports the silence).
//!
//! Velocity commands: the scenario's schedule (evaluated at each tick's simulated time, so lockstep
//! runs stay deterministic), replaced by the newest valid message on cmd/velocity once one arrives.

use std::sync::{Arc, Mutex};

use anyhow::Result;
use brace_core::RobotModel;
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{BaseState, JointCommand, ScheduledVelocity, VelocityCommand};
use brace_core::node::{TickAction, TickReplay, decode, stay_alive_until_shutdown, tick_publisher};
use prost::Message;
use tokio::sync::watch;
use zenoh::{Session, Wait};

use crate::StandController;
use crate::hlip::{HlipController, HlipParams, Velocity};

enum Controller {
    Stand(StandController),
    Hlip(Box<HlipController>),
}

/// The command in force: the schedule until a live command arrives.
pub struct CommandSource {
    schedule: Vec<ScheduledVelocity>,
    live: Option<Velocity>,
    pub rejected: u64,
}

impl CommandSource {
    pub fn new(schedule: Vec<ScheduledVelocity>) -> Self {
        CommandSource { schedule, live: None, rejected: 0 }
    }

    pub fn at(&self, t_s: f64) -> Velocity {
        if let Some(v) = self.live {
            return v;
        }
        brace_core::scenario::command_at(&self.schedule, t_s)
    }

    /// Takes a live command if it is finite and within the scenario limits; else counts it.
    pub fn offer(&mut self, cmd: &VelocityCommand) -> Result<(), String> {
        let v = [cmd.vx_m_s, cmd.vy_m_s, cmd.wz_rad_s];
        if let Some((i, value, lim)) = brace_core::scenario::velocity_out_of_limits(v) {
            self.rejected += 1;
            let name = ["vx_m_s", "vy_m_s", "wz_rad_s"][i];
            return Err(format!("{name} = {value} is outside [-{lim}, {lim}]"));
        }
        self.live = Some(v);
        Ok(())
    }
}

struct TickState {
    controller: Controller,
    commands: Arc<Mutex<CommandSource>>,
    out: JointCommand,
    replay: TickReplay,
    rejected: u64,
}

impl TickState {
    /// The step plan of the last computed tick, if the controller steps.
    fn plan(&self) -> Option<Vec<u8>> {
        match &self.controller {
            Controller::Hlip(c) => Some(c.plan.encode_to_vec()),
            Controller::Stand(_) => None,
        }
    }

    fn on_state(&mut self, state: &BaseState, key: &str) -> Option<Vec<u8>> {
        let tick = state.header.map(|h| h.tick).unwrap_or(0);
        match self.replay.check(tick) {
            TickAction::Replay(bytes) => return Some(bytes),
            TickAction::Ignore => return None,
            TickAction::Compute => {}
        }
        let t = state.header.map(|h| h.sim_time_s).unwrap_or(0.0);
        let command = self.commands.lock().map(|c| c.at(t)).unwrap_or([0.0; 3]);
        let result = match &mut self.controller {
            Controller::Stand(c) => c.step(state, &mut self.out),
            Controller::Hlip(c) => {
                if tick == 0 {
                    c.reset();
                }
                c.step(state, command, &mut self.out)
            }
        };
        if let Err(e) = result {
            self.rejected += 1;
            tracing::warn!(key, tick, rejected = self.rejected, "rejected estimator state: {e}");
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
    schedule: Vec<ScheduledVelocity>,
    shutdown: watch::Receiver<bool>,
) -> Result<()> {
    let stand = StandController::new(model.clone(), &config.control.stand)?;
    let controller = match controller.as_str() {
        "stand" => Controller::Stand(stand),
        "hlip" => {
            let (kp, kd) = stand.gains();
            Controller::Hlip(Box::new(HlipController::new(model, kp, kd, HlipParams::default())?))
        }
        other => anyhow::bail!("unknown controller {other:?}; known controllers: {}", crate::CONTROLLERS.join(", ")),
    };
    let commands = Arc::new(Mutex::new(CommandSource::new(schedule)));
    let publisher = Arc::new(tick_publisher(&session, &keys.joint_cmd).await?);
    let plan_publisher = session
        .declare_publisher(keys.step_plan.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("declare publisher {}: {e}", keys.step_plan))?;
    let state = Arc::new(Mutex::new(TickState {
        controller,
        commands: commands.clone(),
        out: JointCommand::default(),
        replay: TickReplay::default(),
        rejected: 0,
    }));
    let state_key = keys.estimator_state.clone();
    let cb_publisher = publisher.clone();
    let subscriber = session
        .declare_subscriber(keys.estimator_state.clone())
        .callback(move |sample| {
            let estimate: BaseState = match decode(&sample) {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!(key = %state_key, "rejected estimator state: {e:#}");
                    return;
                }
            };
            let Ok(mut s) = state.lock() else { return };
            let Some(bytes) = s.on_state(&estimate, &state_key) else { return };
            let plan = s.plan();
            drop(s);
            if let Err(e) = cb_publisher.put(bytes).wait() {
                tracing::error!("publish joint command: {e}");
            }
            // After the joint command: the plan is for observers (and the MPC), not on the control path.
            if let Some(plan) = plan
                && let Err(e) = plan_publisher.put(plan).wait()
            {
                tracing::error!("publish step plan: {e}");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.estimator_state))?;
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
    stay_alive_until_shutdown(&session, &keys, "control", shutdown).await?;
    let _ = velocity_sub.undeclare().await;
    let _ = subscriber.undeclare().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_then_live_commands_and_bad_ones_are_refused() {
        let schedule = vec![
            ScheduledVelocity { t_s: 0.0, command: Some(VelocityCommand { vx_m_s: 0.1, ..Default::default() }) },
            ScheduledVelocity { t_s: 2.0, command: Some(VelocityCommand { vx_m_s: 0.3, ..Default::default() }) },
        ];
        let mut c = CommandSource::new(schedule);
        assert_eq!(c.at(1.0)[0], 0.1);
        assert_eq!(c.at(2.5)[0], 0.3);
        assert!(c.offer(&VelocityCommand { vx_m_s: f64::NAN, ..Default::default() }).is_err());
        assert!(c.offer(&VelocityCommand { vy_m_s: 3.0, ..Default::default() }).is_err());
        assert_eq!(c.rejected, 2);
        assert_eq!(c.at(2.5)[0], 0.3, "the last valid command stays in force");
        c.offer(&VelocityCommand { vx_m_s: 0.2, wz_rad_s: 0.1, ..Default::default() }).unwrap();
        assert_eq!(c.at(0.0), [0.2, 0.0, 0.1]);
    }
}
