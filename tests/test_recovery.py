"""The recovery mode through the whole stack (lockstep, srb-mpc-hlip, the shipped config, which has
it on): perception's walls, push detection in the MPC's prediction, the reach toward the wall on the
fall side, the hand's own contact sensor, the brace, the release and walking on; the paper's Fig. 5;
and no hand raised without a push or without a wall."""

import csv
import json
import subprocess
import tomllib
from pathlib import Path

import pytest

from .test_closed_loop import BRACE, REPO, brace, env

WALK = """
name = "{name}"
duration = {duration}
controller = "srb-mpc-hlip"
seed = 1
{walls}
[[commands]]
t = 0.0
vx = {vx}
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


def lateral_push(force_y_n: float, height_m: float = 0.1, t_s: float = 2.0) -> str:
    """A scenario's push of 0.2 s along y (negative: from the left, toward -y), `height_m` above the
    CoM, at `t_s`."""
    return f"[[pushes]]\nt = {t_s}\nforce = [0.0, {force_y_n}, 0.0]\nheight = {height_m}\nduration = 0.2\n"


# 100 N for 0.2 s from the left (toward -y) at 2 s, 0.1 m above the CoM: the push.
PUSH_FROM_LEFT = lateral_push(-100.0)


def recovery_config(tmp_path: Path) -> tuple[Path, dict]:
    """The shipped config (the recovery mode is on by default) and its recovery section."""
    path = REPO / "config" / "brace.toml"
    section = tomllib.loads(path.read_text())["control"]["recovery"]
    assert section["enabled"] is True, "the shipped config braces"
    return path, section


def run(
    tmp_path: Path,
    config: Path,
    name: str,
    walls: str,
    push: str,
    duration_s: float = 6.0,
    vx: float = 0.5,
    mirror: bool = False,
) -> tuple[dict, list[dict]]:
    scenario = tmp_path / f"{name}.toml"
    scenario.write_text(WALK.format(name=name, walls=walls, push=push, duration=duration_s, vx=vx))
    truth = tmp_path / f"{name}{'-mirror' if mirror else ''}.csv"
    extra = ["--mirror"] if mirror else []
    out = brace(
        "--config", str(config), "run", "--scenario", str(scenario), *extra, "--json", "--truth-csv", str(truth)
    )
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


def test_with_the_paper_thresholds_the_orbit_reference_keeps_walking_free_of_false_reaches(tmp_path):
    """config/paper-detection.toml detects at the paper's 0.4 m/s and 0.2 rad/s: against the gait's
    HLIP orbit, over two horizon steps. The same thresholds against the constant command read the
    sway between the feet as a push."""
    paper = REPO / "config" / "paper-detection.toml"
    thresholds = tomllib.loads(paper.read_text())["control"]["recovery"]
    assert (thresholds["velocity_deviation_m_s"], thresholds["angular_deviation_rad_s"]) == (0.4, 0.2)
    r, _ = run(tmp_path, paper, "paper-detection-walk", CORRIDOR, "")
    assert not r["fell"] and r["recovery_reaches"] == 0, r
    assert r["mpc_max_horizontal_velocity_deviation_m_s"] < 0.4 and r["mpc_max_tilt_rate_deviation_rad_s"] < 0.2, r
    command_reference = tmp_path / "command-reference.toml"
    command_reference.write_text(
        f'extends = "{paper}"\n[mpc]\norbit_deviation_reference = false\ndeviation_min_steps = 1\n'
    )
    r, _ = run(tmp_path, command_reference, "command-reference-walk", CORRIDOR, "")
    assert r["mpc_max_horizontal_velocity_deviation_m_s"] > 0.4 and r["recovery_reaches"] >= 1, r


@pytest.mark.parametrize("vx", [0.08, 0.1])
def test_with_the_paper_thresholds_the_first_step_from_standing_raises_no_hand(tmp_path, vx):
    """At these speeds the first touchdown falls on the tick after an MPC solve: that solve's
    deviation, from the first step's plan (a transient, not a push: 0.44 m/s), once raised a hand in
    the empty corridor and the robot fell at 1.2 s."""
    paper = REPO / "config" / "paper-detection.toml"
    r, _ = run(tmp_path, paper, f"paper-detection-walk-{vx}", CORRIDOR, "", vx=vx)
    assert not r["fell"] and r["recovery_reaches"] == 0, r
    assert r["mpc_max_horizontal_velocity_deviation_m_s"] < 0.4, r


def test_a_100_n_push_toward_a_wall_is_braced_on_that_side_and_the_robot_walks_on(tmp_path):
    config, _ = recovery_config(tmp_path)
    r, rows = run(tmp_path, config, "corridor-push", CORRIDOR, PUSH_FROM_LEFT, duration_s=8.0)
    assert not r["fell"], r
    assert r["recovery_reaches"] == 1 and r["recoveries"] == 1, "one reach, braced by the hand's own sensor"
    assert r["max_hand_force_n"] > 20.0 and r["hand_contact_s"] > 0.2, r
    # Pushed toward -y, the right hand braces on the right wall (truth, for the check only); the left
    # one stays off its wall.
    after_push = [row for row in rows if 2.0 <= float(row["t_s"])]
    assert any(row["right_hand_wall"] == "1" for row in after_push)
    assert not any(row["left_hand_wall"] == "1" for row in after_push)
    # The hand let go (after about 2 s here) and the robot walks on: walking again at the end, and
    # moving on (0.37 m in the last second, at 0.5 m/s commanded: the gait walks slower than asked).
    assert r["recovery_mode_at_end"] == "walking", r
    x = {round(float(row["t_s"]), 3): float(row["com_x_m"]) for row in rows}
    assert x[8.0] - x[7.0] > 0.25, f"0.5 m/s commanded, {x[8.0] - x[7.0]:.2f} m in the last second"


def test_fig5_braces_on_each_wall_in_turn_and_survives():
    truth = REPO / "test-artifacts" / "fig5.csv"
    truth.parent.mkdir(exist_ok=True)
    out = brace("run", "--scenario", "fig5", "--json", "--truth-csv", str(truth))
    r = json.loads(out.stdout)
    assert not r["fell"] and r["recoveries"] == 2 and r["recovery_mode_at_end"] == "walking", r
    with truth.open() as f:
        rows = list(csv.DictReader(f))

    def touched(side: str, t0: float, t1: float) -> bool:
        return any(row[f"{side}_hand_wall"] == "1" for row in rows if t0 <= float(row["t_s"]) < t1)

    # Pushed toward +y at 2 s: the left hand on the left wall; toward -y at 12 s: the right one.
    assert touched("left", 2.0, 4.0) and not touched("right", 2.0, 4.0)
    assert touched("right", 12.0, 14.0) and not touched("left", 12.0, 14.0)


def test_a_push_without_a_wall_raises_no_hand_and_is_met_by_stepping(tmp_path):
    config, thresholds = recovery_config(tmp_path)
    assert thresholds["step_without_wall"] is True
    push = lateral_push(-60.0)
    r, _ = run(tmp_path, config, "open-push", "", push, vx=0.3)
    detectable = r["mpc_max_horizontal_velocity_deviation_m_s"] > thresholds["velocity_deviation_m_s"]
    assert detectable, "the push is detectable: " + json.dumps(r)
    assert r["recovery_reaches"] == 0 and r["recoveries"] == 0, r
    assert r["recovery_steps_without_wall"] == 1 and not r["fell"], r
    assert r["recovery_mode_at_end"] == "walking", r


def test_without_the_reach_a_push_toward_a_wall_is_met_by_steps_and_no_hand_is_raised(tmp_path):
    """experiments/steps-only.toml (reach_m = 0): the issue's 100 N push toward the right wall is met
    by the recovery's steps alone; the hands stay at the nominal pose and touch the wall only
    passively (seen: 44 N at most, against 270 N for a reaching hand)."""
    config = REPO / "experiments" / "steps-only.toml"
    r, _ = run(tmp_path, config, "steps-only-push", CORRIDOR, PUSH_FROM_LEFT)
    assert not r["fell"], r
    assert r["recovery_reaches"] == 0 and r["recoveries"] == 0, r
    assert r["recovery_steps_without_wall"] >= 1, r
    assert r["max_hand_force_n"] < 100.0, r


def extremes(rows: list[dict], column: str) -> tuple[float, float]:
    values = [float(row[column]) for row in rows]
    return min(values), max(values)


def test_a_pushed_braced_run_and_its_mirror_image_agree(tmp_path):
    """`brace run --mirror` runs the scenario's mirror image (walls swap sides, the push's y flips) with
    the gait starting on the other foot: the outcome mirrors. The two runs' sensor noise is not
    mirrored, so they drift apart after the brace; hence the window (the push and the second after
    it) and the tolerances (seen: roll within 0.012 rad, vy 0.03 m/s, y 0.007 m; the hand's peak
    force, an impact, 348 against 223 N)."""
    config, _ = recovery_config(tmp_path)
    a, rows_a = run(tmp_path, config, "mirror-push", CORRIDOR, PUSH_FROM_LEFT)
    b, rows_b = run(tmp_path, config, "mirror-push", CORRIDOR, PUSH_FROM_LEFT, mirror=True)
    assert b["scenario"] == "mirror-push-mirror", b
    for key in ("fell", "failure", "recoveries", "recovery_reaches", "recovery_mode_at_end"):
        assert a[key] == b[key], (key, a, b)
    assert not a["fell"] and a["recoveries"] == 1, a
    # The hand used swaps: the right one on the right wall, then the left one on the left wall.
    assert any(r["right_hand_wall"] == "1" for r in rows_a) and not any(r["left_hand_wall"] == "1" for r in rows_a)
    assert any(r["left_hand_wall"] == "1" for r in rows_b) and not any(r["right_hand_wall"] == "1" for r in rows_b)

    def window(rows: list[dict]) -> list[dict]:
        return [row for row in rows if 2.0 <= float(row["t_s"]) <= 3.0]

    for column, tolerance in (("roll_rad", 0.02), ("com_vy_m_s", 0.05), ("com_y_m", 0.03)):
        (lo_a, hi_a), (lo_b, hi_b) = extremes(window(rows_a), column), extremes(window(rows_b), column)
        assert abs(lo_a + hi_b) < tolerance and abs(hi_a + lo_b) < tolerance, (column, lo_a, hi_a, lo_b, hi_b)
    force_a, force_b = a["max_hand_force_n"], b["max_hand_force_n"]
    assert abs(force_a - force_b) < 0.5 * max(force_a, force_b), (force_a, force_b)


def test_path_keeping_keeps_the_gait_on_the_line_it_started_on(tmp_path):
    """Pure HLIP keeps no lateral position: the first step from standing leaves the robot about
    0.14 m toward the first swing foot's side, nearer one wall than the other (pushes toward the far
    wall then fell far more often). Path keeping (experiments/centred-steps.toml) walks it back to
    the start line, from either first foot; without it (the defaults) the offset stays."""
    defaults, _ = recovery_config(tmp_path)
    config = CENTRED_STEPS

    def mean_offset(rows: list[dict]) -> float:
        late = [float(row["com_y_m"]) for row in rows if float(row["t_s"]) >= 3.0]
        return sum(late) / len(late)

    _, rows = run(tmp_path, config, "keep-line", CORRIDOR, "", vx=0.3)
    assert abs(mean_offset(rows)) < 0.04, mean_offset(rows)
    _, rows = run(tmp_path, config, "keep-line-mirror", CORRIDOR, "", vx=0.3, mirror=True)
    assert abs(mean_offset(rows)) < 0.04, mean_offset(rows)
    _, rows = run(tmp_path, defaults, "drift", CORRIDOR, "", vx=0.3)
    assert mean_offset(rows) > 0.08, mean_offset(rows)


CENTRED_STEPS = REPO / "experiments" / "centred-steps.toml"


def test_centred_steps_ride_out_strong_pushes_that_the_defaults_or_late_fast_steps_do_not(tmp_path):
    """Two beyond-grid trials, stepping in place (no reach: both push too hard for the hand),
    each with its mirror image. 180 N toward the right wall, 0.3 m above the CoM, at 3 s: the
    defaults' offset gait has that wall 0.64 m away and falls on roll; centred, it survives. 200 N
    toward the left wall, 0.5 m above the CoM, at 3 s: the overlay but with the fast steps
    beginning only at the next step falls on roll within 0.2 s; with the first fast step landing
    now (fast_step_cut_current_min_s), it survives."""
    defaults, _ = recovery_config(tmp_path)
    without_the_cut = tmp_path / "without-the-cut.toml"
    without_the_cut.write_text(f'extends = "{CENTRED_STEPS}"\n[stepping]\nfast_step_cut_current_min_s = 0.0\n')
    for name, push, without in (
        ("far-wall", lateral_push(-180.0, 0.3, 3.0), defaults),
        ("late-step", lateral_push(200.0, 0.5, 3.0), without_the_cut),
    ):
        r, _ = run(tmp_path, without, f"{name}-without", CORRIDOR, push, vx=0.0)
        assert r["fell"] and r["failure"] == "roll", (name, r)
        a, _ = run(tmp_path, CENTRED_STEPS, name, CORRIDOR, push, vx=0.0)
        b, _ = run(tmp_path, CENTRED_STEPS, name, CORRIDOR, push, vx=0.0, mirror=True)
        for r in (a, b):
            assert not r["fell"] and r["recovery_reaches"] == 0, (name, r)
        assert abs(a["max_abs_roll_rad"] - b["max_abs_roll_rad"]) < 0.03, (name, a, b)


def walls_toml(distance_m: float = 0.5, tilt_deg: float = 0.0, yaw_deg: tuple[float, float] = (0.0, 0.0)) -> str:
    return "".join(
        f'[[walls]]\nside = "{side}"\ndistance = {distance_m}\ntilt_deg = {tilt_deg}\nyaw_deg = {yaw}\n'
        for side, yaw in zip(("left", "right"), yaw_deg, strict=True)
    )


@pytest.mark.parametrize(
    "name,walls,vx",
    [
        # Walls leaning in meet a shoulder in the gait's sway (the first step's above all) before
        # any hand: a touch, not a push ([control.recovery] shoulder_touch_clearance_m).
        ("tilted-in-10", walls_toml(tilt_deg=10.0), 0.5),
        ("tilted-in-8", walls_toml(tilt_deg=8.0), 0.0),
        ("tilted-in-8-walking", walls_toml(tilt_deg=8.0), 0.25),
        # A shoulder's touch sets off 3 s of steps here: see the window's test below.
        ("tilted-in-8-fast", walls_toml(tilt_deg=8.0), 0.5),
        ("tilted-away-10", walls_toml(tilt_deg=-10.0), 0.25),
        ("narrow-0.40", walls_toml(distance_m=0.40), 0.5),
        ("yawed-5", walls_toml(yaw_deg=(5.0, -5.0)), 0.3),
    ],
)
def test_walking_between_tilted_narrow_or_yawed_walls_raises_no_hand(tmp_path, name, walls, vx):
    """No push, no reach: walls leaning in or away, a corridor of half-width 0.40 m, and walls
    turned 5 degrees."""
    config, _ = recovery_config(tmp_path)
    duration = 6.0 if name.startswith("yawed") else 10.0
    r, _ = run(tmp_path, config, name, walls, "", duration_s=duration, vx=vx)
    assert not r["fell"], r
    assert r["recovery_reaches"] == 0 and r["recoveries"] == 0, r


def test_no_hand_rises_walking_again_after_the_steps_a_shoulders_touch_set_off(tmp_path):
    """Walking 0.5 m/s between walls tilted 8 degrees in, centred (experiments/centred-steps.toml),
    a shoulder meets a wall and its bump is met by 3 s of steps; the first walking step after them
    reads as a push (0.74 m/s predicted deviation). Without walking_again_window_s a hand rises at
    8.8 s and braces; with it the steps begin again and no hand rises."""
    walls = walls_toml(tilt_deg=8.0)
    without = tmp_path / "without-the-window.toml"
    without.write_text(f'extends = "{CENTRED_STEPS}"\n[control.recovery]\nwalking_again_window_s = 0.0\n')
    r, _ = run(tmp_path, without, "tilted-in-8-without", walls, "", duration_s=10.0, vx=0.5)
    assert r["recovery_reaches"] >= 1, r
    r, _ = run(tmp_path, CENTRED_STEPS, "tilted-in-8-centred", walls, "", duration_s=10.0, vx=0.5)
    assert not r["fell"], r
    assert r["recovery_reaches"] == 0 and r["recoveries"] == 0, r


def test_back_on_the_start_line_after_a_recovery_fig5s_mirror_braces_its_second_push_too(tmp_path):
    """fig5 mirrored under experiments/centred-steps.toml: the first push is braced on the right
    wall and the robot walks on. On a new line from where that recovery ended (the body 0.14 m
    toward the left wall) the second push brings the left hand onto the wall before it is detected:
    the brush counts as the wall's and steps meet the push. Back on the start line
    (path_keeping_after_recovery_back_to_line) the body is midway again and the hand braces."""
    new_line = tmp_path / "new-line-after-recovery.toml"
    new_line.write_text(f'extends = "{CENTRED_STEPS}"\n[stepping]\npath_keeping_after_recovery_back_to_line = false\n')
    runs = {}
    for name, config in (("new-line", new_line), ("start-line", CENTRED_STEPS)):
        out = brace("--config", str(config), "run", "--scenario", "fig5", "--mirror", "--json")
        runs[name] = json.loads(out.stdout)
        assert not runs[name]["fell"], (name, runs[name])
    assert runs["new-line"]["recovery_reaches"] == 1, runs["new-line"]
    assert runs["start-line"]["recovery_reaches"] == 2 and runs["start-line"]["recoveries"] == 2, runs["start-line"]


def test_a_body_rebounding_off_one_wall_is_caught_by_the_other_hand(tmp_path):
    """With contact_felt_within_s under contact_lost_s, a bracing hand that has felt no wall that long
    is out of the MPC's plan, and a push detected toward the other wall (the body rebounding off the
    first) sends the other hand. The paper grid's trial paper-f30-right-h0.1-v0.3-t2.0 with the
    paper's thresholds: 30 N from the right at 2 s, walking at 0.3 m/s; the left hand braces, the body
    rebounds, the right hand catches it. Holding the left hand as long without the handover fell
    (CoM drop at 3.40 s)."""
    config = tmp_path / "rebound-config.toml"
    paper = REPO / "config" / "paper-detection.toml"
    # While a hand reaches or braces, the fast steps keep to max_step_lateral_m (0.4 m), under which
    # this trial rebounds; stepping as wide as fast_step_max_lateral_m (0.6 m) the robot survives it
    # with the first hand alone, and no second reach comes.
    config.write_text(f'extends = "{paper}"\n[control.recovery]\ncontact_lost_s = 0.3\ncontact_felt_within_s = 0.2\n')
    push = lateral_push(30.0)
    r, rows = run(tmp_path, config, "rebound", CORRIDOR, push, vx=0.3)
    assert not r["fell"], r
    assert r["recovery_reaches"] == 2 and r["recoveries"] == 2, r
    # Truth, for the check only: the left hand on the left wall first, then the right on the right.
    first_touch = {
        side: min((float(row["t_s"]) for row in rows if row[f"{side}_hand_wall"] == "1"), default=None)
        for side in ("left", "right")
    }
    assert first_touch["left"] is not None and first_touch["right"] is not None, first_touch
    assert 2.0 < first_touch["left"] < first_touch["right"] < 3.0, first_touch
    assert r["recovery_mode_at_end"] == "walking", r


def test_late_and_reordered_feedback_gives_the_same_trajectory_in_lockstep(tmp_path):
    """The recovery state (control/recovery, read by the MPC) and the gait requests (control/gait,
    read by the stepping) carry the tick they answer, and each reader applies request k from tick
    k + 1, waiting for it in lockstep. Delivered up to 3 ms late (each its own delay, so after the
    next tick's estimate and out of order with the joint command), a braced push run is the same,
    tick for tick."""
    scenario = tmp_path / "braced.toml"
    scenario.write_text(WALK.format(name="braced", walls=CORRIDOR, push=PUSH_FROM_LEFT, duration=4.0, vx=0.5))
    config = REPO / "config" / "brace.toml"

    def run_with(delay_us: int) -> dict:
        e = env()
        e["BRACE_FAULT_FEEDBACK_DELAY_US"] = str(delay_us)
        out = subprocess.run(
            [str(BRACE), "--config", str(config), "run", "--scenario", str(scenario), "--json"],
            env=e,
            capture_output=True,
            text=True,
            timeout=300,
            check=True,
        )
        return json.loads(out.stdout)

    on_time, late = run_with(0), run_with(3000)
    assert on_time["recoveries"] >= 1 and not on_time["fell"], on_time
    assert late["trajectory_sha256"] == on_time["trajectory_sha256"], (on_time, late)
    assert late["recoveries"] == on_time["recoveries"] and late["ticks"] == on_time["ticks"]


def test_perception_reads_its_config_section(tmp_path):
    """[perception] reaches the node: walls must be 20 m long to count, so the corridor's walls are
    not seen and the 100 N push is met by stepping alone, no hand raised."""
    config = tmp_path / "blind-config.toml"
    config.write_text(f'extends = "{REPO / "config" / "brace.toml"}"\n[perception]\nmin_line_length_m = 20.0\n')
    r, _ = run(tmp_path, config, "blind", CORRIDOR, PUSH_FROM_LEFT, duration_s=4.0)
    assert r["recovery_reaches"] == 0 and r["recovery_steps_without_wall"] >= 1, r
