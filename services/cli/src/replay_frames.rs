//! `brace replay F.mcap --node gateway`: the gateway's telemetry frames rebuilt from a recording of
//! a live stack (`brace record`). Each recorded frame names the tick of every message it was built
//! from (`source_ticks`); the replay parks those messages in the gateway's own inbox in the recorded
//! order, lets its core ([`Live`]) absorb them, builds the frame again and compares it with the
//! recorded one, field by field. The gateway builds frames on a wall-clock ticker, not on the
//! control loop's ticks, so its core runs in this process instead of the node on a session: what
//! the replay checks is what a frame says, given what had arrived.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use brace_core::config::BraceConfig;
use brace_gateway::live::{Inbox, Live, SOURCES};
use prost::Message;
use serde_json::Value;

use crate::recording::{Recorded, Recording, message_descriptor, read_header};
use crate::replay::{Divergence, GATEWAY, ReplayReport, floats_agree, rest_keys, robot_of};

/// The key (under brace/<robot_id>/) of catalogue entry `name`.
fn rest_key(name: &str) -> String {
    rest_keys(&[name.to_string()]).remove(0)
}

/// Where each source message lies in the recording: (key under brace/<robot_id>/, tick) → the
/// indices of the messages with that header, in file order.
fn index_sources(
    messages: &[Recorded],
    prefix: &str,
    source_keys: &BTreeMap<&str, String>,
) -> HashMap<(String, u64), Vec<usize>> {
    let mut index: HashMap<(String, u64), Vec<usize>> = HashMap::new();
    for (i, m) in messages.iter().enumerate() {
        let Some(key) = m.topic.strip_prefix(prefix).filter(|k| source_keys.values().any(|s| s == k)) else {
            continue;
        };
        let descriptor = m.message.as_deref().and_then(message_descriptor);
        if let Some(h) = descriptor.and_then(|d| read_header(&d, &m.data).ok().flatten()) {
            index.entry((key.to_string(), h.tick)).or_default().push(i);
        }
    }
    index
}

/// The message a frame at file index `at` was built from, among `candidates` (file indices of the
/// messages with the tick it names): the newest one recorded before the frame, else the first after
/// it (the recorder may receive a message just after the frame built from it).
fn source_at(candidates: &[usize], at: usize) -> Option<usize> {
    candidates.iter().rev().find(|&&i| i < at).or_else(|| candidates.first()).copied()
}

