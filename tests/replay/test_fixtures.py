"""The checked-in recordings (tests/replay/fixtures/NAME.mcap, recorded by scripts/record-fixtures.sh
from NAME.toml beside them) replayed node by node: each node, alone, still answers its recorded
inputs with the outputs it gave when the fixture was recorded, bit for bit.

A failure here means a node's behaviour changed. If the change is on purpose, regenerate the
fixtures in the same commit (./scripts/record-fixtures.sh) and say why in its message."""

import json
import tomllib
from pathlib import Path

import pytest
from mcap.reader import make_reader

from ..test_closed_loop import brace
from .recordings import decoded

FIXTURES = Path(__file__).parent / "fixtures"
BUDGET_BYTES = 2_000_000

# The nodes each fixture holds the outputs of: `hlip` runs no MPC and needs no walls.
NODES = {
    "hlip-walk": ["estimator", "stepping", "control"],
    "srb-mpc-hlip-walk": ["estimator", "stepping", "mpc", "perception", "control"],
    "braced-push": ["estimator", "stepping", "mpc", "perception", "control"],
}
CASES = [(fixture, node) for fixture, nodes in NODES.items() for node in nodes]


def fixture(name: str) -> Path:
    return FIXTURES / f"{name}.mcap"


def ticks(name: str) -> int:
    """The control ticks of a fixture's run (500 Hz over its scenario's duration)."""
    return round(tomllib.loads((FIXTURES / f"{name}.toml").read_text())["duration"] * 500)


def recorded_config(path: Path, into: Path) -> Path:
    """The configuration a fixture was recorded with (its file metadata), written to `into`."""
    with path.open("rb") as f:
        metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    into.write_text(metadata["brace"]["config"])
    return into


def replay(path: Path, node: str, *config_args: str) -> tuple[int, dict]:
    out = brace(*config_args, "replay", str(path), "--node", node, "--json", check=False, timeout=120)
    return out.returncode, json.loads(out.stdout)


def test_each_scenario_has_its_fixture_within_the_budget_and_without_the_truth():
    scenarios = {p.stem for p in FIXTURES.glob("*.toml")}
    recordings = {p.stem for p in FIXTURES.glob("*.mcap")}
    assert scenarios == recordings == set(NODES), (scenarios, recordings)
    total = sum(fixture(n).stat().st_size for n in NODES)
    assert total <= BUDGET_BYTES, f"the fixtures hold {total} bytes: shorten a scenario"
    for name in NODES:
        per_key = decoded(fixture(name))
        assert "sim/truth" not in per_key and "sim/scene" in per_key, sorted(per_key)
        recorded = [p.header.tick for *_, p in per_key["estimator/state"]]
        assert recorded == list(range(ticks(name))), (name, recorded[:3], recorded[-3:])
    # The braced push braces: its recovery state reaches the wall.
    modes = {p.mode for *_, p in decoded(fixture("braced-push"))["control/recovery"]}
    assert {"walking", "reaching", "bracing"} <= modes, modes


@pytest.mark.parametrize(("name", "node"), CASES)
def test_each_node_answers_a_fixtures_recorded_inputs_as_it_did_when_it_was_recorded(name, node):
    code, report = replay(fixture(name), node)
    regenerate = "a node's behaviour changed: if on purpose, ./scripts/record-fixtures.sh and commit"
    assert code == 0 and report["mismatches"] == 0 and report["missing"] == 0, (regenerate, report)
    assert report["config"] == "recording" and report["recording_complete"], report
    assert report["ticks_replayed"] == ticks(name) and report["messages_compared"] > 0, report


@pytest.mark.parametrize(
    ("name", "node", "section", "change", "key"),
    [
        ("hlip-walk", "estimator", "estimator", "accel_noise_m_s2 = 0.6", "estimator/state"),
        ("hlip-walk", "stepping", "stepping", "step_width_m = 0.22", "stepping/plan"),
        ("srb-mpc-hlip-walk", "mpc", "mpc", "r_force = 2e-4", "mpc/solution"),
        ("braced-push", "control", "control.recovery", "press_m = 0.05", "control/recovery"),
    ],
)
def test_a_fixture_replayed_with_one_parameter_changed_fails_at_a_named_tick(
    tmp_path, name, node, section, change, key
):
    path = fixture(name)
    recorded = recorded_config(path, tmp_path / "recorded.toml")
    changed = tmp_path / "changed.toml"
    changed.write_text(f'extends = "{recorded}"\n[{section}]\n{change}\n')
    code, report = replay(path, node, "--config", str(changed))
    assert code == 1 and report["mismatches"] > 0 and report["config"] == "--config", report
    first = report["first_divergence"]
    assert first["key"] == key and first["field"] and first["recorded"] != first["replayed"], first
    assert isinstance(first["tick"], int) and 0 <= first["tick"] < report["ticks_replayed"], first
    # The recorded configuration itself, given the same way, replays clean: the failure is the change's.
    code, report = replay(path, node, "--config", str(recorded))
    assert code == 0 and report["mismatches"] == 0, report


@pytest.mark.parametrize("node", ["mpc", "perception"])
def test_a_node_that_did_not_run_where_it_was_recorded_is_refused_not_passed(node):
    out = brace("replay", str(fixture("hlip-walk")), "--node", node, "--json", check=False, timeout=60)
    assert out.returncode != 0 and "holds no output of " + node in out.stderr, (out.stdout, out.stderr)
