//! `brace bench gateway`: the gateway under load, on a real-time stack (as `brace up` runs it).
//!
//! One run, three spans of wall time: a warm-up, then `phase_s` without load, then `phase_s` with a
//! loopback load generator sending GET /api/v1/state at `rate` per second (open loop: each request
//! has a scheduled time and its latency counts from it, so a stalled server cannot hide its queue).
//! Throughout, a WebSocket client reads the telemetry and times each frame from the simulator's
//! publish time of its tick. From the simulator's status stream: deadline misses and the tick
//! latency (sensor publish -> joint command received) of each span, from the statuses received in it
//! (each carries the round trips of the second before it). With `browser`, a third span follows in
//! which headless Chromium opens the dashboard and reports its own frame latency (a span of its own:
//! the browser loads the machine more than the gateway does).

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use brace_core::RobotModel;
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{self, SimStatus};
use brace_core::node::{decode, wait_alive};
use futures_util::StreamExt;
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::launcher::{self, Services, SimProcess};

pub struct GatewayBenchOptions {
    pub root: PathBuf,
    pub config: BraceConfig,
    pub config_path: Option<PathBuf>,
    pub scenario: String,
    pub controller: Option<String>,
    pub phase_s: f64,
    pub warmup_s: f64,
    /// Spans without and with load alternate this many times (pooled in the report).
    pub rounds: usize,
    pub rate_per_s: f64,
    pub connections: usize,
    pub browser: bool,
}

fn unix_now_s() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// What the simulator's statuses said while a span lasted.
#[derive(Default)]
struct Span {
    round_trips_us: Vec<f64>,
    misses: u64,
    ticks: u64,
    telemetry_latency_ms: Vec<f64>,
}

impl Span {
    fn report(self) -> Value {
        let (misses, ticks) = (self.misses, self.ticks);
        let mut rt = crate::stats::summary(self.round_trips_us);
        rt["unit"] = json!("us");
        let mut tl = crate::stats::summary(self.telemetry_latency_ms);
        tl["unit"] = json!("ms");
        json!({"deadline_misses": misses, "ticks": ticks, "tick_latency_us": rt, "telemetry_latency_ms": tl})
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Phase {
    Warmup,
    Idle,
    Load,
    Browser,
    Done,
}

/// One keep-alive HTTP/1.1 GET; the body is read whole (by Content-Length).
async fn get(stream: &mut tokio::net::TcpStream, buf: &mut Vec<u8>, path: &str) -> Result<u16> {
    stream.write_all(format!("GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").as_bytes()).await?;
    buf.clear();
    let mut chunk = [0u8; 16384];
    loop {
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            anyhow::bail!("connection closed");
        }
        buf.extend_from_slice(&chunk[..n]);
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&buf[..end]).to_ascii_lowercase();
            let status: u16 = head.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
            let len: usize = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .and_then(|v| v.trim().parse().ok())
                .context("no content-length")?;
            while buf.len() < end + 4 + len {
                let n = stream.read(&mut chunk).await?;
                if n == 0 {
                    anyhow::bail!("connection closed");
                }
                buf.extend_from_slice(&chunk[..n]);
            }
            return Ok(status);
        }
    }
}

/// Open-loop load: `rate` requests per second for `duration`, over `connections` keep-alive
/// connections. Latency counts from each request's scheduled time. Runs on its own thread and
/// runtime, like a separate load-generator process would, not on the services' workers.
struct LoadResult {
    requests: usize,
    latencies_us: Vec<f64>,
    errors: usize,
    elapsed_s: f64,
}

