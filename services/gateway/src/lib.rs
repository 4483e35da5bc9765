//! brace's gateway: the REST API (`/api/v1/...`, described by `/api/v1/openapi.json`), WebSocket
//! telemetry and the browser dashboard, on the same Zenoh network as the services.
//!
//! - `api`: request bodies, their validation and the push rate limit (pure).
//! - `live`: the newest message of each key folded into state and telemetry JSON (pure).
//! - `openapi`: the API's document.
//! - `http`: the axum routes; validated requests leave through a bus channel.
//! - `node`: Zenoh subscriptions, the telemetry ticker, and the bus's network side.

pub mod api;
pub mod http;
pub mod live;
pub mod node;
pub mod openapi;

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Context, Result};
use brace_core::config::{BraceConfig, GatewayConfig, Section};
use brace_core::keys::Keys;
use tokio::sync::{mpsc, watch};
use zenoh::Session;

use crate::api::TokenBucket;
use crate::http::AppState;
use crate::live::{Inbox, Live};

/// The bearer token in force: BRACE_GATEWAY_TOKEN, else `gateway.token`; empty means none.
pub fn token_from(cfg: &GatewayConfig) -> Option<String> {
    let t = std::env::var("BRACE_GATEWAY_TOKEN").unwrap_or_else(|_| cfg.token.clone());
    Some(t).filter(|t| !t.is_empty())
}

/// The address to bind (BRACE_GATEWAY_BIND overrides `gateway.bind`); anything but loopback is
/// refused without a token.
pub fn bind_address(cfg: &GatewayConfig, port: u16, token: Option<&str>) -> Result<SocketAddr> {
    let bind = std::env::var("BRACE_GATEWAY_BIND").unwrap_or_else(|_| cfg.bind.clone());
    let ip: IpAddr = if bind == "localhost" {
        IpAddr::from([127, 0, 0, 1])
    } else {
        bind.parse().with_context(|| format!("gateway.bind = {bind:?} is not an IP address"))?
    };
    if !ip.is_loopback() && token.is_none() {
        anyhow::bail!(
            "refusing to serve the gateway on {ip} without a bearer token: set BRACE_GATEWAY_TOKEN (or \
             gateway.token), or bind 127.0.0.1"
        );
    }
    Ok(SocketAddr::new(ip, port))
}

/// The port to serve on: the caller's (`brace up --port`), else BRACE_GATEWAY_PORT, else
/// `gateway.port`.
pub fn port_from(cfg: &GatewayConfig, asked: Option<u16>) -> Result<u16> {
    match (asked, std::env::var("BRACE_GATEWAY_PORT")) {
        (Some(port), _) => Ok(port),
        (None, Ok(port)) => port.parse().with_context(|| format!("BRACE_GATEWAY_PORT = {port:?} is not a port")),
        (None, Err(_)) => Ok(cfg.port),
    }
}

pub struct Options {
    /// Repository root: scenarios/ and dashboard/ are read from it.
    pub root: PathBuf,
    pub config: BraceConfig,
    /// Overrides gateway.port.
    pub port: Option<u16>,
    /// Services the health endpoint reports, alive or not.
    pub expected_services: Vec<String>,
}

pub struct Gateway {
    pub addr: SocketAddr,
    pub url: String,
    thread: std::thread::JoinHandle<Result<()>>,
}

/// Nice value of the gateway's thread: above the control loop's (0), so that under load the HTTP
/// side waits for the CPU, not the control loop.
pub const GATEWAY_NICE: i32 = 10;

fn lower_this_threads_priority() {
    // On Linux the nice value is per thread; `who` = this thread's id.
    #[cfg(target_os = "linux")]
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        if libc::setpriority(libc::PRIO_PROCESS, tid, GATEWAY_NICE) != 0 {
            tracing::warn!("could not lower the gateway thread's priority");
        }
    }
}

