"""Perception against the scene's truth through the whole stack (lockstep): walls from the simulated
LiDAR, placed with the estimator's pose, within 1 cm and 1 degree of the truth on the corridor, on
walls turned or leaned by 10 degrees, and with 10 % of the beams dropped."""

import json
import subprocess

from .test_closed_loop import BRACE, env


def test_walls_are_found_within_a_centimetre_and_a_degree_in_every_case():
    out = subprocess.run(
        [str(BRACE), "bench", "perception", "--json", "--duration", "1.0"],
        env=env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout)
    names = [c["case"] for c in r["cases"]]
    assert {"corridor", "yaw +10", "yaw -10", "tilt +10", "tilt -10", "corridor, 10 % beams dropped"} <= set(names)
    for c in r["cases"]:
        assert c["scans"] >= 15, c  # 20 Hz for 1 s
        assert c["missed"] == 0 and c["extra_long_lines"] == 0, c
        assert c["distance_error_m"]["max"] <= 0.01, c
        assert c["angle_error_deg"]["max"] <= 1.0, c
    assert r["worst_distance_error_m"] <= 0.01 and r["worst_angle_error_deg"] <= 1.0
