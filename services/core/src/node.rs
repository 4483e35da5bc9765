//! The node runtime: a Zenoh session from config, liveliness tokens, and typed publish/decode.
//!
//! Topology of the embedded default: the launcher (`brace up` / `brace run`) is the hub and listens on
//! `zenoh.endpoint` (loopback); the simulator and any `brace service NAME` connect to it. Multicast
//! scouting is off and every process listens on loopback only, so nothing leaves the machine and
//! two stacks on different endpoints never hear each other.

use std::time::Duration;

use anyhow::{Context, Result};
use prost::Message;
use zenoh::Session;
use zenoh::key_expr::KeyExpr;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Sample;

use crate::config::ZenohConfig;

/// Whether this process listens on the shared endpoint or connects to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Hub,
    Member,
}

/// Environment overrides, applied after the config file: BRACE_ZENOH_ENDPOINT, BRACE_ZENOH_MODE,
/// BRACE_ZENOH_CONNECT (comma separated).
pub fn apply_env(cfg: &mut ZenohConfig) {
    if let Ok(e) = std::env::var("BRACE_ZENOH_ENDPOINT") {
        cfg.endpoint = e;
    }
    if let Ok(m) = std::env::var("BRACE_ZENOH_MODE") {
        cfg.mode = m;
    }
    if let Ok(c) = std::env::var("BRACE_ZENOH_CONNECT") {
        cfg.connect = c.split(',').filter(|s| !s.is_empty()).map(str::to_string).collect();
    }
}

/// `cfg.config_file` read, or zenoh's defaults when it is "".
fn config_file(cfg: &ZenohConfig) -> Result<zenoh::Config> {
    if cfg.config_file.is_empty() {
        return Ok(zenoh::Config::default());
    }
    zenoh::Config::from_file(&cfg.config_file)
        .map_err(|e| anyhow::anyhow!("zenoh config file {}: {e}", cfg.config_file))
}

/// Builds the zenoh::Config for `role`. Returns an error (never exits) on a bad file or value.
pub fn zenoh_config(cfg: &ZenohConfig, role: Role) -> Result<zenoh::Config> {
    let mut z = config_file(cfg)?;
    let set = |z: &mut zenoh::Config, key: &str, value: String| {
        z.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))
    };
    if !matches!(cfg.mode.as_str(), "peer" | "client") {
        anyhow::bail!("zenoh.mode must be \"peer\" or \"client\", not {:?}", cfg.mode);
    }
    set(&mut z, "mode", format!("{:?}", cfg.mode))?;
    let mut listen = cfg.listen.clone();
    let mut connect = cfg.connect.clone();
    match role {
        Role::Hub => listen.push(cfg.endpoint.clone()),
        Role::Member => connect.push(cfg.endpoint.clone()),
    }
    if cfg.mode == "peer" && listen.is_empty() {
        // Zenoh's default listens on every interface; brace stays on loopback unless told otherwise.
        listen.push("tcp/127.0.0.1:0".into());
    }
    if cfg.mode == "client" {
        listen.clear();
    }
    set(&mut z, "listen/endpoints", serde_json::to_string(&listen)?)?;
    set(&mut z, "connect/endpoints", serde_json::to_string(&connect)?)?;
    set(&mut z, "scouting/multicast/enabled", "false".into())?;
    Ok(z)
}

pub async fn open_session(cfg: &ZenohConfig, role: Role) -> Result<Session> {
    let z = zenoh_config(cfg, role)?;
    zenoh::open(z).await.map_err(|e| anyhow::anyhow!("cannot open zenoh session ({role:?} on {}): {e}", cfg.endpoint))
}

/// A Zenoh router listening on `cfg.endpoint` (and `cfg.listen`), multicast scouting off: the hub
/// of a deployment whose processes each connect to it in client mode (`brace router`, the
/// containers' router). `cfg.config_file` is applied first, as for a session.
pub async fn open_router(cfg: &ZenohConfig) -> Result<Session> {
    let mut z = config_file(cfg)?;
    let mut listen = cfg.listen.clone();
    listen.push(cfg.endpoint.clone());
    for (key, value) in [
        ("mode", "\"router\"".to_string()),
        ("listen/endpoints", serde_json::to_string(&listen)?),
        ("connect/endpoints", serde_json::to_string(&cfg.connect)?),
        ("scouting/multicast/enabled", "false".to_string()),
    ] {
        z.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))?;
    }
    zenoh::open(z).await.map_err(|e| anyhow::anyhow!("cannot start a zenoh router on {}: {e}", cfg.endpoint))
}

