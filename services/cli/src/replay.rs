//! `brace replay F.mcap --node NAME`: one node alone on a private session, fed the inputs the
//! recording holds for it tick by tick in lockstep (tick k's inputs, then its outputs of tick k),
//! each output compared with the recorded one. Bit-identical is the bar for a deterministic node;
//! fields that measure the machine's own time (a solve's duration) are not compared, and
//! `tolerance` loosens floating-point fields.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use brace_core::config::BraceConfig;
use brace_core::graph::{Graph, Runs, key_expr};
use brace_core::keys::Keys;
use brace_core::node::{tick_publisher, wait_alive};
use brace_core::{RobotModel, msg};
use prost::Message;
use prost_reflect::{DynamicMessage, MessageDescriptor, ReflectMessage, Value};
use serde::Serialize;
use zenoh::Wait;

use crate::launcher;
use crate::recording::{Recorded, Recording, message_descriptor, read_header, read_mcap};

/// Fields that measure wall time on the machine that ran the node: never the same twice.
pub const WALL_CLOCK_FIELDS: &[&str] = &["brace.v1.MpcSolution.solve_us", "brace.v1.WallList.compute_us"];

/// How long a node may take to answer one tick before the replay calls the output missing.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(10);

pub struct ReplayOptions {
    pub root: PathBuf,
    pub recording: PathBuf,
    pub node: String,
    /// The configuration the node runs with: `--config`, else the one the recording was made with.
    pub config: Option<BraceConfig>,
    pub until_tick: Option<u64>,
    /// Floating-point fields may differ by this much (absolute); 0: bit-identical.
    pub tolerance: f64,
}

/// Where a replayed output first differs from the recorded one.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Divergence {
    pub tick: u64,
    /// The key under brace/<robot_id>/ (mpc/solution).
    pub key: String,
    /// The field path within the message (`wrenches[1].force_world_n.y`); "" for a whole message
    /// missing or unexpected.
    pub field: String,
    pub recorded: String,
    pub replayed: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub node: String,
    pub recording: PathBuf,
    /// Whether the recording ended properly (a killed recorder's file reads up to its last chunk).
    pub recording_complete: bool,
    /// The configuration the node ran with: "recording" or the file given.
    pub config: String,
    pub ticks_replayed: u64,
    pub messages_published: u64,
    pub messages_compared: u64,
    pub mismatches: u64,
    /// Recorded outputs the node did not give within the answer timeout (the replay stops there).
    pub missing: u64,
    /// Outputs the node gave that the recording does not hold.
    pub extra: u64,
    /// Recorded outputs not compared: the gateway's frames built from a message the recording
    /// lacks, and its first complete one (what it had sent before the recording began is unknown).
    pub not_compared: u64,
    pub first_divergence: Option<Divergence>,
    /// Per field, what counts as equal: "ignored (wall time)" or the float tolerance.
    pub tolerances: BTreeMap<String, String>,
    /// Wall time to start the node alone, s (not in the figures below).
    pub startup_s: f64,
    /// Wall time from the first tick's inputs to the last tick's outputs, s.
    pub wall_s: f64,
    pub ticks_per_s: f64,
    /// Simulated time replayed over wall time.
    pub realtime_factor: f64,
}

/// A recorded message with the tick it belongs to (its header's, else the latest one before it).
struct Ticked<'a> {
    tick: u64,
    /// The key under brace/<robot_id>/.
    key: String,
    message: &'a Recorded,
}

/// The robot id of a recording's topics (brace/<robot_id>/...).
pub(crate) fn robot_of(messages: &[Recorded]) -> Result<String> {
    let topic = &messages.first().context("the recording holds no message")?.topic;
    let id = topic.strip_prefix("brace/").and_then(|r| r.split('/').next());
    id.map(str::to_string).with_context(|| format!("topic {topic:?} is not brace/<robot_id>/..."))
}

/// Every message with its tick and key, in file order.
fn ticked<'a>(messages: &'a [Recorded], robot_id: &str) -> Vec<Ticked<'a>> {
    let prefix = format!("brace/{robot_id}/");
    let mut latest = 0;
    messages
        .iter()
        .filter_map(|m| {
            let key = m.topic.strip_prefix(&prefix)?.to_string();
            let descriptor = m.message.as_deref().and_then(message_descriptor);
            let tick = descriptor.and_then(|d| read_header(&d, &m.data).ok().flatten()).map(|h| h.tick);
            if let Some(t) = tick {
                latest = t;
            }
            Some(Ticked { tick: tick.unwrap_or(latest), key, message: m })
        })
        .collect()
}

