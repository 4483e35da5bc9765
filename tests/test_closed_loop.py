"""Closed-loop tests through the `brace` binary: the whole stack (MuJoCo simulator process, Rust
services, Zenoh on loopback) in lockstep, evaluated from ground truth."""

import csv
import json
import multiprocessing
import os
import subprocess
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BRACE = REPO / "target" / "release" / "brace"


def env() -> dict:
    e = dict(os.environ)
    e["BRACE_ROOT"] = str(REPO)
    e.setdefault("BRACE_PYTHON", str(REPO / ".venv" / "bin" / "python"))
    return e


def brace(*args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(BRACE), *args], env=env(), capture_output=True, text=True, timeout=timeout, check=check)


def run_json(*args: str) -> dict:
    out = brace("run", *args, "--json")
    return json.loads(out.stdout)


def children_of(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


REQUIRED_KEYS = {
    "scenario",
    "controller",
    "seed",
    "duration_s",
    "ticks",
    "fell",
    "failure",
    "t_fail_s",
    "rtf",
    "max_abs_roll_rad",
    "max_abs_pitch_rad",
    "max_com_drop_m",
    "roll_rate_min_rad_s",
    "roll_rate_max_rad_s",
    "roll_rate_settled_min_rad_s",
    "roll_rate_settled_max_rad_s",
    "vx_rmse_m_s",
    "vy_rmse_m_s",
    "wz_rmse_rad_s",
    "hand_contact_s",
    "trajectory_sha256",
}


def burn(seconds: float) -> None:
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        x += 1


def test_model_json_has_the_papers_proportions():
    model = json.loads(brace("model", "--json").stdout)
    assert abs(model["total_mass_kg"] - 20.0) <= 0.5
    assert abs(model["com_height_m"] - 0.70) <= 0.02
    assert len(model["joints"]) == 18
    names = [j["name"] for j in model["joints"]]
    for side in ("left", "right"):
        for j in (
            "hip_yaw",
            "hip_roll",
            "hip_pitch",
            "knee",
            "ankle",
            "shoulder_pitch",
            "shoulder_roll",
            "shoulder_yaw",
            "elbow",
        ):
            assert f"{side}_{j}" in names
    for j in model["joints"]:
        assert set(j) >= {"name", "axis", "range_rad", "torque_limit_nm"} and j["torque_limit_nm"] > 0


def test_stand_for_10_s_is_deterministic_idle_and_under_load():
    first = run_json("--scenario", "stand", "--duration", "10")
    assert REQUIRED_KEYS <= set(first)
    assert first["fell"] is False and first["failure"] is None and first["t_fail_s"] is None
    assert first["ticks"] == 5001
    second = run_json("--scenario", "stand", "--duration", "10")
    assert second["trajectory_sha256"] == first["trajectory_sha256"]
    # Both cores kept busy by other processes for the whole run: still bit-identical.
    burners = [multiprocessing.Process(target=burn, args=(120.0,)) for _ in range(2)]
    for p in burners:
        p.start()
    try:
        loaded = [run_json("--scenario", "stand", "--duration", "10") for _ in range(2)]
    finally:
        for p in burners:
            p.terminate()
            p.join()
    for run in loaded:
        assert run["trajectory_sha256"] == first["trajectory_sha256"]
    other_seed = run_json("--scenario", "stand", "--duration", "2", "--seed", "2")
    short = run_json("--scenario", "stand", "--duration", "2")
    assert other_seed["trajectory_sha256"] != short["trajectory_sha256"], "the seed drives the sensor noise"


def test_a_15_n_push_at_the_com_shows_in_the_truth_and_never_breaks_the_run(tmp_path):
    path = tmp_path / "truth.csv"
    out = run_json("--scenario", "stand_push", "--truth-csv", str(path))
    assert out["fell"] is False and out["max_push_force_n"] == pytest.approx(15.0)
    rows = list(csv.DictReader(path.open()))
    vy = lambda lo, hi: [abs(float(r["com_vy_m_s"])) for r in rows if lo <= float(r["t_s"]) < hi]  # noqa: E731
    assert max(vy(1.0, 2.0)) < 0.005, "quiet before the push"
    assert max(vy(2.0, 2.6)) > 0.05, "the push moves the CoM sideways"
    assert max(vy(5.0, 6.0)) < 0.02, "and the stance recovers"


def test_velocity_overrides_replace_the_schedule_and_are_checked():
    bad = brace("run", "--scenario", "stand", "--vx", "9", "--json", check=False)
    assert bad.returncode != 0 and "--vx 9 is outside" in bad.stderr


def test_unknown_scenario_lists_the_known_ones():
    out = brace("run", "--scenario", "no_such_scenario", "--json", check=False)
    assert out.returncode != 0
    assert "known scenarios" in out.stderr and "stand" in out.stderr and "corridor" in out.stderr


def test_malformed_scenario_names_file_line_and_field(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "bad"\nduration = 5.0\n[[walls]]\nside = "left"\ndistance = -3.0\n')
    out = brace("run", "--scenario", str(f), "--json", check=False)
    assert out.returncode != 0
    assert str(f) in out.stderr and "line 5" in out.stderr and "walls[0].distance" in out.stderr


def test_unknown_controller_is_refused_with_the_known_ones():
    out = brace("run", "--scenario", "stand", "--controller", "nope", "--json", check=False)
    assert out.returncode != 0 and "known controllers: stand" in out.stderr


def test_bench_loop_prints_its_figures():
    out = json.loads(brace("bench", "loop", "--json", "--duration", "2").stdout)
    assert {"rtf", "rtt_p50_us", "rtt_p99_us", "ticks"} <= set(out)
    assert out["ticks"] == 1001 and out["rtf"] > 0 and 0 < out["rtt_p50_us"] <= out["rtt_p99_us"]


def test_bench_mpc_refuses_an_mcap_recording_and_names_the_one_it_reads(tmp_path):
    f = tmp_path / "walk.mcap"
    f.write_bytes(b"\x89MCAP0\r\n")
    out = brace("bench", "mpc", "--states", str(f), "--json", check=False)
    assert out.returncode != 0
    assert "an MCAP recording" in out.stderr and "--record F.rec" in out.stderr


def test_a_simulator_that_dies_mid_run_ends_the_run_at_once_with_its_exit_status():
    # A 60 s lockstep run whose simulator is killed a few seconds in: the run must end within
    # seconds, naming how the simulator ended (it used to wait 120 s for truth that never came).
    run = subprocess.Popen(
        [str(BRACE), "run", "--scenario", "stand", "--duration", "60", "--json"],
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        sims: list[int] = []
        while not sims and time.monotonic() < deadline and run.poll() is None:
            time.sleep(0.2)
            sims = children_of(run.pid)  # `brace run` starts one process: the simulator
        assert sims, "the run's simulator never started"
        time.sleep(3.0)
        assert run.poll() is None, "the 60 s run ended early"
        os.kill(sims[0], 9)
        killed_at = time.monotonic()
        _, stderr = run.communicate(timeout=60)
        assert time.monotonic() - killed_at < 20, "the run went on waiting for a dead simulator"
        assert run.returncode != 0
        assert "the simulator exited during the run" in stderr and "signal: 9" in stderr, stderr
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()


def test_brace_config_prints_the_configuration_in_force_with_its_extends_chain(tmp_path):
    """`brace config --json` resolves --config's extends chain over the defaults; a gateway token
    shows only as set."""
    overlay = tmp_path / "overlay.toml"
    overlay.write_text(
        f'extends = "{REPO / "experiments" / "foothold-margin.toml"}"\n[gateway]\ntoken = "secret"\n'
        "[stepping]\nstep_period_s = 0.35\n"
    )
    shown = json.loads(brace("--config", str(overlay), "config", "--json").stdout)
    assert shown["control"]["recovery"]["foothold_wall_margin_m"] == 0.05, "from the extended file"
    assert shown["stepping"]["step_period_s"] == 0.35 and shown["stepping"]["fast_step_period_s"] == 0.2
    assert shown["gateway"]["token"] == "(set)"
    defaults = json.loads(brace("config", "--json").stdout)
    assert defaults["control"]["recovery"]["foothold_wall_margin_m"] == 0.0
    assert defaults["gateway"]["token"] == ""
