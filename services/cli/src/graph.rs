//! `brace graph`: the service graph (services/graph.toml) as a table, JSON, a Mermaid diagram, or
//! the docker/compose.yaml generated from it.

use brace_core::graph::{Graph, Needed, Node, Runs};
use brace_core::keys::Keys;

/// The header of the generated docker/compose.yaml.
const COMPOSE_HEADER: &str = "\
# Generated from services/graph.toml by `brace graph --compose`: do not edit; a test checks it.
# Router-based deployment: multicast does not cross a Docker bridge, so every container connects to
# the zenohd router in client mode. `docker compose -f docker/compose.yaml up --build`.
# Run ./scripts/setup.sh first (the gateway image takes dashboard/node_modules from the host). The
# gateway listens on all interfaces inside its container, so it needs a bearer token:
# `BRACE_GATEWAY_TOKEN=... docker compose -f docker/compose.yaml up --build`; the dashboard is then on
# http://127.0.0.1:8080/ and the 3D view on http://127.0.0.1:8081/. BRACE_CONTROLLER picks the
# controller the services start with (default srb-mpc-hlip).
# The simulator waits for a reset on brace/brace/sim/reset (e.g. from `brace run`/`brace up` on the host
# pointed at the router with BRACE_ZENOH_MODE=client BRACE_ZENOH_ENDPOINT=tcp/127.0.0.1:7447).
";

const ROUTER: &str = "tcp/router:7447";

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

/// docker/compose.yaml: the router, then one container per node of the graph.
pub fn compose(graph: &Graph) -> String {
    let mut out = String::from(COMPOSE_HEADER);
    out.push_str("services:\n");
    out.push_str("  router:\n    build: { context: .., dockerfile: docker/Dockerfile.zenohd }\n");
    out.push_str("    ports: [\"127.0.0.1:7447:7447\"]\n");
    for node in &graph.nodes {
        out.push_str(&compose_service(node));
    }
    out
}

fn compose_service(node: &Node) -> String {
    let name = &node.name;
    let client_env = format!("{{ BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: \"{ROUTER}\" }}");
    let body = match (node.runs, name.as_str()) {
        (Runs::Python, "sim") => format!(
            "    build: {{ context: .., dockerfile: docker/Dockerfile.sim }}\n    command: [\"--endpoint\", \"{ROUTER}\"]\n    \
             environment: {{ BRACE_ZENOH_MODE: client }}\n"
        ),
        (Runs::Python, _) => format!(
            "    build: {{ context: .., dockerfile: docker/Dockerfile.sim }}\n    entrypoint: [\".venv/bin/python\", \"-m\", \
             \"brace_sim.{name}\", \"--endpoint\", \"{ROUTER}\", \"--host\", \"0.0.0.0\"]\n    ports: [\"127.0.0.1:8081:8081\"]\n"
        ),
        (Runs::Rust, _) if node.needed == Needed::RealTime => format!(
            "    build: {{ context: .., dockerfile: docker/Dockerfile.services }}\n    command: [\"service\", \"{name}\"]\n    \
             environment:\n      BRACE_ZENOH_MODE: client\n      BRACE_ZENOH_ENDPOINT: \"{ROUTER}\"\n      \
             BRACE_GATEWAY_BIND: \"0.0.0.0\"\n      BRACE_GATEWAY_TOKEN: \"${{BRACE_GATEWAY_TOKEN:?set BRACE_GATEWAY_TOKEN: \
             the gateway refuses to listen beyond loopback without one}}\"\n    ports: [\"127.0.0.1:8080:8080\"]\n"
        ),
        (Runs::Rust, _) => format!(
            "    build: {{ context: .., dockerfile: docker/Dockerfile.services }}\n    command: [\"service\", \"{name}\", \
             \"--controller\", \"${{BRACE_CONTROLLER:-srb-mpc-hlip}}\"]\n    environment: {client_env}\n"
        ),
    };
    format!("  {name}:\n    # {}\n{body}    depends_on: [router]\n", node.doc)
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
    fn every_loop_service_starts_with_the_configured_controller_and_the_gateway_needs_a_token() {
        let c = compose(Graph::get());
        assert!(c.contains(
            "command: [\"service\", \"perception\", \"--controller\", \"${BRACE_CONTROLLER:-srb-mpc-hlip}\"]"
        ));
        assert!(c.contains("command: [\"service\", \"gateway\"]") && c.contains("BRACE_GATEWAY_TOKEN:?"));
        assert!(c.contains("\"-m\", \"brace_sim.viewer\""));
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
