//! The REST API's request bodies and their validation: pure, no I/O. A request that passes
//! [`parse_body`] and its `validate` is safe to put on the Zenoh network; anything else is answered
//! with an [`ApiError`] naming the field and the limit, and nothing is sent.

use brace_core::config::GatewayConfig;
use brace_core::scenario::limits;
use brace_core::{Controller, msg};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// A 4xx (or 503) answer: JSON `{error, message, field?, limit?}`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ApiError {
    #[serde(skip)]
    pub status: u16,
    /// Machine-readable class: invalid_json, invalid_field, out_of_range, unknown_name, ...
    pub error: &'static str,
    pub message: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// The limit the value broke (a number, a range or a list of allowed names).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub limit: Option<serde_json::Value>,
}

impl ApiError {
    pub fn new(status: u16, error: &'static str, message: impl Into<String>) -> Self {
        ApiError { status, error, message: message.into(), field: None, limit: None }
    }
    pub fn field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }
    pub fn limit(mut self, limit: serde_json::Value) -> Self {
        self.limit = Some(limit);
        self
    }
    fn out_of_range(field: &str, value: f64, limit: serde_json::Value, what: &str) -> Self {
        ApiError::new(422, "out_of_range", format!("{field} = {value} {what}")).field(field).limit(limit)
    }
}

/// Parses a JSON body into `T`: 400 for malformed JSON (non-finite numbers cannot be written in JSON
/// and numbers beyond f64 are refused here), 422 naming the field for a wrong type, a missing field
/// or an unknown one.
pub fn parse_body<T: DeserializeOwned>(body: &[u8]) -> Result<T, ApiError> {
    let value: serde_json::Value = serde_json::from_slice(body)
        .map_err(|e| ApiError::new(400, "invalid_json", format!("the body is not valid JSON: {e}")))?;
    if !value.is_object() {
        return Err(ApiError::new(422, "invalid_field", "the body must be a JSON object").field("$"));
    }
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner().to_string();
        // A missing field is reported at the enclosing object (an unknown one at itself): name it.
        let field = quoted_name(&inner)
            .filter(|_| inner.starts_with("missing field"))
            .map(|n| if path == "." { n } else { format!("{path}.{n}") })
            .unwrap_or(path);
        ApiError::new(422, "invalid_field", format!("{field}: {inner}")).field(field)
    })
}

fn quoted_name(message: &str) -> Option<String> {
    let start = message.find('`')? + 1;
    let len = message[start..].find('`')?;
    Some(message[start..start + len].to_string())
}

fn finite(field: &str, v: f64) -> Result<f64, ApiError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ApiError::new(422, "out_of_range", format!("{field} must be finite")).field(field))
    }
}

fn within(field: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ApiError> {
    finite(field, v)?;
    if (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(ApiError::out_of_range(field, v, serde_json::json!([lo, hi]), &format!("is outside [{lo}, {hi}]")))
    }
}

fn default_push_duration_s() -> f64 {
    0.2
}

/// `POST /api/v1/push`: a force on the torso, world frame, applied at the point on the torso's axis
/// `height_above_com_m` above the centre of mass, for `duration_s`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PushRequest {
    pub force_world_n: [f64; 3],
    #[serde(default)]
    pub height_above_com_m: f64,
    /// Default 0.2 s, the paper's impulse.
    #[serde(default = "default_push_duration_s")]
    pub duration_s: f64,
}

impl PushRequest {
    pub fn validate(&self, cfg: &GatewayConfig, id: String) -> Result<msg::PushCommand, ApiError> {
        for (i, f) in self.force_world_n.iter().enumerate() {
            finite(&format!("force_world_n[{i}]"), *f)?;
        }
        let [x, y, z] = self.force_world_n;
        let norm = (x * x + y * y + z * z).sqrt();
        if norm > cfg.max_push_force_n {
            return Err(ApiError::out_of_range(
                "force_world_n",
                norm,
                serde_json::json!(cfg.max_push_force_n),
                &format!("N (its norm) exceeds the limit of {} N", cfg.max_push_force_n),
            ));
        }
        let [hlo, hhi] = limits::PUSH_HEIGHT_RANGE_M;
        let height = within("height_above_com_m", self.height_above_com_m, hlo, hhi)?;
        let duration = finite("duration_s", self.duration_s)?;
        if !(duration > 0.0 && duration <= cfg.max_push_duration_s) {
            return Err(ApiError::out_of_range(
                "duration_s",
                duration,
                serde_json::json!([0.0, cfg.max_push_duration_s]),
                &format!("s is outside (0, {}]", cfg.max_push_duration_s),
            ));
        }
        Ok(msg::PushCommand {
            id,
            force_world_n: Some(msg::Vec3::from_array(self.force_world_n)),
            height_above_com_m: height,
            duration_s: duration,
        })
    }
}

