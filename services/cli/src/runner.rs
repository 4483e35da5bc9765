//! `brace run`: one lockstep run of a scenario on its own private stack (its own loopback port and
//! robot id), evaluated from ground truth, summarised as JSON.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use brace_core::RobotModel;
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{self, BaseState, GroundTruth, SimState, SimStatus};
use brace_core::node::{declare_message_keys, decode, tick_of, wait_alive};
use serde::Serialize;

use crate::evaluate::{EstimateErrors, Evaluator, Failure};
use crate::launcher::{self, Services, SimProcess};

#[derive(Debug, Serialize)]
pub struct RunSummary {
    pub scenario: String,
    pub controller: String,
    pub seed: u64,
    pub duration_s: f64,
    pub ticks: u64,
    pub control_rate_hz: f64,
    pub fell: bool,
    pub failure: Option<Failure>,
    pub t_fail_s: Option<f64>,
    pub rtf: f64,
    /// Wall time of the run itself, from the reset to the last tick, s.
    pub wall_s: f64,
    /// Wall time before it (the model read, the services and the simulator started, every member
    /// alive) and after it (the simulator and services stopped, the session closed), s.
    pub startup_s: f64,
    pub teardown_s: f64,
    pub max_abs_roll_rad: f64,
    pub max_abs_pitch_rad: f64,
    pub max_com_drop_m: f64,
    pub roll_rate_min_rad_s: f64,
    pub roll_rate_max_rad_s: f64,
    /// The roll-rate band after `[run] tracking_settle_s` (null for a shorter run), rad/s.
    pub roll_rate_settled_min_rad_s: Option<f64>,
    pub roll_rate_settled_max_rad_s: Option<f64>,
    pub vx_rmse_m_s: Option<f64>,
    pub vy_rmse_m_s: Option<f64>,
    pub wz_rmse_rad_s: Option<f64>,
    pub hand_contact_s: f64,
    pub max_push_force_n: f64,
    /// Estimator accuracy against truth over the run: CoM velocity error (vector norm) and the RMS of
    /// the roll and pitch errors.
    pub estimator_com_velocity_rmse_m_s: Option<f64>,
    pub estimator_roll_pitch_rmse_rad: Option<f64>,
    pub rejected_commands: u64,
    /// MPC answers of the run (controllers that use the MPC; null otherwise): solves, failed solves
    /// (answered with the HLIP stance law), and build + solve time percentiles.
    pub mpc_solves: Option<u64>,
    pub mpc_failed_solves: Option<u64>,
    pub mpc_solve_p50_us: Option<f64>,
    pub mpc_solve_p99_us: Option<f64>,
    /// Largest deviation of the MPC's predicted CoM velocity and angular velocity from the reference
    /// after the first second (push detection compares them with its thresholds).
    pub mpc_max_velocity_deviation_m_s: Option<f64>,
    pub mpc_max_angular_velocity_deviation_rad_s: Option<f64>,
    /// The same for what push detection compares: horizontal CoM velocity and tilt (roll, pitch) rates.
    pub mpc_max_horizontal_velocity_deviation_m_s: Option<f64>,
    pub mpc_max_tilt_rate_deviation_rad_s: Option<f64>,
    /// Recovery mode (srb-mpc-hlip): recoveries that reached a brace, and the largest hand contact
    /// force the robot's own sensors measured, N.
    pub recoveries: u64,
    /// Pushes detected with a wall in reach: reaches started (a hand raised), this run.
    pub recovery_reaches: u64,
    /// Pushes detected with no wall in reach, met by stepping alone (no hand), this run.
    pub recovery_steps_without_wall: u64,
    /// The recovery mode's state at the run's last tick (walking, reaching, bracing, releasing,
    /// stepping);
    /// null without the recovery mode.
    pub recovery_mode_at_end: Option<String>,
    pub max_hand_force_n: f64,
    pub rtt_p50_us: f64,
    pub rtt_p99_us: f64,
    pub rtt_max_us: f64,
    pub trajectory_sha256: String,
    /// With `--record F.mcap`: the recording's path, messages and messages per topic.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording: Option<crate::recording::RecordingStats>,
}

pub struct RunOptions {
    pub root: PathBuf,
    pub config: BraceConfig,
    pub config_path: Option<PathBuf>,
    pub scenario: msg::Scenario,
    pub quiet_sim: bool,
    /// Write every truth sample as CSV here (t, CoM, CoM velocity, roll, pitch, yaw, push force).
    pub truth_csv: Option<PathBuf>,
    /// Record the run here: a path ending in `.mcap` gets every message on every key (an MCAP
    /// file, see [`crate::recording`]); any other, each tick's estimate, step plan, MPC answer,
    /// recovery state and joint command (length-delimited `RecordedTick` messages).
    pub record: Option<PathBuf>,
    /// The key expressions an MCAP recording holds (see [`crate::recording::record_exprs`]; empty:
    /// every key).
    pub record_keys: Vec<String>,
    /// Overrides the simulator's `[sim] lockstep_spin_us` (see [`crate::sweep::lockstep_spin_us`]).
    pub sim_lockstep_spin_us: Option<f64>,
}