impl Gateway {
    /// Binds, subscribes and serves until `shutdown` turns true. HTTP, WebSocket and the telemetry
    /// ticker run on a runtime of their own (one worker) at a lower priority than the control loop;
    /// the Zenoh callbacks only park payloads (see [`live::Inbox`]).
    pub async fn start(session: &Session, keys: &Keys, opts: Options, shutdown: watch::Receiver<bool>) -> Result<Self> {
        let cfg = opts.config.gateway.clone();
        cfg.check_ranges("gateway").map_err(anyhow::Error::msg)?;
        let token = token_from(&cfg);
        let addr = bind_address(&cfg, port_from(&cfg, opts.port)?, token.as_deref())?;
        let listener =
            std::net::TcpListener::bind(addr).with_context(|| format!("cannot bind the gateway to {addr}"))?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let url = format!("http://{addr}/");
        let started = Instant::now();
        let live = Arc::new(Mutex::new(Live::default()));
        let inbox = Arc::new(Mutex::new(Inbox::default()));
        let (arrivals_tx, arrivals_rx) = mpsc::unbounded_channel();
        let guards = node::subscribe(session, keys, live.clone(), inbox.clone(), started, arrivals_tx).await?;
        let token_guard = session
            .liveliness()
            .declare_token(keys.alive("gateway"))
            .await
            .map_err(|e| anyhow::anyhow!("liveliness token for gateway: {e}"))?;
        let frame_publisher = session
            .declare_publisher(keys.gateway_telemetry.clone())
            .await
            .map_err(|e| anyhow::anyhow!("publisher of {}: {e}", keys.gateway_telemetry))?;
        let (session, keys, url_out) = (session.clone(), keys.clone(), url.clone());
        let thread = std::thread::Builder::new().name("brace-gateway".into()).spawn(move || -> Result<()> {
            lower_this_threads_priority();
            // Zenoh needs a multi-thread runtime (it panics on a current-thread one); one worker,
            // at the same lowered priority.
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .thread_name("brace-gateway-worker")
                .on_thread_start(lower_this_threads_priority)
                .enable_all()
                .build()?;
            rt.block_on(async move {
                let _keep = (guards, token_guard);
                let listener = tokio::net::TcpListener::from_std(listener)?;
                let (bus_tx, bus_rx) = mpsc::channel(64);
                let (frames_tx, frames_rx) = watch::channel(Arc::<str>::from("{}"));
                let scenarios = brace_core::scenario::known_names(&opts.root);
                let state = Arc::new(AppState {
                    openapi: openapi::document(&cfg, &scenarios),
                    bucket: Mutex::new(TokenBucket::new(cfg.push_burst, cfg.push_rate_per_s)),
                    cfg: cfg.clone(),
                    token,
                    live: live.clone(),
                    inbox: inbox.clone(),
                    run: opts.config.run.clone(),
                    state_cache: Mutex::new(None),
                    bus: bus_tx.clone(),
                    started,
                    scenarios,
                    telemetry: frames_rx,
                    dashboard_dir: opts.root.join("dashboard"),
                    expected_services: opts.expected_services,
                    dashboard_url: url_out,
                    next_push_id: AtomicU64::new(0),
                });
                tokio::spawn(node::telemetry_ticker(
                    live.clone(),
                    inbox,
                    opts.config.run.clone(),
                    cfg.telemetry_rate_hz,
                    frames_tx,
                    frame_publisher,
                    shutdown.clone(),
                ));
                tokio::spawn(node::refresh_loop(session.clone(), keys.clone(), live.clone(), shutdown.clone()));
                tokio::spawn(node::restore_arrivals(
                    session.clone(),
                    keys.clone(),
                    live.clone(),
                    bus_tx.clone(),
                    arrivals_rx,
                ));
                tokio::spawn(node::bus_loop(session, keys, opts.root.clone(), live, bus_rx));
                let mut stop = shutdown.clone();
                let stopped = async move {
                    while !*stop.borrow() {
                        if stop.changed().await.is_err() {
                            break;
                        }
                    }
                };
                let mut stop2 = shutdown;
                let serve = axum::serve(listener, http::router(state)).with_graceful_shutdown(stopped);
                tokio::select! {
                    r = serve => r.context("gateway server"),
                    // Open WebSockets keep a graceful shutdown waiting: give them 3 s, then drop them.
                    _ = async move {
                        while !*stop2.borrow() {
                            if stop2.changed().await.is_err() {
                                break;
                            }
                        }
                        tokio::time::sleep(std::time::Duration::from_secs(3)).await;
                    } => Ok(()),
                }
            })
        })?;
        Ok(Gateway { addr, url, thread })
    }

    pub fn is_finished(&self) -> bool {
        self.thread.is_finished()
    }

    /// Waits for the server to end (after shutdown).
    pub async fn join(self) -> Result<()> {
        let thread = self.thread;
        tokio::task::spawn_blocking(move || thread.join())
            .await
            .map_err(|e| anyhow::anyhow!("gateway join: {e}"))?
            .map_err(|_| anyhow::anyhow!("the gateway thread panicked"))?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binding_beyond_loopback_needs_a_token() {
        let mut cfg = GatewayConfig::default();
        assert!(bind_address(&cfg, 8080, None).unwrap().ip().is_loopback());
        cfg.bind = "0.0.0.0".into();
        let e = bind_address(&cfg, 8080, None).unwrap_err().to_string();
        assert!(e.contains("without a bearer token"), "{e}");
        assert!(bind_address(&cfg, 8080, Some("s3cret")).is_ok());
        cfg.bind = "not-an-ip".into();
        assert!(bind_address(&cfg, 8080, Some("s3cret")).is_err());
    }
}