/// The keys (under brace/<robot_id>/) of catalogue entries `names`.
pub(crate) fn rest_keys(names: &[String]) -> Vec<String> {
    let probe = Keys::new("r").expect("a valid robot id");
    names
        .iter()
        .filter_map(|n| key_expr(&probe, n))
        .map(|(k, _)| k.trim_start_matches("brace/r/").to_string())
        .collect()
}

/// For each tick, the recorded messages the replay feeds the node and the outputs it waits for.
struct Schedule<'a> {
    feed: BTreeMap<u64, Vec<&'a Ticked<'a>>>,
    expected: BTreeMap<u64, Vec<&'a Ticked<'a>>>,
    /// Every (key, tick) the recording holds an output for.
    slots: HashSet<(String, u64)>,
    /// The node's input and output keys (under brace/<robot_id>/).
    inputs: Vec<String>,
    outputs: Vec<String>,
}

impl<'a> Schedule<'a> {
    fn new(ticked: &'a [Ticked<'a>], inputs: Vec<String>, outputs: Vec<String>, last_tick: u64) -> Self {
        let mut s =
            Schedule { feed: BTreeMap::new(), expected: BTreeMap::new(), slots: HashSet::new(), inputs, outputs };
        for m in ticked.iter().filter(|m| m.tick <= last_tick) {
            // The simulator's truth is for evaluation only: it is never an input.
            if s.inputs.contains(&m.key) && !m.message.truth {
                s.feed.entry(m.tick).or_default().push(m);
            } else if s.outputs.contains(&m.key) && s.slots.insert((m.key.clone(), m.tick)) {
                // A node re-sends an answer when the simulator asks again: the first one counts.
                s.expected.entry(m.tick).or_default().push(m);
            }
        }
        s
    }

    /// Every tick with an input or an output, in order.
    fn ticks(&self) -> Vec<u64> {
        self.feed.keys().chain(self.expected.keys()).copied().collect::<BTreeSet<_>>().into_iter().collect()
    }
}

/// What the node answered during a replay.
#[derive(Default)]
struct Answers {
    /// Its first answer per (key, tick).
    replayed: HashMap<(String, u64), Vec<u8>>,
    /// Recorded outputs it did not give within [`ANSWER_TIMEOUT`] (the replay stops at the first).
    missing: Vec<(String, u64)>,
    /// Outputs the recording does not hold.
    extra: Vec<(String, u64)>,
    ticks_replayed: u64,
    published: u64,
    /// The simulated time the fed messages span, s.
    sim_s: f64,
    /// Wall time to start the node, s, and to replay every tick, s.
    startup_s: f64,
    ticks_s: f64,
}

impl Answers {
    fn take(&mut self, key: String, bytes: Vec<u8>, slots: &HashSet<(String, u64)>) {
        let header = message_of_key(&key).and_then(|d| read_header(&d, &bytes).ok().flatten());
        let tick = header.map_or(u64::MAX, |h| h.tick);
        if !slots.contains(&(key.clone(), tick)) {
            self.extra.push((key.clone(), tick));
        }
        self.replayed.entry((key, tick)).or_insert(bytes);
    }
}

/// The node whose outputs are telemetry frames (replayed through its core, see [`crate::replay_frames`]).
pub const GATEWAY: &str = "gateway";

/// The configuration a replayed node runs with, and where it came from: `--config` ("--config"),
/// else the one the recording was made with ("recording").
pub(crate) fn node_config(
    file: &Recording,
    given: Option<BraceConfig>,
    path: &std::path::Path,
) -> Result<(String, BraceConfig)> {
    Ok(match given {
        Some(c) => ("--config".to_string(), c),
        None => ("recording".to_string(), file.config().with_context(|| path.display().to_string())?),
    })
}