/// Reads a file written by `brace run --record F.rec` (refusing an MCAP recording, which is
/// `crate::recording`'s).
pub fn read_recording(path: &std::path::Path) -> Result<Vec<msg::RecordedTick>> {
    use prost::Message;
    anyhow::ensure!(
        !crate::recording::is_mcap(path),
        "{}: an MCAP recording; this reads the per-tick recording that `brace run --record F.rec` \
         writes (any path not ending in .mcap)",
        path.display()
    );
    let bytes = std::fs::read(path).with_context(|| format!("read {}", path.display()))?;
    let mut buf = bytes.as_slice();
    let mut ticks = Vec::new();
    while !buf.is_empty() {
        ticks.push(
            msg::RecordedTick::decode_length_delimited(&mut buf)
                .with_context(|| format!("decode {}", path.display()))?,
        );
    }
    Ok(ticks)
}

/// Estimates and plans of a run, paired by tick when written.
#[derive(Default)]
struct Recorder {
    states: Vec<BaseState>,
    plans: std::collections::HashMap<u64, msg::StepPlan>,
    mpc: std::collections::HashMap<u64, msg::MpcSolution>,
    recovery: std::collections::HashMap<u64, msg::RecoveryState>,
    commands: std::collections::HashMap<u64, msg::JointCommand>,
}

impl Recorder {
    fn write(self, path: &std::path::Path) -> Result<()> {
        use prost::Message;
        let mut out = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for state in self.states {
            let tick = tick_of(state.header);
            if !seen.insert(tick) {
                continue; // a re-sent tick
            }
            let plan = self.plans.get(&tick).cloned();
            let (mpc, recovery) = (self.mpc.get(&tick).cloned(), self.recovery.get(&tick).cloned());
            let command = self.commands.get(&tick).cloned();
            msg::RecordedTick { state: Some(state), plan, mpc, recovery, command }.encode_length_delimited(&mut out)?;
        }
        std::fs::write(path, out).with_context(|| format!("write {}", path.display()))
    }
}

/// Runs one scenario in lockstep and evaluates it.
pub async fn run(opts: RunOptions) -> Result<RunSummary> {
    let RunOptions {
        root,
        mut config,
        config_path,
        scenario,
        quiet_sim,
        truth_csv,
        record,
        record_keys,
        sim_lockstep_spin_us,
    } = opts;
    let entered = Instant::now();
    let model = Arc::new(RobotModel::from_file(root.join(brace_core::model::DEFAULT_MODEL_PATH))?);
    let (session, port) = launcher::open_private_hub(&mut config.zenoh).await?;
    // A private robot id as well: two runs side by side share no key even if their networks met.
    let robot_id = format!("{}-run{}-{port}", config.robot_id, std::process::id());
    let keys = Keys::new(&robot_id)?;
    let _declared_keys = declare_message_keys(&session, &keys).await?;
    let (mcap, record) = match record {
        Some(path) if crate::recording::is_mcap(&path) => {
            let exprs = crate::recording::record_exprs(&robot_id, &record_keys);
            let source = "brace run (lockstep)";
            let recorder = crate::recording::Recorder::start(&session, &keys, &exprs, &path, source, &config).await?;
            (Some(recorder), None)
        }
        other => (None, other),
    };
    let truth_sub = launcher::fifo_subscriber(&session, &keys.sim_truth, 1 << 16).await?;
    let estimate_sub = launcher::fifo_subscriber(&session, &keys.estimator_state, 1 << 16).await?;
    let status_sub = launcher::fifo_subscriber(&session, &keys.sim_status, 1024).await?;
    let (plan_sub, command_sub) = match &record {
        Some(_) => (
            Some(launcher::fifo_subscriber(&session, &keys.step_plan, 1 << 16).await?),
            Some(launcher::fifo_subscriber(&session, &keys.joint_cmd, 1 << 16).await?),
        ),
        None => (None, None),
    };
    let mut recorder = record.as_ref().map(|_| Recorder::default());
    // The MPC's answers and the recovery state exist only under a controller that uses the MPC.
    let controller = brace_core::scenario::controller(&scenario)?;
    let (mpc_sub, recovery_sub) = match controller.uses_mpc() {
        true => (
            Some(launcher::fifo_subscriber(&session, &keys.mpc_solution, 1 << 16).await?),
            Some(launcher::fifo_subscriber(&session, &keys.control_recovery, 1 << 16).await?),
        ),
        false => (None, None),
    };
    let mut services = Services::start(&session, &keys, model, &config, &scenario, false, &[])?;
    let mut sim = SimProcess::spawn(
        &root,
        config_path.as_deref(),
        &robot_id,
        &config.zenoh.endpoint,
        quiet_sim,
        sim_lockstep_spin_us,
    )?;
    let mut csv = match &truth_csv {
        Some(p) => Some(TruthCsv::create(p)?),
        None => None,
    };
    let feeds = Feeds {
        sim: &mut sim.child,
        truth: &truth_sub,
        status: &status_sub,
        estimate: &estimate_sub,
        plan: plan_sub.as_ref(),
        command: command_sub.as_ref(),
        mpc: mpc_sub.as_ref(),
        recovery: recovery_sub.as_ref(),
    };
    let outputs = Outputs { csv: csv.as_mut(), recorder: recorder.as_mut() };
    let result = drive(&session, &keys, &config, scenario, feeds, &mut services, outputs).await;
    let finished = Instant::now();
    if let (Some(r), Some(path)) = (recorder, &record) {
        r.write(path)?;
    }
    if let Some(c) = csv {
        c.finish()?;
    }
    sim.shutdown(&session, &keys, Duration::from_secs(5)).await;
    let stopped = services.stop().await;
    let recording = match mcap {
        Some(recorder) => Some(recorder.stop().await?),
        None => None,
    };
    let _ = session.close().await;
    let mut summary = result?;
    stopped?;
    summary.recording = recording;
    summary.startup_s = (finished.duration_since(entered).as_secs_f64() - summary.wall_s).max(0.0);
    summary.teardown_s = finished.elapsed().as_secs_f64();
    Ok(summary)
}

