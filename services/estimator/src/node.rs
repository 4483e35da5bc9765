//! The estimator's Zenoh node: sim/sensors in, estimator/state out, in the subscriber's callback
//! (tick k from tick k's sensors). A re-sent tick gets the same answer; a tick 0 after a later one is
//! a new run and resets the filter.

use std::sync::{Arc, Mutex};

use anyhow::Result;
use brace_core::RobotModel;
use brace_core::keys::Keys;
use brace_core::msg::{BaseState, SensorFrame};
use brace_core::node::{TickAction, TickReplay, decode, stay_alive_until_shutdown, tick_publisher};
use prost::Message;
use tokio::sync::watch;
use zenoh::{Session, Wait};

use crate::Estimator;

struct TickState {
    core: Estimator,
    out: BaseState,
    replay: TickReplay,
    rejected: u64,
}

pub async fn run(
    session: Session,
    keys: Keys,
    model: Arc<RobotModel>,
    config: brace_core::config::EstimatorConfig,
    shutdown: watch::Receiver<bool>,
) -> Result<()> {
    let core = Estimator::new(model, config)?;
    let publisher = Arc::new(tick_publisher(&session, &keys.estimator_state).await?);
    let state =
        Arc::new(Mutex::new(TickState { core, out: BaseState::default(), replay: TickReplay::default(), rejected: 0 }));
    let key = keys.sim_sensors.clone();
    let cb_publisher = publisher.clone();
    let subscriber = session
        .declare_subscriber(keys.sim_sensors.clone())
        .callback(move |sample| {
            let Ok(mut s) = state.lock() else { return };
            let frame: SensorFrame = match decode(&sample) {
                Ok(f) => f,
                Err(e) => {
                    s.rejected += 1;
                    tracing::warn!(key = %key, rejected = s.rejected, "rejected sensor frame: {e:#}");
                    return;
                }
            };
            let tick = frame.header.map(|h| h.tick).unwrap_or(0);
            let bytes = match s.replay.check(tick) {
                TickAction::Replay(bytes) => bytes,
                TickAction::Ignore => return,
                TickAction::Compute => {
                    if tick == 0 {
                        s.core.reset();
                    }
                    let TickState { core, out, .. } = &mut *s;
                    if let Err(e) = core.step(&frame, out) {
                        s.rejected += 1;
                        tracing::warn!(key = %key, tick, rejected = s.rejected, "rejected sensor frame: {e}");
                        return;
                    }
                    let bytes = s.out.encode_to_vec();
                    s.replay.store(tick, &bytes);
                    bytes
                }
            };
            drop(s);
            brace_core::node::hold_answer();
            if let Err(e) = cb_publisher.put(bytes).wait() {
                tracing::error!("publish estimator state: {e}");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.sim_sensors))?;
    stay_alive_until_shutdown(&session, &keys, "estimator", shutdown).await?;
    let _ = subscriber.undeclare().await;
    Ok(())
}
