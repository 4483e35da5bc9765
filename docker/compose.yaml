# Router-based deployment: multicast does not cross a Docker bridge, so every container connects to
# the zenohd router in client mode. `docker compose -f docker/compose.yaml up --build`.
# Run ./scripts/setup.sh first (the gateway image takes dashboard/node_modules from the host). The
# gateway listens on all interfaces inside its container, so it needs a bearer token:
# `BRACE_GATEWAY_TOKEN=... docker compose -f docker/compose.yaml up --build`; the dashboard is then on
# http://127.0.0.1:8080/ and the 3D view on http://127.0.0.1:8081/.
# The simulator waits for a reset on brace/brace/sim/reset (e.g. from `brace run`/`brace up` on the host
# pointed at the router with BRACE_ZENOH_MODE=client BRACE_ZENOH_ENDPOINT=tcp/127.0.0.1:7447).
services:
  router:
    build: { context: .., dockerfile: docker/Dockerfile.zenohd }
    ports: ["127.0.0.1:7447:7447"]
  sim:
    build: { context: .., dockerfile: docker/Dockerfile.sim }
    command: ["--endpoint", "tcp/router:7447"]
    environment: { BRACE_ZENOH_MODE: client }
    depends_on: [router]
  estimator:
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "estimator"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  stepping:
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "stepping"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  mpc:
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "mpc", "--controller", "srb-mpc-hlip"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  control:
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "control", "--controller", "srb-mpc-hlip"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  gateway:
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "gateway"]
    environment:
      BRACE_ZENOH_MODE: client
      BRACE_ZENOH_ENDPOINT: "tcp/router:7447"
      BRACE_GATEWAY_BIND: "0.0.0.0"
      BRACE_GATEWAY_TOKEN: "${BRACE_GATEWAY_TOKEN:?set BRACE_GATEWAY_TOKEN: the gateway refuses to listen beyond loopback without one}"
    ports: ["127.0.0.1:8080:8080"]
    depends_on: [router]
  viewer:
    build: { context: .., dockerfile: docker/Dockerfile.sim }
    entrypoint: [".venv/bin/python", "-m", "brace_sim.viewer", "--endpoint", "tcp/router:7447", "--host", "0.0.0.0"]
    ports: ["127.0.0.1:8081:8081"]
    depends_on: [router]