/// Replays the gateway's telemetry frames of `file` (read from `path`) with `config`.
pub fn replay_gateway(
    file: &Recording,
    path: PathBuf,
    config_source: String,
    config: BraceConfig,
    until_tick: Option<u64>,
    tolerance: f64,
) -> Result<ReplayReport> {
    let messages = &file.messages;
    let prefix = format!("brace/{}/", robot_of(messages)?);
    let frames_key = rest_key("gateway_telemetry");
    let frames_topic = format!("{prefix}{frames_key}");
    let scene_topic = format!("{prefix}{}", rest_key("sim_scene"));
    anyhow::ensure!(
        messages.iter().any(|m| m.topic == frames_topic),
        "{}: no telemetry frames on {frames_topic} (record a stack with a gateway: `brace record`)",
        path.display()
    );
    let source_keys: BTreeMap<&str, String> = SOURCES.iter().map(|s| (*s, rest_key(s))).collect();
    let index = index_sources(messages, &prefix, &source_keys);

    let started = Instant::now();
    let (mut live, mut inbox) = (Live::default(), Inbox::default());
    let mut fed: BTreeMap<String, u64> = BTreeMap::new();
    let mut scene = None;
    let (mut frames, mut published, mut compared, mut not_compared) = (0u64, 0u64, 0u64, 0u64);
    let mut warm = false;
    let mut divergences = Vec::new();
    let mut sim_span: Option<(f64, f64)> = None;
    for (at, m) in messages.iter().enumerate() {
        if m.topic == scene_topic {
            scene = brace_core::msg::Scenario::decode(m.data.as_slice()).ok();
            continue;
        }
        if m.topic != frames_topic {
            continue;
        }
        let recorded: Value = serde_json::from_slice(&m.data).with_context(|| format!("frame {at} is not JSON"))?;
        let Some(tick) = recorded["tick"].as_u64() else { continue };
        if until_tick.is_some_and(|k| tick > k) {
            break;
        }
        frames += 1;
        let mut complete = true;
        let sources = recorded["source_ticks"].as_object().cloned().unwrap_or_default();
        for (source, source_tick) in &sources {
            let (Some(key), Some(source_tick)) = (source_keys.get(source.as_str()), source_tick.as_u64()) else {
                complete = false;
                continue;
            };
            if fed.get(source) == Some(&source_tick) {
                continue;
            }
            let found = index.get(&(key.clone(), source_tick)).and_then(|c| source_at(c, at));
            let Some(i) = found else {
                complete = false;
                continue;
            };
            inbox.park(source, messages[i].data.clone(), 0.0);
            fed.insert(source.clone(), source_tick);
            published += 1;
        }
        // The gateway asks the simulator for the scene when it sees a new run; when the answer came
        // is not on the bus: the recorded scene counts from the first frame that names one.
        live.scene = if recorded["scenario"].is_null() { None } else { scene.clone() };
        live.scene_stale = false;
        live.absorb(&mut inbox, &config.run);
        // Compared as text reads back: both sides' numbers parsed the same way.
        let replayed: Value = serde_json::from_str(&live.telemetry_frame().to_string())?;
        if let Some(t) = recorded["t_s"].as_f64() {
            sim_span = Some(sim_span.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
        }
        // The first complete frame sets the state a frame carries over (the LiDAR scan already
        // sent): the recording does not show what the gateway had sent before it began.
        if !complete || !warm {
            warm |= complete;
            not_compared += 1;
            continue;
        }
        compared += 1;
        if let Some((field, recorded, replayed)) = json_difference(&recorded, &replayed, "", tolerance) {
            divergences.push(Divergence { tick, key: frames_key.clone(), field, recorded, replayed });
        }
    }
    let wall_s = started.elapsed().as_secs_f64();
    let mut tolerances = BTreeMap::new();
    if tolerance > 0.0 {
        tolerances.insert("every number".to_string(), format!("within {tolerance} (absolute)"));
    }
    Ok(ReplayReport {
        node: GATEWAY.to_string(),
        recording: path,
        recording_complete: file.complete,
        config: config_source,
        ticks_replayed: frames,
        messages_published: published,
        messages_compared: compared,
        mismatches: divergences.len() as u64,
        missing: 0,
        extra: 0,
        not_compared,
        first_divergence: divergences.into_iter().next(),
        tolerances,
        startup_s: 0.0,
        wall_s,
        ticks_per_s: frames as f64 / wall_s.max(1e-9),
        realtime_factor: sim_span.map_or(0.0, |(a, b)| b - a) / wall_s.max(1e-9),
    })
}

/// The first place where `replayed` differs from `recorded` (JSON): its path (`estimate.rpy_rad[0]`)
/// and both values. Numbers agree bit for bit or within `tolerance`.
pub fn json_difference(
    recorded: &Value,
    replayed: &Value,
    path: &str,
    tolerance: f64,
) -> Option<(String, String, String)> {
    let differ = || Some((path.to_string(), recorded.to_string(), replayed.to_string()));
    match (recorded, replayed) {
        (Value::Object(a), Value::Object(b)) => {
            let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|k| {
                let sub = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match (a.get(k), b.get(k)) {
                    (Some(x), Some(y)) => json_difference(x, y, &sub, tolerance),
                    (x, y) => Some((sub, show(x), show(y))),
                }
            })
        }
        (Value::Array(a), Value::Array(b)) => {
            if a.len() != b.len() {
                return Some((format!("{path}.len"), a.len().to_string(), b.len().to_string()));
            }
            a.iter()
                .zip(b)
                .enumerate()
                .find_map(|(i, (x, y))| json_difference(x, y, &format!("{path}[{i}]"), tolerance))
        }
        (Value::Number(a), Value::Number(b)) if a != b => match (a.as_f64(), b.as_f64()) {
            (Some(x), Some(y)) if floats_agree(x, y, tolerance) => None,
            _ => differ(),
        },
        _ if recorded != replayed => differ(),
        _ => None,
    }
}

