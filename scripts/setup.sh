#!/usr/bin/env bash
# Sets up everything brace needs on a fresh machine: the Python environment (from the
# hash-pinned lock), the Python protobuf modules generated from proto/, the dashboard's npm
# packages (from its lock file), and the release build of the Rust workspace. Safe to rerun: each step is skipped when it is up to date.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
log() { printf '[setup] %s\n' "$*" >&2; }

python_bin="${BRACE_SYSTEM_PYTHON:-python3}"
stamp=.venv/.lock-sha256
want="$(sha256sum sim/requirements.lock | cut -d' ' -f1)"
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  log "creating the Python environment in .venv from sim/requirements.lock"
  "$python_bin" -m venv .venv
  .venv/bin/python -m pip install -q --disable-pip-version-check --require-hashes --no-deps \
    -r sim/requirements.lock
  echo "$want" > "$stamp"
fi

# Python messages are generated from the same proto/ files the Rust build compiles.
out=sim/brace_sim/proto
if [ ! -f "$out/brace_pb2.py" ] || [ -n "$(find proto -name '*.proto' -newer "$out/brace_pb2.py")" ]; then
  log "generating Python protobuf modules from proto/"
  .venv/bin/python -m grpc_tools.protoc -Iproto --python_out="$out" --pyi_out="$out" proto/*.proto
fi

# The dashboard's pinned front-end packages (uPlot; playwright-core for its browser test), from
# dashboard/package-lock.json.
if [ ! -f dashboard/node_modules/.package-lock.json ] || [ dashboard/package-lock.json -nt dashboard/node_modules/.package-lock.json ]; then
  log "installing the dashboard's npm packages from dashboard/package-lock.json"
  npm ci --prefix dashboard --no-audit --no-fund --loglevel=error >&2
fi

if [ "${BRACE_SKIP_CARGO:-0}" != 1 ]; then
  log "building the Rust workspace (release; incremental after the first time)"
  cargo build --release --quiet --bin brace
fi
