//! Recordings of the pub/sub traffic as MCAP: one channel per key expression (the topic is the key
//! as published), schema encoding `protobuf` with the message's full name and a FileDescriptorSet of
//! the proto/brace.proto types it reaches ([`schema_data`]), message encoding `protobuf`; `log_time`
//! is when the recorder received the message, `publish_time` the simulated time of the tick it
//! carries (a message without a header gets the latest tick's time). Chunks are zstd-compressed and
//! closed at least every second, so a recorder that is killed leaves a file whose complete chunks
//! still read.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg;
use prost_reflect::{DescriptorPool, MessageDescriptor};
use serde::Serialize;
use zenoh::Session;

/// A channel's metadata key that marks the simulator's ground truth ("true"): evaluation data that
/// no controller reads, kept apart by replay and by anyone testing a controller on a recording.
pub const TRUTH_METADATA: &str = "truth";

/// The file metadata's key that holds the configuration in force where the recording was made
/// (TOML): replay runs a node with it unless told otherwise.
pub const CONFIG_METADATA: &str = "config";

/// The message encoding of the gateway's telemetry frames (JSON text, no schema).
pub const JSON_ENCODING: &str = "json";

/// How long the writer leaves a chunk open at most.
const FLUSH_EVERY: Duration = Duration::from_secs(1);

/// The messages' descriptors, from the compiled proto/brace.proto.
pub fn descriptor_pool() -> &'static DescriptorPool {
    static POOL: std::sync::OnceLock<DescriptorPool> = std::sync::OnceLock::new();
    POOL.get_or_init(|| DescriptorPool::decode(msg::FILE_DESCRIPTOR_SET).expect("the compiled descriptor set decodes"))
}

/// The descriptor of the message `name` (brace.proto's name, `SensorFrame`).
pub fn message_descriptor(name: &str) -> Option<MessageDescriptor> {
    descriptor_pool().get_message_by_name(&format!("{}.{name}", msg::PACKAGE))
}

/// The schema data of `descriptor`'s channel: a FileDescriptorSet holding brace.proto with only the
/// top-level messages and enums the message reaches, and no source info (comments). A decoder needs
/// nothing more, and a summary section repeats each schema uncompressed: the whole file with its
/// comments is 35 kB a channel, more than a second of a channel's messages.
pub fn schema_data(descriptor: &MessageDescriptor) -> Vec<u8> {
    use prost::Message;
    use prost_reflect::{Kind, prost_types};
    fn top_level(m: &MessageDescriptor) -> MessageDescriptor {
        m.parent_message().map_or_else(|| m.clone(), |p| top_level(&p))
    }
    fn with_nested(m: MessageDescriptor, out: &mut Vec<MessageDescriptor>) {
        for n in m.child_messages() {
            with_nested(n, out);
        }
        out.push(m);
    }
    let (mut messages, mut enums) = (BTreeSet::new(), BTreeSet::new());
    let mut todo = vec![descriptor.clone()];
    while let Some(m) = todo.pop() {
        let top = top_level(&m);
        if !messages.insert(top.full_name().to_string()) {
            continue;
        }
        let mut within = Vec::new();
        with_nested(top, &mut within);
        for field in within.iter().flat_map(|m| m.fields()) {
            match field.kind() {
                Kind::Message(r) => todo.push(r),
                Kind::Enum(e) => match e.parent_message() {
                    Some(p) => todo.push(p),
                    None => {
                        enums.insert(e.full_name().to_string());
                    }
                },
                _ => {}
            }
        }
    }
    let file = descriptor.parent_file();
    let package = file.package_name().to_string();
    let full = |name: &Option<String>| format!("{package}.{}", name.as_deref().unwrap_or_default());
    let mut proto = file.file_descriptor_proto().clone();
    proto.message_type.retain(|m| messages.contains(&full(&m.name)));
    proto.enum_type.retain(|e| enums.contains(&full(&e.name)));
    proto.source_code_info = None;
    prost_types::FileDescriptorSet { file: vec![proto] }.encode_to_vec()
}