/// A private lockstep stack kept from one run to the next (a sweep job's): the hub session, the
/// simulator's process and the runner's subscriptions stay, while each run starts its services
/// afresh (new cores: no state carried over) and resets the simulator to its scenario, which
/// rebuilds the scene, the physics and the sensor noise's generator from the scenario's seed. A
/// run on a warm stack computes what a run on a new one does (the same trajectory hash); it only
/// skips the simulator's start-up (Python, MuJoCo, its session) and shutdown.
pub struct WarmStack {
    config: BraceConfig,
    model: Arc<RobotModel>,
    session: zenoh::Session,
    keys: Keys,
    sim: SimProcess,
    subs: RunSubscriptions,
    /// Held for the session's life, so the runs' publishers never declare or undeclare a key's id.
    _declared_keys: Vec<zenoh::key_expr::KeyExpr<'static>>,
}

/// What the runner listens to on a warm stack (no recording, no truth CSV).
struct RunSubscriptions {
    truth: SampleSubscriber,
    estimate: SampleSubscriber,
    status: SampleSubscriber,
    mpc: Option<SampleSubscriber>,
    recovery: Option<SampleSubscriber>,
}

impl RunSubscriptions {
    /// Drops whatever is queued: a finished run's last messages are not the next one's.
    fn drain(&self) {
        let queues =
            [Some(&self.truth), Some(&self.estimate), Some(&self.status), self.mpc.as_ref(), self.recovery.as_ref()];
        for sub in queues.into_iter().flatten() {
            while let Ok(Some(_)) = sub.try_recv() {}
        }
    }
}

impl WarmStack {
    /// Opens the session, subscribes and starts the simulator; `uses_mpc` for the controller every
    /// run of this stack will use (an MPC controller's answers and recovery states are tallied).
    pub async fn start(
        root: &std::path::Path,
        mut config: BraceConfig,
        config_path: Option<&std::path::Path>,
        uses_mpc: bool,
        quiet_sim: bool,
        sim_lockstep_spin_us: Option<f64>,
    ) -> Result<WarmStack> {
        let model = Arc::new(RobotModel::from_file(root.join(brace_core::model::DEFAULT_MODEL_PATH))?);
        let (session, port) = launcher::open_private_hub(&mut config.zenoh).await?;
        let robot_id = format!("{}-run{}-{port}", config.robot_id, std::process::id());
        let keys = Keys::new(&robot_id)?;
        let declared_keys = declare_message_keys(&session, &keys).await?;
        let sub = |key: String, capacity: usize| {
            let session = session.clone();
            async move { launcher::fifo_subscriber(&session, &key, capacity).await }
        };
        let subs = RunSubscriptions {
            truth: sub(keys.sim_truth.clone(), 1 << 16).await?,
            estimate: sub(keys.estimator_state.clone(), 1 << 16).await?,
            status: sub(keys.sim_status.clone(), 1024).await?,
            mpc: if uses_mpc { Some(sub(keys.mpc_solution.clone(), 1 << 16).await?) } else { None },
            recovery: if uses_mpc { Some(sub(keys.control_recovery.clone(), 1 << 16).await?) } else { None },
        };
        let endpoint = config.zenoh.endpoint.clone();
        let sim = SimProcess::spawn(root, config_path, &robot_id, &endpoint, quiet_sim, sim_lockstep_spin_us)?;
        Ok(WarmStack { config, model, session, keys, sim, subs, _declared_keys: declared_keys })
    }