/// `PUT /api/v1/command/velocity`, heading frame: m/s, m/s, rad/s.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VelocityRequest {
    #[serde(alias = "vx_m_s")]
    pub vx: f64,
    #[serde(alias = "vy_m_s")]
    pub vy: f64,
    #[serde(alias = "wz_rad_s")]
    pub wz: f64,
}

impl VelocityRequest {
    pub fn validate(&self) -> Result<msg::VelocityCommand, ApiError> {
        let [lx, ly, lw] = limits::VELOCITY;
        Ok(msg::VelocityCommand {
            vx_m_s: within("vx", self.vx, -lx, lx)?,
            vy_m_s: within("vy", self.vy, -ly, ly)?,
            wz_rad_s: within("wz", self.wz, -lw, lw)?,
        })
    }
}

/// `PUT /api/v1/controller`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerRequest {
    pub name: String,
}

impl ControllerRequest {
    /// The controller's name, parsed and given back as the one it names.
    pub fn validate(&self) -> Result<String, ApiError> {
        match self.name.parse::<Controller>() {
            Ok(c) => Ok(c.name().to_string()),
            Err(e) => Err(ApiError::new(422, "unknown_name", e.to_string())
                .field("name")
                .limit(serde_json::json!(Controller::names()))),
        }
    }
}

/// A wall in a reset request; the geometry of scenarios/README.md.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallRequest {
    /// "left" (y > 0) or "right".
    pub side: String,
    #[serde(alias = "distance")]
    pub distance_m: f64,
    #[serde(default)]
    pub yaw_deg: f64,
    #[serde(default)]
    pub tilt_deg: f64,
    #[serde(default, alias = "length")]
    pub length_m: Option<f64>,
    #[serde(default, alias = "height")]
    pub height_m: Option<f64>,
}

/// Most walls a reset may ask for.
pub const MAX_WALLS: usize = 8;

/// `POST /api/v1/reset`: start over in a named scenario, or with the given walls (and no schedule),
/// optionally under another controller (else the one in force stays).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetRequest {
    #[serde(default)]
    pub scenario: Option<String>,
    #[serde(default)]
    pub walls: Option<Vec<WallRequest>>,
    #[serde(default)]
    pub controller: Option<String>,
}

/// What a valid reset asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum ResetTarget {
    /// A scenario name from scenarios/ (never a path: the API reads no files it is told to).
    Scenario(String),
    Walls(Vec<msg::Wall>),
    /// The scene that was in force, as it was: the gateway's own restore after a simulator restart
    /// (never from a request).
    Scene(msg::Scenario),
}

impl ResetRequest {
    /// `known_scenarios`: the names in scenarios/.
    pub fn validate(&self, known_scenarios: &[String]) -> Result<(ResetTarget, Option<String>), ApiError> {
        let controller = match &self.controller {
            Some(name) => Some(ControllerRequest { name: name.clone() }.validate().map_err(|e| e.field("controller"))?),
            None => None,
        };
        let target = match (&self.scenario, &self.walls) {
            (Some(_), Some(_)) => {
                return Err(
                    ApiError::new(422, "invalid_field", "give either scenario or walls, not both").field("walls")
                );
            }
            (None, None) => {
                return Err(
                    ApiError::new(422, "invalid_field", "give a scenario name or a list of walls").field("scenario")
                );
            }
            (Some(name), None) => {
                if !known_scenarios.contains(name) {
                    return Err(ApiError::new(
                        422,
                        "unknown_name",
                        format!("unknown scenario {name:?}; known: {}", known_scenarios.join(", ")),
                    )
                    .field("scenario")
                    .limit(serde_json::json!(known_scenarios)));
                }
                ResetTarget::Scenario(name.clone())
            }
            (None, Some(walls)) => {
                if walls.len() > MAX_WALLS {
                    return Err(ApiError::new(422, "out_of_range", format!("at most {MAX_WALLS} walls"))
                        .field("walls")
                        .limit(serde_json::json!(MAX_WALLS)));
                }
                let mut out = Vec::with_capacity(walls.len());
                for (i, w) in walls.iter().enumerate() {
                    out.push(w.validate(i)?);
                }
                ResetTarget::Walls(out)
            }
        };
        Ok((target, controller))
    }
}

