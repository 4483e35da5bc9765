//! `brace up`: the simulator in real time, every service, the gateway (REST, WebSocket telemetry,
//! the dashboard) and the 3D view, on loopback. Ctrl-C (SIGINT) or SIGTERM stops every process it
//! started.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use brace_core::RobotModel;
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{self, SimStatus};
use brace_core::node::{Role, decode, open_session, wait_alive};

use crate::launcher::{self, Services, SimProcess};

pub struct UpOptions {
    pub port: Option<u16>,
    pub scenario: String,
    pub controller: Option<String>,
    /// Start without the 3D view (viser).
    pub no_viewer: bool,
    /// Services this stack does not start: each runs elsewhere (`brace service NAME`).
    pub external: Vec<String>,
}

pub async fn up(root: PathBuf, config: BraceConfig, config_path: Option<PathBuf>, opts: UpOptions) -> Result<()> {
    let (mut scenario, _) = brace_core::scenario::load(&root, &opts.scenario)?;
    if let Some(c) = opts.controller {
        scenario.controller = c;
    }
    // Signals are caught from the start: a Ctrl-C while the stack comes up stops it cleanly too.
    let mut stop = launcher::StopSignals::new()?;
    let model = Arc::new(RobotModel::from_file(root.join(brace_core::model::DEFAULT_MODEL_PATH))?);
    let keys = Keys::new(&config.robot_id)?;
    let session = open_session(&config.zenoh, Role::Hub)
        .await
        .with_context(|| format!("is another `brace up` already listening on {}?", config.zenoh.endpoint))?;
    let mut services = Services::start(&session, &keys, model, &config, &scenario, true, &opts.external)?;
    if !opts.external.is_empty() {
        eprintln!("brace up: waiting for {} from `brace service` (not started here)", opts.external.join(", "));
    }
    let expected = launcher::health_watch_list(!opts.no_viewer);
    let (gw_stop, gw_stop_rx) = tokio::sync::watch::channel(false);
    let gateway = brace_gateway::Gateway::start(
        &session,
        &keys,
        brace_gateway::Options {
            root: root.clone(),
            config: config.clone(),
            port: opts.port,
            expected_services: expected,
        },
        gw_stop_rx,
    )
    .await?;
    let mut sim =
        Some(SimProcess::spawn(&root, config_path.as_deref(), &keys.robot_id, &config.zenoh.endpoint, false, None)?);
    let mut viewer = if opts.no_viewer {
        None
    } else {
        Some(launcher::spawn_viewer(&root, &keys.robot_id, &config.zenoh.endpoint, config.gateway.viewer_port)?)
    };
    let status_sub = session
        .declare_subscriber(keys.sim_status.clone())
        .await
        .map_err(|e| anyhow::anyhow!("subscribe status: {e}"))?;

    let result: Result<()> = async {
        wait_alive(&session, &keys, &launcher::stack_members_all(), Duration::from_secs(60)).await?;
        let req = msg::ResetRequest { scenario: Some(scenario.clone()), mode: msg::TimingMode::RealTime as i32 };
        launcher::reset(&session, &keys, &req).await?;
        eprintln!("brace up: robot {:?} running scenario {:?} in real time with controller {:?}",
            keys.robot_id, scenario.name, scenario.controller);
        eprintln!("brace up: zenoh endpoint {} (peer mode, loopback; keys under brace/{}/)", config.zenoh.endpoint, keys.robot_id);
        eprintln!("brace up: dashboard {}  (REST under {}api/v1/, OpenAPI at {}api/v1/openapi.json)", gateway.url, gateway.url, gateway.url);
        if viewer.is_some() {
            let (session, keys) = (session.clone(), keys.clone());
            tokio::spawn(async move {
                match viewer_url(&session, &keys).await {
                    Some(url) => eprintln!("brace up: 3D view {url}"),
                    None => eprintln!("brace up: the 3D view has not answered yet; GET /api/v1/health names its URL"),
                }
            });
        }
        eprintln!("brace up: push with  curl -X POST {}api/v1/push -H 'content-type: application/json' -d '{{\"force_world_n\": [0, 60, 0], \"duration_s\": 0.2}}'", gateway.url);
        eprintln!("brace up: Ctrl-C stops everything");
        loop {
            tokio::select! {
                _ = stop.recv() => break,
                s = status_sub.recv_async() => {
                    let Ok(s) = s else { break };
                    if let Ok(st) = decode::<SimStatus>(&s) {
                        let h = st.header.unwrap_or_default();
                        eprintln!("sim t = {:8.1} s  tick {:>8}  deadline misses {:>5}  rejected commands {}",
                            h.sim_time_s, h.tick, st.deadline_misses, st.rejected_commands);
                    }
                }
                status = async { sim.as_mut().unwrap().child.wait().await } => {
                    sim = None;
                    anyhow::bail!("the simulator exited ({status:?})");
                }
                status = async { viewer.as_mut().unwrap().wait().await }, if viewer.is_some() => {
                    viewer = None;
                    eprintln!("brace up: the 3D view exited ({status:?}); the rest keeps running");
                }
            }
            if let Some(name) = services.failed() {
                anyhow::bail!("service {name} stopped");
            }
            if gateway.is_finished() {
                anyhow::bail!("the gateway stopped");
            }
        }
        Ok(())
    }
    .await;
    eprintln!("brace up: stopping");
    if let Some(mut v) = viewer {
        if let Some(pid) = v.id() {
            // SIGTERM lets viser close its server; kill after a grace period.
            let _ = std::process::Command::new("kill").arg("-TERM").arg(pid.to_string()).status();
        }
        if tokio::time::timeout(Duration::from_secs(3), v.wait()).await.is_err() {
            let _ = v.kill().await;
        }
    }
    if let Some(sim) = sim {
        sim.shutdown(&session, &keys, Duration::from_secs(5)).await;
    }
    let _ = gw_stop.send(true);
    let gw = gateway.join().await;
    let stopped = services.stop().await;
    let _ = session.close().await;
    result?;
    gw?;
    stopped
}

/// The 3D view's bound URL, asked on viewer/info (it may take a few seconds to start).
async fn viewer_url(session: &zenoh::Session, keys: &Keys) -> Option<String> {
    for _ in 0..40 {
        if let Ok(replies) = session.get(keys.viewer_info.clone()).timeout(Duration::from_millis(500)).await {
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result()
                    && let Ok(v) = serde_json::from_slice::<serde_json::Value>(&sample.payload().to_bytes())
                    && let Some(url) = v.get("url").and_then(|u| u.as_str())
                {
                    return Some(url.to_string());
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    None
}
