//! `brace up`: the simulator in real time and every service, on loopback. Ctrl-C (SIGINT) or SIGTERM
//! stops every process it started. The gateway and dashboard (issue 5) are not part of the stack yet.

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

pub async fn up(
    root: PathBuf,
    config: BraceConfig,
    config_path: Option<PathBuf>,
    port: u16,
    scenario_name: &str,
    controller: Option<String>,
) -> Result<()> {
    let (mut scenario, _) = brace_core::scenario::load(&root, scenario_name)?;
    if let Some(c) = controller {
        scenario.controller = c;
    }
    let model = Arc::new(RobotModel::from_file(root.join(brace_core::model::DEFAULT_MODEL_PATH))?);
    let keys = Keys::new(&config.robot_id)?;
    let session = open_session(&config.zenoh, Role::Hub)
        .await
        .with_context(|| format!("is another `brace up` already listening on {}?", config.zenoh.endpoint))?;
    let mut services = Services::start(&session, &keys, model, &config, &scenario, true);
    let mut sim =
        Some(SimProcess::spawn(&root, config_path.as_deref(), &keys.robot_id, &config.zenoh.endpoint, false)?);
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
        eprintln!("brace up: gateway and dashboard on http://127.0.0.1:{port}/ are not built yet (issue 5); push with the cmd/push key");
        eprintln!("brace up: Ctrl-C stops everything");
        let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        loop {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => break,
                _ = sigterm.recv() => break,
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
            }
            if let Some(name) = services.failed() {
                anyhow::bail!("service {name} stopped");
            }
        }
        Ok(())
    }
    .await;
    eprintln!("brace up: stopping");
    if let Some(sim) = sim {
        sim.shutdown(&session, &keys, Duration::from_secs(5)).await;
    }
    let stopped = services.stop().await;
    let _ = session.close().await;
    result?;
    stopped
}