/// The header (tick and simulated time) of a message of type `descriptor`, read off the wire without
/// decoding the rest: None for a message type without a header or a message that does not set it,
/// an error for bytes that are not a protobuf message.
pub fn read_header(descriptor: &MessageDescriptor, payload: &[u8]) -> Result<Option<msg::Header>> {
    use prost::Message;
    use prost::encoding::{WireType, decode_key, decode_varint};
    let Some(number) = descriptor.get_field_by_name("header").map(|f| f.number()) else {
        return Ok(None);
    };
    let mut buf = payload;
    let mut header = None;
    while !buf.is_empty() {
        let (field, wire_type) = decode_key(&mut buf)?;
        let skip = match wire_type {
            WireType::Varint => {
                decode_varint(&mut buf)?;
                0
            }
            WireType::SixtyFourBit => 8,
            WireType::ThirtyTwoBit => 4,
            WireType::LengthDelimited => decode_varint(&mut buf)? as usize,
            _ => anyhow::bail!("group fields are not used by brace.proto"),
        };
        if skip > buf.len() {
            anyhow::bail!("a field runs past the message's end");
        }
        let (value, rest) = buf.split_at(skip);
        if field == number && wire_type == WireType::LengthDelimited {
            header = Some(msg::Header::decode(value)?); // the last one wins, as in a full decode
        }
        buf = rest;
    }
    Ok(header)
}

/// A header's simulated time, ns.
fn sim_time_ns(header: &msg::Header) -> u64 {
    (header.sim_time_s.max(0.0) * 1e9).round() as u64
}

/// One message as received: its key, its bytes, and when, ns since the Unix epoch.
pub struct Received {
    pub key: String,
    pub payload: Vec<u8>,
    pub log_time_ns: u64,
}

/// What a recording holds, per topic.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RecordingStats {
    pub path: PathBuf,
    pub messages: u64,
    /// Messages per topic.
    pub channels: BTreeMap<String, u64>,
    /// Messages on keys the catalogue does not name, written without a schema.
    pub unknown_messages: u64,
    /// Messages that did not decode as their key's message (written as they came).
    pub undecodable_messages: u64,
}

/// What a channel's messages are.
#[derive(Debug, Clone)]
enum Payload {
    /// A brace.proto message.
    Protobuf(MessageDescriptor),
    /// The gateway's telemetry frames (JSON with the simulated time in `t_s`).
    TelemetryFrame,
    /// Not a catalogued key's.
    Unknown,
}

/// The simulated time of a telemetry frame, ns (None: it has none, or is not JSON).
fn frame_time_ns(payload: &[u8]) -> Option<u64> {
    #[derive(serde::Deserialize)]
    struct FrameTime {
        t_s: Option<f64>,
    }
    let t = serde_json::from_slice::<FrameTime>(payload).ok()?.t_s?;
    Some((t.max(0.0) * 1e9).round() as u64)
}

/// An MCAP file being written: channels and schemas are added as their first message arrives.
pub struct McapWriter {
    writer: mcap::Writer<BufWriter<File>>,
    keys: Keys,
    /// Per topic: its channel id and what its messages are.
    channels: HashMap<String, (u16, Payload)>,
    latest_sim_time_ns: u64,
    stats: RecordingStats,
}

