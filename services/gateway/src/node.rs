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
    arrivals: mpsc::UnboundedSender<String>,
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
                        let _ = arrivals.send(name.to_string());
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

/// A service that comes up (a restart, say) starts afresh, so the gateway tells it what is in force:
/// each arriving service that reads cmd/controller gets the controller in force (none before the
/// first reset or switch); a simulator that comes up idle while a scene was running (a restart: a
/// router coming back leaves a running simulator running) is reset to that scene with that
/// controller, and a velocity command sent since the last reset is sent again, so the nodes start a
/// new run with it and the robot walks again. Until the channel closes.
pub async fn restore_arrivals(
    session: Session,
    keys: Keys,
    live: Arc<Mutex<Live>>,
    bus: mpsc::Sender<BusRequest>,
    mut arrivals: mpsc::UnboundedReceiver<String>,
) {
    while let Some(name) = arrivals.recv().await {
        if name == "sim" {
            let bus = bus.clone();
            let live = live.clone();
            tokio::spawn(async move { restore_simulator(&live, &bus).await });
            continue;
        }
        let reads =
            brace_core::graph::Graph::get().node(&name).is_some_and(|n| n.reads.iter().any(|r| r == "cmd_controller"));
        let in_force = live.lock().ok().and_then(|l| l.controller_to_keep());
        let (true, Some(controller)) = (reads, in_force) else { continue };
        let bytes = msg::ControllerCommand { name: controller.clone() }.encode_to_vec();
        match put(&session, &keys.cmd_controller, bytes).await {
            Ok(_) => tracing::info!("{name} came up: told it the controller in force, {controller}"),
            Err(e) => tracing::warn!("{name} came up, and the controller could not be sent: {e}"),
        }
    }
}

/// How long a simulator that came up must stay silent (no truth) to be taken for an idle one.
const SIM_IDLE_AFTER: Duration = Duration::from_millis(1500);

/// See [`restore_arrivals`]: the simulator came up.
async fn restore_simulator(live: &Arc<Mutex<Live>>, bus: &mpsc::Sender<BusRequest>) {
    let tick_before = live.lock().ok().and_then(|l| l.tick());
    tokio::time::sleep(SIM_IDLE_AFTER).await;
    let (scene, velocity) = {
        let Ok(l) = live.lock() else { return };
        // A restarted simulator says nothing while idle, so its last status is the one it sent
        // running; one that finished its run said so, and is left alone.
        let was_running = l.status.as_ref().is_some_and(|s| s.state == msg::SimState::Running as i32);
        if l.tick() != tick_before || !was_running {
            return; // it runs (no restart, or someone reset it meanwhile), or it had finished
        }
        let Some(scene) = l.scene.clone() else { return };
        (scene, l.velocity_commanded)
    };
    let ask = |outgoing| async {
        let (reply, answer) = tokio::sync::oneshot::channel();
        bus.send(BusRequest { outgoing, reply }).await.map_err(|e| e.to_string())?;
        answer.await.map_err(|e| e.to_string())?
    };
    let name = scene.name.clone();
    match ask(Outgoing::Reset(ResetTarget::Scene(scene), None)).await {
        Ok(_) => tracing::info!("the simulator came up idle: reset to the scene in force ({name})"),
        Err(e) => {
            tracing::warn!("the simulator came up idle, and the reset to {name} failed: {e}");
            return;
        }
    }
    if let Some(v) = velocity
        && let Err(e) = ask(Outgoing::Velocity(v)).await
    {
        tracing::warn!("the velocity command could not be sent again: {e}");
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
        Outgoing::Velocity(v) => {
            let sent = put(session, &keys.cmd_velocity, v.encode_to_vec()).await?;
            if let Ok(mut l) = live.lock() {
                l.velocity_commanded = Some(v);
            }
            Ok(sent)
        }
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
                ResetTarget::Scene(scene) => scene,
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
                l.velocity_commanded = None;
            }
            Ok(BusReply::Reset(scenario))
        }
    }
}
