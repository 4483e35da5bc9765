//! The service graph, read from `services/graph.toml` (compiled in): every node, the keys it reads,
//! writes, serves and queries (names in `proto/keys.toml`), and when a stack runs it. The launcher,
//! `brace service`, the health list, `brace graph` and docker/compose.yaml all take it from here.

use std::collections::BTreeSet;
use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

use crate::Controller;
use crate::keys::Keys;

const GRAPH: &str = include_str!("../../graph.toml");
const CATALOGUE: &str = include_str!("../../../proto/keys.toml");

/// proto/keys.toml as a table (its typed reading, and the test that it parses, are crate::keys's).
fn catalogue() -> &'static toml::Table {
    static PARSED: OnceLock<toml::Table> = OnceLock::new();
    PARSED.get_or_init(|| toml::from_str(CATALOGUE).expect("proto/keys.toml parses"))
}

/// What runs a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Runs {
    /// A Rust service: `brace service NAME`, or a task of `brace run` / `brace up`.
    Rust,
    /// A Python process of sim/ (`python -m brace_sim`, `python -m brace_sim.viewer`).
    Python,
}

/// When a stack runs a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Needed {
    Always,
    /// Under a controller that steps ([`Controller::steps`]).
    Stepping,
    /// Under a controller that uses the MPC ([`Controller::uses_mpc`]).
    Mpc,
    /// Under a controller that braces ([`Controller::braces`]) with `[control.recovery] enabled`.
    Bracing,
    /// In a real-time stack (`brace up`, containers), not in lockstep runs.
    RealTime,
    /// In `brace up` unless `--no-viewer`.
    Viewer,
}

/// One node of the graph. Key fields hold catalogue names (`sim_sensors`), not key expressions.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Node {
    pub name: String,
    pub runs: Runs,
    pub doc: String,
    pub reads: Vec<String>,
    pub writes: Vec<String>,
    pub serves: Vec<String>,
    pub queries: Vec<String>,
    pub needed: Needed,
}

impl Node {
    /// The controllers under which a lockstep run needs this node (none for real-time-only nodes).
    pub fn controllers(&self) -> Vec<Controller> {
        Controller::ALL.into_iter().filter(|c| self.needed_in_lockstep(*c, true)).collect()
    }

    /// A lockstep run of `controller` needs it; `bracing_enabled`: `[control.recovery] enabled`.
    pub fn needed_in_lockstep(&self, controller: Controller, bracing_enabled: bool) -> bool {
        match self.needed {
            Needed::Always => true,
            Needed::Stepping => controller.steps(),
            Needed::Mpc => controller.uses_mpc(),
            Needed::Bracing => controller.braces() && bracing_enabled,
            Needed::RealTime | Needed::Viewer => false,
        }
    }

    /// Part of the control loop: every lockstep run or real-time stack may run it (not the gateway
    /// or the 3D view, which only watch and command).
    pub fn in_control_loop(&self) -> bool {
        !matches!(self.needed, Needed::RealTime | Needed::Viewer)
    }

    /// Every key it touches, by catalogue name.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.reads.iter().chain(&self.writes).chain(&self.serves).chain(&self.queries).map(String::as_str)
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Graph {
    #[serde(rename = "node")]
    pub nodes: Vec<Node>,
}

impl Graph {
    /// The compiled-in graph. It is checked against the key catalogue by [`Graph::check`] (and a
    /// test), so a malformed graph never ships.
    pub fn get() -> &'static Graph {
        static GRAPH_PARSED: OnceLock<Graph> = OnceLock::new();
        GRAPH_PARSED.get_or_init(|| Graph::parse(GRAPH).expect("services/graph.toml parses and checks"))
    }

    pub fn parse(text: &str) -> Result<Graph, String> {
        let graph: Graph = toml::from_str(text).map_err(|e| format!("services/graph.toml: {e}"))?;
        graph.check()?;
        Ok(graph)
    }