impl WallRequest {
    fn validate(&self, i: usize) -> Result<msg::Wall, ApiError> {
        let f = |name: &str| format!("walls[{i}].{name}");
        let side = match self.side.as_str() {
            "left" => msg::WallSide::Left,
            "right" => msg::WallSide::Right,
            other => {
                return Err(ApiError::new(422, "invalid_field", format!("{other:?} is not left or right"))
                    .field(f("side"))
                    .limit(serde_json::json!(["left", "right"])));
            }
        };
        let [dlo, dhi] = limits::WALL_DISTANCE_RANGE_M;
        let (ly, lt) = (limits::MAX_ABS_WALL_YAW_DEG, limits::MAX_ABS_WALL_TILT_DEG);
        Ok(msg::Wall {
            side: side as i32,
            distance_m: within(&f("distance_m"), self.distance_m, dlo, dhi)?,
            yaw_deg: within(&f("yaw_deg"), self.yaw_deg, -ly, ly)?,
            tilt_deg: within(&f("tilt_deg"), self.tilt_deg, -lt, lt)?,
            length_m: within(
                &f("length_m"),
                self.length_m.unwrap_or(brace_core::scenario::DEFAULT_WALL_LENGTH_M),
                0.1,
                1000.0,
            )?,
            height_m: within(
                &f("height_m"),
                self.height_m.unwrap_or(brace_core::scenario::DEFAULT_WALL_HEIGHT_M),
                0.1,
                10.0,
            )?,
        })
    }
}

/// A token bucket for pushes: `burst` at once, refilled at `rate_per_s`. Time is passed in (seconds
/// on any monotonic clock) so the core has no clock.
#[derive(Debug, Clone)]
pub struct TokenBucket {
    capacity: f64,
    rate_per_s: f64,
    tokens: f64,
    last_s: Option<f64>,
}

impl TokenBucket {
    pub fn new(burst: u32, rate_per_s: f64) -> Self {
        TokenBucket { capacity: f64::from(burst), rate_per_s, tokens: f64::from(burst), last_s: None }
    }

