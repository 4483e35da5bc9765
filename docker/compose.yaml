# Router-based deployment: multicast does not cross a Docker bridge, so every container connects to
# the zenohd router in client mode. `docker compose -f docker/compose.yaml up --build`.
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