fn load(addr: std::net::SocketAddr, rate: f64, duration: Duration, connections: usize) -> Result<LoadResult> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async move {
        let n_total = (rate * duration.as_secs_f64()).round() as usize;
        let (tx, rx) = async_channel(n_total);
        let latencies = Arc::new(Mutex::new(Vec::with_capacity(n_total)));
        let errors = Arc::new(Mutex::new(0usize));
        let mut workers = Vec::new();
        for _ in 0..connections {
            let (rx, latencies, errors) = (rx.clone(), latencies.clone(), errors.clone());
            workers.push(tokio::spawn(async move {
                let mut stream = tokio::net::TcpStream::connect(addr).await.ok();
                let mut buf = Vec::new();
                while let Ok(scheduled) = rx.recv().await {
                    let ok = match stream.as_mut() {
                        Some(s) => matches!(get(s, &mut buf, "/api/v1/state").await, Ok(200)),
                        None => false,
                    };
                    if ok {
                        latencies.lock().unwrap().push(scheduled.elapsed().as_secs_f64() * 1e6);
                    } else {
                        *errors.lock().unwrap() += 1;
                        stream = tokio::net::TcpStream::connect(addr).await.ok();
                    }
                }
            }));
        }
        let start = tokio::time::Instant::now();
        let period = Duration::from_secs_f64(1.0 / rate);
        for i in 0..n_total {
            let at = start + period * i as u32;
            tokio::time::sleep_until(at).await;
            let _ = tx.send(at.into_std()).await;
        }
        drop(tx);
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        for w in workers {
            let _ = tokio::time::timeout_at(deadline, w).await;
        }
        let elapsed_s = start.elapsed().as_secs_f64();
        let latencies_us = std::mem::take(&mut *latencies.lock().unwrap());
        let errors = *errors.lock().unwrap();
        Ok(LoadResult { requests: n_total, latencies_us, errors, elapsed_s })
    })
}

/// A bounded MPMC channel of scheduled times (tokio's mpsc has one receiver; a mutex around it is
/// enough at 1 kHz).
fn async_channel(cap: usize) -> (tokio::sync::mpsc::Sender<Instant>, SharedReceiver) {
    let (tx, rx) = tokio::sync::mpsc::channel(cap.max(1));
    (tx, SharedReceiver(Arc::new(tokio::sync::Mutex::new(rx))))
}

#[derive(Clone)]
struct SharedReceiver(Arc<tokio::sync::Mutex<tokio::sync::mpsc::Receiver<Instant>>>);

impl SharedReceiver {
    async fn recv(&self) -> Result<Instant, ()> {
        self.0.lock().await.recv().await.ok_or(())
    }
}