    /// One lockstep run of `scenario` (its controller must be the one the stack was started for).
    pub async fn run(&mut self, scenario: msg::Scenario) -> Result<RunSummary> {
        let entered = Instant::now();
        anyhow::ensure!(
            brace_core::scenario::controller(&scenario)?.uses_mpc() == self.subs.mpc.is_some(),
            "a warm stack runs one kind of controller"
        );
        self.subs.drain();
        let mut services =
            Services::start(&self.session, &self.keys, self.model.clone(), &self.config, &scenario, false, &[])?;
        let feeds = Feeds {
            sim: &mut self.sim.child,
            truth: &self.subs.truth,
            status: &self.subs.status,
            estimate: &self.subs.estimate,
            plan: None,
            command: None,
            mpc: self.subs.mpc.as_ref(),
            recovery: self.subs.recovery.as_ref(),
        };
        let outputs = Outputs { csv: None, recorder: None };
        let result = drive(&self.session, &self.keys, &self.config, scenario, feeds, &mut services, outputs).await;
        let finished = Instant::now();
        let stopped = services.stop().await;
        let mut summary = result?;
        stopped?;
        summary.startup_s = (finished.duration_since(entered).as_secs_f64() - summary.wall_s).max(0.0);
        summary.teardown_s = finished.elapsed().as_secs_f64();
        Ok(summary)
    }

    /// Stops the simulator and closes the session.
    pub async fn close(self) {
        self.sim.shutdown(&self.session, &self.keys, Duration::from_secs(5)).await;
        let _ = self.session.close().await;
    }
}

/// `slot` becomes the larger of itself and `v` (None counts as 0).
fn raise(slot: &mut Option<f64>, v: f64) {
    *slot = Some(slot.unwrap_or(0.0).max(v));
}

fn percentile(values: &mut [f64], p: f64) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    crate::stats::percentile(values, p)
}

/// What a run writes besides its summary.
struct Outputs<'a> {
    csv: Option<&'a mut TruthCsv>,
    recorder: Option<&'a mut Recorder>,
}

type SampleSubscriber = launcher::FifoSubscriber;

/// The simulator's outputs the runner listens to.
struct Feeds<'a> {
    /// The simulator's process: its exit ends the run at once, with its status.
    sim: &'a mut tokio::process::Child,
    truth: &'a SampleSubscriber,
    status: &'a SampleSubscriber,
    estimate: &'a SampleSubscriber,
    /// Only while recording.
    plan: Option<&'a SampleSubscriber>,
    /// The joint commands, only while recording.
    command: Option<&'a SampleSubscriber>,
    /// Only under an MPC controller.
    mpc: Option<&'a SampleSubscriber>,
    /// Only under an MPC controller (the one that braces).
    recovery: Option<&'a SampleSubscriber>,
}