    /// Takes one token at `now_s`, or says how long until one is free, s.
    pub fn take(&mut self, now_s: f64) -> Result<(), f64> {
        if let Some(last) = self.last_s {
            self.tokens = (self.tokens + (now_s - last).max(0.0) * self.rate_per_s).min(self.capacity);
        }
        self.last_s = Some(now_s);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            Ok(())
        } else {
            Err((1.0 - self.tokens) / self.rate_per_s)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> GatewayConfig {
        GatewayConfig::default()
    }

    #[test]
    fn a_valid_push_becomes_a_push_command() {
        let p: PushRequest =
            parse_body(br#"{"force_world_n": [0, 60, 0], "height_above_com_m": 0.1, "duration_s": 0.2}"#).unwrap();
        let cmd = p.validate(&cfg(), "push-1".into()).unwrap();
        assert_eq!(cmd.force_world_n.unwrap().y, 60.0);
        assert_eq!(cmd.duration_s, 0.2);
        let d: PushRequest = parse_body(br#"{"force_world_n": [10, 0, 0]}"#).unwrap();
        assert_eq!((d.height_above_com_m, d.duration_s), (0.0, 0.2));
    }

    #[test]
    fn push_limits_name_the_field_and_the_limit() {
        let e = parse_body::<PushRequest>(br#"{"force_world_n": [0, 301, 0]}"#)
            .unwrap()
            .validate(&cfg(), "x".into())
            .unwrap_err();
        assert_eq!((e.status, e.error, e.field.as_deref()), (422, "out_of_range", Some("force_world_n")));
        assert_eq!(e.limit, Some(serde_json::json!(300.0)));
        let e = parse_body::<PushRequest>(br#"{"force_world_n": [0, 10, 0], "duration_s": 1.5}"#)
            .unwrap()
            .validate(&cfg(), "x".into())
            .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("duration_s"));
        let e = parse_body::<PushRequest>(br#"{"force_world_n": [0, 10, 0], "duration_s": 0}"#)
            .unwrap()
            .validate(&cfg(), "x".into())
            .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("duration_s"));
        let e = parse_body::<PushRequest>(br#"{"force_world_n": [0, 10, 0], "height_above_com_m": 2}"#)
            .unwrap()
            .validate(&cfg(), "x".into())
            .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("height_above_com_m"));
    }

    #[test]
    fn malformed_bodies_are_refused_with_the_field_named() {
        assert_eq!(parse_body::<PushRequest>(b"{").unwrap_err().status, 400);
        assert_eq!(parse_body::<PushRequest>(br#"{"force_world_n": [NaN, 0, 0]}"#).unwrap_err().status, 400);
        assert_eq!(parse_body::<PushRequest>(br#"{"force_world_n": [1e999, 0, 0]}"#).unwrap_err().status, 400);
        let e = parse_body::<PushRequest>(br#"{"force_world_n": ["a", 0, 0]}"#).unwrap_err();
        assert_eq!((e.status, e.field.as_deref()), (422, Some("force_world_n[0]")));
        let e = parse_body::<PushRequest>(br#"{"force_world_n": [1, 2]}"#).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("force_world_n"));
        let e = parse_body::<PushRequest>(br#"{"height_above_com_m": 0.1}"#).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("force_world_n"), "{e:?}");
        let e = parse_body::<VelocityRequest>(br#"{"vx": 0.1, "vy": 0, "wz": 0, "vq": 1}"#).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("vq"), "{e:?}");
        let e = parse_body::<ResetRequest>(br#"{"walls": [{"side": "left"}]}"#).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("walls[0].distance_m"), "{e:?}");
        assert_eq!(parse_body::<VelocityRequest>(b"[1, 2, 3]").unwrap_err().status, 422);
    }

    #[test]
    fn velocity_controller_and_reset_are_checked_against_their_limits() {
        let v: VelocityRequest = parse_body(br#"{"vx": 0.3, "vy": 0.0, "wz": -0.2}"#).unwrap();
        assert_eq!(v.validate().unwrap().vx_m_s, 0.3);
        let v: VelocityRequest = parse_body(br#"{"vx": 3, "vy": 0.0, "wz": 0}"#).unwrap();
        assert_eq!(v.validate().unwrap_err().field.as_deref(), Some("vx"));
        let c = ControllerRequest { name: "fly".into() }.validate().unwrap_err();
        assert_eq!((c.status, c.error), (422, "unknown_name"));
        let known = vec!["walk".to_string(), "corridor".to_string()];
        let r: ResetRequest = parse_body(br#"{"scenario": "walk"}"#).unwrap();
        assert_eq!(r.validate(&known).unwrap().0, ResetTarget::Scenario("walk".into()));
        let r: ResetRequest = parse_body(br#"{"scenario": "../etc/passwd"}"#).unwrap();
        assert_eq!(r.validate(&known).unwrap_err().error, "unknown_name");
        let r: ResetRequest = parse_body(br#"{"walls": [{"side": "left", "distance_m": 0.6, "yaw_deg": 5}]}"#).unwrap();
        match r.validate(&known).unwrap().0 {
            ResetTarget::Walls(w) => assert_eq!((w[0].distance_m, w[0].yaw_deg, w[0].length_m), (0.6, 5.0, 20.0)),
            other => panic!("{other:?}"),
        }
        let r: ResetRequest = parse_body(br#"{"walls": [{"side": "up", "distance_m": 0.6}]}"#).unwrap();
        assert_eq!(r.validate(&known).unwrap_err().field.as_deref(), Some("walls[0].side"));
        let r: ResetRequest = parse_body(br#"{"walls": [{"side": "left", "distance_m": 0.01}]}"#).unwrap();
        assert_eq!(r.validate(&known).unwrap_err().field.as_deref(), Some("walls[0].distance_m"));
        let r: ResetRequest = parse_body(br#"{}"#).unwrap();
        assert!(r.validate(&known).is_err());
        let r: ResetRequest = parse_body(br#"{"scenario": "walk", "controller": "x"}"#).unwrap();
        assert_eq!(r.validate(&known).unwrap_err().field.as_deref(), Some("controller"));
    }

    #[test]
    fn the_token_bucket_allows_a_burst_then_the_rate() {
        let mut b = TokenBucket::new(3, 2.0);
        assert!(b.take(0.0).is_ok() && b.take(0.0).is_ok() && b.take(0.0).is_ok());
        let wait = b.take(0.0).unwrap_err();
        assert!((wait - 0.5).abs() < 1e-9);
        assert!(b.take(0.4).is_err());
        assert!(b.take(0.6).is_ok());
        assert!(b.take(10.0).is_ok() && b.take(10.0).is_ok() && b.take(10.0).is_ok());
        assert!(b.take(10.0).is_err(), "the bucket holds at most the burst");
    }
}
