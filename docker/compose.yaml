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
services:
  router:
    build: { context: .., dockerfile: docker/Dockerfile.zenohd }
    ports: ["127.0.0.1:7447:7447"]
  sim:
    # MuJoCo simulator: physics, sensors, LiDAR, pushes; lockstep or real time
    build: { context: .., dockerfile: docker/Dockerfile.sim }
    command: ["--endpoint", "tcp/router:7447"]
    environment: { BRACE_ZENOH_MODE: client }
    depends_on: [router]
  estimator:
    # base state estimator (IMU, encoders, contacts)
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "estimator", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  stepping:
    # HLIP step planner: footholds, swing reference, contact schedule
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "stepping", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  mpc:
    # SRB-MPC (Clarabel): contact wrenches and push detection
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "mpc", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  perception:
    # walls from the LiDAR scans (split-and-merge, line fit)
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "perception", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  control:
    # joint-level control and the recovery mode (reach, brace, release)
    build: { context: .., dockerfile: docker/Dockerfile.services }
    command: ["service", "control", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "tcp/router:7447" }
    depends_on: [router]
  gateway:
    # REST API, WebSocket telemetry and the browser dashboard (axum)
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
    # 3D view (viser) of the simulated robot and walls
    build: { context: .., dockerfile: docker/Dockerfile.sim }
    entrypoint: [".venv/bin/python", "-m", "brace_sim.viewer", "--endpoint", "tcp/router:7447", "--host", "0.0.0.0"]
    ports: ["127.0.0.1:8081:8081"]
    depends_on: [router]