async fn drive(
    session: &zenoh::Session,
    keys: &Keys,
    config: &BraceConfig,
    scenario: msg::Scenario,
    feeds: Feeds<'_>,
    services: &mut Services,
    outputs: Outputs<'_>,
) -> Result<RunSummary> {
    let Outputs { mut csv, mut recorder } = outputs;
    wait_alive(
        session,
        keys,
        &launcher::stack_members(brace_core::scenario::controller(&scenario)?, config.control.recovery.enabled),
        Duration::from_secs(60),
    )
    .await
    .context("starting the stack")?;
    if let Some(name) = services.failed() {
        anyhow::bail!("service {name} ended during start-up");
    }
    let req = msg::ResetRequest { scenario: Some(scenario.clone()), mode: msg::TimingMode::Lockstep as i32 };
    let started = Instant::now();
    let reply = launcher::reset(session, keys, &req).await?;
    let control_dt = reply.physics_dt_s * reply.control_decimation as f64;
    let n_ticks = (scenario.duration_s / control_dt).round() as u64;
    // Nominal CoM height: the first truth sample is the nominal stance on the ground.
    let mut evaluator: Option<Evaluator> = None;
    let mut final_status: Option<SimStatus> = None;
    let mut stop_sent = false;
    let mut tally = RunTally::default();
    loop {
        tokio::select! {
            s = feeds.estimate.recv_async() => {
                let est: BaseState = decode(&s.map_err(|e| anyhow::anyhow!("estimate: {e}"))?)?;
                tally.on_estimate(&est);
                if let Some(c) = csv.as_deref_mut() {
                    c.estimate(&est);
                }
                if let Some(r) = recorder.as_deref_mut() {
                    r.states.push(est);
                }
            }
            s = async { feeds.mpc.expect("guarded").recv_async().await }, if feeds.mpc.is_some() => {
                let m: msg::MpcSolution = decode(&s.map_err(|e| anyhow::anyhow!("MPC solution: {e}"))?)?;
                tally.on_mpc(&m);
                if let Some(r) = recorder.as_deref_mut() {
                    r.mpc.insert(tick_of(m.header), m);
                }
            }
            s = async { feeds.recovery.expect("guarded").recv_async().await }, if feeds.recovery.is_some() => {
                let r: msg::RecoveryState = decode(&s.map_err(|e| anyhow::anyhow!("recovery: {e}"))?)?;
                tally.on_recovery(&r);
                if let Some(rec) = recorder.as_deref_mut() {
                    rec.recovery.insert(tick_of(r.header), r);
                }
            }
            s = async { feeds.plan.expect("guarded").recv_async().await }, if feeds.plan.is_some() => {
                let plan: msg::StepPlan = decode(&s.map_err(|e| anyhow::anyhow!("step plan: {e}"))?)?;
                if let Some(r) = recorder.as_deref_mut() {
                    r.plans.insert(tick_of(plan.header), plan);
                }
            }
            s = async { feeds.command.expect("guarded").recv_async().await }, if feeds.command.is_some() => {
                let c: msg::JointCommand = decode(&s.map_err(|e| anyhow::anyhow!("joint command: {e}"))?)?;
                if let Some(r) = recorder.as_deref_mut() {
                    r.commands.insert(tick_of(c.header), c);
                }
            }
            s = feeds.truth.recv_async() => {
                let truth: GroundTruth = decode(&s.map_err(|e| anyhow::anyhow!("truth: {e}"))?)?;
                let tick = tick_of(truth.header);
                let ev = evaluator.get_or_insert_with(|| {
                    let z = truth.com_position_world_m.map(|c| c.z).unwrap_or(0.0);
                    Evaluator::new(config.run.clone(), scenario.clone(), z, control_dt)
                });
                if stop_sent || ev.last_tick.is_some_and(|t| tick <= t) {
                    continue;
                }
                ev.push(&truth);
                tally.on_truth(&truth);
                if let Some(c) = csv.as_deref_mut() {
                    c.write(&truth, ev.command_at(truth.header.map(|h| h.sim_time_s).unwrap_or(0.0)))?;
                }
                if ev.failure.is_some() || tick >= n_ticks {
                    if ev.failure.is_some() {
                        let _ = launcher::sim_control(session, keys, msg::sim_control_request::Action::Stop).await;
                    }
                    stop_sent = true;
                }
            }
            s = feeds.status.recv_async() => {
                let status: SimStatus = decode(&s.map_err(|e| anyhow::anyhow!("status: {e}"))?)?;
                match status.state() {
                    SimState::Error => anyhow::bail!("simulator: {}", status.error),
                    SimState::Finished | SimState::Stopped => { final_status = Some(status); }
                    _ => {}
                }
            }
            exit = feeds.sim.wait() => {
                let how = exit.map(|s| s.to_string()).unwrap_or_else(|e| e.to_string());
                anyhow::bail!("the simulator exited during the run ({how})");
            }
            _ = tokio::time::sleep(Duration::from_secs(120)) => {
                anyhow::bail!("no truth or status from the simulator for 120 s");
            }
        }
        if final_status.is_some() && stop_sent {
            break;
        }
        if let Some(name) = services.failed() {
            anyhow::bail!("service {name} ended during the run");
        }
    }
    let wall_s = started.elapsed().as_secs_f64();
    let ev = evaluator.context("no ground truth received")?;
    let status = final_status.unwrap_or_default();
    Ok(tally.summary(&scenario, config, &ev, &status, wall_s, control_dt))
}

/// How many of the newest MPC answers the tally keeps for [`RunTally::mpc_counts_before`].
const MPC_COUNTS_KEPT: usize = 16;

/// What a run's messages add up to besides the truth's evaluation: the estimator's errors, the
/// MPC's counts, solve times and predicted deviations, the recovery's counts and last mode, and the
/// hands' largest force. No I/O: the run's loop feeds it.
#[derive(Default)]
struct RunTally {
    estimate_errors: EstimateErrors,
    mpc_last_tick: Option<u64>,
    /// The newest answers' ticks and (solves, failed solves), oldest first.
    mpc_counts: std::collections::VecDeque<(u64, (u64, u64))>,
    mpc_times_us: Vec<f64>,
    dev_v: Option<f64>,
    dev_w: Option<f64>,
    dev_v_xy: Option<f64>,
    dev_tilt: Option<f64>,
    max_hand_force_n: f64,
    recoveries: u64,
    reaches: u64,
    steps_without_wall: u64,
    last_mode: Option<(u64, String)>,
}