impl McapWriter {
    /// A new file at `path` for `keys`' robot; `source` says what was recorded, and `config` (the
    /// configuration in force where it was recorded) goes into the file's metadata with it.
    pub fn create(path: &Path, keys: &Keys, source: &str, config: &BraceConfig) -> Result<Self> {
        let file = File::create(path).with_context(|| format!("create {}", path.display()))?;
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(256 * 1024))
            .profile("")
            .library(format!("brace {}", env!("CARGO_PKG_VERSION")));
        let mut writer = options.create(BufWriter::new(file)).context("start the MCAP file")?;
        let metadata = BTreeMap::from([
            ("robot_id".to_string(), keys.robot_id.clone()),
            ("source".to_string(), source.to_string()),
            (CONFIG_METADATA.to_string(), toml::to_string(config)?),
        ]);
        writer.write_metadata(&mcap::records::Metadata { name: "brace".into(), metadata })?;
        Ok(McapWriter {
            writer,
            keys: keys.clone(),
            channels: HashMap::new(),
            latest_sim_time_ns: 0,
            stats: RecordingStats { path: path.to_path_buf(), ..Default::default() },
        })
    }

    /// Writes one received message on its key's channel.
    pub fn write(&mut self, received: &Received) -> Result<()> {
        let (channel_id, payload) = self.channel(&received.key)?;
        let publish_time = match &payload {
            Payload::Protobuf(d) => match read_header(d, &received.payload) {
                Ok(header) => header.as_ref().map(sim_time_ns),
                Err(_) => {
                    self.stats.undecodable_messages += 1;
                    None
                }
            },
            Payload::TelemetryFrame => frame_time_ns(&received.payload),
            Payload::Unknown => {
                self.stats.unknown_messages += 1;
                None
            }
        };
        if let Some(t) = publish_time {
            self.latest_sim_time_ns = self.latest_sim_time_ns.max(t);
        }
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.stats.messages as u32,
            log_time: received.log_time_ns,
            publish_time: publish_time.unwrap_or(self.latest_sim_time_ns),
        };
        self.writer.write_to_known_channel(&header, &received.payload)?;
        self.stats.messages += 1;
        *self.stats.channels.entry(received.key.clone()).or_default() += 1;
        Ok(())
    }

    /// The channel of `key`, added with its schema on first use.
    fn channel(&mut self, key: &str) -> Result<(u16, Payload)> {
        if let Some(c) = self.channels.get(key) {
            return Ok(c.clone());
        }
        let payload = match self.keys.message_of(key).and_then(message_descriptor) {
            Some(d) => Payload::Protobuf(d),
            None if key == self.keys.gateway_telemetry => Payload::TelemetryFrame,
            None => Payload::Unknown,
        };
        let (schema_id, encoding) = match &payload {
            Payload::Protobuf(d) => (self.writer.add_schema(d.full_name(), "protobuf", &schema_data(d))?, "protobuf"),
            Payload::TelemetryFrame => (0, JSON_ENCODING),
            Payload::Unknown => (0, "application/octet-stream"),
        };
        let mut metadata = BTreeMap::new();
        if key == self.keys.sim_truth {
            metadata.insert(TRUTH_METADATA.to_string(), "true".to_string());
        }
        let id = self.writer.add_channel(schema_id, key, encoding, &metadata)?;
        self.channels.insert(key.to_string(), (id, payload.clone()));
        Ok((id, payload))
    }

    /// Closes the open chunk: what is written so far reads even if the process dies.
    pub fn flush(&mut self) -> Result<()> {
        Ok(self.writer.flush()?)
    }

    /// Writes the summary and the footer.
    pub fn finish(mut self) -> Result<RecordingStats> {
        self.writer.finish().context("finish the MCAP file")?;
        Ok(self.stats)
    }
}

/// Now, ns since the Unix epoch.
pub fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Records what a session receives on some key expressions into an MCAP file: Zenoh's callbacks
/// only queue the samples; a thread of its own writes them.
pub struct Recorder {
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    sender: mpsc::Sender<Received>,
    writer: std::thread::JoinHandle<Result<RecordingStats>>,
}

impl Recorder {
    /// Subscribes to each of `exprs` on `session` and writes what arrives to `path`.
    pub async fn start(
        session: &Session,
        keys: &Keys,
        exprs: &[String],
        path: &Path,
        source: &str,
        config: &BraceConfig,
    ) -> Result<Self> {
        let mut file = McapWriter::create(path, keys, source, config)?;
        let (sender, queue) = mpsc::channel::<Received>();
        let writer = std::thread::Builder::new().name("brace-recorder".into()).spawn(move || {
            let mut last_flush = Instant::now();
            loop {
                match queue.recv_timeout(FLUSH_EVERY) {
                    Ok(received) => file.write(&received)?,
                    Err(mpsc::RecvTimeoutError::Timeout) => {}
                    Err(mpsc::RecvTimeoutError::Disconnected) => break,
                }
                if last_flush.elapsed() >= FLUSH_EVERY {
                    file.flush()?;
                    last_flush = Instant::now();
                }
            }
            file.finish()
        })?;
        let mut subscribers = Vec::new();
        for expr in exprs {
            let tx = sender.clone();
            let subscriber = session
                .declare_subscriber(expr.clone())
                .callback(move |sample| {
                    let received = Received {
                        key: sample.key_expr().as_str().to_string(),
                        payload: sample.payload().to_bytes().into_owned(),
                        log_time_ns: now_ns(),
                    };
                    let _ = tx.send(received);
                })
                .await
                .map_err(|e| anyhow::anyhow!("subscribe {expr}: {e}"))?;
            subscribers.push(subscriber);
        }
        Ok(Recorder { subscribers, sender, writer })
    }

