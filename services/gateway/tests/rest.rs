//! The REST API against a fake bus (no network): every bad-input class gets a 4xx JSON error naming
//! the field, and nothing invalid reaches the bus; valid requests reach it once, as validated messages.

use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use brace_core::config::GatewayConfig;
use brace_core::msg;
use brace_gateway::api::{ResetTarget, TokenBucket};
use brace_gateway::http::{AppState, BusReply, Outgoing, router};
use brace_gateway::live::{Inbox, Live};
use http_body_util::BodyExt;
use serde_json::{Value, json};
use tokio::sync::{mpsc, watch};
use tower::ServiceExt;

struct Fixture {
    app: axum::Router,
    sent: Arc<Mutex<Vec<Outgoing>>>,
}

fn fixture(cfg: GatewayConfig, token: Option<&str>) -> Fixture {
    let (bus_tx, mut bus_rx) = mpsc::channel::<brace_gateway::http::BusRequest>(16);
    let sent = Arc::new(Mutex::new(Vec::new()));
    let log = sent.clone();
    tokio::spawn(async move {
        while let Some(req) = bus_rx.recv().await {
            log.lock().unwrap().push(req.outgoing.clone());
            let reply = match req.outgoing {
                Outgoing::Push(p) => BusReply::Pushed(msg::PushReply {
                    ok: true,
                    id: p.id,
                    start_tick: 1234,
                    start_time_s: 2.468,
                    ..Default::default()
                }),
                Outgoing::Reset(_, c) => BusReply::Reset(msg::Scenario {
                    name: "walk".into(),
                    controller: c.unwrap_or_else(|| "hlip".into()),
                    ..Default::default()
                }),
                _ => BusReply::Sent,
            };
            let _ = req.reply.send(Ok(reply));
        }
    });
    let root = brace_core::repo_root();
    let scenarios = brace_core::scenario::known_names(&root);
    let (_frames_tx, frames_rx) = watch::channel(Arc::<str>::from("{}"));
    let state = AppState {
        openapi: brace_gateway::openapi::document(&cfg, &scenarios),
        bucket: Mutex::new(TokenBucket::new(cfg.push_burst, cfg.push_rate_per_s)),
        cfg,
        token: token.map(str::to_string),
        live: Arc::new(Mutex::new(Live::default())),
        inbox: Arc::new(Mutex::new(Inbox::default())),
        run: brace_core::config::RunConfig::default(),
        state_cache: Mutex::new(None),
        bus: bus_tx,
        started: Instant::now(),
        scenarios,
        telemetry: frames_rx,
        dashboard_dir: root.join("dashboard"),
        expected_services: vec!["sim".into(), "estimator".into()],
        dashboard_url: "http://127.0.0.1:0/".into(),
        next_push_id: AtomicU64::new(0),
    };
    Fixture { app: router(Arc::new(state)), sent }
}

async fn call(f: &Fixture, method: &str, uri: &str, body: Option<&[u8]>, headers: &[(&str, &str)]) -> (u16, Value) {
    let mut req = Request::builder().method(method).uri(uri);
    if body.is_some() {
        req = req.header(header::CONTENT_TYPE, "application/json");
    }
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    let req = req.body(body.map(|b| Body::from(b.to_vec())).unwrap_or_else(Body::empty)).unwrap();
    let resp = f.app.clone().oneshot(req).await.unwrap();
    let status = resp.status().as_u16();
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    (status, serde_json::from_slice(&bytes).unwrap_or(Value::Null))
}

