#!/usr/bin/env bash
# brace in containers: images built here from Debian's packages (no image registry), and the stack
# of docker/compose.yaml, every container on the host's network.
#
#   ./scripts/containers.sh build   the base image (debootstrap, once) and the images: brace-services,
#                                   brace-sim, brace-router, brace-sweep (deploy/k8s/; a rebuild reuses
#                                   the unchanged layers)
#   ./scripts/containers.sh up      starts the stack detached (dashboard http://127.0.0.1:8080/)
#   ./scripts/containers.sh down    stops it and removes its containers
#   ./scripts/containers.sh sizes   the images' sizes
#   ./scripts/containers.sh faults  with the stack up: each container's process killed in turn while
#                                   the robot walks (scripts/container_faults.py), with the figures
#   ./scripts/containers.sh test    the container test: build, up, all alive, a REST push in the truth,
#                                   a walk at a REST velocity, kills, down with nothing left behind,
#                                   then deploy/k8s/'s sweep and merge Jobs run pod by pod. As root
#                                   it installs Debian's docker.io and starts dockerd (--bridge=none);
#                                   elsewhere, without an engine, it says so and skips.
#
# BRACE_ZENOH_ENDPOINT, BRACE_GATEWAY_PORT, BRACE_VIEWER_PORT and BRACE_CONTROLLER reach the compose
# file (their defaults: tcp/127.0.0.1:7447, 8080, 8081, srb-mpc-hlip).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
log() { printf '[containers] %s\n' "$*" >&2; }

work=target/containers
project=brace
base_image=brace-base:bookworm
# Debian's client matches Debian's engine; another one on PATH may be newer than the engine's API.
docker_bin() { if [ -x /usr/bin/docker ]; then echo /usr/bin/docker; else command -v docker; fi; }
DOCKER="${DOCKER:-$(docker_bin || true)}"

engine_answers() { [ -n "$DOCKER" ] && "$DOCKER" info >/dev/null 2>&1; }

