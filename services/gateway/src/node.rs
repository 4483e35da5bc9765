//! The gateway's Zenoh side: subscriptions feed [`Live`], a ticker publishes telemetry frames, and
//! the bus task carries validated requests to the simulator and the services.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use brace_core::graph::key_expr;
use brace_core::keys::Keys;
use brace_core::msg;
use prost::Message;
use tokio::sync::{mpsc, watch};
use zenoh::Session;
use zenoh::sample::SampleKind;

use crate::api::ResetTarget;
use crate::http::{BusReply, BusRequest, Outgoing};
use crate::live::{Inbox, Live, SOURCES};

/// Subscribes to everything the dashboard shows; the returned guards keep the subscriptions. The
/// callbacks only park the newest payload in `inbox`.
pub async fn subscribe(
    session: &Session,
    keys: &Keys,
    live: Arc<Mutex<Live>>,
    inbox: Arc<Mutex<Inbox>>,
    started: Instant,
) -> Result<Vec<Box<dyn std::any::Any + Send>>> {
    let mut guards: Vec<Box<dyn std::any::Any + Send>> = Vec::new();
    for source in SOURCES {
        let (key, _) = key_expr(keys, source).with_context(|| format!("{source} is not in proto/keys.toml"))?;
        let inbox = inbox.clone();
        let sub = session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes().into_owned();
                // Only the truth's arrival is kept (the health's tick age): no clock read for the rest.
                let arrived_s = if source == "sim_truth" { started.elapsed().as_secs_f64() } else { 0.0 };
                if let Ok(mut i) = inbox.lock() {
                    i.park(source, bytes, arrived_s);
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribe {key}: {e}"))?;
        guards.push(Box::new(sub));
    }
    let (live_alive, keys_alive) = (live.clone(), keys.clone());
    let alive = session
        .liveliness()
        .declare_subscriber(keys.alive_all())
        .history(true)
        .callback(move |sample| {
            let Some(name) = keys_alive.service_of_alive_key(sample.key_expr().as_str()) else { return };
            if let Ok(mut l) = live_alive.lock() {
                match sample.kind() {
                    SampleKind::Put => {
                        l.alive.insert(name.to_string());
                    }
                    SampleKind::Delete => {
                        l.alive.remove(name);
                        if name == "viewer" {
                            l.viewer_url = None;
                        }
                    }
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    guards.push(Box::new(alive));
    Ok(guards)
}

/// Builds a telemetry frame every 1 / `rate_hz` s (when a new tick came) into `frames`, for the
/// WebSockets, and publishes each one on gateway/telemetry, for recorders (Zenoh sends it only
/// where a subscriber matches), until `shutdown`.
pub async fn telemetry_ticker(
    live: Arc<Mutex<Live>>,
    inbox: Arc<Mutex<Inbox>>,
    run: brace_core::config::RunConfig,
    rate_hz: f64,
    frames: watch::Sender<Arc<str>>,
    publisher: zenoh::pubsub::Publisher<'static>,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut interval = tokio::time::interval(Duration::from_secs_f64(1.0 / rate_hz));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_tick = None;
    loop {
        tokio::select! {
            _ = interval.tick() => {}
            _ = shutdown.changed() => return,
        }
        let frame = {
            let Ok(mut l) = live.lock() else { return };
            if let Ok(mut i) = inbox.lock() {
                l.absorb(&mut i, &run);
            }
            // No new tick (no run, or the simulator paused): nothing new to send.
            if l.tick().is_none() || l.tick() == last_tick {
                continue;
            }
            last_tick = l.tick();
            l.telemetry_frame().to_string()
        };
        if let Err(e) = publisher.put(frame.clone()).await {
            tracing::warn!("publish a telemetry frame: {e}");
        }
        frames.send_replace(Arc::from(frame));
    }
}

async fn query(session: &Session, key: &str, payload: Vec<u8>, timeout: Duration) -> Result<Vec<u8>, String> {
    let replies = session
        .get(key.to_string())
        .payload(payload)
        .timeout(timeout)
        .await
        .map_err(|e| format!("query {key}: {e}"))?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            return Ok(sample.payload().to_bytes().to_vec());
        }
    }
    Err(format!("no answer on {key} within {:.1} s", timeout.as_secs_f64()))
}

/// Keeps the scene (walls) and the 3D view's URL current: asks the simulator after each new run and
/// the viewer until it answers.
pub async fn refresh_loop(session: Session, keys: Keys, live: Arc<Mutex<Live>>, mut shutdown: watch::Receiver<bool>) {
    let mut interval = tokio::time::interval(Duration::from_millis(250));
    loop {
        tokio::select! {
            _ = interval.tick() => {}
            _ = shutdown.changed() => return,
        }
        let (stale, need_viewer) = match live.lock() {
            Ok(l) => (l.scene_stale || l.scene.is_none(), l.viewer_url.is_none() && l.alive.contains("viewer")),
            Err(_) => return,
        };
        if stale
            && let Ok(bytes) = query(&session, &keys.sim_scene, vec![], Duration::from_secs(2)).await
            && let Ok(scene) = msg::Scenario::decode(bytes.as_slice())
            && let Ok(mut l) = live.lock()
        {
            l.scene = Some(scene);
            l.scene_stale = false;
        }
        if need_viewer
            && let Ok(bytes) = query(&session, &keys.viewer_info, vec![], Duration::from_secs(1)).await
            && let Ok(info) = serde_json::from_slice::<serde_json::Value>(&bytes)
            && let Some(url) = info.get("url").and_then(|u| u.as_str())
            && let Ok(mut l) = live.lock()
        {
            l.viewer_url = Some(url.to_string());
        }
    }
}

/// Carries validated requests onto the network, one at a time, until the channel closes.
pub async fn bus_loop(
    session: Session,
    keys: Keys,
    root: std::path::PathBuf,
    live: Arc<Mutex<Live>>,
    mut requests: mpsc::Receiver<BusRequest>,
) {
    while let Some(BusRequest { outgoing, reply }) = requests.recv().await {
        let result = carry(&session, &keys, &root, &live, outgoing).await;
        if let Err(e) = &result {
            tracing::warn!("gateway request failed: {e}");
        }
        let _ = reply.send(result);
    }
}

async fn put(session: &Session, key: &str, bytes: Vec<u8>) -> Result<BusReply, String> {
    session.put(key.to_string(), bytes).await.map_err(|e| format!("publish {key}: {e}"))?;
    Ok(BusReply::Sent)
}

async fn carry(
    session: &Session,
    keys: &Keys,
    root: &std::path::Path,
    live: &Arc<Mutex<Live>>,
    outgoing: Outgoing,
) -> Result<BusReply, String> {
    match outgoing {
        Outgoing::Push(p) => {
            let bytes = query(session, &keys.sim_push, p.encode_to_vec(), Duration::from_secs(3)).await?;
            let r = msg::PushReply::decode(bytes.as_slice()).map_err(|e| format!("bad push reply: {e}"))?;
            tracing::info!(id = %p.id, ok = r.ok, tick = r.start_tick, "push");
            Ok(BusReply::Pushed(r))
        }
        Outgoing::Velocity(v) => put(session, &keys.cmd_velocity, v.encode_to_vec()).await,
        Outgoing::Controller(name) => {
            let sent =
                put(session, &keys.cmd_controller, msg::ControllerCommand { name: name.clone() }.encode_to_vec())
                    .await?;
            if let Ok(mut l) = live.lock() {
                l.on_controller_commanded(&name);
            }
            Ok(sent)
        }
        Outgoing::Reset(target, controller) => {
            let mut scenario = match target {
                ResetTarget::Scenario(name) => brace_core::scenario::load(root, &name).map_err(|e| e.to_string())?.0,
                ResetTarget::Walls(walls) => msg::Scenario {
                    name: "custom".into(),
                    duration_s: brace_core::scenario::limits::MAX_DURATION_S,
                    seed: 1,
                    walls,
                    ..Default::default()
                },
            };
            // The controller in force (or just switched to) stays unless the request names one.
            let in_force = live.lock().ok().and_then(|l| l.controller_to_keep());
            if let Some(c) = controller.or(in_force) {
                scenario.controller = c;
            }
            let req = msg::ResetRequest { scenario: Some(scenario.clone()), mode: msg::TimingMode::RealTime as i32 };
            let bytes = query(session, &keys.sim_reset, req.encode_to_vec(), Duration::from_secs(30)).await?;
            let r = msg::ResetReply::decode(bytes.as_slice()).map_err(|e| format!("bad reset reply: {e}"))?;
            if !r.ok {
                return Err(format!("the simulator refused the reset: {}", r.error));
            }
            put(
                session,
                &keys.cmd_controller,
                msg::ControllerCommand { name: scenario.controller.clone() }.encode_to_vec(),
            )
            .await?;
            if let Ok(mut l) = live.lock() {
                l.on_controller_commanded(&scenario.controller);
                l.scene = Some(scenario.clone());
                l.scene_stale = false;
            }
            Ok(BusReply::Reset(scenario))
        }
    }
}