    /// Writes a message that no subscription brought (a query's answer), after what is queued.
    pub fn write(&self, received: Received) {
        let _ = self.sender.send(received);
    }

    /// Stops listening, writes what is queued and finishes the file.
    pub async fn stop(self) -> Result<RecordingStats> {
        let Recorder { subscribers, sender, writer } = self;
        for s in subscribers {
            s.undeclare().await.map_err(|e| anyhow::anyhow!("undeclare the recorder: {e}"))?;
        }
        drop(sender);
        tokio::task::spawn_blocking(move || writer.join().map_err(|_| anyhow::anyhow!("the recorder panicked"))?)
            .await?
    }
}

/// The key expressions a recording of robot `robot_id` subscribes to: each of `given` that starts
/// with "brace/" as it is, any other under brace/<robot_id>/; none given: every key of the robot.
pub fn record_exprs(robot_id: &str, given: &[String]) -> Vec<String> {
    let prefix = format!("brace/{robot_id}/");
    if given.is_empty() {
        return vec![format!("{prefix}**")];
    }
    given.iter().map(|e| if e.starts_with("brace/") { e.clone() } else { format!("{prefix}{e}") }).collect()
}

/// Whether any of `exprs` (key expressions) matches `key`.
pub fn records_key(exprs: &[String], key: &str) -> bool {
    use zenoh::key_expr::KeyExpr;
    let Ok(key) = KeyExpr::try_from(key) else { return false };
    exprs.iter().any(|e| KeyExpr::try_from(e.as_str()).is_ok_and(|e| e.intersects(&key)))
}

/// The scene in force, as the simulator answers it on sim/scene (None: no answer within 2 s).
pub async fn query_scene(session: &Session, keys: &Keys) -> Option<Vec<u8>> {
    let replies = session.get(keys.sim_scene.clone()).timeout(Duration::from_secs(2)).await.ok()?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            return Some(sample.payload().to_bytes().into_owned());
        }
    }
    None
}

/// A recorded message.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub topic: String,
    /// brace.proto's name of its message (`SensorFrame`), None on a channel without a schema.
    pub message: Option<String>,
    pub truth: bool,
    pub publish_time_ns: u64,
    pub data: Vec<u8>,
}

/// A recording as read: its messages in file order, whether it ended properly (a file cut short, its
/// writer killed, reads up to its last complete chunk), and the configuration it was made with.
pub struct Recording {
    pub messages: Vec<Recorded>,
    pub complete: bool,
    /// The file metadata's configuration (TOML), if it holds one.
    config: Option<String>,
}

impl Recording {
    /// The configuration the recording was made with.
    pub fn config(&self) -> Result<BraceConfig> {
        let text = self.config.as_deref().context("no recorded configuration (pass --config)")?;
        toml::from_str(text).context("the recorded configuration")
    }
}

/// Reads a recording (the file once).
pub fn read_mcap(path: &Path) -> Result<Recording> {
    let bytes = std::fs::read(path).with_context(|| format!("read {}", path.display()))?;
    let mut config = None;
    // The metadata comes first, outside the chunks.
    for record in mcap::read::LinearReader::new(&bytes)? {
        match record {
            Ok(mcap::records::Record::Metadata(m)) if m.name == "brace" => {
                config = m.metadata.get(CONFIG_METADATA).cloned();
                break;
            }
            Ok(mcap::records::Record::Chunk { .. }) | Err(_) => break,
            Ok(_) => {}
        }
    }
    let prefix = format!("{}.", msg::PACKAGE);
    let mut messages = Vec::new();
    let mut complete = true;
    for item in mcap::MessageStream::new(&bytes).with_context(|| format!("{}: not an MCAP file", path.display()))? {
        let Ok(m) = item else {
            complete = false;
            break;
        };
        let message = m.channel.schema.as_ref().and_then(|s| s.name.strip_prefix(&prefix)).map(str::to_string);
        messages.push(Recorded {
            topic: m.channel.topic.clone(),
            message,
            truth: m.channel.metadata.get(TRUTH_METADATA).is_some_and(|v| v == "true"),
            publish_time_ns: m.publish_time,
            data: m.data.into_owned(),
        });
    }
    Ok(Recording { messages, complete, config })
}

