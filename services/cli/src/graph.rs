//! `brace graph`: the service graph (services/graph.toml) as a table, JSON, a Mermaid diagram, or
//! the docker/compose.yaml generated from it.

use brace_core::graph::{Graph, Needed, Node, Runs};
use brace_core::keys::Keys;

/// The header of the generated docker/compose.yaml.
const COMPOSE_HEADER: &str = "\
# Generated from services/graph.toml by `brace graph --compose`: do not edit; a test checks it.
# Every node in its own container, all on the host's network (dockerd may run with --bridge=none):
# the router listens on BRACE_ZENOH_ENDPOINT (default tcp/127.0.0.1:7447) and every node connects
# to it in client mode, so that a node that stops or restarts takes no route away from the others.
# All traffic stays on loopback. The images come from
# `./scripts/containers.sh build` (a base image built here from Debian's packages, no registry);
# `./scripts/containers.sh up|down` runs and stops this file. The dashboard is on
# http://127.0.0.1:${BRACE_GATEWAY_PORT:-8080}/ (loopback, so no token is needed) and the 3D view on
# port ${BRACE_VIEWER_PORT:-8081}; BRACE_CONTROLLER picks the controller the services start with
# (default srb-mpc-hlip). The simulator waits for a reset: POST /api/v1/reset.
";

/// The router's endpoint as every container sees it (host networking: the host's loopback).
const ENDPOINT: &str = "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}";

/// How compose checks a container's health (`argv` asks for its liveliness token: `brace alive
/// NAME`, or the simulator image's Python probe), and the container's CPU weight. Each check is a
/// `docker exec`, whose machinery (dockerd, containerd, runc) delays the real-time loop on a small
/// machine: checks are rare, the stack's containers weigh more than those host processes (cgroup
/// CPU shares; 1024 is the default), and the check itself runs at nice 19, since it shares its
/// container's weight with the node it checks.
fn healthcheck(argv: &[&str]) -> String {
    let test: Vec<String> = ["CMD", "nice", "-n", "19"].iter().chain(argv).map(|a| format!("\"{a}\"")).collect();
    format!(
        "    healthcheck: {{ test: [{}], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }}\n    \
         cpu_shares: 8192\n",
        test.join(", ")
    )
}

/// docker/compose.yaml: the router, then one container per node of the graph.
pub fn compose(graph: &Graph) -> String {
    let mut out = String::from(COMPOSE_HEADER);
    out.push_str("services:\n");
    out.push_str("  router:\n    # Zenoh router (brace router): every node connects to it in client mode\n");
    out.push_str("    image: brace-router:latest\n    network_mode: host\n");
    out.push_str(&format!("    environment: {{ BRACE_ZENOH_ENDPOINT: \"{ENDPOINT}\" }}\n"));
    out.push_str("    restart: on-failure\n");
    out.push_str(&healthcheck(&["brace", "alive"]));
    for node in &graph.nodes {
        out.push_str(&compose_service(node));
    }
    out
}

fn compose_service(node: &Node) -> String {
    let name = &node.name;
    let env = format!("BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: \"{ENDPOINT}\"");
    let python_alive = [".venv/bin/python", "-m", "brace_sim.alive", name.as_str()];
    let body = match (node.runs, name.as_str()) {
        (Runs::Python, "sim") => format!(
            "    image: brace-sim:latest\n    network_mode: host\n    environment: {{ {env} }}\n    restart: on-failure\n{}",
            healthcheck(&python_alive)
        ),
        (Runs::Python, _) => format!(
            "    image: brace-sim:latest\n    network_mode: host\n    entrypoint: [\".venv/bin/python\", \"-m\", \"brace_sim.{name}\", \
             \"--endpoint\", \"{ENDPOINT}\", \"--port\", \"${{BRACE_VIEWER_PORT:-8081}}\"]\n    environment: {{ {env} }}\n    \
             restart: on-failure\n{}",
            healthcheck(&python_alive)
        ),
        (Runs::Rust, _) if node.needed == Needed::RealTime => format!(
            "    image: brace-services:latest\n    network_mode: host\n    command: [\"service\", \"{name}\"]\n    \
             environment: {{ {env}, BRACE_GATEWAY_PORT: \"${{BRACE_GATEWAY_PORT:-8080}}\" }}\n    restart: on-failure\n{}",
            healthcheck(&["brace", "alive", name])
        ),
        (Runs::Rust, _) => format!(
            "    image: brace-services:latest\n    network_mode: host\n    command: [\"service\", \"{name}\", \
             \"--controller\", \"${{BRACE_CONTROLLER:-srb-mpc-hlip}}\"]\n    environment: {{ {env} }}\n    \
             restart: on-failure\n{}",
            healthcheck(&["brace", "alive", name])
        ),
    };
    // Started, not healthy: a first check comes only after its interval. A node that finds no router
    // yet exits and is restarted (on-failure).
    format!("  {name}:\n    # {}\n{body}    depends_on: [router]\n", node.doc)
}

