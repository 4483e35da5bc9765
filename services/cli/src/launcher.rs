//! Starting a stack: the simulator as its own Python process, the Rust services as tasks in this
//! process sharing one Zenoh session (their traffic still goes through Zenoh key expressions).

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use brace_core::config::BraceConfig;
use brace_core::graph::{Graph, Needed};
use brace_core::keys::Keys;
use brace_core::msg;
use brace_core::{Controller, RobotModel};
use prost::Message;
use tokio::process::{Child, Command};
use tokio::sync::watch;
use tokio::task::JoinHandle;
use zenoh::Session;

/// The control-loop services the CLI hosts as tasks (services/graph.toml); `brace service NAME`
/// runs one of them (or the gateway) alone.
pub fn control_loop_services() -> Vec<&'static str> {
    Graph::get().control_loop_services()
}

/// The services a lockstep run of `controller` needs (services/graph.toml): stepping only under a
/// controller that steps, mpc only under one that applies its wrenches, perception only under one
/// that braces with the recovery mode on (`braces`: control.recovery.enabled), as only it reads the
/// walls: a loop should not pay for answers nobody reads.
pub fn services_for(controller: Controller, braces: bool) -> Vec<&'static str> {
    let loop_services = control_loop_services();
    Graph::get().lockstep_members(controller, braces).into_iter().filter(|n| loop_services.contains(n)).collect()
}

/// Everything a real-time stack runs: the simulator and every control-loop service.
pub fn stack_members_all() -> Vec<&'static str> {
    Graph::get().control_loop_members()
}

/// A subscriber on `key` whose samples queue (up to `capacity`) for the caller to take in order.
pub type FifoSubscriber = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

pub async fn fifo_subscriber(session: &Session, key: &str, capacity: usize) -> Result<FifoSubscriber> {
    session
        .declare_subscriber(key.to_string())
        .with(zenoh::handlers::FifoChannel::new(capacity))
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {key}: {e}"))
}

/// The processes the gateway's health endpoint reports on: the real-time stack, and the 3D view when
/// it runs.
pub fn health_watch_list(viewer: bool) -> Vec<String> {
    let mut names: Vec<String> = stack_members_all().iter().map(|s| s.to_string()).collect();
    if viewer {
        names.extend(Graph::get().nodes.iter().filter(|n| n.needed == Needed::Viewer).map(|n| n.name.clone()));
    }
    names
}

/// Everything a lockstep run of `controller` runs: the simulator and its services (liveliness token
/// names).
pub fn stack_members(controller: Controller, braces: bool) -> Vec<&'static str> {
    Graph::get().lockstep_members(controller, braces)
}

/// Starts `cmd` as a child that gets SIGTERM when this process dies, however it dies (kill_on_drop
/// covers only orderly exits): a killed `brace up` must not leave a simulator running.
///
/// Linux sends the parent-death signal when the *thread* that forked the child ends, not the
/// process. Tokio ends threads while the process runs: `block_in_place` (zenoh calls it) turns a
/// worker into a blocking-pool thread, and those end after 10 s idle. Forked there, a sweep trial's
/// simulator got SIGTERM 10 s into its run and the trial errored with "no truth or status from the
/// simulator for 120 s". So the fork happens on one thread that lasts as long as the process.
pub fn spawn_tied_to_process(mut cmd: Command) -> std::io::Result<Child> {
    die_with_forking_thread(&mut cmd);
    // The child's reaper belongs to the caller's runtime.
    let runtime = tokio::runtime::Handle::current();
    on_lasting_thread(move || {
        let _entered = runtime.enter();
        cmd.spawn()
    })
}

/// SIGTERM to the child when the thread that forks it ends (see `spawn_tied_to_process`).
fn die_with_forking_thread(cmd: &mut Command) {
    #[cfg(target_os = "linux")]
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
}

type LastingJob = Box<dyn FnOnce() + Send>;

/// Runs `job` on a thread that is started once and never ends, and returns its result (blocking
/// the caller for as long as the job takes: a fork, here).
fn on_lasting_thread<T: Send + 'static>(job: impl FnOnce() -> T + Send + 'static) -> T {
    static JOBS: std::sync::OnceLock<std::sync::mpsc::Sender<LastingJob>> = std::sync::OnceLock::new();
    let jobs = JOBS.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel::<LastingJob>();
        std::thread::Builder::new()
            .name("brace-spawner".into())
            .spawn(move || {
                for job in rx {
                    job();
                }
            })
            .expect("cannot start the thread that forks child processes");
        tx
    });
    let (reply_tx, reply_rx) = std::sync::mpsc::sync_channel(1);
    let job: LastingJob = Box::new(move || {
        let _ = reply_tx.send(job());
    });
    jobs.send(job).expect("the spawner thread never ends");
    reply_rx.recv().expect("the spawner thread answers every job")
}