    /// Names are unique, every key is in the catalogue, and every key a node reads or queries has a
    /// node that writes or serves it, or comes from outside the stack (the catalogue's `from`
    /// names tools: `cmd/*`).
    pub fn check(&self) -> Result<(), String> {
        let catalogue = catalogue();
        let mut names = BTreeSet::new();
        for node in &self.nodes {
            if !names.insert(node.name.as_str()) {
                return Err(format!("services/graph.toml: node {:?} twice", node.name));
            }
            if let Some(unknown) = node.keys().find(|k| !catalogue.contains_key(*k) || *k == "alive") {
                return Err(format!(
                    "services/graph.toml: node {:?}: {unknown:?} is no key of proto/keys.toml",
                    node.name
                ));
            }
        }
        let provided: BTreeSet<&str> =
            self.nodes.iter().flat_map(|n| n.writes.iter().chain(&n.serves)).map(String::as_str).collect();
        let from_outside = |key: &str| {
            catalogue.get(key).and_then(|e| e.get("from")).and_then(|f| f.as_str()).is_some_and(|f| f.contains("tools"))
        };
        for node in &self.nodes {
            for key in node.reads.iter().chain(&node.queries) {
                if !provided.contains(key.as_str()) && !from_outside(key) {
                    return Err(format!(
                        "services/graph.toml: node {:?} reads {key:?}, which no node provides",
                        node.name
                    ));
                }
            }
        }
        Ok(())
    }

    pub fn node(&self, name: &str) -> Option<&Node> {
        self.nodes.iter().find(|n| n.name == name)
    }

    /// The Rust services `brace service NAME` runs.
    pub fn rust_services(&self) -> Vec<&str> {
        self.nodes.iter().filter(|n| n.runs == Runs::Rust).map(|n| n.name.as_str()).collect()
    }

    /// The Rust services of the control loop, in graph order: what `brace run` and `brace up` host
    /// as tasks.
    pub fn control_loop_services(&self) -> Vec<&str> {
        self.nodes.iter().filter(|n| n.runs == Runs::Rust && n.in_control_loop()).map(|n| n.name.as_str()).collect()
    }

    /// Every node a lockstep run of `controller` needs, the simulator included.
    pub fn lockstep_members(&self, controller: Controller, bracing_enabled: bool) -> Vec<&str> {
        self.nodes
            .iter()
            .filter(|n| n.needed_in_lockstep(controller, bracing_enabled))
            .map(|n| n.name.as_str())
            .collect()
    }

    /// Every node of the control loop (the simulator and every loop service): what a real-time
    /// stack runs whatever its controller, as the controller can be switched at run time.
    pub fn control_loop_members(&self) -> Vec<&str> {
        self.nodes.iter().filter(|n| n.in_control_loop()).map(|n| n.name.as_str()).collect()
    }

    /// The graph as JSON for `robot`'s keys: each node with its full key expressions.
    pub fn to_json(&self, keys: &Keys) -> serde_json::Value {
        let full = |names: &[String]| -> Vec<serde_json::Value> {
            names
                .iter()
                .map(|name| {
                    let (key, message) = key_expr(keys, name).unzip();
                    serde_json::json!({"name": name, "key": key, "message": message})
                })
                .collect()
        };
        let nodes: Vec<_> = self
            .nodes
            .iter()
            .map(|n| {
                serde_json::json!({
                    "name": n.name,
                    "runs": n.runs,
                    "doc": n.doc,
                    "needed": n.needed,
                    "controllers": n.controllers().iter().map(|c| c.name()).collect::<Vec<_>>(),
                    "alive": keys.alive(&n.name),
                    "reads": full(&n.reads),
                    "writes": full(&n.writes),
                    "serves": full(&n.serves),
                    "queries": full(&n.queries),
                })
            })
            .collect();
        serde_json::json!({"robot_id": keys.robot_id, "nodes": nodes})
    }

    /// The graph as a Mermaid flowchart: a solid edge from the writer of a key to each reader, a
    /// dotted one from a node that queries a key to the node that serves it; one edge per pair of
    /// nodes and kind, labelled with its keys.
    pub fn to_mermaid(&self) -> String {
        type Edge<'a> = ((&'a str, &'a str, &'a str), Vec<&'a str>);
        let mut edges: Vec<Edge<'_>> = Vec::new();
        for from in &self.nodes {
            for to in self.nodes.iter().filter(|to| to.name != from.name) {
                let published = from.writes.iter().filter(|k| to.reads.contains(k)).map(|k| ("-->", k));
                let queried = from.queries.iter().filter(|k| to.serves.contains(k)).map(|k| ("-.->", k));
                for (arrow, key) in published.chain(queried) {
                    let edge = (from.name.as_str(), to.name.as_str(), arrow);
                    match edges.iter_mut().find(|(e, _)| *e == edge) {
                        Some((_, keys)) => keys.push(key),
                        None => edges.push((edge, vec![key])),
                    }
                }
            }
        }
        let mut out = String::from("flowchart LR\n");
        for ((from, to, arrow), keys) in edges {
            out.push_str(&format!("  {from} {arrow}|{}| {to}\n", keys.join(", ")));
        }
        out
    }
}

