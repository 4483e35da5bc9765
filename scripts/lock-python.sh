#!/usr/bin/env bash
# Regenerates sim/requirements.lock (exact pins with hashes) from sim/requirements.in.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv /tmp/brace-lock-venv
/tmp/brace-lock-venv/bin/pip install -q uv==0.13.8
/tmp/brace-lock-venv/bin/uv pip compile --python-version 3.11 --generate-hashes \
  --output-file sim/requirements.lock sim/requirements.in