/// Whether `path` names an MCAP file (by its extension).
pub fn is_mcap(path: &Path) -> bool {
    path.extension().is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    fn state(tick: u64) -> msg::BaseState {
        let header = Some(msg::Header { tick, sim_time_s: tick as f64 * 0.002 });
        msg::BaseState {
            header,
            com_position_world_m: Some(msg::Vec3::from_array([0.1, -0.2, 0.7])),
            ..Default::default()
        }
    }

    #[test]
    fn the_header_is_read_off_the_wire_and_garbage_is_refused() {
        let d = message_descriptor("BaseState").unwrap();
        let header = read_header(&d, &state(7).encode_to_vec()).unwrap().unwrap();
        assert_eq!((header.tick, header.sim_time_s), (7, 0.014));
        assert_eq!(read_header(&d, &msg::BaseState::default().encode_to_vec()).unwrap(), None, "no header set");
        let scene = message_descriptor("Scenario").unwrap();
        assert_eq!(read_header(&scene, &msg::Scenario::default().encode_to_vec()).unwrap(), None, "no header field");
        assert!(read_header(&d, &[0x0a, 0x50, 0x01]).is_err(), "a length past the end");
    }

    #[test]
    fn each_messages_schema_holds_every_type_it_reaches_and_no_comments() {
        let full = descriptor_pool();
        for m in full.all_messages() {
            let data = schema_data(&m);
            // The pool refuses a set that names a type it does not hold.
            let pool = DescriptorPool::decode(data.as_slice()).unwrap_or_else(|e| panic!("{}: {e}", m.full_name()));
            let pruned = pool.get_message_by_name(m.full_name()).unwrap();
            assert_eq!(pruned.descriptor_proto(), m.descriptor_proto(), "{}", m.full_name());
            assert!(pool.files().all(|f| f.file_descriptor_proto().source_code_info.is_none()));
            assert!(data.len() < msg::FILE_DESCRIPTOR_SET.len() / 2, "{}: {} bytes", m.full_name(), data.len());
        }
        // A message reaching an enum keeps it: the step plan's stance foot.
        let pool = DescriptorPool::decode(schema_data(&message_descriptor("StepPlan").unwrap()).as_slice());
        assert!(pool.unwrap().all_enums().count() > 0);
    }

    #[test]
    fn a_written_recording_reads_back_with_its_schemas_times_and_truth_mark() {
        let dir = std::env::temp_dir().join(format!("brace-recording-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("r.mcap");
        let keys = Keys::new("r1").unwrap();
        let mut file = McapWriter::create(&path, &keys, "test", &BraceConfig::default()).unwrap();
        let sent = [
            (keys.estimator_state.clone(), state(3).encode_to_vec()),
            (keys.sim_truth.clone(), msg::GroundTruth::default().encode_to_vec()),
            ("brace/r1/not/in/catalogue".to_string(), vec![1, 2, 3]),
        ];
        for (i, (key, payload)) in sent.iter().enumerate() {
            file.write(&Received { key: key.clone(), payload: payload.clone(), log_time_ns: 1000 + i as u64 }).unwrap();
        }
        let stats = file.finish().unwrap();
        assert_eq!((stats.messages, stats.unknown_messages, stats.channels.len()), (3, 1, 3));
        let recording = read_mcap(&path).unwrap();
        let (read, complete) = (&recording.messages, recording.complete);
        assert!(complete);
        assert_eq!(
            read.iter().map(|m| m.topic.as_str()).collect::<Vec<_>>(),
            sent.iter().map(|s| s.0.as_str()).collect::<Vec<_>>()
        );
        assert_eq!(
            (read[0].message.as_deref(), read[0].publish_time_ns, read[0].truth),
            (Some("BaseState"), 6_000_000, false)
        );
        // A message without a header takes the latest tick's time.
        assert_eq!(
            (read[1].message.as_deref(), read[1].publish_time_ns, read[1].truth),
            (Some("GroundTruth"), 6_000_000, true)
        );
        assert_eq!((read[2].message.as_deref(), read[2].data.as_slice()), (None, [1u8, 2, 3].as_slice()));
        assert_eq!(recording.config().unwrap(), BraceConfig::default());
        // Cut short (its writer killed), a file reads up to where it is whole.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        assert!(read_mcap(&path).is_ok_and(|r| !r.complete));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