impl RunTally {
    fn on_estimate(&mut self, est: &BaseState) {
        let c = est.contacts.unwrap_or_default();
        self.max_hand_force_n = self.max_hand_force_n.max(c.left_hand_normal_force_n).max(c.right_hand_normal_force_n);
        let v = est.com_velocity_world_m_s.unwrap_or_default();
        let rpy = est.rpy_rad.unwrap_or_default();
        self.estimate_errors.estimate(tick_of(est.header), [v.x, v.y, v.z, rpy.x, rpy.y]);
    }

    fn on_truth(&mut self, truth: &GroundTruth) {
        let v = truth.com_velocity_world_m_s.unwrap_or_default();
        let q = truth.base_orientation_world_wxyz.unwrap_or_default();
        let (roll, pitch, _) = crate::evaluate::euler_zyx([q.w, q.x, q.y, q.z]);
        self.estimate_errors.truth(tick_of(truth.header), [v.x, v.y, v.z, roll, pitch]);
    }

    /// The newest answer's counts; solve times and, after the first second, deviations of every
    /// solved answer.
    fn on_mpc(&mut self, m: &msg::MpcSolution) {
        let tick = tick_of(m.header);
        if self.mpc_last_tick.is_some_and(|t| tick <= t) {
            return;
        }
        self.mpc_last_tick = Some(tick);
        if self.mpc_counts.len() == MPC_COUNTS_KEPT {
            self.mpc_counts.pop_front();
        }
        self.mpc_counts.push_back((tick, (m.solves, m.failed_solves)));
        if m.ok {
            self.mpc_times_us.push(m.solve_us);
            if m.header.map(|h| h.sim_time_s).unwrap_or(0.0) >= 1.0 {
                raise(&mut self.dev_v, m.max_velocity_deviation_m_s);
                raise(&mut self.dev_w, m.max_angular_velocity_deviation_rad_s);
                raise(&mut self.dev_v_xy, m.max_horizontal_velocity_deviation_m_s);
                raise(&mut self.dev_tilt, m.max_tilt_rate_deviation_rad_s);
            }
        }
    }

    fn on_recovery(&mut self, r: &msg::RecoveryState) {
        self.recoveries = self.recoveries.max(r.recoveries);
        let tick = tick_of(r.header);
        if self.last_mode.as_ref().is_none_or(|(t, _)| tick >= *t) {
            self.last_mode = Some((tick, r.mode.clone()));
        }
        self.reaches = self.reaches.max(r.reaches);
        self.steps_without_wall = self.steps_without_wall.max(r.steps_without_wall);
    }

    /// The counts of the newest answer stamped before `last_tick`, the run's last evaluated tick:
    /// those had reached the controller before the simulator stepped to it, so every run of a
    /// trial counts the same, whichever later answers were still in flight when it stopped.
    fn mpc_counts_before(&self, last_tick: Option<u64>) -> Option<(u64, u64)> {
        let before = |&&(tick, _): &&(u64, (u64, u64))| last_tick.is_none_or(|last| tick < last);
        self.mpc_counts.iter().rev().find(before).or(self.mpc_counts.front()).map(|(_, c)| *c)
    }

