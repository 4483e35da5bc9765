"""The recovery mode's wiring through the whole stack (lockstep, srb-mpc-hlip, recovery enabled):
perception's walls, push detection in the MPC's prediction, the reach toward the wall on the fall side,
the hand's own contact sensor, and no hand raised without a push or without a wall.

What is not asserted, because it does not hold yet (issue 6): that the brace saves the fall. The
pushed run below falls after the brace; its figures are printed for the record."""

import csv
import json
import tomllib
from pathlib import Path

from .test_closed_loop import REPO, brace

WALK = """
name = "{name}"
duration = 6.0
controller = "srb-mpc-hlip"
seed = 1
{walls}
[[commands]]
t = 0.0
vx = 0.5
{push}
"""

CORRIDOR = """
[[walls]]
side = "left"
distance = 0.5
[[walls]]
side = "right"
distance = 0.5
"""

# 100 N for 0.2 s from the left (toward -y) at 2 s, 0.1 m above the CoM: the push.
PUSH_FROM_LEFT = """
[[pushes]]
t = 2.0
force = [0.0, -100.0, 0.0]
height = 0.1
duration = 0.2
"""


def recovery_config(tmp_path: Path) -> tuple[Path, dict]:
    text = (REPO / "config" / "brace.toml").read_text()
    assert "\nenabled = false\n" in text, "the shipped config keeps the recovery mode off"
    path = tmp_path / "recovery.toml"
    path.write_text(text.replace("\nenabled = false\n", "\nenabled = true\n", 1))
    return path, tomllib.loads(path.read_text())["control"]["recovery"]


def run(tmp_path: Path, config: Path, name: str, walls: str, push: str) -> tuple[dict, list[dict]]:
    scenario = tmp_path / f"{name}.toml"
    scenario.write_text(WALK.format(name=name, walls=walls, push=push))
    truth = tmp_path / f"{name}.csv"
    out = brace("--config", str(config), "run", "--scenario", str(scenario), "--json", "--truth-csv", str(truth))
    with truth.open() as f:
        return json.loads(out.stdout), list(csv.DictReader(f))


def test_walking_between_walls_without_a_push_raises_no_hand(tmp_path):
    config, thresholds = recovery_config(tmp_path)
    r, _ = run(tmp_path, config, "corridor-walk", CORRIDOR, "")
    assert not r["fell"], r
    assert r["recovery_reaches"] == 0 and r["recoveries"] == 0, r
    # The margins under the detection thresholds (walking without a push, walls in reach).
    assert r["mpc_max_horizontal_velocity_deviation_m_s"] < thresholds["velocity_deviation_m_s"], r
    assert r["mpc_max_tilt_rate_deviation_rad_s"] < thresholds["angular_deviation_rad_s"], r


def test_a_push_toward_a_wall_is_detected_and_the_hand_on_that_side_braces(tmp_path):
    config, _ = recovery_config(tmp_path)
    r, rows = run(tmp_path, config, "corridor-push", CORRIDOR, PUSH_FROM_LEFT)
    print("pushed run:", {k: r[k] for k in ("fell", "failure", "t_fail_s", "recoveries", "max_hand_force_n")})
    assert r["recovery_reaches"] >= 1, r
    assert r["recoveries"] >= 1, "the hand's own sensor reported the wall: " + json.dumps(r)
    assert r["max_hand_force_n"] > 5.0, r
    # Pushed toward -y, the right hand braces on the right wall (truth, for the check only); the left
    # one stays off its wall while the robot stands.
    after_push = [row for row in rows if 2.0 <= float(row["t_s"])]
    assert any(row["right_hand_wall"] == "1" for row in after_push)
    assert not any(row["left_hand_wall"] == "1" for row in after_push)


def test_a_push_without_a_wall_raises_no_hand(tmp_path):
    config, thresholds = recovery_config(tmp_path)
    r, _ = run(tmp_path, config, "open-push", "", PUSH_FROM_LEFT)
    detectable = r["mpc_max_horizontal_velocity_deviation_m_s"] > thresholds["velocity_deviation_m_s"]
    assert detectable, "the push is detectable: " + json.dumps(r)
    assert r["recovery_reaches"] == 0 and r["recoveries"] == 0, r