/// The full key expression of catalogue entry `name` for `keys`' robot, and its message.
pub fn key_expr(keys: &Keys, name: &str) -> Option<(String, String)> {
    let entry = catalogue().get(name)?;
    let key = entry.get("key")?.as_str()?;
    let message = entry.get("message").and_then(|m| m.as_str()).unwrap_or_default();
    Some((format!("brace/{}/{key}", keys.robot_id), message.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_graph_parses_and_every_key_is_in_the_catalogue_and_provided() {
        let g = Graph::get();
        assert_eq!(
            g.nodes.iter().map(|n| n.name.as_str()).collect::<Vec<_>>(),
            ["sim", "estimator", "stepping", "mpc", "perception", "control", "gateway", "viewer"]
        );
        assert_eq!(g.control_loop_services(), ["estimator", "stepping", "mpc", "perception", "control"]);
        assert_eq!(g.rust_services(), ["estimator", "stepping", "mpc", "perception", "control", "gateway"]);
    }

    #[test]
    fn a_run_starts_the_nodes_its_controller_needs() {
        let g = Graph::get();
        assert_eq!(g.lockstep_members(Controller::Stand, true), ["sim", "estimator", "control"]);
        assert_eq!(g.lockstep_members(Controller::Hlip, true), ["sim", "estimator", "stepping", "control"]);
        assert_eq!(
            g.lockstep_members(Controller::SrbMpcHlip, true),
            ["sim", "estimator", "stepping", "mpc", "perception", "control"]
        );
        // Without the recovery mode nothing reads the walls.
        assert!(!g.lockstep_members(Controller::SrbMpcHlip, false).contains(&"perception"));
        assert_eq!(g.node("perception").unwrap().controllers(), [Controller::SrbMpcHlip]);
        assert!(g.node("gateway").unwrap().controllers().is_empty());
    }

    #[test]
    fn a_graph_naming_an_unknown_key_or_reading_what_nobody_writes_is_refused() {
        let node = |name: &str, reads: &str, writes: &str| {
            format!(
                "[[node]]\nname = \"{name}\"\nruns = \"rust\"\ndoc = \"\"\nreads = [{reads}]\nwrites = [{writes}]\n\
                 serves = []\nqueries = []\nneeded = \"always\"\n"
            )
        };
        let typo = node("a", "\"estimator_sate\"", "");
        assert!(Graph::parse(&typo).unwrap_err().contains("\"estimator_sate\" is no key"));
        let orphan = node("a", "\"step_plan\"", "");
        assert!(Graph::parse(&orphan).unwrap_err().contains("reads \"step_plan\", which no node provides"));
        let fed = format!("{}{}", node("a", "\"step_plan\"", ""), node("b", "", "\"step_plan\""));
        assert!(Graph::parse(&fed).is_ok());
        // cmd/* come from tools outside the stack.
        assert!(Graph::parse(&node("a", "\"cmd_velocity\"", "")).is_ok());
        let twice = format!("{}{}", node("a", "", ""), node("a", "", ""));
        assert!(Graph::parse(&twice).unwrap_err().contains("twice"));
    }

    #[test]
    fn the_json_names_every_node_with_its_full_keys() {
        let j = Graph::get().to_json(&Keys::new("r1").unwrap());
        let control = j["nodes"].as_array().unwrap().iter().find(|n| n["name"] == "control").unwrap();
        assert_eq!(control["writes"][0]["key"], "brace/r1/control/joint_cmd");
        assert_eq!(control["writes"][0]["message"], "JointCommand");
        assert_eq!(control["alive"], "brace/r1/alive/control");
        assert_eq!(control["controllers"], serde_json::json!(["stand", "hlip", "srb-mpc-hlip"]));
    }

    #[test]
    fn the_diagram_has_an_edge_for_each_key_from_its_writer_to_its_readers() {
        let m = Graph::get().to_mermaid();
        assert!(m.starts_with("flowchart LR\n"));
        assert!(!m.contains("  sim -->|joint_cmd|"), "edges run from writer to reader");
        assert!(m.contains("  control -->|joint_cmd| sim\n"), "{m}");
        assert!(m.contains("  estimator -->|estimator_state| stepping\n"), "{m}");
        assert!(m.contains("  gateway -.->|sim_reset, sim_push, sim_scene| sim\n"), "queries run to the server: {m}");
    }
}