/// The table `brace graph` prints: each node, what runs it, when it is needed, and its keys.
pub fn table(graph: &Graph, keys: &Keys) -> String {
    let mut out = String::new();
    for n in &graph.nodes {
        let runs = match n.runs {
            Runs::Rust => "rust",
            Runs::Python => "python",
        };
        let controllers: Vec<&str> = n.controllers().iter().map(|c| c.name()).collect();
        let needed = match n.needed {
            Needed::RealTime => "real-time stacks".to_string(),
            Needed::Viewer => "brace up, unless --no-viewer".to_string(),
            Needed::Bracing => format!("{} with [control.recovery] enabled", controllers.join(", ")),
            _ => controllers.join(", "),
        };
        out.push_str(&format!("{} ({runs}): {}\n  needed: {needed}\n", n.name, n.doc));
        for (what, names) in
            [("reads", &n.reads), ("writes", &n.writes), ("serves", &n.serves), ("queries", &n.queries)]
        {
            if !names.is_empty() {
                let full: Vec<String> = names.iter().map(|k| key_expr(keys, k)).collect();
                out.push_str(&format!("  {what}: {}\n", full.join(", ")));
            }
        }
    }
    out
}

fn key_expr(keys: &Keys, name: &str) -> String {
    brace_core::graph::key_expr(keys, name).map(|(key, _)| key).unwrap_or_else(|| name.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// docker/compose.yaml is the graph's: a node missing there (or one edited by hand) fails here.
    /// Regenerate it with `./brace graph --compose > docker/compose.yaml`.
    #[test]
    fn docker_compose_yaml_is_generated_from_the_graph() {
        let path = brace_core::repo_root().join("docker/compose.yaml");
        let on_disk = std::fs::read_to_string(&path).unwrap();
        let graph = Graph::get();
        for node in &graph.nodes {
            assert!(
                on_disk.contains(&format!("\n  {}:\n", node.name)),
                "docker/compose.yaml has no service {:?} (services/graph.toml has the node); \
                 regenerate it: ./brace graph --compose > docker/compose.yaml",
                node.name
            );
        }
        assert_eq!(on_disk, compose(graph), "docker/compose.yaml differs from `brace graph --compose`");
    }

    #[test]
    fn every_container_is_on_the_host_network_with_a_healthcheck_and_loop_services_start_with_the_controller() {
        let c = compose(Graph::get());
        assert!(c.contains(
            "command: [\"service\", \"perception\", \"--controller\", \"${BRACE_CONTROLLER:-srb-mpc-hlip}\"]"
        ));
        assert!(c.contains("command: [\"service\", \"gateway\"]") && c.contains("BRACE_GATEWAY_PORT"));
        assert!(c.contains("\"-m\", \"brace_sim.viewer\""));
        // Host networking everywhere (no bridge), a healthcheck, a CPU weight and a restart policy
        // for every container, and every node starts after the router.
        let services = 1 + Graph::get().nodes.len();
        for (needle, count) in [
            ("    network_mode: host\n", services),
            ("    healthcheck: { test: [\"CMD\", ", services),
            ("    restart: on-failure\n", services),
            ("    cpu_shares: 8192\n", services),
            ("    depends_on: [router]\n", services - 1),
        ] {
            assert_eq!(c.matches(needle).count(), count, "{needle}");
        }
        assert!(
            !c.contains("ports:") && !c.contains("build:"),
            "host networking publishes no ports; images come from containers.sh"
        );
    }

    /// The README's diagram is `brace graph --mermaid`'s (regenerate it there when the graph changes).
    #[test]
    fn the_readme_shows_the_graph_as_it_is() {
        let readme = std::fs::read_to_string(brace_core::repo_root().join("README.md")).unwrap();
        let diagram = format!("```mermaid\n{}```\n", Graph::get().to_mermaid());
        assert!(readme.contains(&diagram), "README.md's mermaid block differs from `brace graph --mermaid`");
    }

    #[test]
    fn the_table_names_every_node_and_its_full_keys() {
        let t = table(Graph::get(), &Keys::new("r1").unwrap());
        assert!(t.contains("perception (rust):"), "{t}");
        assert!(t.contains("  needed: srb-mpc-hlip with [control.recovery] enabled\n"), "{t}");
        assert!(
            t.contains("  writes: brace/r1/control/joint_cmd, brace/r1/control/recovery, brace/r1/control/gait\n"),
            "{t}"
        );
    }
}