pub async fn run(opts: GatewayBenchOptions) -> Result<Value> {
    let root = opts.root.clone();
    let config = opts.config.clone();
    let (mut scenario, _) = brace_core::scenario::load(&root, &opts.scenario)?;
    if let Some(c) = &opts.controller {
        scenario.controller = c.clone();
    }
    let mut config_z = config.zenoh.clone();
    let model = Arc::new(RobotModel::from_file(root.join(brace_core::model::DEFAULT_MODEL_PATH))?);
    let keys = Keys::new(&config.robot_id)?;
    let (session, _) = launcher::open_private_hub(&mut config_z).await?;
    let services = Services::start(&session, &keys, model, &config, &scenario, true, &[])?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let expected = launcher::health_watch_list(false);
    let gateway = brace_gateway::Gateway::start(
        &session,
        &keys,
        brace_gateway::Options {
            root: root.clone(),
            config: config.clone(),
            port: Some(0),
            expected_services: expected,
        },
        stop_rx,
    )
    .await?;
    let sim = SimProcess::spawn(&root, opts.config_path.as_deref(), &keys.robot_id, &config_z.endpoint, true, None)?;
    let phase = Arc::new(Mutex::new(Phase::Warmup));
    let spans = Arc::new(Mutex::new([Span::default(), Span::default(), Span::default()]));
    let result: Result<Value> = async {
        wait_alive(&session, &keys, &launcher::stack_members_all(), Duration::from_secs(60)).await?;
        let req = msg::ResetRequest { scenario: Some(scenario.clone()), mode: msg::TimingMode::RealTime as i32 };
        launcher::reset(&session, &keys, &req).await?;
        let (p, s) = (phase.clone(), spans.clone());
        // Deadline misses and ticks are counters: each status adds its increase to the span it arrives in.
        let prev: Mutex<Option<(u64, u64)>> = Mutex::new(None);
        let _status = session
            .declare_subscriber(keys.sim_status.clone())
            .callback(move |sample| {
                let Ok(st) = decode::<SimStatus>(&sample) else { return };
                let tick = st.header.map(|h| h.tick).unwrap_or(0);
                let (d_misses, d_ticks) = match prev.lock().unwrap().replace((st.deadline_misses, tick)) {
                    Some((m, t)) => (st.deadline_misses.saturating_sub(m), tick.saturating_sub(t)),
                    None => (0, 0),
                };
                let i = match *p.lock().unwrap() {
                    Phase::Idle => 0,
                    Phase::Load => 1,
                    Phase::Browser => 2,
                    _ => return,
                };
                let mut spans = s.lock().unwrap();
                let span = &mut spans[i];
                span.round_trips_us.extend(st.command_round_trip_samples_us.iter().map(|&x| f64::from(x)));
                span.misses += d_misses;
                span.ticks += d_ticks;
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribe status: {e}"))?;
        // The telemetry client (stands in for a browser; `browser` adds a real one).
        let url = format!("ws://{}/api/v1/telemetry", gateway.addr);
        let (ws, _) = tokio_tungstenite::connect_async(url.as_str()).await.context("telemetry WebSocket")?;
        let (p, s) = (phase.clone(), spans.clone());
        let ws_task = tokio::spawn(async move {
            let (_tx, mut rx) = ws.split();
            while let Some(Ok(m)) = rx.next().await {
                let now = unix_now_s();
                let i = match *p.lock().unwrap() {
                    Phase::Idle => 0,
                    Phase::Load => 1,
                    Phase::Browser => 2,
                    Phase::Done => break,
                    Phase::Warmup => continue,
                };
                if let Ok(text) = m.to_text()
                    && let Ok(v) = serde_json::from_str::<Value>(text)
                    && let Some(t) = v["publish_unix_time_s"].as_f64()
                {
                    s.lock().unwrap()[i].telemetry_latency_ms.push((now - t) * 1e3);
                }
            }
        });
        tokio::time::sleep(Duration::from_secs_f64(opts.warmup_s)).await;
        let (mut requests, mut lat_us, mut errors, mut load_s) = (0, Vec::new(), 0, 0.0);
        for _ in 0..opts.rounds {
            *phase.lock().unwrap() = Phase::Idle;
            tokio::time::sleep(Duration::from_secs_f64(opts.phase_s)).await;
            *phase.lock().unwrap() = Phase::Load;
            let (addr, rate, conns) = (gateway.addr, opts.rate_per_s, opts.connections);
            let duration = Duration::from_secs_f64(opts.phase_s);
            let r = tokio::task::spawn_blocking(move || load(addr, rate, duration, conns)).await??;
            requests += r.requests;
            lat_us.extend(r.latencies_us);
            errors += r.errors;
            load_s += r.elapsed_s;
            // The status covering the last second of load is still on its way.
            tokio::time::sleep(Duration::from_millis(1100)).await;
        }
        let ok = lat_us.len();
        let mut latency = crate::stats::summary(lat_us);
        latency["unit"] = json!("us");
        let load_report = json!({
            "path": "/api/v1/state", "requests": requests, "ok": ok, "errors": errors,
            "offered_per_s": opts.rate_per_s, "achieved_per_s": ok as f64 / load_s, "connections": opts.connections,
            "latency_us": latency,
        });
        let browser = if opts.browser {
            *phase.lock().unwrap() = Phase::Browser;
            let script = root.join("dashboard/tests/latency.mjs");
            let out = tokio::process::Command::new("node")
                .arg(script)
                .arg(&gateway.url)
                .arg(format!("{}", opts.phase_s))
                .current_dir(root.join("dashboard"))
                .output()
                .await
                .context("node (for --browser)")?;
            let text = String::from_utf8_lossy(&out.stdout);
            if !out.status.success() {
                anyhow::bail!("browser latency: {}{}", text, String::from_utf8_lossy(&out.stderr));
            }
            Some(serde_json::from_str::<Value>(text.lines().last().unwrap_or("null"))?)
        } else {
            None
        };
        *phase.lock().unwrap() = Phase::Done;
        ws_task.abort();
        let [idle, loaded, with_browser] = std::mem::take(&mut *spans.lock().unwrap());
        let (idle, loaded) = (idle.report(), loaded.report());
        let with_browser = browser.as_ref().map(|_| with_browser.report());
        let ratio = |k: &str| {
            let a = idle["tick_latency_us"][k].as_f64()?;
            let b = loaded["tick_latency_us"][k].as_f64()?;
            Some(b / a)
        };
        Ok(json!({
            "scenario": scenario.name,
            "controller": scenario.controller,
            "phase_s": opts.phase_s,
            "rounds": opts.rounds,
            "without_load": idle,
            "with_load": loaded,
            "load": load_report,
            "tick_latency_p99_ratio_load_over_idle": ratio("p99"),
            "tick_latency_p50_ratio_load_over_idle": ratio("p50"),
            "browser_telemetry_latency_ms": browser,
            "with_browser": with_browser,
        }))
    }
    .await;
    sim.shutdown(&session, &keys, Duration::from_secs(5)).await;
    let _ = stop_tx.send(true);
    let _ = gateway.join().await;
    let _ = services.stop().await;
    let _ = session.close().await;
    result
}
