//! The control service's Zenoh node: sim/sensors in, control/joint_cmd out, one answer per tick
//! (lockstep answers tick k from tick k's sensors). The answer is computed and published inside the
//! subscriber's callback: no queue and no task hop on the control path, which halves the round trip.
//! A tick seen again (the simulator re-sends while waiting) gets the same answer again; an older tick
//! is ignored; a bad frame gets no answer (in lockstep the simulator then reports the silence).

use std::sync::{Arc, Mutex};

use anyhow::Result;
use brace_core::RobotModel;
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{JointCommand, SensorFrame};
use brace_core::node::{decode, tick_publisher};
use prost::Message;
use tokio::sync::watch;
use zenoh::pubsub::Publisher;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

use crate::StandController;

/// What the callback owns between ticks.
struct TickState {
    core: StandController,
    out: JointCommand,
    last: Option<(u64, Vec<u8>)>,
    rejected: u64,
}

impl TickState {
    /// Handles one sensor frame; returns the payload to publish, if any.
    fn on_sample(&mut self, sample: &Sample, key: &str) -> Option<Vec<u8>> {
        let frame: SensorFrame = match decode(sample) {
            Ok(f) => f,
            Err(e) => {
                self.rejected += 1;
                tracing::warn!(key, rejected = self.rejected, "rejected sensor frame: {e:#}");
                return None;
            }
        };
        let tick = frame.header.map(|h| h.tick).unwrap_or(0);
        if let Some((last_tick, bytes)) = &self.last {
            if tick == *last_tick {
                return Some(bytes.clone());
            }
            if tick < *last_tick && tick != 0 {
                return None;
            }
        }
        if let Err(e) = self.core.step(&frame, &mut self.out) {
            self.rejected += 1;
            tracing::warn!(key, tick, rejected = self.rejected, "rejected sensor frame: {e}");
            return None;
        }
        let bytes = self.out.encode_to_vec();
        self.last = Some((tick, bytes.clone()));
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
    mut shutdown: watch::Receiver<bool>,
) -> Result<()> {
    if !crate::CONTROLLERS.contains(&controller.as_str()) {
        anyhow::bail!("unknown controller {controller:?}; known controllers: {}", crate::CONTROLLERS.join(", "));
    }
    let core = StandController::new(model, &config.control.stand)?;
    let publisher: Arc<Publisher<'static>> = Arc::new(tick_publisher(&session, &keys.joint_cmd).await?);
    let state = Arc::new(Mutex::new(TickState { core, out: JointCommand::default(), last: None, rejected: 0 }));
    let sensors_key = keys.sim_sensors.clone();
    let cb_publisher = publisher.clone();
    let subscriber = session
        .declare_subscriber(keys.sim_sensors.clone())
        .callback(move |sample| {
            let Some(bytes) = state.lock().map(|mut s| s.on_sample(&sample, &sensors_key)).unwrap_or(None) else {
                return;
            };
            if let Err(e) = cb_publisher.put(bytes).wait() {
                tracing::error!("publish joint command: {e}");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.sim_sensors))?;
    let token = session
        .liveliness()
        .declare_token(keys.alive("control"))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    while !*shutdown.borrow() {
        if shutdown.changed().await.is_err() {
            break;
        }
    }
    let _ = token.undeclare().await;
    let _ = subscriber.undeclare().await;
    Ok(())
}