#[tokio::test]
async fn valid_requests_reach_the_bus_as_validated_messages() {
    let f = fixture(GatewayConfig::default(), None);
    let (s, b) = call(
        &f,
        "POST",
        "/api/v1/push",
        Some(br#"{"force_world_n": [0, 80, 0], "height_above_com_m": 0.1, "duration_s": 0.2}"#),
        &[],
    )
    .await;
    assert_eq!(s, 202, "{b}");
    assert_eq!((b["id"].as_str(), b["start_tick"].as_u64()), (Some("push-1"), Some(1234)));
    let (s, _) = call(&f, "PUT", "/api/v1/command/velocity", Some(br#"{"vx": 0.3, "vy": 0, "wz": 0.1}"#), &[]).await;
    assert_eq!(s, 200);
    let (s, _) = call(&f, "PUT", "/api/v1/controller", Some(br#"{"name": "srb-mpc-hlip"}"#), &[]).await;
    assert_eq!(s, 200);
    let (s, b) = call(
        &f,
        "POST",
        "/api/v1/reset",
        Some(br#"{"walls": [{"side": "left", "distance_m": 0.6, "yaw_deg": 5}]}"#),
        &[],
    )
    .await;
    assert_eq!(s, 200, "{b}");
    let sent = f.sent.lock().unwrap().clone();
    assert_eq!(sent.len(), 4);
    match &sent[0] {
        Outgoing::Push(p) => assert_eq!((p.force_world_n.unwrap().y, p.duration_s), (80.0, 0.2)),
        other => panic!("{other:?}"),
    }
    assert_eq!(sent[1], Outgoing::Velocity(msg::VelocityCommand { vx_m_s: 0.3, vy_m_s: 0.0, wz_rad_s: 0.1 }));
    assert_eq!(sent[2], Outgoing::Controller("srb-mpc-hlip".into()));
    assert!(matches!(&sent[3], Outgoing::Reset(ResetTarget::Walls(w), None) if w.len() == 1 && w[0].yaw_deg == 5.0));
    for path in ["/api/v1/state", "/api/v1/health", "/api/v1/openapi.json"] {
        let (s, b) = call(&f, "GET", path, None, &[]).await;
        assert_eq!(s, 200, "{path}: {b}");
    }
    let (_, doc) = call(&f, "GET", "/api/v1/openapi.json", None, &[]).await;
    assert_eq!(doc["openapi"], "3.0.3");
    assert!(doc["paths"]["/api/v1/push"]["post"]["responses"]["422"].is_object());
}

#[tokio::test]
async fn every_bad_input_class_is_a_4xx_naming_the_field_and_nothing_is_sent() {
    let f = fixture(GatewayConfig { max_body_bytes: 512, ..GatewayConfig::default() }, None);
    let big = format!(r#"{{"force_world_n": [0, 1, 0], "pad": "{}"}}"#, "x".repeat(600));
    // (method, path, body, expected status, expected field)
    type Case<'a> = (&'a str, &'a str, Vec<u8>, u16, Option<&'a str>);
    let cases: Vec<Case> = vec![
        ("POST", "/api/v1/push", b"{not json".to_vec(), 400, None),
        ("POST", "/api/v1/push", br#"{"force_world_n": [NaN, 0, 0]}"#.to_vec(), 400, None),
        ("POST", "/api/v1/push", br#"{"force_world_n": [1e400, 0, 0]}"#.to_vec(), 400, None),
        ("POST", "/api/v1/push", br#"{"force_world_n": [0, 301, 0]}"#.to_vec(), 422, Some("force_world_n")),
        (
            "POST",
            "/api/v1/push",
            br#"{"force_world_n": [0, 10, 0], "duration_s": 1.01}"#.to_vec(),
            422,
            Some("duration_s"),
        ),
        (
            "POST",
            "/api/v1/push",
            br#"{"force_world_n": [0, 10, 0], "duration_s": -1}"#.to_vec(),
            422,
            Some("duration_s"),
        ),
        (
            "POST",
            "/api/v1/push",
            br#"{"force_world_n": [0, 10, 0], "height_above_com_m": 9}"#.to_vec(),
            422,
            Some("height_above_com_m"),
        ),
        ("POST", "/api/v1/push", br#"{"force_world_n": "left"}"#.to_vec(), 422, Some("force_world_n")),
        ("POST", "/api/v1/push", br#"{"force_world_n": [0, true, 0]}"#.to_vec(), 422, Some("force_world_n[1]")),
        ("POST", "/api/v1/push", br#"{"duration_s": 0.2}"#.to_vec(), 422, Some("force_world_n")),
        ("POST", "/api/v1/push", br#"{"force_world_n": [0, 1, 0], "colour": 1}"#.to_vec(), 422, Some("colour")),
        ("POST", "/api/v1/push", big.into_bytes(), 413, None),
        ("PUT", "/api/v1/command/velocity", br#"{"vx": 5, "vy": 0, "wz": 0}"#.to_vec(), 422, Some("vx")),
        ("PUT", "/api/v1/command/velocity", br#"{"vx": 0, "vy": 0}"#.to_vec(), 422, Some("wz")),
        ("PUT", "/api/v1/command/velocity", br#"{"vx": "fast", "vy": 0, "wz": 0}"#.to_vec(), 422, Some("vx")),
        ("PUT", "/api/v1/controller", br#"{"name": "autopilot"}"#.to_vec(), 422, Some("name")),
        ("PUT", "/api/v1/controller", br#"{"name": 3}"#.to_vec(), 422, Some("name")),
        ("POST", "/api/v1/reset", br#"{"scenario": "nowhere"}"#.to_vec(), 422, Some("scenario")),
        ("POST", "/api/v1/reset", br#"{"scenario": "/etc/passwd"}"#.to_vec(), 422, Some("scenario")),
        (
            "POST",
            "/api/v1/reset",
            br#"{"walls": [{"side": "left", "distance_m": 99}]}"#.to_vec(),
            422,
            Some("walls[0].distance_m"),
        ),
        (
            "POST",
            "/api/v1/reset",
            br#"{"walls": [{"side": "left", "distance_m": 0.5, "tilt_deg": 80}]}"#.to_vec(),
            422,
            Some("walls[0].tilt_deg"),
        ),
        ("POST", "/api/v1/reset", br#"{}"#.to_vec(), 422, Some("scenario")),
        ("POST", "/api/v1/reset", br#"[]"#.to_vec(), 422, Some("$")),
    ];
    for (method, path, body, want, field) in cases {
        let text = String::from_utf8_lossy(&body).chars().take(80).collect::<String>();
        let (s, b) = call(&f, method, path, Some(&body), &[]).await;
        assert_eq!(s, want, "{method} {path} {text}: {b}");
        assert!(b["error"].is_string() && b["message"].is_string(), "{text}: a JSON error body: {b}");
        if let Some(field) = field {
            assert_eq!(b["field"], field, "{text}: {b}");
        }
    }
    // Wrong media type, unknown endpoint, wrong method.
    let req = Request::builder()
        .method("POST")
        .uri("/api/v1/push")
        .header(header::CONTENT_TYPE, "text/plain")
        .body(Body::from(r#"{"force_world_n": [0, 1, 0]}"#))
        .unwrap();
    assert_eq!(f.app.clone().oneshot(req).await.unwrap().status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);
    let (s, b) = call(&f, "GET", "/api/v1/nothing", None, &[]).await;
    assert_eq!((s, b["error"].as_str()), (404, Some("not_found")));
    let (s, b) = call(&f, "DELETE", "/api/v1/push", None, &[]).await;
    assert_eq!((s, b["error"].as_str()), (405, Some("method_not_allowed")));
    let (s, _) = call(&f, "GET", "/api/v1/telemetry", None, &[]).await;
    assert_eq!(s, 400, "telemetry without a WebSocket upgrade");
    assert!(f.sent.lock().unwrap().is_empty(), "nothing invalid reached the bus: {:?}", f.sent.lock().unwrap());
    // Also the limits stated by the config: a smaller push limit is enforced.
    let g = fixture(GatewayConfig { max_push_force_n: 50.0, ..GatewayConfig::default() }, None);
    let (s, b) = call(&g, "POST", "/api/v1/push", Some(br#"{"force_world_n": [0, 60, 0]}"#), &[]).await;
    assert_eq!((s, b["limit"].as_f64()), (422, Some(50.0)));
}

#[tokio::test]
async fn pushes_are_rate_limited() {
    let f = fixture(GatewayConfig { push_burst: 2, push_rate_per_s: 0.5, ..GatewayConfig::default() }, None);
    let body = br#"{"force_world_n": [0, 20, 0]}"#;
    assert_eq!(call(&f, "POST", "/api/v1/push", Some(body), &[]).await.0, 202);
    assert_eq!(call(&f, "POST", "/api/v1/push", Some(body), &[]).await.0, 202);
    let (s, b) = call(&f, "POST", "/api/v1/push", Some(body), &[]).await;
    assert_eq!((s, b["error"].as_str()), (429, Some("rate_limited")), "{b}");
    assert!(b["limit"]["retry_after_s"].as_f64().unwrap() > 1.0);
    assert_eq!(f.sent.lock().unwrap().len(), 2, "the refused push was not sent");
    // An invalid push does not use up the bucket (it is refused before).
    let g = fixture(GatewayConfig { push_burst: 1, ..GatewayConfig::default() }, None);
    assert_eq!(call(&g, "POST", "/api/v1/push", Some(br#"{"force_world_n": [0, 999, 0]}"#), &[]).await.0, 422);
    assert_eq!(call(&g, "POST", "/api/v1/push", Some(body), &[]).await.0, 202);
}

#[tokio::test]
async fn with_a_token_mutating_endpoints_need_it_and_reads_stay_open() {
    let f = fixture(GatewayConfig::default(), Some("s3cret"));
    let body: &[u8] = br#"{"vx": 0.1, "vy": 0, "wz": 0}"#;
    let (s, b) = call(&f, "PUT", "/api/v1/command/velocity", Some(body), &[]).await;
    assert_eq!((s, b["error"].as_str()), (401, Some("unauthorized")));
    let (s, _) = call(&f, "PUT", "/api/v1/command/velocity", Some(body), &[("authorization", "Bearer wrong")]).await;
    assert_eq!(s, 401);
    let (s, _) = call(&f, "PUT", "/api/v1/command/velocity", Some(body), &[("authorization", "Bearer s3cret")]).await;
    assert_eq!(s, 200);
    assert_eq!(call(&f, "GET", "/api/v1/state", None, &[]).await.0, 200);
    assert_eq!(f.sent.lock().unwrap().len(), 1);
    let _ = json!(null);
}
