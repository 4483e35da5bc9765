//! Typed configuration (`config/brace.toml`). Each service reads its own section; defaults work out
//! of the box, and unknown keys are errors (a misspelt key must not fall back silently).

use std::path::{Path, PathBuf};

use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BraceConfig {
    pub robot_id: String,
    pub zenoh: ZenohConfig,
    /// The simulator's section, validated by the simulator itself (sim/brace_sim/config.py).
    pub sim: toml::Table,
    pub control: ControlConfig,
    pub run: RunConfig,
}

impl Default for BraceConfig {
    fn default() -> Self {
        BraceConfig {
            robot_id: "brace".into(),
            zenoh: ZenohConfig::default(),
            sim: toml::Table::new(),
            control: ControlConfig::default(),
            run: RunConfig::default(),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    /// The launcher listens here; the simulator and standalone services connect here.
    pub endpoint: String,
    /// "peer" or "client".
    pub mode: String,
    /// Extra endpoints to connect to (e.g. a router).
    pub connect: Vec<String>,
    /// Extra endpoints to listen on.
    pub listen: Vec<String>,
    /// Optional zenoh JSON5 file applied before the keys above.
    pub config_file: String,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        ZenohConfig {
            endpoint: "tcp/127.0.0.1:7447".into(),
            mode: "peer".into(),
            connect: vec![],
            listen: vec![],
            config_file: String::new(),
        }
    }
}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    pub stand: StandConfig,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StandConfig {
    pub kp_leg: [f64; 5],
    pub kd_leg: [f64; 5],
    pub kp_arm: [f64; 4],
    pub kd_arm: [f64; 4],
    pub gravity_compensation: bool,
}

impl Default for StandConfig {
    fn default() -> Self {
        StandConfig {
            kp_leg: [800.0, 800.0, 800.0, 900.0, 250.0],
            kd_leg: [8.0, 8.0, 8.0, 8.0, 2.0],
            kp_arm: [60.0, 60.0, 30.0, 40.0],
            kd_arm: [1.0, 1.0, 0.5, 0.8],
            gravity_compensation: true,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub max_abs_tilt_rad: f64,
    pub max_com_drop_m: f64,
    pub shoulder_contact_limit_s: f64,
    pub tracking_settle_s: f64,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig { max_abs_tilt_rad: 0.3, max_com_drop_m: 0.1, shoulder_contact_limit_s: 0.5, tracking_settle_s: 2.0 }
    }
}

impl BraceConfig {
    /// Reads `path`, or `BRACE_CONFIG`, or `<root>/config/brace.toml`, or the built-in defaults.
    pub fn load(path: Option<&Path>, root: &Path) -> anyhow::Result<(Self, Option<PathBuf>)> {
        let path = path
            .map(Path::to_path_buf)
            .or_else(|| std::env::var_os("BRACE_CONFIG").map(PathBuf::from))
            .or_else(|| Some(root.join("config/brace.toml")).filter(|p| p.is_file()));
        let Some(path) = path else {
            return Ok((BraceConfig::default(), None));
        };
        let text = std::fs::read_to_string(&path)
            .map_err(|e| anyhow::anyhow!("cannot read config {}: {e}", path.display()))?;
        let config: BraceConfig =
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("config {}: {}", path.display(), e.message()))?;
        Ok((config, Some(path)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_parses_and_matches_the_defaults() {
        let root = crate::repo_root();
        let (c, path) = BraceConfig::load(None, &root).unwrap();
        assert!(path.is_some());
        let d = BraceConfig::default();
        assert_eq!(c.robot_id, d.robot_id);
        assert_eq!(c.zenoh.endpoint, d.zenoh.endpoint);
        assert_eq!(c.control.stand.kp_leg, d.control.stand.kp_leg);
        assert_eq!(c.run.max_abs_tilt_rad, d.run.max_abs_tilt_rad);
    }

    #[test]
    fn unknown_keys_are_errors() {
        assert!(toml::from_str::<BraceConfig>("[run]\nmax_tilt = 1.0\n").is_err());
    }
}