/// Declares every message key of `keys` on `session` once, one after the other, and returns the
/// declarations for the caller to hold as long as the session. Publishers declare their key's wire
/// id on first use and undeclare it when the last one goes; services started together, or stopped
/// while the next run's start (a warm stack), race on that, and zenoh then drops a publisher's
/// interest with an "unknown scope" error. With the ids held, no publisher declares or undeclares one.
pub async fn declare_message_keys(session: &Session, keys: &crate::keys::Keys) -> Result<Vec<KeyExpr<'static>>> {
    let mut declared = Vec::with_capacity(keys.message_keys().len());
    for key in keys.message_keys() {
        let key_expr = session
            .declare_keyexpr(key.clone())
            .await
            .map_err(|e| anyhow::anyhow!("declare key expression {key}: {e}"))?;
        declared.push(key_expr);
    }
    Ok(declared)
}

/// A publisher for per-tick data: reliable, blocking on congestion (lockstep must never lose a
/// tick), express (no batching delay), declared once and reused.
pub async fn tick_publisher(session: &Session, key: &str) -> Result<Publisher<'static>> {
    session
        .declare_publisher(key.to_string())
        .congestion_control(CongestionControl::Block)
        .priority(Priority::RealTime)
        .express(true)
        .await
        .map_err(|e| anyhow::anyhow!("declare publisher {key}: {e}"))
}

/// Decodes a protobuf payload, naming the key on failure.
pub fn decode<M: Message + Default>(sample: &Sample) -> Result<M> {
    let bytes = sample.payload().to_bytes();
    M::decode(bytes.as_ref()).with_context(|| format!("cannot decode payload on {}", sample.key_expr()))
}

/// What a lockstep service does with an input stamped `tick` ([`TickReplay::check`]).
#[derive(Debug, PartialEq)]
pub enum TickAction {
    /// The tick was answered already (the simulator re-sends while it waits): send this again.
    Replay(Vec<u8>),
    /// An older tick of the current run: ignore it.
    Ignore,
    /// A new tick (tick 0 after later ones is a new run): compute the answer and [`TickReplay::store`] it.
    Compute,
}

/// The last answer of a per-tick service, so re-sent inputs get the same answer and stale ones none.
#[derive(Debug, Default)]
pub struct TickReplay {
    last: Option<(u64, Vec<u8>)>,
}

impl TickReplay {
    pub fn check(&self, tick: u64) -> TickAction {
        match &self.last {
            Some((last, bytes)) if *last == tick => TickAction::Replay(bytes.clone()),
            Some((last, _)) if tick < *last && tick != 0 => TickAction::Ignore,
            _ => TickAction::Compute,
        }
    }

    pub fn store(&mut self, tick: u64, bytes: &[u8]) {
        self.last = Some((tick, bytes.to_vec()));
    }
}

/// Whether the MPC answers `tick` (services/mpc answers by it, control in lockstep waits by it): every
/// `every`-th tick, and with `solve_on_stance_switch` a tick whose plan has another stance foot
/// (`plan_stance`) than the newest answer was solved for (`newest_answer_stance`): a touchdown
/// between MPC ticks.
pub fn mpc_answers_tick(
    tick: u64,
    every: u64,
    solve_on_stance_switch: bool,
    plan_stance: Option<i32>,
    newest_answer_stance: Option<i32>,
) -> bool {
    tick.is_multiple_of(every)
        || (solve_on_stance_switch
            && matches!((plan_stance, newest_answer_stance), (Some(plan), Some(answer)) if plan != answer))
}

/// The tick a message answers (0 without a header: a message from before the first tick).
pub fn tick_of(header: Option<crate::msg::Header>) -> u64 {
    header.map(|h| h.tick).unwrap_or(0)
}

/// Fault injection for tests of a slow node: `BRACE_FAULT_ANSWER_DELAY_US` (read once per process;
/// `brace service NAME` runs one node a process) holds each of the node's answers this long before it
/// is published. None: unset or 0. Never set in a deployment.
pub fn answer_delay() -> Option<Duration> {
    static DELAY: std::sync::OnceLock<Option<Duration>> = std::sync::OnceLock::new();
    *DELAY.get_or_init(|| {
        let us: u64 = std::env::var("BRACE_FAULT_ANSWER_DELAY_US").ok()?.parse().ok()?;
        (us > 0).then(|| Duration::from_micros(us))
    })
}