    fn summary(
        mut self,
        scenario: &msg::Scenario,
        config: &BraceConfig,
        ev: &Evaluator,
        status: &SimStatus,
        wall_s: f64,
        control_dt: f64,
    ) -> RunSummary {
        let rtt = status.command_round_trip.unwrap_or_default();
        let simulated_s = ev.last_tick.unwrap_or(0) as f64 * control_dt;
        let tracking = ev.tracking_rmse();
        let mpc_counts = self.mpc_counts_before(ev.last_tick);
        RunSummary {
            scenario: scenario.name.clone(),
            controller: scenario.controller.clone(),
            seed: scenario.seed,
            duration_s: scenario.duration_s,
            ticks: ev.ticks,
            control_rate_hz: 1.0 / control_dt,
            fell: ev.failure.is_some(),
            failure: ev.failure.map(|f| f.0),
            t_fail_s: ev.failure.map(|f| f.1),
            rtf: simulated_s / status.wall_s.max(1e-9),
            wall_s,
            startup_s: 0.0,
            teardown_s: 0.0,
            max_abs_roll_rad: ev.max_abs_roll_rad,
            max_abs_pitch_rad: ev.max_abs_pitch_rad,
            max_com_drop_m: ev.max_com_drop_m,
            roll_rate_min_rad_s: ev.roll_rate_min_rad_s,
            roll_rate_max_rad_s: ev.roll_rate_max_rad_s,
            roll_rate_settled_min_rad_s: ev.roll_rate_settled_rad_s.map(|b| b.0),
            roll_rate_settled_max_rad_s: ev.roll_rate_settled_rad_s.map(|b| b.1),
            vx_rmse_m_s: tracking.map(|t| t[0]),
            vy_rmse_m_s: tracking.map(|t| t[1]),
            wz_rmse_rad_s: tracking.map(|t| t[2]),
            hand_contact_s: ev.hand_contact_s,
            max_push_force_n: ev.max_push_force_n,
            estimator_com_velocity_rmse_m_s: self.estimate_errors.rmse().map(|e| e.0),
            estimator_roll_pitch_rmse_rad: self.estimate_errors.rmse().map(|e| e.1),
            rejected_commands: status.rejected_commands,
            mpc_solves: mpc_counts.map(|c| c.0),
            mpc_failed_solves: mpc_counts.map(|c| c.1),
            mpc_solve_p50_us: percentile(&mut self.mpc_times_us, 0.5),
            mpc_solve_p99_us: percentile(&mut self.mpc_times_us, 0.99),
            mpc_max_velocity_deviation_m_s: self.dev_v,
            mpc_max_angular_velocity_deviation_rad_s: self.dev_w,
            mpc_max_horizontal_velocity_deviation_m_s: self.dev_v_xy,
            mpc_max_tilt_rate_deviation_rad_s: self.dev_tilt,
            recoveries: self.recoveries,
            recovery_reaches: self.reaches,
            recovery_steps_without_wall: self.steps_without_wall,
            // Without the recovery mode control still stamps a (walking) state each tick: no mode
            // to report.
            recovery_mode_at_end: self.last_mode.filter(|_| config.control.recovery.enabled).map(|(_, mode)| mode),
            max_hand_force_n: self.max_hand_force_n,
            rtt_p50_us: rtt.p50_us,
            rtt_p99_us: rtt.p99_us,
            rtt_max_us: rtt.max_us,
            trajectory_sha256: ev.trajectory_sha256(),
            recording: None,
        }
    }
}

/// Applies the command-line overrides to a loaded scenario.
pub fn apply_overrides(
    scenario: &mut msg::Scenario,
    controller: Option<String>,
    duration: Option<f64>,
    seed: Option<u64>,
    velocity: Option<[f64; 3]>,
) -> Result<()> {
    use brace_core::scenario::limits::MAX_DURATION_S;
    if let Some(c) = controller {
        scenario.controller = c;
    }
    if let Some(d) = duration {
        if !(d.is_finite() && d > 0.0 && d <= MAX_DURATION_S) {
            anyhow::bail!("--duration {d} is outside (0, {MAX_DURATION_S}]");
        }
        scenario.duration_s = d;
    }
    if let Some(s) = seed {
        scenario.seed = s;
    }
    if let Some([vx, vy, wz]) = velocity {
        if let Some((i, value, lim)) = brace_core::scenario::velocity_out_of_limits([vx, vy, wz]) {
            anyhow::bail!("{} {value} is outside [-{lim}, {lim}]", ["--vx", "--vy", "--wz"][i]);
        }
        scenario.commands = vec![msg::ScheduledVelocity {
            t_s: 0.0,
            command: Some(msg::VelocityCommand { vx_m_s: vx, vy_m_s: vy, wz_rad_s: wz }),
        }];
    }
    Ok(())
}

/// Ground truth as CSV, one row per control tick, with the command in force and the estimator's
/// values of the same tick (empty where none arrived), for plots (Fig. 3) and tests. Rows are
/// buffered and written by [`TruthCsv::finish`], so estimates that arrive after their truth still join.
pub struct TruthCsv {
    path: PathBuf,
    rows: Vec<(GroundTruth, [f64; 3])>,
    estimates: std::collections::HashMap<u64, BaseState>,
}

impl TruthCsv {
    pub fn create(path: &std::path::Path) -> Result<Self> {
        std::fs::write(path, "").with_context(|| format!("create {}", path.display()))?;
        Ok(TruthCsv { path: path.to_path_buf(), rows: Vec::new(), estimates: Default::default() })
    }

    pub fn write(&mut self, t: &GroundTruth, command: [f64; 3]) -> Result<()> {
        self.rows.push((t.clone(), command));
        Ok(())
    }

    pub fn estimate(&mut self, e: &BaseState) {
        if let Some(h) = e.header {
            self.estimates.insert(h.tick, e.clone());
        }
    }