/// The Python interpreter of the project's environment (BRACE_PYTHON overrides).
pub fn python(root: &Path) -> PathBuf {
    std::env::var_os("BRACE_PYTHON").map(PathBuf::from).unwrap_or_else(|| root.join(".venv/bin/python"))
}

/// A free loopback TCP port (bound and released: another process may take it before it is bound
/// again; `open_private_hub` retries).
pub fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Attempts of `open_private_hub` before it gives up.
const PRIVATE_HUB_ATTEMPTS: usize = 5;

/// Opens the hub of a private stack on a free loopback port, sets `zenoh.endpoint` to it and
/// returns the session and the port. Between `free_port` releasing a port and zenoh binding it,
/// another process (a second sweep beside this one) can take it: a bind that fails with "address
/// already in use" is retried on a fresh port; any other error is returned at once.
/// SIGINT and SIGTERM, caught from its creation on: either one stops a long-running command.
pub struct StopSignals {
    interrupt: tokio::signal::unix::Signal,
    terminate: tokio::signal::unix::Signal,
}

impl StopSignals {
    pub fn new() -> Result<Self> {
        use tokio::signal::unix::{SignalKind, signal};
        Ok(StopSignals { interrupt: signal(SignalKind::interrupt())?, terminate: signal(SignalKind::terminate())? })
    }

    /// Until the next SIGINT or SIGTERM.
    pub async fn recv(&mut self) {
        tokio::select! {
            _ = self.interrupt.recv() => {}
            _ = self.terminate.recv() => {}
        }
    }
}

pub async fn open_private_hub(zenoh: &mut brace_core::config::ZenohConfig) -> Result<(zenoh::Session, u16)> {
    let mut last = None;
    for _ in 0..PRIVATE_HUB_ATTEMPTS {
        let port = free_port()?;
        zenoh.endpoint = format!("tcp/127.0.0.1:{port}");
        match brace_core::node::open_session(zenoh, brace_core::node::Role::Hub).await {
            Ok(session) => return Ok((session, port)),
            Err(e) if is_address_in_use(&e) => {
                tracing::debug!(port, "private hub port taken meanwhile; trying another");
                last = Some(e);
            }
            Err(e) => return Err(e),
        }
    }
    Err(last.expect("at least one attempt").context(format!("no free port after {PRIVATE_HUB_ATTEMPTS} attempts")))
}

fn is_address_in_use(e: &anyhow::Error) -> bool {
    let text = format!("{e:#}");
    text.contains("Address already in use") || text.contains("os error 98")
}

pub struct SimProcess {
    pub child: Child,
}