/// Blocks the calling thread for [`answer_delay`], if set: a node computing in its subscriber's
/// callback calls it just before publishing an answer.
pub fn hold_answer() {
    if let Some(d) = answer_delay() {
        std::thread::sleep(d);
    }
}

/// The newest message of one input of a per-tick join: a node that answers tick k from several
/// inputs keeps one slot per input and answers once every slot holds tick k. Older ticks are dropped;
/// tick 0 (a new run) always replaces.
#[derive(Debug)]
pub struct TickSlot<T> {
    latest: Option<(u64, T)>,
}

impl<T> Default for TickSlot<T> {
    fn default() -> Self {
        TickSlot { latest: None }
    }
}

impl<T> TickSlot<T> {
    pub fn offer(&mut self, tick: u64, item: T) {
        if self.latest.as_ref().is_none_or(|(t, _)| *t <= tick) || tick == 0 {
            self.latest = Some((tick, item));
        }
    }
    /// The item of `tick`, if that is the newest held.
    pub fn at(&self, tick: u64) -> Option<&T> {
        self.latest.as_ref().filter(|(t, _)| *t == tick).map(|(_, v)| v)
    }
    /// The newest item at or before `tick`, with its tick.
    pub fn latest_up_to(&self, tick: u64) -> Option<(u64, &T)> {
        self.latest.as_ref().filter(|(t, _)| *t <= tick).map(|(t, v)| (*t, v))
    }
}

/// Holds the service's liveliness token (`alive/<service>`) until `shutdown` turns true (or its
/// sender is gone), then withdraws it. A service's `run` ends with this after declaring its entities.
pub async fn stay_alive_until_shutdown(
    session: &Session,
    keys: &crate::keys::Keys,
    service: &str,
    mut shutdown: tokio::sync::watch::Receiver<bool>,
) -> Result<()> {
    let token = session
        .liveliness()
        .declare_token(keys.alive(service))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness token for {service}: {e}"))?;
    while !*shutdown.borrow() {
        if shutdown.changed().await.is_err() {
            break;
        }
    }
    let _ = token.undeclare().await;
    Ok(())
}

/// Waits until every service in `names` holds a liveliness token, or fails after `timeout` naming
/// the missing ones.
pub async fn wait_alive(session: &Session, keys: &crate::keys::Keys, names: &[&str], timeout: Duration) -> Result<()> {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let replies = session
            .liveliness()
            .get(keys.alive_all())
            .timeout(Duration::from_millis(500))
            .await
            .map_err(|e| anyhow::anyhow!("liveliness query: {e}"))?;
        let mut alive = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result()
                && let Some(s) = keys.service_of_alive_key(sample.key_expr().as_str())
            {
                alive.push(s.to_string());
            }
        }
        let missing: Vec<&str> = names.iter().copied().filter(|n| !alive.iter().any(|a| a == n)).collect();
        if missing.is_empty() {
            return Ok(());
        }
        if tokio::time::Instant::now() >= deadline {
            anyhow::bail!("services not alive after {:.1} s: {}", timeout.as_secs_f64(), missing.join(", "));
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_replay_answers_again_ignores_old_ticks_and_restarts_at_zero() {
        let mut r = TickReplay::default();
        assert_eq!(r.check(0), TickAction::Compute);
        r.store(5, b"five");
        assert_eq!(r.check(5), TickAction::Replay(b"five".to_vec()));
        assert_eq!(r.check(4), TickAction::Ignore);
        assert_eq!(r.check(6), TickAction::Compute);
        assert_eq!(r.check(0), TickAction::Compute, "a new run");
    }

    #[test]
    fn default_config_stays_on_loopback_without_multicast() {
        let cfg = ZenohConfig::default();
        for role in [Role::Hub, Role::Member] {
            let z = zenoh_config(&cfg, role).unwrap();
            let text = format!("{z}");
            assert!(text.contains("127.0.0.1"), "{text}");
            assert!(!text.contains("0.0.0.0") && !text.contains("[::]"), "{text}");
        }
    }
}
