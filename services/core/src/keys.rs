//! The key-expression catalogue, read from `proto/keys.toml` (compiled in), so Rust and Python name
//! every key from one file.

use serde::Deserialize;

const CATALOGUE: &str = include_str!("../../../proto/keys.toml");

#[derive(Debug, Clone, Deserialize)]
struct Entry {
    key: String,
}

/// Every key the catalogue names; unknown or missing entries fail to deserialize (and a test).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct Catalogue {
    sim_sensors: Entry,
    sim_lidar: Entry,
    sim_truth: Entry,
    sim_status: Entry,
    sim_reset: Entry,
    sim_push: Entry,
    sim_scene: Entry,
    viewer_info: Entry,
    sim_control: Entry,
    estimator_state: Entry,
    step_plan: Entry,
    mpc_solution: Entry,
    perception_walls: Entry,
    joint_cmd: Entry,
    control_recovery: Entry,
    control_gait: Entry,
    cmd_push: Entry,
    cmd_velocity: Entry,
    cmd_gait: Entry,
    cmd_controller: Entry,
    gateway_telemetry: Entry,
    alive: Entry,
}

/// Full key expressions for one robot: `brace/<robot-id>/<key>`.
#[derive(Debug, Clone)]
pub struct Keys {
    pub robot_id: String,
    pub sim_sensors: String,
    pub sim_lidar: String,
    pub sim_truth: String,
    pub sim_status: String,
    pub sim_reset: String,
    pub sim_push: String,
    pub sim_scene: String,
    pub viewer_info: String,
    pub sim_control: String,
    pub estimator_state: String,
    pub step_plan: String,
    pub mpc_solution: String,
    pub perception_walls: String,
    pub joint_cmd: String,
    pub control_recovery: String,
    pub control_gait: String,
    pub cmd_push: String,
    pub cmd_velocity: String,
    pub cmd_gait: String,
    pub cmd_controller: String,
    /// The gateway's telemetry frames (JSON text, not a brace.proto message).
    pub gateway_telemetry: String,
    alive_prefix: String,
    /// Every entry's full key but the liveliness tokens' prefix, derived from the catalogue.
    message_keys: Vec<String>,
}

impl Keys {
    /// Keys for `robot_id`, which must be a single non-empty key chunk without wildcards.
    pub fn new(robot_id: &str) -> anyhow::Result<Self> {
        if robot_id.is_empty() || robot_id.contains(['/', '*', '$', '?', '#']) {
            anyhow::bail!("robot id {robot_id:?} must be a non-empty key chunk without / * $ ? #");
        }
        let catalogue: toml::Value = toml::from_str(CATALOGUE)?;
        let entries: std::collections::BTreeMap<String, Entry> = catalogue.clone().try_into()?;
        let c: Catalogue = catalogue.try_into()?;
        let full = |e: Entry| format!("brace/{robot_id}/{}", e.key);
        let message_keys = entries.into_iter().filter(|(name, _)| name != "alive").map(|(_, e)| full(e)).collect();
        Ok(Keys {
            robot_id: robot_id.to_string(),
            sim_sensors: full(c.sim_sensors),
            sim_lidar: full(c.sim_lidar),
            sim_truth: full(c.sim_truth),
            sim_status: full(c.sim_status),
            sim_reset: full(c.sim_reset),
            sim_push: full(c.sim_push),
            sim_scene: full(c.sim_scene),
            viewer_info: full(c.viewer_info),
            sim_control: full(c.sim_control),
            estimator_state: full(c.estimator_state),
            step_plan: full(c.step_plan),
            mpc_solution: full(c.mpc_solution),
            perception_walls: full(c.perception_walls),
            joint_cmd: full(c.joint_cmd),
            control_recovery: full(c.control_recovery),
            control_gait: full(c.control_gait),
            cmd_push: full(c.cmd_push),
            cmd_velocity: full(c.cmd_velocity),
            cmd_gait: full(c.cmd_gait),
            cmd_controller: full(c.cmd_controller),
            gateway_telemetry: full(c.gateway_telemetry),
            alive_prefix: full(c.alive),
            message_keys,
        })
    }