fn show(v: Option<&Value>) -> String {
    v.map_or_else(|| "absent".to_string(), Value::to_string)
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::config::RunConfig;
    use brace_core::keys::Keys;
    use brace_core::msg;

    use crate::recording::{McapWriter, Received, read_mcap};

    fn truth(tick: u64, roll: f64) -> msg::GroundTruth {
        let (s, c) = (roll / 2.0).sin_cos();
        msg::GroundTruth {
            header: Some(msg::Header { tick, sim_time_s: tick as f64 * 0.002 }),
            base_orientation_world_wxyz: Some(msg::Quat { w: c, x: s, y: 0.0, z: 0.0 }),
            com_position_world_m: Some(msg::Vec3::from_array([0.0, 0.0, 0.7])),
            ..Default::default()
        }
    }

    fn state(tick: u64) -> msg::BaseState {
        msg::BaseState {
            header: Some(msg::Header { tick, sim_time_s: tick as f64 * 0.002 }),
            com_position_world_m: Some(msg::Vec3::from_array([0.01 * tick as f64, 0.0, 0.7])),
            ..Default::default()
        }
    }

    /// A gateway's life in a recording: truths and estimates every tick, a frame built from what
    /// had arrived every third tick, the robot rolling over from tick 10 on.
    fn record_gateway(path: &std::path::Path, tamper_frame: Option<usize>) {
        let keys = Keys::new("r1").unwrap();
        let mut file = McapWriter::create(path, &keys, "test", &BraceConfig::default()).unwrap();
        let (mut live, mut inbox, run) = (Live::default(), Inbox::default(), RunConfig::default());
        let mut log_time_ns = 0;
        let mut put = |file: &mut McapWriter, key: &str, payload: Vec<u8>| {
            log_time_ns += 1;
            file.write(&Received { key: key.to_string(), payload, log_time_ns }).unwrap();
        };
        let mut frames = 0;
        for tick in 1..=30u64 {
            let roll = if tick >= 10 { 0.05 * (tick - 9) as f64 } else { 0.0 };
            put(&mut file, &keys.sim_truth, truth(tick, roll).encode_to_vec());
            put(&mut file, &keys.estimator_state, state(tick).encode_to_vec());
            inbox.park("sim_truth", truth(tick, roll).encode_to_vec(), 0.0);
            inbox.park("estimator_state", state(tick).encode_to_vec(), 0.0);
            if tick % 3 == 0 {
                live.absorb(&mut inbox, &run);
                let mut frame = live.telemetry_frame();
                if tamper_frame == Some(frames) {
                    frame["estimate"]["com_world_m"][0] = serde_json::json!(9.0);
                }
                put(&mut file, &keys.gateway_telemetry, frame.to_string().into_bytes());
                frames += 1;
            }
        }
        file.finish().unwrap();
    }

    fn replay(path: &std::path::Path, config: BraceConfig) -> ReplayReport {
        let file = read_mcap(path).unwrap();
        replay_gateway(&file, path.to_path_buf(), "test".into(), config, None, 0.0).unwrap()
    }

    #[test]
    fn recorded_frames_replay_to_themselves_and_a_change_shows_at_its_frame() {
        let dir = std::env::temp_dir().join(format!("brace-frames-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("frames.mcap");
        record_gateway(&path, None);
        let report = replay(&path, BraceConfig::default());
        assert_eq!((report.ticks_replayed, report.messages_compared, report.not_compared), (10, 9, 1));
        assert_eq!(report.mismatches, 0, "{:?}", report.first_divergence);
        assert_eq!(report.messages_published, 20, "each frame's truth and estimate, once");

        // A tighter tilt limit: the replayed gateway calls the fall earlier than the recorded one.
        let mut strict = BraceConfig::default();
        strict.run.max_abs_tilt_rad = 0.12;
        let d = replay(&path, strict).first_divergence.unwrap();
        assert_eq!((d.tick, d.field.as_str()), (12, "fallen"), "{d:?}");

        record_gateway(&path, Some(4));
        let d = replay(&path, BraceConfig::default()).first_divergence.unwrap();
        assert_eq!((d.tick, d.field.as_str(), d.recorded.as_str()), (15, "estimate.com_world_m[0]", "9.0"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn json_differences_name_their_path_and_numbers_may_differ_within_the_tolerance() {
        let a = serde_json::json!({"x": [1.0, 2.0], "n": 3, "s": "a"});
        assert_eq!(json_difference(&a, &a.clone(), "", 0.0), None);
        let b = serde_json::json!({"x": [1.0, 2.5], "n": 3, "s": "a"});
        assert_eq!(json_difference(&a, &b, "", 0.0).unwrap().0, "x[1]");
        assert_eq!(json_difference(&a, &b, "", 0.6), None);
        let c = serde_json::json!({"x": [1.0, 2.0], "s": "a"});
        assert_eq!(json_difference(&a, &c, "", 0.0).unwrap(), ("n".into(), "3".into(), "absent".into()));
    }
}
