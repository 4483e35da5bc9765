#!/usr/bin/env bash
# Records the replay tests' fixtures: for each scenario tests/replay/fixtures/NAME.toml, a lockstep
# run recorded as NAME.mcap beside it, holding every key that the control loop's Rust nodes
# (estimator, stepping, mpc, perception, control) read or write, as `brace graph --json` lists them;
# the simulator's truth is left out (no node reads it). A fixture whose messages come out the same
# keeps its file (a new recording differs only in receive times). The fixtures must stay within
# 2 MB in all (tests/replay/test_fixtures.py checks it too).
#
# Run it when a change alters a node's behaviour on purpose, and commit the fixtures with the change.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
budget_bytes=2000000
fixtures=tests/replay/fixtures

./scripts/setup.sh
brace=target/release/brace
keys="$("$brace" graph --json | .venv/bin/python -c '
import json, sys
nodes = json.load(sys.stdin)["nodes"]
loop = {"estimator", "stepping", "mpc", "perception", "control"}
keys = {k["key"].split("/", 2)[2] for n in nodes if n["name"] in loop for k in n["reads"] + n["writes"]}
print(" ".join(sorted(keys - {"sim/truth"})))')"
echo "keys: $keys" >&2

scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
for scenario in "$fixtures"/*.toml; do
  name="$(basename "$scenario" .toml)"
  fresh="$scratch/$name.mcap"
  # shellcheck disable=SC2086 # one argument per key
  "$brace" run --scenario "$scenario" --record "$fresh" --record-keys $keys --json > "$scratch/$name.json"
  if [ -f "$fixtures/$name.mcap" ] && .venv/bin/python -m tests.replay.recordings same "$fixtures/$name.mcap" "$fresh" > "$scratch/diff"; then
    echo "$name: unchanged" >&2
  else
    echo "$name: recorded ($(cat "$scratch/diff" 2>/dev/null || true))" >&2
    mv "$fresh" "$fixtures/$name.mcap"
  fi
done

total=$(cat "$fixtures"/*.mcap | wc -c)
echo "fixtures: $total bytes in all (budget $budget_bytes)" >&2
if [ "$total" -gt "$budget_bytes" ]; then
  echo "the fixtures exceed $budget_bytes bytes: shorten a scenario in $fixtures" >&2
  exit 1
fi