pub async fn replay_node(opts: ReplayOptions) -> Result<ReplayReport> {
    let ReplayOptions { root, recording, node, config, until_tick, tolerance } = opts;
    if node == GATEWAY {
        let file = read_mcap(&recording)?;
        let (config_source, config) = node_config(&file, config, &recording)?;
        return crate::replay_frames::replay_gateway(&file, recording, config_source, config, until_tick, tolerance);
    }
    let graph_node = Graph::get().node(&node).filter(|n| n.runs == Runs::Rust && n.in_control_loop());
    let Some(graph_node) = graph_node else {
        let nodes = Graph::get().control_loop_services().join(", ");
        anyhow::bail!("--node {node:?}: one of {nodes} or {GATEWAY} (its telemetry frames)");
    };
    let file = read_mcap(&recording)?;
    let (messages, complete) = (&file.messages, file.complete);
    let recorded_robot = robot_of(messages)?;
    let ticked = ticked(messages, &recorded_robot);
    let (config_source, config) = node_config(&file, config, &recording)?;
    let scene_key = rest_keys(&["sim_scene".to_string()]).remove(0);
    let scenario = ticked
        .iter()
        .find(|m| m.key == scene_key)
        .map(|m| msg::Scenario::decode(m.message.data.as_slice()))
        .context("the recording holds no sim/scene (the scenario a run starts with)")??;
    let (inputs, outputs) = (rest_keys(&graph_node.reads), rest_keys(&graph_node.writes));
    let schedule = Schedule::new(&ticked, inputs, outputs, until_tick.unwrap_or(u64::MAX));
    // Nothing to compare with: the node did not run where it was recorded (hlip runs no MPC), or
    // the recording left its keys out.
    anyhow::ensure!(
        !schedule.expected.is_empty(),
        "{} holds no output of {node} ({}): nothing to compare its answers with",
        recording.display(),
        schedule.outputs.join(", ")
    );

    let answers = run_alone(&root, &node, &recorded_robot, config, &scenario, &schedule).await?;
    let wall_s = answers.ticks_s;
    let (compared, divergences) = compare_outputs(&schedule, &answers, tolerance);
    Ok(ReplayReport {
        node,
        recording,
        recording_complete: complete,
        config: config_source,
        ticks_replayed: answers.ticks_replayed,
        messages_published: answers.published,
        messages_compared: compared,
        mismatches: divergences.len() as u64,
        missing: answers.missing.len() as u64,
        extra: answers.extra.len() as u64,
        not_compared: 0,
        first_divergence: divergences.into_iter().min_by_key(|d| d.tick),
        tolerances: tolerances(&schedule.outputs, tolerance),
        startup_s: answers.startup_s,
        wall_s,
        ticks_per_s: answers.ticks_replayed as f64 / wall_s.max(1e-9),
        realtime_factor: answers.sim_s / wall_s.max(1e-9),
    })
}