impl SimProcess {
    /// Starts `python -m brace_sim` connected to `endpoint`; `lockstep_spin_us` overrides the
    /// config's `[sim] lockstep_spin_us`.
    pub fn spawn(
        root: &Path,
        config_path: Option<&Path>,
        robot_id: &str,
        endpoint: &str,
        quiet: bool,
        lockstep_spin_us: Option<f64>,
    ) -> Result<Self> {
        let py = python(root);
        if !py.exists() {
            anyhow::bail!("Python environment missing ({}): run ./scripts/setup.sh", py.display());
        }
        let mut cmd = Command::new(&py);
        cmd.arg("-m").arg("brace_sim").arg("--robot-id").arg(robot_id).arg("--endpoint").arg(endpoint);
        if let Some(c) = config_path {
            cmd.arg("--config").arg(c);
        }
        if let Some(us) = lockstep_spin_us {
            cmd.arg("--lockstep-spin-us").arg(us.to_string());
        }
        cmd.env("PYTHONPATH", root.join("sim"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(if quiet { Stdio::null() } else { Stdio::inherit() })
            .kill_on_drop(true);
        if quiet {
            cmd.env("BRACE_SIM_LOG", "WARNING");
        }
        let child =
            spawn_tied_to_process(cmd).with_context(|| format!("cannot start the simulator with {}", py.display()))?;
        Ok(SimProcess { child })
    }

    /// Asks the simulator to exit, then waits (and kills it after `grace`).
    pub async fn shutdown(mut self, session: &Session, keys: &Keys, grace: Duration) {
        let _ = sim_control(session, keys, msg::sim_control_request::Action::Shutdown).await;
        if tokio::time::timeout(grace, self.child.wait()).await.is_err() {
            let _ = self.child.kill().await;
        }
    }
}

/// The 3D view (`python -m brace_sim.viewer`), a display-only companion of the simulator.
pub fn spawn_viewer(root: &Path, robot_id: &str, endpoint: &str, port: u16) -> Result<Child> {
    let py = python(root);
    let mut cmd = Command::new(&py);
    cmd.args(["-m", "brace_sim.viewer", "--robot-id", robot_id, "--endpoint", endpoint, "--port"])
        .arg(port.to_string())
        .arg("--log-level")
        .arg("WARNING")
        .env("PYTHONPATH", root.join("sim"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .kill_on_drop(true);
    spawn_tied_to_process(cmd).with_context(|| format!("cannot start the 3D view with {}", py.display()))
}

pub async fn sim_control(session: &Session, keys: &Keys, action: msg::sim_control_request::Action) -> Result<()> {
    let req = msg::SimControlRequest { action: action as i32 };
    let replies = session
        .get(keys.sim_control.clone())
        .payload(req.encode_to_vec())
        .timeout(Duration::from_secs(3))
        .await
        .map_err(|e| anyhow::anyhow!("sim/control query: {e}"))?;
    while let Ok(reply) = replies.recv_async().await {
        if reply.result().is_ok() {
            return Ok(());
        }
    }
    anyhow::bail!("the simulator did not answer {}", keys.sim_control)
}

/// Sends a reset and returns the simulator's reply.
pub async fn reset(session: &Session, keys: &Keys, req: &msg::ResetRequest) -> Result<msg::ResetReply> {
    let replies = session
        .get(keys.sim_reset.clone())
        .payload(req.encode_to_vec())
        .timeout(Duration::from_secs(30))
        .await
        .map_err(|e| anyhow::anyhow!("sim/reset query: {e}"))?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            let r: msg::ResetReply = brace_core::node::decode(sample)?;
            if !r.ok {
                anyhow::bail!("the simulator refused the reset: {}", r.error);
            }
            return Ok(r);
        }
    }
    anyhow::bail!("no reply from {} (is the simulator running?)", keys.sim_reset)
}

/// The in-process services and the switch that stops them.
pub struct Services {
    shutdown: watch::Sender<bool>,
    tasks: Vec<(String, JoinHandle<Result<()>>)>,
}

impl Services {
    /// Starts every service on `session` for `scenario` (its controller and command schedule);
    /// `realtime` for a wall-clock stack (`brace up`), else lockstep; but for those named in
    /// `external`, which run elsewhere (`brace service NAME` in a process of its own, to debug,
    /// restart or kill it alone).
    pub fn start(
        session: &Session,
        keys: &Keys,
        model: Arc<RobotModel>,
        config: &BraceConfig,
        scenario: &msg::Scenario,
        realtime: bool,
        external: &[String],
    ) -> Result<Self> {
        let controller = brace_core::scenario::controller(scenario)?;
        let (tx, rx) = watch::channel(false);
        let mut tasks = Vec::new();
        // A real-time stack runs every service: the controller can be switched at run time.
        let braces = config.control.recovery.enabled;
        let names = if realtime { control_loop_services() } else { services_for(controller, braces) };
        if let Some(unknown) = external.iter().find(|e| !names.contains(&e.as_str())) {
            anyhow::bail!("{unknown:?} is not one of the stack's services ({})", names.join(", "));
        }
        for name in names.into_iter().filter(|n| !external.iter().any(|e| e == n)) {
            let handle = spawn_service(
                name,
                session.clone(),
                keys.clone(),
                model.clone(),
                config.clone(),
                StartFor { scenario, controller, realtime },
                rx.clone(),
            );
            tasks.push((name.to_string(), handle));
        }
        Ok(Services { shutdown: tx, tasks })
    }

    /// A service that ended early, with its error.
    pub fn failed(&mut self) -> Option<String> {
        for (name, t) in &self.tasks {
            if t.is_finished() {
                return Some(name.clone());
            }
        }
        None
    }

    pub async fn stop(self) -> Result<()> {
        let _ = self.shutdown.send(true);
        let mut first_error = None;
        for (name, t) in self.tasks {
            match t.await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => first_error = first_error.or(Some(e.context(format!("service {name}")))),
                Err(e) => first_error = first_error.or(Some(anyhow::anyhow!("service {name} panicked: {e}"))),
            }
        }
        first_error.map_or(Ok(()), Err)
    }
}

/// What a service is started for: the scenario (controller, command schedule) and the timing.
pub struct StartFor<'a> {
    /// The command schedule the stepping starts with.
    pub scenario: &'a msg::Scenario,
    /// The controller in force at start.
    pub controller: Controller,
    /// A wall-clock stack (`brace up`), else lockstep.
    pub realtime: bool,
}

