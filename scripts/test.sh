#!/usr/bin/env bash
# Runs every test of brace on a fresh machine: sets up what is missing (scripts/setup.sh), then
# formatting and lint checks, the Rust unit tests, and the Python tests (simulator core, the
# simulator's Zenoh node, kinematics against MuJoCo, closed-loop runs through the CLI, the gateway's
# REST / WebSocket / fuzz tests and the dashboard in headless Chromium), then the Slurm test (a
# one-node cluster on localhost) and the container test (images built here, the stack in
# containers); as root these install and start what they need, elsewhere they say why they skip.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
step() { printf '\n== %s\n' "$*"; }

step "setup"
./scripts/setup.sh

# The dashboard's browser test drives Debian's Chromium (headless). CI runs as root on a fresh
# machine: install it there; elsewhere say what is missing (the test then fails, naming it).
if [ ! -x "${BRACE_CHROMIUM:-/usr/bin/chromium}" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    step "installing Debian's chromium for the browser test"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null
  else
    echo "warning: no Chromium at ${BRACE_CHROMIUM:-/usr/bin/chromium}: install Debian's chromium (or set BRACE_CHROMIUM)" >&2
  fi
fi

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy -D warnings"
cargo clippy --release --workspace --all-targets --quiet -- -D warnings

step "ruff"
.venv/bin/ruff check sim tests scripts
.venv/bin/ruff format --check sim tests scripts

step "cargo test (release profile: shares the build with the binary)"
cargo test --release --workspace --quiet

step "pytest"
.venv/bin/python -m pytest -q

step "slurm (scripts/slurm.sh test: the smoke sweep as a 3-task array and its merge)"
./scripts/slurm.sh test

step "containers (scripts/containers.sh test)"
./scripts/containers.sh test