/// Starts `node` alone on a private session and feeds it the schedule tick by tick: tick k's inputs,
/// then wait for each of its recorded outputs of tick k.
async fn run_alone(
    root: &std::path::Path,
    node: &str,
    recorded_robot: &str,
    mut config: BraceConfig,
    scenario: &msg::Scenario,
    schedule: &Schedule<'_>,
) -> Result<Answers> {
    let started = Instant::now();
    let model = Arc::new(RobotModel::from_file(root.join(brace_core::model::DEFAULT_MODEL_PATH))?);
    let (session, port) = launcher::open_private_hub(&mut config.zenoh).await?;
    let keys = Keys::new(&format!("{recorded_robot}-replay{}-{port}", std::process::id()))?;
    let full = |rest: &str| format!("brace/{}/{rest}", keys.robot_id);
    let (answers_tx, mut incoming) = tokio::sync::mpsc::unbounded_channel::<(String, Vec<u8>)>();
    let mut subscribers = Vec::new();
    for rest in &schedule.outputs {
        let (tx, rest_key) = (answers_tx.clone(), rest.clone());
        let sub = session
            .declare_subscriber(full(rest))
            .callback(move |s| {
                let _ = tx.send((rest_key.clone(), s.payload().to_bytes().into_owned()));
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribe {rest}: {e}"))?;
        subscribers.push(sub);
    }
    let mut publishers = HashMap::new();
    for rest in &schedule.inputs {
        publishers.insert(rest.clone(), tick_publisher(&session, &full(rest)).await?);
    }
    let controller = brace_core::scenario::controller(scenario)?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let start = launcher::StartFor { scenario, controller, realtime: false };
    let task = launcher::spawn_service(node, session.clone(), keys.clone(), model, config, start, stop_rx);
    wait_alive(&session, &keys, &[node], Duration::from_secs(30)).await.context("starting the node")?;

    let mut answers = Answers { startup_s: started.elapsed().as_secs_f64(), ..Default::default() };
    let ticks_started = Instant::now();
    let mut sim_span: Option<(u64, u64)> = None;
    'ticks: for tick in schedule.ticks() {
        for m in schedule.feed.get(&tick).into_iter().flatten() {
            let bytes = m.message.data.clone();
            publishers[&m.key].put(bytes).await.map_err(|e| anyhow::anyhow!("publish {}: {e}", m.key))?;
            answers.published += 1;
            let t = m.message.publish_time_ns;
            sim_span = Some(sim_span.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
        }
        answers.ticks_replayed += 1;
        for want in schedule.expected.get(&tick).into_iter().flatten() {
            let slot = (want.key.clone(), tick);
            let deadline = tokio::time::Instant::now() + ANSWER_TIMEOUT;
            while !answers.replayed.contains_key(&slot) {
                match tokio::time::timeout_at(deadline, incoming.recv()).await {
                    Ok(Some((key, bytes))) => answers.take(key, bytes, &schedule.slots),
                    _ => {
                        answers.missing.push(slot);
                        break 'ticks;
                    }
                }
            }
        }
    }
    answers.ticks_s = ticks_started.elapsed().as_secs_f64();
    // Anything the node still says after the last tick.
    while let Ok(Some((key, bytes))) = tokio::time::timeout(Duration::from_millis(100), incoming.recv()).await {
        answers.take(key, bytes, &schedule.slots);
    }
    answers.sim_s = sim_span.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-9);
    let _ = stop_tx.send(true);
    let _ = tokio::time::timeout(Duration::from_secs(5), task).await;
    for s in subscribers {
        let _ = s.undeclare().await;
    }
    let _ = session.close().await;
    Ok(answers)
}

/// Each recorded output against the node's answer: how many were compared, and every divergence
/// (a differing field, a missing answer, an answer the recording does not hold).
fn compare_outputs(schedule: &Schedule<'_>, answers: &Answers, tolerance: f64) -> (u64, Vec<Divergence>) {
    let mut compared = 0;
    let mut divergences = Vec::new();
    for (tick, wants) in &schedule.expected {
        for want in wants {
            let Some(got) = answers.replayed.get(&(want.key.clone(), *tick)) else { continue };
            compared += 1;
            if let Some((field, recorded, replayed)) = first_difference(&want.key, &want.message.data, got, tolerance) {
                divergences.push(Divergence { tick: *tick, key: want.key.clone(), field, recorded, replayed });
            }
        }
    }
    let whole = |(key, tick): &(String, u64), recorded: &str, replayed: &str| Divergence {
        tick: *tick,
        key: key.clone(),
        field: String::new(),
        recorded: recorded.into(),
        replayed: replayed.into(),
    };
    divergences.extend(answers.missing.iter().map(|slot| whole(slot, "a message", "none")));
    divergences.extend(answers.extra.iter().map(|slot| whole(slot, "none", "a message")));
    (compared, divergences)
}

/// How often `--to-stack` says it is a replay: a dashboard that joins later knows within this.
const STATUS_PERIOD: Duration = Duration::from_millis(200);

/// What `brace replay --to-stack` played.
#[derive(Debug, Clone, Serialize)]
pub struct PlaybackReport {
    pub recording: PathBuf,
    /// The robot id the messages were published under (the configuration's).
    pub robot_id: String,
    pub messages_published: u64,
    /// Simulated time played, s, and the wall time it took.
    pub sim_s: f64,
    pub wall_s: f64,
    /// The speed asked for and the one reached (simulated over wall time).
    pub speed: f64,
    pub achieved_speed: f64,
    /// Whether it stopped early (SIGINT or SIGTERM).
    pub interrupted: bool,
}

/// Plays every message of a recording onto the configured endpoint at `speed` times the simulated
/// time, under the configured robot id, so the dashboard and the 3D view show it. The recorded
/// sim/status is replaced by one saying `TIMING_MODE_REPLAY` (the dashboard marks the data as a
/// replay). Listens on the endpoint when nothing else does (a dashboard can then join it), else
/// joins the stack that does.
pub async fn play_to_stack(recording: PathBuf, config: BraceConfig, speed: f64) -> Result<PlaybackReport> {
    use brace_core::node::{Role, open_session};
    anyhow::ensure!(speed.is_finite() && speed > 0.0, "--speed {speed} must be > 0");
    let messages = read_mcap(&recording)?.messages;
    let recorded_robot = robot_of(&messages)?;
    let keys = Keys::new(&config.robot_id)?;
    let session = match open_session(&config.zenoh, Role::Hub).await {
        Ok(s) => s,
        Err(_) => open_session(&config.zenoh, Role::Member).await?,
    };
    let (from, to) = (format!("brace/{recorded_robot}/"), format!("brace/{}/", keys.robot_id));
    // The dashboard and the 3D view ask the simulator for the scene (the walls): the recording's answers.
    let scene = messages.iter().find(|m| m.topic == format!("{from}sim/scene")).map(|m| m.data.clone());
    let scene_key = keys.sim_scene.clone();
    let _scene_queryable = session
        .declare_queryable(keys.sim_scene.clone())
        .callback(move |query| {
            if let Some(bytes) = &scene {
                let _ = query.reply(scene_key.clone(), bytes.clone()).wait();
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("serve {}: {e}", keys.sim_scene))?;
    let mut publishers = HashMap::new();
    let status_publisher = tick_publisher(&session, &keys.sim_status).await?;
    let status = |state: msg::SimState, header: Option<msg::Header>| msg::SimStatus {
        header,
        state: state as i32,
        mode: msg::TimingMode::Replay as i32,
        ..Default::default()
    };
    let mut stop = launcher::StopSignals::new()?;
    let recorded_status = format!("{from}sim/status");
    let started = Instant::now();
    let first_ns = messages.first().map_or(0, |m| m.publish_time_ns);
    let (mut published, mut last_ns, mut interrupted) = (0u64, first_ns, false);
    let mut next_status = started;
    for m in &messages {
        if m.topic == recorded_status {
            continue; // the original run's; this one is a replay
        }
        let Some(rest) = m.topic.strip_prefix(&from) else { continue };
        let due = started + Duration::from_secs_f64(m.publish_time_ns.saturating_sub(first_ns) as f64 * 1e-9 / speed);
        tokio::select! {
            _ = tokio::time::sleep_until(due.into()) => {}
            _ = stop.recv() => { interrupted = true; break; }
        }
        if Instant::now() >= next_status {
            let header = Some(msg::Header { tick: 0, sim_time_s: m.publish_time_ns as f64 * 1e-9 });
            status_publisher
                .put(status(msg::SimState::Running, header).encode_to_vec())
                .await
                .map_err(anyhow::Error::msg)?;
            next_status += STATUS_PERIOD;
        }
        if !publishers.contains_key(rest) {
            publishers.insert(rest.to_string(), tick_publisher(&session, &format!("{to}{rest}")).await?);
        }
        publishers[rest].put(m.data.clone()).await.map_err(|e| anyhow::anyhow!("publish {rest}: {e}"))?;
        published += 1;
        last_ns = last_ns.max(m.publish_time_ns);
    }
    let header = Some(msg::Header { tick: 0, sim_time_s: last_ns as f64 * 1e-9 });
    status_publisher.put(status(msg::SimState::Finished, header).encode_to_vec()).await.map_err(anyhow::Error::msg)?;
    let wall_s = started.elapsed().as_secs_f64();
    let sim_s = (last_ns - first_ns) as f64 * 1e-9;
    let _ = session.close().await;
    Ok(PlaybackReport {
        recording,
        robot_id: keys.robot_id,
        messages_published: published,
        sim_s,
        wall_s,
        speed,
        achieved_speed: sim_s / wall_s.max(1e-9),
        interrupted,
    })
}

/// The descriptor of the message published on `key` (under brace/<robot_id>/).
fn message_of_key(key: &str) -> Option<MessageDescriptor> {
    brace_core::keys::message_under_robot(key).and_then(message_descriptor)
}

/// What counts as equal, per field of the outputs' messages that is not compared bit for bit.
fn tolerances(outputs: &[String], tolerance: f64) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    for d in outputs.iter().filter_map(|k| message_of_key(k)) {
        for f in WALL_CLOCK_FIELDS.iter().filter(|f| f.starts_with(&format!("{}.", d.full_name()))) {
            out.insert(f.to_string(), "ignored (wall time on the machine that ran it)".into());
        }
    }
    if tolerance > 0.0 {
        out.insert("every float and double field".into(), format!("within {tolerance} (absolute)"));
    }
    out
}

/// The first field where `replayed` differs from `recorded` (both of `key`'s message): its path and
/// both values. None when they agree (bit for bit, or but for wall-time fields and the tolerance).
pub fn first_difference(
    key: &str,
    recorded: &[u8],
    replayed: &[u8],
    tolerance: f64,
) -> Option<(String, String, String)> {
    if recorded == replayed {
        return None;
    }
    let Some(d) = message_of_key(key) else {
        return Some((String::new(), format!("{} bytes", recorded.len()), format!("{} bytes", replayed.len())));
    };
    let (a, b) = match (DynamicMessage::decode(d.clone(), recorded), DynamicMessage::decode(d, replayed)) {
        (Ok(a), Ok(b)) => (a, b),
        _ => return Some((String::new(), "undecodable".into(), "undecodable".into())),
    };
    message_difference(&a, &b, "", tolerance)
}

fn message_difference(
    a: &DynamicMessage,
    b: &DynamicMessage,
    path: &str,
    tol: f64,
) -> Option<(String, String, String)> {
    for field in a.descriptor().fields() {
        if WALL_CLOCK_FIELDS.contains(&field.full_name()) {
            continue;
        }
        let name = if path.is_empty() { field.name().to_string() } else { format!("{path}.{}", field.name()) };
        let (va, vb) = (a.get_field(&field), b.get_field(&field));
        if let Some(d) = value_difference(&va, &vb, &name, tol) {
            return Some(d);
        }
    }
    None
}

fn value_difference(a: &Value, b: &Value, path: &str, tol: f64) -> Option<(String, String, String)> {
    let differ = || Some((path.to_string(), format!("{a:?}"), format!("{b:?}")));
    match (a, b) {
        (Value::Message(ma), Value::Message(mb)) => message_difference(ma, mb, path, tol),
        (Value::List(la), Value::List(lb)) => {
            if la.len() != lb.len() {
                return Some((format!("{path}.len"), la.len().to_string(), lb.len().to_string()));
            }
            la.iter().zip(lb).enumerate().find_map(|(i, (x, y))| value_difference(x, y, &format!("{path}[{i}]"), tol))
        }
        (Value::F64(x), Value::F64(y)) => (!floats_agree(*x, *y, tol)).then(differ).flatten(),
        (Value::F32(x), Value::F32(y)) => (!floats_agree(f64::from(*x), f64::from(*y), tol)).then(differ).flatten(),
        _ => (a != b).then(differ).flatten(),
    }
}

/// Equal bit for bit (NaN included), or within `tol` when it is above 0.
pub(crate) fn floats_agree(x: f64, y: f64, tol: f64) -> bool {
    x.to_bits() == y.to_bits() || (tol > 0.0 && (x - y).abs() <= tol)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_difference_names_the_field_path_and_wall_time_is_not_compared() {
        let solution = |x: f64, solve_us: f64| msg::MpcSolution {
            header: Some(msg::Header { tick: 4, sim_time_s: 0.008 }),
            ok: true,
            right_foot_force_world_n: Some(msg::Vec3::from_array([x, 0.0, 100.0])),
            solve_us,
            ..Default::default()
        };
        let bytes = |m: msg::MpcSolution| m.encode_to_vec();
        let key = "mpc/solution";
        assert_eq!(first_difference(key, &bytes(solution(1.0, 300.0)), &bytes(solution(1.0, 300.0)), 0.0), None);
        assert_eq!(
            first_difference(key, &bytes(solution(1.0, 300.0)), &bytes(solution(1.0, 450.0)), 0.0),
            None,
            "solve time"
        );
        let (field, recorded, replayed) =
            first_difference(key, &bytes(solution(1.0, 300.0)), &bytes(solution(1.0 + 1e-9, 300.0)), 0.0).unwrap();
        assert_eq!(field, "right_foot_force_world_n.x");
        assert!(recorded.contains("1.0") && replayed.contains("1.000000001"), "{recorded} {replayed}");
        assert_eq!(first_difference(key, &bytes(solution(1.0, 0.0)), &bytes(solution(1.0 + 1e-9, 0.0)), 1e-6), None);
        let list =
            |n: usize| msg::WallList { walls: vec![Default::default(); n], ..Default::default() }.encode_to_vec();
        assert_eq!(first_difference("perception/walls", &list(2), &list(1), 0.0).unwrap().0, "walls.len");
    }
}
