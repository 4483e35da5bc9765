//! The control service's Zenoh node: sim/sensors in, control/joint_cmd out, one answer per tick
//! (lockstep answers tick k from tick k's sensors). A tick seen again (the simulator re-sends while
//! waiting) gets the same answer again; an older tick is ignored.

use std::sync::Arc;

use anyhow::Result;
use brace_core::RobotModel;
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{JointCommand, SensorFrame};
use brace_core::node::{decode, tick_publisher};
use prost::Message;
use tokio::sync::watch;
use zenoh::Session;

use crate::StandController;

/// Runs the control service until `shutdown` turns true or the session closes.
pub async fn run(
    session: Session,
    keys: Keys,
    model: Arc<RobotModel>,
    config: BraceConfig,
    controller: String,
    mut shutdown: watch::Receiver<bool>,
) -> Result<()> {
    if !crate::CONTROLLERS.contains(&controller.as_str()) {
        anyhow::bail!(
            "unknown controller {controller:?}; known controllers: {}",
            crate::CONTROLLERS.join(", ")
        );
    }
    let mut core = StandController::new(model, &config.control.stand)?;
    let subscriber = session
        .declare_subscriber(keys.sim_sensors.clone())
        .with(zenoh::handlers::FifoChannel::new(1024))
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.sim_sensors))?;
    let publisher = tick_publisher(&session, &keys.joint_cmd).await?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive("control"))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    let mut out = JointCommand::default();
    let mut last: Option<(u64, Vec<u8>)> = None;
    let mut errors = 0u64;
    loop {
        let sample = tokio::select! {
            s = subscriber.recv_async() => match s { Ok(s) => s, Err(_) => break },
            _ = shutdown.changed() => break,
        };
        let frame: SensorFrame = match decode(&sample) {
            Ok(f) => f,
            Err(e) => {
                errors += 1;
                tracing::warn!(key = %keys.sim_sensors, errors, "rejected sensor frame: {e:#}");
                continue;
            }
        };
        let tick = frame.header.map(|h| h.tick).unwrap_or(0);
        if let Some((last_tick, bytes)) = &last {
            if tick == *last_tick {
                publisher
                    .put(bytes.clone())
                    .await
                    .map_err(|e| anyhow::anyhow!("put: {e}"))?;
                continue;
            }
            if tick < *last_tick && tick != 0 {
                continue;
            }
        }
        if let Err(e) = core.step(&frame, &mut out) {
            // No command rather than a wrong one: in lockstep the simulator reports the silence.
            errors += 1;
            tracing::warn!(key = %keys.sim_sensors, tick, errors, "rejected sensor frame: {e}");
            continue;
        }
        let bytes = out.encode_to_vec();
        publisher
            .put(bytes.clone())
            .await
            .map_err(|e| anyhow::anyhow!("put: {e}"))?;
        last = Some((tick, bytes));
    }
    Ok(())
}
