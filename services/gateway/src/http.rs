//! The HTTP side: axum routes over [`AppState`]. Requests are checked here (auth, media type, size,
//! JSON, limits, rate) and only then handed to the bus (the Zenoh node, or a test's fake) as an
//! [`Outgoing`] message: nothing invalid reaches the network.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use brace_core::config::{GatewayConfig, RunConfig};
use brace_core::msg;
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio::sync::{mpsc, oneshot, watch};
use tower_http::services::{ServeDir, ServeFile};

use crate::api::{self, ApiError, ControllerRequest, PushRequest, ResetRequest, TokenBucket, VelocityRequest};
use crate::live::{Inbox, Live};

/// What the gateway asks of the robot's network, after validation.
#[derive(Debug, Clone, PartialEq)]
pub enum Outgoing {
    Push(msg::PushCommand),
    Velocity(msg::VelocityCommand),
    Controller(String),
    /// The target and the controller to apply with it (None: the one in force stays).
    Reset(api::ResetTarget, Option<String>),
}

/// The bus's answer.
#[derive(Debug, Clone, PartialEq)]
pub enum BusReply {
    Pushed(msg::PushReply),
    /// Reset done: the scenario now running.
    Reset(msg::Scenario),
    Sent,
}

pub struct BusRequest {
    pub outgoing: Outgoing,
    pub reply: oneshot::Sender<Result<BusReply, String>>,
}

/// Everything a handler reads.
pub struct AppState {
    pub cfg: GatewayConfig,
    /// Bearer token the mutating endpoints require (None: open, loopback only).
    pub token: Option<String>,
    pub live: Arc<Mutex<Live>>,
    /// The newest raw payloads (see [`Inbox`]), absorbed into `live` by readers.
    pub inbox: Arc<Mutex<Inbox>>,
    pub run: RunConfig,
    /// `GET /api/v1/state`'s body for the newest tick: at most one build per control tick however
    /// many clients ask.
    pub state_cache: Mutex<Option<(Option<u64>, Bytes)>>,
    pub bus: mpsc::Sender<BusRequest>,
    pub bucket: Mutex<TokenBucket>,
    pub started: Instant,
    pub scenarios: Vec<String>,
    pub openapi: Value,
    /// Newest telemetry frame (JSON text).
    pub telemetry: watch::Receiver<Arc<str>>,
    pub dashboard_dir: PathBuf,
    /// Services the health endpoint reports on, alive or not.
    pub expected_services: Vec<String>,
    /// The URL the dashboard is served on (for health and logs).
    pub dashboard_url: String,
    pub next_push_id: AtomicU64,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.status).unwrap_or(StatusCode::BAD_REQUEST);
        let mut r = (status, axum::Json(&self)).into_response();
        if self.error == "rate_limited"
            && let Some(secs) = self.limit.as_ref().and_then(|l| l.get("retry_after_s")).and_then(Value::as_f64)
            && let Ok(v) = HeaderValue::from_str(&format!("{}", secs.ceil().max(1.0) as u64))
        {
            r.headers_mut().insert(header::RETRY_AFTER, v);
        }
        if self.status == 401 {
            r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        r
    }
}

type Shared = Arc<AppState>;

pub fn router(state: Shared) -> Router {
    let dir = state.dashboard_dir.clone();
    let api = Router::new()
        .route("/push", post(push))
        .route("/command/velocity", put(velocity))
        .route("/controller", put(controller))
        .route("/reset", post(reset))
        .route("/state", get(state_handler))
        .route("/health", get(health))
        .route("/telemetry", get(telemetry))
        .route("/openapi.json", get(openapi))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed);
    Router::new()
        .nest("/api/v1", api)
        .route_service("/", ServeFile::new(dir.join("index.html")))
        .nest_service("/dashboard", ServeDir::new(&dir))
        .nest_service("/vendor/uplot", ServeDir::new(dir.join("node_modules/uplot/dist")))
        .fallback(not_found)
        .with_state(state)
}

async fn not_found() -> ApiError {
    ApiError::new(404, "not_found", "no such endpoint; see /api/v1/openapi.json")
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(405, "method_not_allowed", "this endpoint does not take that method; see /api/v1/openapi.json")
}