    /// Every key of this robot but the liveliness tokens', sorted by catalogue entry name.
    pub fn message_keys(&self) -> &[String] {
        &self.message_keys
    }

    /// Liveliness token of one service: `brace/<robot-id>/alive/<service>`.
    pub fn alive(&self, service: &str) -> String {
        format!("{}/{service}", self.alive_prefix)
    }

    /// Selector of every liveliness token of this robot.
    pub fn alive_all(&self) -> String {
        format!("{}/*", self.alive_prefix)
    }

    /// The message published on `key` (a full key expression of this robot), from the catalogue:
    /// its name in brace.proto (`SensorFrame`), or None for a key that is not published as one
    /// message (a queryable's, a liveliness token's) or not ours.
    pub fn message_of(&self, key: &str) -> Option<&'static str> {
        let rest = key.strip_prefix("brace/")?.strip_prefix(self.robot_id.as_str())?.strip_prefix('/')?;
        message_under_robot(rest)
    }

    /// The service name in a liveliness key, if it is one of ours.
    pub fn service_of_alive_key<'a>(&self, key: &'a str) -> Option<&'a str> {
        key.strip_prefix(&self.alive_prefix)?.strip_prefix('/')
    }
}

/// The message published on `rest`, a key under `brace/<robot-id>/` (`sim/sensors`): see
/// [`Keys::message_of`].
pub fn message_under_robot(rest: &str) -> Option<&'static str> {
    published_messages().iter().find(|(k, _)| k == rest).map(|(_, m)| m.as_str())
}

/// Every catalogue key published as one message: (the key under `brace/<robot-id>/`, the message's
/// name). Entries whose `message` is not a bare name (queries `A -> B`, tokens) are left out, and
/// sim/scene, both a queryable and a put of `Scenario`, is kept as the put.
fn published_messages() -> &'static [(String, String)] {
    static PUBLISHED: std::sync::OnceLock<Vec<(String, String)>> = std::sync::OnceLock::new();
    PUBLISHED.get_or_init(|| {
        let table: toml::Table = toml::from_str(CATALOGUE).expect("proto/keys.toml parses");
        let field = |entry: &toml::Value, name: &str| entry.get(name).and_then(|v| v.as_str()).map(str::to_string);
        table
            .values()
            .filter_map(|entry| {
                let (key, message) = (field(entry, "key")?, field(entry, "message")?);
                let bare = message.split(';').next()?.trim();
                let name = bare.strip_prefix("(empty) -> ").unwrap_or(bare);
                let simple = !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric());
                (simple && !message.contains("->") || key == "sim/scene").then(|| (key, name.to_string()))
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_parses_and_keys_carry_the_robot_id() {
        let k = Keys::new("r1").unwrap();
        assert_eq!(k.sim_sensors, "brace/r1/sim/sensors");
        assert_eq!(k.joint_cmd, "brace/r1/control/joint_cmd");
        assert_eq!(k.alive("control"), "brace/r1/alive/control");
        assert_eq!(k.service_of_alive_key("brace/r1/alive/sim"), Some("sim"));
        assert_eq!(k.message_of("brace/r1/sim/sensors"), Some("SensorFrame"));
        assert_eq!(k.message_of("brace/r1/sim/scene"), Some("Scenario"));
        assert_eq!(k.message_of("brace/r1/cmd/gait"), Some("GaitCommand"));
        assert_eq!(k.message_of("brace/r1/sim/push"), None, "a queryable");
        assert_eq!(k.message_of("brace/r2/sim/sensors"), None, "another robot's");
        assert!(Keys::new("a/b").is_err());
        assert!(Keys::new("").is_err());
    }

    #[test]
    fn message_keys_name_every_catalogue_key_but_the_liveliness_tokens_once() {
        let k = Keys::new("r1").unwrap();
        let entries: toml::Table = toml::from_str(CATALOGUE).unwrap();
        let listed: std::collections::BTreeSet<&str> = k.message_keys().iter().map(String::as_str).collect();
        assert_eq!(listed.len(), k.message_keys().len(), "a key listed twice");
        assert_eq!(listed.len(), entries.len() - 1, "every entry but `alive`");
        assert!(listed.iter().all(|key| key.starts_with("brace/r1/") && !key.contains("/alive")));
    }
}
