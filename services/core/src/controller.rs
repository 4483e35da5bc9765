//! The controllers brace runs: the one type every service, the CLI and the gateway name them by.
//! Names are parsed once, at the edge (command line, scenario file, config, `cmd/controller`).

use std::fmt;
use std::str::FromStr;

/// A walking (or standing) controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Controller {
    /// Joint PD toward the nominal pose with gravity compensation; no stepping.
    Stand,
    /// The paper's baseline: HLIP stepping, the HLIP stance law, hands at the nominal pose.
    Hlip,
    /// HLIP stepping and swing, the stance leg driven by the SRB-MPC's contact wrench, and the
    /// recovery mode (push detection, bracing a hand on a wall).
    SrbMpcHlip,
}

impl Controller {
    /// Every controller, in the order the CLI lists them.
    pub const ALL: [Controller; 3] = [Controller::Stand, Controller::Hlip, Controller::SrbMpcHlip];

    /// The name on the command line, in scenarios, the config and on `cmd/controller`.
    pub const fn name(self) -> &'static str {
        match self {
            Controller::Stand => "stand",
            Controller::Hlip => "hlip",
            Controller::SrbMpcHlip => "srb-mpc-hlip",
        }
    }

    /// Every controller's name, in [`Controller::ALL`]'s order.
    pub fn names() -> Vec<&'static str> {
        Self::ALL.iter().map(|c| c.name()).collect()
    }

    /// It follows the stepping service's plan (and needs the stepping node).
    pub const fn steps(self) -> bool {
        matches!(self, Controller::Hlip | Controller::SrbMpcHlip)
    }

    /// It applies the MPC's contact wrenches (and needs the MPC node).
    pub const fn uses_mpc(self) -> bool {
        matches!(self, Controller::SrbMpcHlip)
    }

    /// It runs the recovery mode when `[control.recovery] enabled` is on (and then reads the walls
    /// perception sees).
    pub const fn braces(self) -> bool {
        matches!(self, Controller::SrbMpcHlip)
    }
}

impl fmt::Display for Controller {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is no controller's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown controller {name:?}; known controllers: {}", Controller::names().join(", "))]
pub struct UnknownController {
    pub name: String,
}

impl FromStr for Controller {
    type Err = UnknownController;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|c| c.name() == name).ok_or_else(|| UnknownController { name: name.to_string() })
    }
}

impl serde::Serialize for Controller {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> serde::Deserialize<'de> for Controller {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_parses_back_to_its_controller_and_an_unknown_one_lists_the_known() {
        for c in Controller::ALL {
            assert_eq!(c.name().parse::<Controller>(), Ok(c));
            assert_eq!(c.to_string(), c.name());
        }
        let err = "srb-mpc".parse::<Controller>().unwrap_err().to_string();
        assert_eq!(err, "unknown controller \"srb-mpc\"; known controllers: stand, hlip, srb-mpc-hlip");
    }

    #[test]
    fn only_the_walking_controllers_step_and_only_srb_mpc_hlip_uses_the_mpc() {
        let stepping: Vec<_> = Controller::ALL.into_iter().filter(|c| c.steps()).collect();
        assert_eq!(stepping, [Controller::Hlip, Controller::SrbMpcHlip]);
        let mpc: Vec<_> = Controller::ALL.into_iter().filter(|c| c.uses_mpc()).collect();
        assert_eq!(mpc, [Controller::SrbMpcHlip]);
        assert!(Controller::ALL.into_iter().all(|c| !c.braces() || c.uses_mpc()), "bracing runs on the MPC");
    }

    #[test]
    fn a_controller_reads_and_writes_as_its_name_in_toml() {
        #[derive(serde::Deserialize, serde::Serialize)]
        struct Doc {
            controllers: Vec<Controller>,
        }
        let doc: Doc = toml::from_str("controllers = [\"hlip\", \"srb-mpc-hlip\"]").unwrap();
        assert_eq!(doc.controllers, [Controller::Hlip, Controller::SrbMpcHlip]);
        assert!(toml::to_string(&doc).unwrap().contains("\"srb-mpc-hlip\""));
        assert!(toml::from_str::<Doc>("controllers = [\"walk\"]").is_err());
    }
}