fn authorize(state: &AppState, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(token) = &state.token else { return Ok(()) };
    let given =
        headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(|v| v.strip_prefix("Bearer "));
    // Compare in time independent of where the strings differ.
    let matches = given.is_some_and(|g| {
        g.len() == token.len() && g.bytes().zip(token.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    });
    if matches {
        Ok(())
    } else {
        Err(ApiError::new(401, "unauthorized", "this endpoint needs Authorization: Bearer <token>"))
    }
}

/// Auth, media type and size checks, then the JSON body as `T`.
async fn read_json<T: serde::de::DeserializeOwned>(
    state: &AppState,
    headers: &HeaderMap,
    body: Body,
) -> Result<T, ApiError> {
    authorize(state, headers)?;
    let json = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(';').next().is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json")));
    if !json {
        return Err(ApiError::new(415, "unsupported_media_type", "send the body as Content-Type: application/json"));
    }
    let limit = state.cfg.max_body_bytes;
    let bytes: Bytes = axum::body::to_bytes(body, limit).await.map_err(|_| {
        ApiError::new(413, "payload_too_large", format!("the body is larger than {limit} bytes")).limit(json!(limit))
    })?;
    api::parse_body(&bytes)
}

async fn send(state: &AppState, outgoing: Outgoing) -> Result<BusReply, ApiError> {
    let (tx, rx) = oneshot::channel();
    let unavailable = |m: String| ApiError::new(503, "unavailable", m);
    state
        .bus
        .send(BusRequest { outgoing, reply: tx })
        .await
        .map_err(|_| unavailable("the gateway's network side has stopped".into()))?;
    match tokio::time::timeout(Duration::from_secs(40), rx).await {
        Ok(Ok(Ok(reply))) => Ok(reply),
        Ok(Ok(Err(e))) => Err(unavailable(e)),
        _ => Err(unavailable("no answer from the robot's network in time".into())),
    }
}

async fn push(State(state): State<Shared>, headers: HeaderMap, body: Body) -> Result<Response, ApiError> {
    let req: PushRequest = read_json(&state, &headers, body).await?;
    let mut cmd = req.validate(&state.cfg, String::new())?;
    let now_s = state.started.elapsed().as_secs_f64();
    if let Err(wait_s) = state.bucket.lock().map_err(|_| ApiError::new(503, "unavailable", "lock"))?.take(now_s) {
        return Err(ApiError::new(
            429,
            "rate_limited",
            format!(
                "at most {} pushes at once and {} per second; retry in {wait_s:.2} s",
                state.cfg.push_burst, state.cfg.push_rate_per_s
            ),
        )
        .limit(json!({"burst": state.cfg.push_burst, "per_s": state.cfg.push_rate_per_s, "retry_after_s": wait_s})));
    }
    // Ids count accepted pushes only (refused ones never reach the network).
    let id = format!("push-{}", state.next_push_id.fetch_add(1, Ordering::Relaxed) + 1);
    cmd.id = id.clone();
    match send(&state, Outgoing::Push(cmd.clone())).await? {
        BusReply::Pushed(r) if r.ok => {
            if let Ok(mut l) = state.live.lock() {
                l.pushes_sent += 1;
            }
            let f = cmd.force_world_n.unwrap_or_default();
            let body = json!({
                "id": id, "start_tick": r.start_tick, "start_time_s": r.start_time_s,
                "force_world_n": [f.x, f.y, f.z], "height_above_com_m": cmd.height_above_com_m, "duration_s": cmd.duration_s,
            });
            Ok((StatusCode::ACCEPTED, axum::Json(body)).into_response())
        }
        BusReply::Pushed(r) => {
            Err(ApiError::new(503, "unavailable", format!("the simulator refused the push: {}", r.error)))
        }
        other => Err(ApiError::new(503, "unavailable", format!("unexpected answer {other:?}"))),
    }
}

async fn velocity(State(state): State<Shared>, headers: HeaderMap, body: Body) -> Result<Response, ApiError> {
    let req: VelocityRequest = read_json(&state, &headers, body).await?;
    let cmd = req.validate()?;
    send(&state, Outgoing::Velocity(cmd)).await?;
    Ok(axum::Json(json!({"vx": cmd.vx_m_s, "vy": cmd.vy_m_s, "wz": cmd.wz_rad_s})).into_response())
}

async fn controller(State(state): State<Shared>, headers: HeaderMap, body: Body) -> Result<Response, ApiError> {
    let req: ControllerRequest = read_json(&state, &headers, body).await?;
    let name = req.validate()?;
    send(&state, Outgoing::Controller(name.clone())).await?;
    Ok(axum::Json(json!({"name": name})).into_response())
}

async fn reset(State(state): State<Shared>, headers: HeaderMap, body: Body) -> Result<Response, ApiError> {
    let req: ResetRequest = read_json(&state, &headers, body).await?;
    let (target, controller) = req.validate(&state.scenarios)?;
    match send(&state, Outgoing::Reset(target, controller)).await? {
        BusReply::Reset(s) => Ok(axum::Json(json!({
            "scenario": s.name, "controller": s.controller, "walls": s.walls.len(),
        }))
        .into_response()),
        other => Err(ApiError::new(503, "unavailable", format!("unexpected answer {other:?}"))),
    }
}

/// Brings `live` up to date with the inbox; returns the newest tick.
fn refresh(state: &AppState, live: &mut Live) -> Option<u64> {
    if let Ok(mut inbox) = state.inbox.lock() {
        live.absorb(&mut inbox, &state.run);
    }
    live.tick()
}

async fn state_handler(State(state): State<Shared>) -> Response {
    let body = {
        let Ok(mut l) = state.live.lock() else { return ApiError::new(503, "unavailable", "lock").into_response() };
        let tick = refresh(&state, &mut l);
        let mut cache = state.state_cache.lock().unwrap_or_else(|e| e.into_inner());
        match cache.as_ref() {
            Some((t, body)) if *t == tick && tick.is_some() => body.clone(),
            _ => {
                let body = Bytes::from(l.state_json().to_string());
                *cache = Some((tick, body.clone()));
                body
            }
        }
    };
    ([(header::CONTENT_TYPE, HeaderValue::from_static("application/json"))], body).into_response()
}

async fn health(State(state): State<Shared>) -> Response {
    let now_s = state.started.elapsed().as_secs_f64();
    let Ok(mut l) = state.live.lock() else { return ApiError::new(503, "unavailable", "lock").into_response() };
    refresh(&state, &mut l);
    let mut services = serde_json::Map::new();
    for name in state.expected_services.iter().chain(l.alive.iter()) {
        services.insert(name.clone(), json!({"alive": l.alive.contains(name)}));
    }
    services.insert("gateway".into(), json!({"alive": true}));
    let status = l.status.as_ref();
    let body = json!({
        "services": services,
        "all_alive": state.expected_services.iter().all(|s| l.alive.contains(s)),
        "last_tick": l.tick(),
        "last_tick_age_s": l.last_truth_wall_s.map(|t| now_s - t),
        "sim_state": status
            .map(|s| format!("{:?}", msg::SimState::try_from(s.state).unwrap_or(msg::SimState::Unspecified)).to_lowercase()),
        "deadline_misses": status.map(|s| s.deadline_misses),
        "rejected_commands": status.map(|s| s.rejected_commands),
        "viser_url": l.viewer_url,
        "dashboard_url": state.dashboard_url,
    });
    axum::Json(body).into_response()
}

async fn openapi(State(state): State<Shared>) -> Response {
    axum::Json(state.openapi.clone()).into_response()
}

async fn telemetry(
    State(state): State<Shared>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let ws = ws.map_err(|e| {
        ApiError::new(
            400,
            "not_a_websocket",
            format!("open this endpoint as a WebSocket (ws://.../api/v1/telemetry): {e}"),
        )
    })?;
    let frames = state.telemetry.clone();
    Ok(ws.on_upgrade(move |socket| stream_telemetry(socket, frames)))
}

/// Sends every new frame; a slow client skips frames (it always gets the newest), never stalls others.
async fn stream_telemetry(socket: WebSocket, mut frames: watch::Receiver<Arc<str>>) {
    let (mut tx, mut rx) = socket.split();
    loop {
        tokio::select! {
            changed = frames.changed() => {
                if changed.is_err() {
                    break;
                }
                let text = frames.borrow_and_update().clone();
                if tx.send(Message::Text(text.as_ref().into())).await.is_err() {
                    break;
                }
            }
            incoming = rx.next() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
        }
    }
}
