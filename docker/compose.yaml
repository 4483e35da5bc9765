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
services:
  router:
    # Zenoh router (brace router): every node connects to it in client mode
    image: brace-router:latest
    network_mode: host
    environment: { BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", "brace", "alive"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
  sim:
    # MuJoCo simulator: physics, sensors, LiDAR, pushes; lockstep or real time
    image: brace-sim:latest
    network_mode: host
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", ".venv/bin/python", "-m", "brace_sim.alive", "sim"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
    depends_on: [router]
  estimator:
    # base state estimator (IMU, encoders, contacts)
    image: brace-services:latest
    network_mode: host
    command: ["service", "estimator", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", "brace", "alive", "estimator"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
    depends_on: [router]
  stepping:
    # HLIP step planner: footholds, swing reference, contact schedule
    image: brace-services:latest
    network_mode: host
    command: ["service", "stepping", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", "brace", "alive", "stepping"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
    depends_on: [router]
  mpc:
    # SRB-MPC (Clarabel): contact wrenches and push detection
    image: brace-services:latest
    network_mode: host
    command: ["service", "mpc", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", "brace", "alive", "mpc"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
    depends_on: [router]
  perception:
    # walls from the LiDAR scans (split-and-merge, line fit)
    image: brace-services:latest
    network_mode: host
    command: ["service", "perception", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", "brace", "alive", "perception"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
    depends_on: [router]
  control:
    # joint-level control and the recovery mode (reach, brace, release)
    image: brace-services:latest
    network_mode: host
    command: ["service", "control", "--controller", "${BRACE_CONTROLLER:-srb-mpc-hlip}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", "brace", "alive", "control"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
    depends_on: [router]
  gateway:
    # REST API, WebSocket telemetry and the browser dashboard (axum)
    image: brace-services:latest
    network_mode: host
    command: ["service", "gateway"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}", BRACE_GATEWAY_PORT: "${BRACE_GATEWAY_PORT:-8080}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", "brace", "alive", "gateway"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
    depends_on: [router]
  viewer:
    # 3D view (viser) of the simulated robot and walls
    image: brace-sim:latest
    network_mode: host
    entrypoint: [".venv/bin/python", "-m", "brace_sim.viewer", "--endpoint", "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}", "--port", "${BRACE_VIEWER_PORT:-8081}"]
    environment: { BRACE_ZENOH_MODE: client, BRACE_ZENOH_ENDPOINT: "${BRACE_ZENOH_ENDPOINT:-tcp/127.0.0.1:7447}" }
    restart: on-failure
    healthcheck: { test: ["CMD", "nice", "-n", "19", ".venv/bin/python", "-m", "brace_sim.alive", "viewer"], interval: 30s, timeout: 10s, retries: 3, start_period: 30s }
    cpu_shares: 8192
    depends_on: [router]