    pub fn finish(self) -> Result<()> {
        use std::io::Write;
        let file = std::fs::File::create(&self.path).with_context(|| format!("create {}", self.path.display()))?;
        let mut out = std::io::BufWriter::new(file);
        writeln!(
            out,
            "tick,t_s,com_x_m,com_y_m,com_z_m,com_vx_m_s,com_vy_m_s,com_vz_m_s,roll_rad,pitch_rad,yaw_rad,\
             push_fx_n,push_fy_n,push_fz_n,torso_ground,left_hand_wall,right_hand_wall,\
             cmd_vx_m_s,cmd_vy_m_s,cmd_wz_rad_s,wz_rad_s,base_vx_m_s,base_vy_m_s,\
             est_com_vx_m_s,est_com_vy_m_s,est_com_vz_m_s,est_roll_rad,est_pitch_rad,est_yaw_rad,est_wz_rad_s,\
             est_base_vx_m_s,est_base_vy_m_s,roll_rate_rad_s"
        )?;
        for (t, cmd) in &self.rows {
            let h = t.header.unwrap_or_default();
            let c = t.com_position_world_m.unwrap_or_default();
            let v = t.com_velocity_world_m_s.unwrap_or_default();
            let q = t.base_orientation_world_wxyz.unwrap_or_default();
            let (roll, pitch, yaw) = crate::evaluate::euler_zyx([q.w, q.x, q.y, q.z]);
            let f = t.push_force_world_n.unwrap_or_default();
            let k = t.contacts.unwrap_or_default();
            let w = t.base_angular_velocity_world_rad_s.unwrap_or_default();
            let bv = t.base_linear_velocity_world_m_s.unwrap_or_default();
            write!(
                out,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                h.tick,
                h.sim_time_s,
                c.x,
                c.y,
                c.z,
                v.x,
                v.y,
                v.z,
                roll,
                pitch,
                yaw,
                f.x,
                f.y,
                f.z,
                k.torso_ground as u8,
                k.left_hand_wall as u8,
                k.right_hand_wall as u8,
                cmd[0],
                cmd[1],
                cmd[2],
                w.z,
                bv.x,
                bv.y
            )?;
            match self.estimates.get(&h.tick) {
                Some(e) => {
                    let ev = e.com_velocity_world_m_s.unwrap_or_default();
                    let r = e.rpy_rad.unwrap_or_default();
                    let ew = e.angular_velocity_world_rad_s.unwrap_or_default();
                    let eb = e.base_velocity_world_m_s.unwrap_or_default();
                    write!(out, ",{},{},{},{},{},{},{},{},{}", ev.x, ev.y, ev.z, r.x, r.y, r.z, ew.z, eb.x, eb.y)?;
                }
                None => write!(out, ",,,,,,,,,")?,
            }
            // The truth's roll rate in the heading frame, as `roll_rate_*` of the evaluation.
            writeln!(out, ",{}", (crate::evaluate::world_to_heading(yaw) * w.to_vector()).x)?;
        }
        out.flush()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn answer(tick: u64, t_s: f64, solves: u64, deviation: f64) -> msg::MpcSolution {
        msg::MpcSolution {
            header: Some(msg::Header { tick, sim_time_s: t_s }),
            ok: true,
            solves,
            solve_us: 100.0 * tick as f64,
            max_horizontal_velocity_deviation_m_s: deviation,
            ..Default::default()
        }
    }

    #[test]
    fn the_tally_counts_the_newest_mpc_answer_and_deviations_after_the_first_second() {
        let mut t = RunTally::default();
        t.on_mpc(&answer(10, 0.5, 5, 9.0)); // before 1 s: no deviation
        t.on_mpc(&answer(600, 1.2, 300, 0.4));
        t.on_mpc(&answer(500, 1.0, 250, 7.0)); // older than the newest: ignored
        assert_eq!((t.mpc_counts_before(None), t.dev_v_xy, t.mpc_times_us.len()), (Some((300, 0)), Some(0.4), 2));
        // An answer for the last tick (or later) may not have arrived: it is not counted.
        t.on_mpc(&answer(602, 1.204, 301, 0.0));
        assert_eq!(t.mpc_counts_before(Some(602)), Some((300, 0)));
        assert_eq!(t.mpc_counts_before(Some(603)), Some((301, 0)));
    }

    #[test]
    fn the_tally_keeps_the_newest_recovery_mode_and_the_largest_counts() {
        let mut t = RunTally::default();
        let state = |tick: u64, mode: &str, reaches: u64| msg::RecoveryState {
            header: Some(msg::Header { tick, sim_time_s: 0.0 }),
            mode: mode.into(),
            reaches,
            ..Default::default()
        };
        t.on_recovery(&state(20, "bracing", 1));
        t.on_recovery(&state(10, "reaching", 0)); // late: the mode stays the newest tick's
        assert_eq!((t.last_mode.clone().map(|m| m.1).as_deref(), t.reaches), (Some("bracing"), 1));
    }
}