pub fn spawn_service(
    name: &str,
    session: Session,
    keys: Keys,
    model: Arc<RobotModel>,
    config: BraceConfig,
    start: StartFor<'_>,
    shutdown: watch::Receiver<bool>,
) -> JoinHandle<Result<()>> {
    let StartFor { scenario, controller, realtime } = start;
    match name {
        "estimator" => tokio::spawn(brace_estimator::node::run(session, keys, model, config.estimator, shutdown)),
        "stepping" => {
            let schedule = scenario.commands.clone();
            let stepping = config.stepping.clone();
            tokio::spawn(brace_stepping::node::run(
                session, keys, model, schedule, stepping, controller, !realtime, shutdown,
            ))
        }
        "mpc" => {
            // In lockstep the solver has no time bound: answers must not depend on the machine's load.
            let lockstep = !realtime;
            let enabled = controller.uses_mpc();
            tokio::spawn(brace_mpc::node::run(session, keys, model, config.mpc.clone(), lockstep, enabled, shutdown))
        }
        "perception" => tokio::spawn(brace_perception::node::run(session, keys, config.perception, shutdown)),
        "control" => {
            tokio::spawn(brace_control::node::run(session, keys, model, config, controller, !realtime, shutdown))
        }
        other => {
            let other = other.to_string();
            tokio::spawn(async move { anyhow::bail!("unknown service {other:?}") })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What `open_private_hub` retries on: zenoh's error for a port another process holds (a
    /// second sweep beside this one took it between `free_port` and the bind).
    #[tokio::test(flavor = "multi_thread")]
    async fn a_hub_on_a_taken_port_fails_as_address_in_use_and_the_private_hub_opens_elsewhere() {
        let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = taken.local_addr().unwrap().port();
        let mut zenoh = BraceConfig::default().zenoh;
        zenoh.endpoint = format!("tcp/127.0.0.1:{port}");
        let err = match brace_core::node::open_session(&zenoh, brace_core::node::Role::Hub).await {
            Ok(_) => panic!("a hub opened on a port another socket listens on"),
            Err(e) => e,
        };
        assert!(is_address_in_use(&err), "not recognised as a taken port: {err:#}");
        assert!(!is_address_in_use(&anyhow::anyhow!("cannot open zenoh session: invalid endpoint")));

        let (session, opened) = open_private_hub(&mut zenoh).await.unwrap();
        assert_ne!(opened, port);
        assert_eq!(zenoh.endpoint, format!("tcp/127.0.0.1:{opened}"));
        session.close().await.unwrap();
    }

    /// What killed sweep trials' simulators: the parent-death signal follows the thread that
    /// forked the child. Forked on a thread that then ends, a child gets SIGTERM; started by
    /// `spawn_tied_to_process` from such a thread, it lives on.
    #[cfg(target_os = "linux")]
    #[tokio::test(flavor = "multi_thread")]
    async fn a_child_outlives_the_thread_that_started_it_where_a_bare_fork_does_not() {
        use std::os::unix::process::ExitStatusExt;
        let start_on_a_passing_thread = |tied: bool| {
            let runtime = tokio::runtime::Handle::current();
            std::thread::spawn(move || {
                let _entered = runtime.enter();
                let mut cmd = Command::new("sleep");
                cmd.arg("30").kill_on_drop(true);
                if tied {
                    spawn_tied_to_process(cmd)
                } else {
                    die_with_forking_thread(&mut cmd);
                    cmd.spawn()
                }
            })
            .join()
            .expect("the starting thread")
            .expect("sleep starts")
        };
        let mut bare = start_on_a_passing_thread(false);
        let mut tied = start_on_a_passing_thread(true);
        let bare_exit = tokio::time::timeout(Duration::from_secs(10), bare.wait())
            .await
            .expect("the bare fork ends with its thread")
            .unwrap();
        assert_eq!(bare_exit.signal(), Some(libc::SIGTERM));
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(tied.try_wait().unwrap().is_none(), "the tied child was ended with its starting thread");
        tied.kill().await.unwrap();
    }
}
