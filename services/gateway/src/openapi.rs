//! The OpenAPI 3.0 document served at `/api/v1/openapi.json`. Its request schemas state the same
//! limits the validation in `api.rs` enforces (a test fuzzes the API against this document).

use brace_core::config::GatewayConfig;
use brace_core::scenario::limits;
use serde_json::{Value, json};

pub fn document(cfg: &GatewayConfig, scenarios: &[String]) -> Value {
    let [hlo, hhi] = limits::PUSH_HEIGHT_RANGE_M;
    let [lx, ly, lw] = limits::VELOCITY;
    let [dlo, dhi] = limits::WALL_DISTANCE_RANGE_M;
    let error = json!({"$ref": "#/components/schemas/Error"});
    let err = |d: &str| json!({"description": d, "content": {"application/json": {"schema": error.clone()}}});
    let body = |schema: &str| json!({"required": true, "content": {"application/json": {"schema": {"$ref": format!("#/components/schemas/{schema}")}}}});
    let ok_json = |d: &str| json!({"description": d, "content": {"application/json": {"schema": {"type": "object"}}}});
    let bad_input = |mut r: serde_json::Map<String, Value>| {
        r.insert("400".into(), err("malformed JSON"));
        r.insert("401".into(), err("a bearer token is configured and the request lacks it"));
        r.insert("413".into(), err("the body is larger than gateway.max_body_bytes"));
        r.insert("415".into(), err("the body is not application/json"));
        r.insert("422".into(), err("a field is missing, of the wrong type, unknown, or outside its limit"));
        Value::Object(r)
    };
    let mutating = |summary: &str, schema: &str, ok: (&str, &str), extra: &[(&str, &str)]| {
        let mut r = serde_json::Map::new();
        r.insert(ok.0.into(), ok_json(ok.1));
        for (code, d) in extra {
            r.insert((*code).into(), err(d));
        }
        json!({"summary": summary, "security": [{}, {"bearer": []}], "requestBody": body(schema), "responses": bad_input(r)})
    };
    json!({
        "openapi": "3.0.3",
        "info": {
            "title": "brace gateway",
            "version": "1.0.0",
            "description": "Push the simulated humanoid, steer it, switch its controller, reset its scene, and read its state. Units and frames are in the field names; the world frame is z up, x the walking direction at the start.",
        },
        "servers": [{"url": "/"}],
        "paths": {
            "/api/v1/push": {"post": mutating(
                "Push the torso; the simulator applies it from the tick in the answer",
                "PushRequest",
                ("202", "accepted: id, start_tick, start_time_s"),
                &[("429", "too many pushes (gateway.push_rate_per_s, push_burst); see Retry-After"),
                  ("503", "the simulator is not running or did not answer")],
            )},
            "/api/v1/command/velocity": {"put": mutating(
                "Walking velocity command, heading frame", "VelocityRequest", ("200", "sent"), &[])},
            "/api/v1/controller": {"put": mutating(
                "Switch the controller at run time", "ControllerRequest", ("200", "sent"), &[])},
            "/api/v1/reset": {"post": mutating(
                "Start over in a named scenario or with the given walls",
                "ResetRequest",
                ("200", "the simulator restarted"),
                &[("503", "the simulator refused the reset or did not answer")],
            )},
            "/api/v1/state": {"get": {"summary": "Newest estimate, ground truth (marked), mode, contacts, walls, MPC solve time, recovery mode and hand target",
                "responses": {"200": ok_json("the robot's state")}}},
            "/api/v1/health": {"get": {"summary": "Each service alive or not (Zenoh liveliness), last tick, deadline misses, the 3D view's URL",
                "responses": {"200": ok_json("health")}}},
            "/api/v1/telemetry": {"get": {"summary": "WebSocket: decimated telemetry frames (JSON text) at gateway.telemetry_rate_hz",
                "responses": {"101": {"description": "switching to the WebSocket protocol"},
                              "400": {"description": "not a WebSocket upgrade request"}}}},
            "/api/v1/openapi.json": {"get": {"summary": "This document", "responses": {"200": ok_json("OpenAPI 3.0")}}},
        },
        "components": {
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}},
            "schemas": {
                "Error": {"type": "object", "required": ["error", "message"], "properties": {
                    "error": {"type": "string"}, "message": {"type": "string"}, "field": {"type": "string"}, "limit": {}}},
                "PushRequest": {"type": "object", "additionalProperties": false, "required": ["force_world_n"], "properties": {
                    "force_world_n": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                        "description": format!("world frame, N; its norm at most {} N", cfg.max_push_force_n)},
                    "height_above_com_m": {"type": "number", "minimum": hlo, "maximum": hhi, "default": 0.0},
                    "duration_s": {"type": "number", "exclusiveMinimum": true, "minimum": 0.0,
                        "maximum": cfg.max_push_duration_s, "default": 0.2}}},
                "VelocityRequest": {"type": "object", "additionalProperties": false, "required": ["vx", "vy", "wz"], "properties": {
                    "vx": {"type": "number", "minimum": -lx, "maximum": lx, "description": "m/s, heading frame"},
                    "vy": {"type": "number", "minimum": -ly, "maximum": ly, "description": "m/s, heading frame"},
                    "wz": {"type": "number", "minimum": -lw, "maximum": lw, "description": "rad/s"}}},
                "ControllerRequest": {"type": "object", "additionalProperties": false, "required": ["name"], "properties": {
                    "name": {"type": "string", "enum": brace_core::Controller::names()}}},
                "Wall": {"type": "object", "additionalProperties": false, "required": ["side", "distance_m"], "properties": {
                    "side": {"type": "string", "enum": ["left", "right"]},
                    "distance_m": {"type": "number", "minimum": dlo, "maximum": dhi},
                    "yaw_deg": {"type": "number", "minimum": -limits::MAX_ABS_WALL_YAW_DEG, "maximum": limits::MAX_ABS_WALL_YAW_DEG},
                    "tilt_deg": {"type": "number", "minimum": -limits::MAX_ABS_WALL_TILT_DEG, "maximum": limits::MAX_ABS_WALL_TILT_DEG},
                    "length_m": {"type": "number", "minimum": 0.1, "maximum": 1000.0},
                    "height_m": {"type": "number", "minimum": 0.1, "maximum": 10.0}}},
                "ResetRequest": {"type": "object", "additionalProperties": false,
                    "description": "exactly one of scenario and walls",
                    "properties": {
                        "scenario": {"type": "string", "enum": scenarios},
                        "walls": {"type": "array", "maxItems": crate::api::MAX_WALLS, "items": {"$ref": "#/components/schemas/Wall"}},
                        "controller": {"type": "string", "enum": brace_core::Controller::names()}}},
            },
        },
    })
}