# Makes sure an engine answers: as root, installs what is missing and starts dockerd with no default
# bridge (every container here uses the host's network). Returns 1 where it cannot.
engine() {
  engine_answers && return 0
  [ "$(id -u)" = 0 ] || return 1
  local want=()
  command -v dockerd >/dev/null || want+=(docker.io)
  command -v debootstrap >/dev/null || want+=(debootstrap)
  compose_cmd >/dev/null 2>&1 || want+=(docker-compose)
  if [ ${#want[@]} -gt 0 ]; then
    log "installing ${want[*]} (Debian's packages)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${want[@]}" >/dev/null
  fi
  DOCKER="$(docker_bin)"
  if ! engine_answers; then
    mkdir -p "$work"
    log "starting dockerd --bridge=none (log: $work/dockerd.log)"
    nohup dockerd --bridge=none --iptables=false --ip6tables=false >"$work/dockerd.log" 2>&1 &
    for _ in $(seq 60); do engine_answers && break; sleep 0.5; done
  fi
  engine_answers
}

compose_cmd() {
  if [ -n "$DOCKER" ] && "$DOCKER" compose version >/dev/null 2>&1; then
    echo "$DOCKER compose"
  elif command -v docker-compose >/dev/null; then
    echo docker-compose
  else
    return 1
  fi
}

compose() {
  local c
  c="$(compose_cmd)" || { log "no docker compose: install Debian's docker-compose"; exit 1; }
  $c -p "$project" -f docker/compose.yaml "$@"
}

# The Debian mirror this machine's apt uses (debootstrap's default when it names none).
apt_mirror() {
  local sources=/etc/apt/sources.list.d/debian.sources
  if [ -f "$sources" ]; then awk '/^URIs:/ {print $2; exit}' "$sources"; fi
  if [ -f /etc/apt/sources.list ]; then awk '$1 == "deb" {print $2; exit}' /etc/apt/sources.list; fi
}

# The base image: Debian bookworm minbase from debootstrap, imported once.
base() {
  if "$DOCKER" image inspect "$base_image" >/dev/null 2>&1; then return; fi
  [ "$(id -u)" = 0 ] || { log "building $base_image needs root (debootstrap)"; exit 1; }
  local rootfs="$work/rootfs" mirror
  mirror="$(apt_mirror | head -n1)"
  rm -rf "$rootfs"
  mkdir -p "$work"
  log "debootstrap --variant=minbase bookworm (the base image, once)"
  debootstrap --variant=minbase bookworm "$rootfs" ${mirror:+"$mirror"} >"$work/debootstrap.log" 2>&1 \
    || { tail -n 20 "$work/debootstrap.log" >&2; exit 1; }
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
  tar -C "$rootfs" -c . | "$DOCKER" import -c 'ENV LANG=C.UTF-8' - "$base_image" >/dev/null
  rm -rf "$rootfs"
}

# Each image's build context, staged under target/containers/ from the host's build.
stage() {
  [ -x target/release/brace ] || { log "building the release binary"; cargo build --release --quiet --bin brace; }
  [ -f dashboard/node_modules/.package-lock.json ] || ./scripts/setup.sh
  [ -f sim/brace_sim/proto/brace_pb2.py ] || ./scripts/setup.sh
  local ctx="$work/context"
  rm -rf "$ctx"
  mkdir -p "$ctx/services/bin" "$ctx/services/brace/sim" "$ctx/router/bin" "$ctx/sim/brace/sim" "$ctx/sweep/bin" \
    "$ctx/sweep/brace"
  strip -o "$ctx/services/bin/brace" target/release/brace
  cp "$ctx/services/bin/brace" "$ctx/router/bin/brace"
  cp "$ctx/services/bin/brace" "$ctx/sweep/bin/brace"
  cp -r scenarios "$ctx/sweep/brace/"
  cp -r proto config scenarios dashboard "$ctx/services/brace/"
  cp -r sim/models "$ctx/services/brace/sim/"
  cp -r proto config "$ctx/sim/brace/"
  cp -r sim/models sim/brace_sim sim/requirements.runtime "$ctx/sim/brace/sim/"
  find "$ctx" -name __pycache__ -prune -exec rm -rf {} +
  # The lock's files, hash-checked as they are downloaded (pip's cache keeps them between builds).
  log "fetching the files of sim/requirements.lock (hash-checked)"
  .venv/bin/python -m pip download -q --disable-pip-version-check --require-hashes --no-deps \
    -r sim/requirements.lock -d "$work/wheels"
  cp -rl "$work/wheels" "$ctx/sim/wheels" 2>/dev/null || cp -r "$work/wheels" "$ctx/sim/wheels"
}

build() {
  engine || { log "no Docker engine answers (run as root to install and start one)"; exit 1; }
  base
  stage
  local started=$SECONDS
  # brace-sweep builds on brace-sim, so after it.
  local commit
  commit="$(git rev-parse HEAD 2>/dev/null || echo unknown)"
  for image in services router sim sweep; do
    log "building brace-$image"
    "$DOCKER" build -q --network host --build-arg "BRACE_COMMIT=$commit" -t "brace-$image:latest" \
      -f "docker/Dockerfile.$image" "$work/context/$image" >/dev/null
  done
  log "images built in $((SECONDS - started)) s"
  sizes
}

sizes() {
  "$DOCKER" image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep '^brace-' | sort
}

up() { compose up -d; }

down() { compose down --remove-orphans --timeout 20; }

# The stack's processes, seen from the host (containers share its network, not its process table,
# but their processes show in it).
stack_processes() { pgrep -f 'brace (service|router)|brace_sim' || true; }

free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

api() { curl -sf --max-time 10 "$@"; }

test_containers() {
  if ! engine; then
    echo "containers test skipped: no Docker engine answers here and this is not root (as root, CI installs docker.io and starts dockerd)"
    return 0
  fi
  if [ "$(id -u)" != 0 ] && ! "$DOCKER" image inspect "$base_image" >/dev/null 2>&1; then
    echo "containers test skipped: the base image $base_image is missing and building it (debootstrap) needs root"
    return 0
  fi
  local started=$SECONDS
  build
  local built=$((SECONDS - started))
  export BRACE_ZENOH_ENDPOINT="tcp/127.0.0.1:$(free_port)" BRACE_GATEWAY_PORT="$(free_port)" BRACE_VIEWER_PORT="$(free_port)"
  local url="http://127.0.0.1:$BRACE_GATEWAY_PORT/api/v1"
  trap 'down >/dev/null 2>&1 || true' EXIT
  up
  log "waiting for every service to be alive ($url/health)"
  local health=""
  for _ in $(seq 120); do
    health="$(api "$url/health" || true)"
    if [ -n "$health" ] && python3 -c 'import json, sys; sys.exit(0 if json.loads(sys.argv[1])["all_alive"] else 1)' "$health"; then
      break
    fi
    sleep 1
  done
  python3 - "$health" <<'EOF'
import json, sys
h = json.loads(sys.argv[1] or "{}")
dead = [name for name, s in h.get("services", {}).items() if not s["alive"]]
assert h.get("all_alive") and not dead, f"not all alive: {dead or h}"
print(f"[containers] all alive: {', '.join(sorted(h['services']))}", file=sys.stderr)
EOF
  log "reset to the corridor under srb-mpc-hlip, walk at 0.3 m/s set over REST"
  api -X POST "$url/reset" -H 'content-type: application/json' -d '{"scenario": "corridor", "controller": "srb-mpc-hlip"}' >/dev/null
  api -X PUT "$url/command/velocity" -H 'content-type: application/json' -d '{"vx": 0.3, "vy": 0, "wz": 0}' >/dev/null
  sleep 2
  local before walked
  before="$(api "$url/state")"
  sleep 3
  walked="$(api "$url/state")"
  api -X POST "$url/push" -H 'content-type: application/json' \
    -d '{"force_world_n": [0, 20, 0], "duration_s": 0.2}' >/dev/null
  # The push in the truth: some state during the next second shows the applied force.
  local seen=0
  for _ in $(seq 50); do
    if api "$url/state" | python3 -c 'import json, sys; f = json.load(sys.stdin)["truth"]["push_force_world_n"]; sys.exit(0 if abs(f[1]) > 1 else 1)'; then
      seen=1
      break
    fi
    sleep 0.02
  done
  sleep 3
  local after
  after="$(api "$url/state")"
  python3 - "$before" "$walked" "$after" "$seen" <<'EOF'
import json, sys
before, walked, after = (json.loads(a) for a in sys.argv[1:4])
assert sys.argv[4] == "1", "the REST push never showed in the truth"
dx = walked["truth"]["com_world_m"][0] - before["truth"]["com_world_m"][0]
dt = walked["t_s"] - before["t_s"]
vx = dx / dt
assert 0.2 < vx < 0.4, f"walked at {vx:.2f} m/s over {dt:.1f} s, asked 0.3"
assert after["mode"] == "walking" and not after["fallen"], (after["mode"], after["fallen"])
print(f"[containers] walked {dx:.2f} m in {dt:.1f} s ({vx:.2f} m/s, asked 0.3); the push showed in the truth "
      f"and the robot walks on; {after['sim']['deadline_misses']} deadline misses", file=sys.stderr)
EOF
  log "faults: each container's process killed in turn while the robot walks"
  python3 scripts/container_faults.py "$url" "$DOCKER" "$project"
  # Docker's own view: every container's healthcheck (its liveliness token) passes.
  local unhealthy=""
  for _ in $(seq 90); do
    unhealthy="$("$DOCKER" ps --filter "label=com.docker.compose.project=$project" --format '{{.Names}} {{.Status}}' | grep -v '(healthy)' || true)"
    [ -z "$unhealthy" ] && break
    sleep 1
  done
  [ -z "$unhealthy" ] || { log "not healthy: $unhealthy"; exit 1; }
  log "every container healthy (docker healthchecks: brace alive NAME)"
  down
  trap - EXIT
  local left
  left="$("$DOCKER" ps -aq --filter "label=com.docker.compose.project=$project")"
  [ -z "$left" ] || { log "containers left behind: $left"; exit 1; }
  ! "$DOCKER" network ls --format '{{.Name}}' | grep -q "^${project}_" || { log "a network left behind"; exit 1; }
  local procs
  procs="$(stack_processes)"
  [ -z "$procs" ] || { log "processes left behind: $procs"; exit 1; }
  log "deploy/k8s: the sweep Job's pods (smoke grid, 4 indices, 4 trials) and the merge Job in brace-sweep"
  local results="$work/k8s-results"
  rm -rf "$results"
  .venv/bin/python scripts/k8s_jobs.py run --engine "$DOCKER" --results "$results" \
    --set BRACE_GRID=smoke --set BRACE_SHARDS=4 --set BRACE_SWEEP_ARGS="--limit 4" >"$work/k8s-summary.json"
  python3 - "$work/k8s-summary.json" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
assert s["trials"] == 4 and s["missing_trials"] == [] and s["merged_shards"] == 4 and s["errors"] == 0, s
assert s["commit"] != "unknown", "the image names its source"
EOF
  log "nothing left behind; build $built s, whole test $((SECONDS - started)) s"
  sizes
}

case "${1:-}" in
  build) build ;;
  up) engine || { log "no Docker engine answers"; exit 1; }; up ;;
  down) engine || { log "no Docker engine answers"; exit 1; }; down ;;
  sizes) sizes ;;
  faults) python3 scripts/container_faults.py "http://127.0.0.1:${BRACE_GATEWAY_PORT:-8080}/api/v1" "$DOCKER" "$project" --json ;;
  test) test_containers ;;
  *) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 2 ;;
esac
