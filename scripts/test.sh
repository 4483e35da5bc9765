#!/usr/bin/env bash
# Runs every test of brace on a fresh machine: sets up what is missing (scripts/setup.sh), then
# formatting and lint checks, the Rust unit tests, and the Python tests (simulator core, the
# simulator's Zenoh node, kinematics against MuJoCo, closed-loop runs through the CLI).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
step() { printf '\n== %s\n' "$*"; }

step "setup"
./scripts/setup.sh

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy -D warnings"
cargo clippy --release --workspace --all-targets --quiet -- -D warnings

step "ruff"
.venv/bin/ruff check sim tests
.venv/bin/ruff format --check sim tests

step "cargo test (release profile: shares the build with the binary)"
cargo test --release --workspace --quiet

step "pytest"
.venv/bin/python -m pytest -q
