"""The gateway against a running real-time stack (`brace up`): REST, WebSocket telemetry, the 3D
view's URL, a schema-driven fuzz of the API, and the dashboard in headless Chromium."""

import json
import os
import pathlib
import shutil
import subprocess
import time
import urllib.error
import urllib.request

import pytest
import websockets.sync.client
import zenoh

from brace_sim.bus import zenoh_config
from brace_sim.keys import Keys
from brace_sim.proto import brace_pb2 as pb

from .test_up import running_stack

ROOT = pathlib.Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"


def call(method: str, url: str, body=None, headers: dict | None = None, raw: bytes | None = None):
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    req = urllib.request.Request(url, data=data, method=method, headers=headers or {})
    if data is not None and "content-type" not in {k.lower() for k in req.headers}:
        req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=40) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def wait_for(pred, timeout_s: float, what: str, period_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(period_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_rest_api_pushes_steers_switches_and_resets_a_running_robot(tmp_path):
    with running_stack(tmp_path, "--scenario", "walk", "--controller", "hlip") as up:
        api = f"{up.url}/api/v1"
        health = wait_for(lambda: (h := call("GET", f"{api}/health")[1])["all_alive"] and h, 20, "every service alive")
        assert set(health["services"]) >= {"sim", "estimator", "stepping", "mpc", "control", "gateway"}
        assert health["last_tick"] > 0 and health["deadline_misses"] is not None

        # What goes out on the network, to check that refused requests send nothing.
        keys = Keys.for_robot("brace")
        session = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{up.zenoh_port}"))
        seen: dict[str, list] = {"velocity": [], "controller": [], "push_ticks": []}
        subs = [
            session.declare_subscriber(keys.cmd_velocity, lambda s: seen["velocity"].append(s.payload.to_bytes())),
            session.declare_subscriber(keys.cmd_controller, lambda s: seen["controller"].append(s.payload.to_bytes())),
            session.declare_subscriber(
                keys.sim_truth,
                lambda s: (
                    (t := pb.GroundTruth.FromString(s.payload.to_bytes())).push_force_world_n.y > 0
                    and seen["push_ticks"].append(t.header.tick)
                ),
            ),
        ]
        time.sleep(0.5)
        try:
            state = call("GET", f"{api}/state")[1]
            assert state["mode"] == "walking" and state["controller"] == "hlip"
            assert "ground truth" in state["truth"]["note"], "truth is marked as such"
            assert state["estimate"]["com_world_m"][2] > 0.5

            # Refused: nothing reaches the network.
            bad = [
                ("POST", "push", {"force_world_n": [0, 400, 0]}, 422, "force_world_n"),
                ("POST", "push", {"force_world_n": [0, 10, 0], "duration_s": 3}, 422, "duration_s"),
                ("POST", "push", {"force_world_n": [0, "x", 0]}, 422, "force_world_n[1]"),
                ("PUT", "command/velocity", {"vx": 9, "vy": 0, "wz": 0}, 422, "vx"),
                ("PUT", "command/velocity", {"vx": 0.1}, 422, "vy"),
                ("PUT", "controller", {"name": "autopilot"}, 422, "name"),
                ("POST", "reset", {"scenario": "../../etc/passwd"}, 422, "scenario"),
            ]
            for method, path, body, code, field in bad:
                status, err = call(method, f"{api}/{path}", body)
                assert (status, err["field"]) == (code, field), (path, body, err)
            assert call("POST", f"{api}/push", raw=b'{"force_world_n": [NaN, 0, 0]}')[0] == 400
            assert call("POST", f"{api}/push", raw=b"x" * 20000)[0] == 413
            assert call("POST", f"{api}/push", raw=b"{}", headers={"Content-Type": "text/plain"})[0] == 415
            time.sleep(0.3)
            assert seen["velocity"] == [] and seen["controller"] == [] and seen["push_ticks"] == []

            # A push: 202 with the tick it starts at; the simulator applies it from that tick.
            status, ack = call("POST", f"{api}/push", {"force_world_n": [0, 40, 0], "duration_s": 0.2})
            assert status == 202, ack
            wait_for(lambda: seen["push_ticks"], 5, "the push in the truth")
            # truth(k) carries the force of the physics steps that led to tick k: the first is start + 1.
            assert min(seen["push_ticks"]) == ack["start_tick"] + 1, (seen["push_ticks"][:3], ack)

            # Velocity and controller.
            assert call("PUT", f"{api}/command/velocity", {"vx": 0.1, "vy": 0.0, "wz": 0.2})[0] == 200
            wait_for(lambda: call("GET", f"{api}/state")[1]["command"]["wz"] > 0.19, 5, "the command in the plan")
            assert call("PUT", f"{api}/controller", {"name": "srb-mpc-hlip"})[0] == 200
            s = wait_for(
                lambda: (s := call("GET", f"{api}/state")[1])["controller"] == "srb-mpc-hlip" and s, 5, "switch"
            )
            wait_for(lambda: call("GET", f"{api}/state")[1]["mpc"], 5, "an MPC solve time in the state")
            assert len(seen["velocity"]) == 1 and len(seen["controller"]) == 1

            # Reset with walls: the run starts over and the walls are there.
            status, r = call("POST", f"{api}/reset", {"walls": [{"side": "left", "distance_m": 0.6, "yaw_deg": 4}]})
            assert status == 200 and r["walls"] == 1, r
            s = wait_for(
                lambda: (s := call("GET", f"{api}/state")[1])["tick"] is not None and s["tick"] < 1500 and s,
                10,
                "the new run",
            )
            assert [w["side"] for w in s["walls"]] == ["left"] and s["walls"][0]["yaw_deg"] == 4
            # A new run takes the new scenario's command schedule (none here) over the live command.
            wait_for(lambda: call("GET", f"{api}/state")[1]["command"]["wz"] == 0.0, 5, "the new run's schedule")
            assert s["controller"] == "srb-mpc-hlip", "the controller in force stays over a reset"
            status, r = call("POST", f"{api}/reset", {"scenario": "corridor", "controller": "hlip"})
            assert status == 200 and r["scenario"] == "corridor" and r["controller"] == "hlip"
            wait_for(lambda: len(call("GET", f"{api}/state")[1]["walls"]) == 2, 10, "the corridor's walls")
            assert not call("GET", f"{api}/state")[1]["fallen"]
            # A reset right after a switch keeps the controller switched to, though the joint
            # commands still name the one it replaces.
            wait_for(lambda: call("GET", f"{api}/state")[1]["controller"] == "hlip", 5, "hlip in force")
            assert call("PUT", f"{api}/controller", {"name": "srb-mpc-hlip"})[0] == 200
            status, r = call("POST", f"{api}/reset", {"scenario": "corridor"})
            assert status == 200 and r["controller"] == "srb-mpc-hlip", r
            wait_for(lambda: call("GET", f"{api}/state")[1]["controller"] == "srb-mpc-hlip", 10, "it stays in force")
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()


def test_websocket_telemetry_arrives_at_30_hz_or_more_with_lidar_points(tmp_path):
    with running_stack(tmp_path, "--scenario", "corridor") as up:
        ws_url = f"ws://127.0.0.1:{up.http_port}/api/v1/telemetry"
        wait_for(lambda: call("GET", f"{up.url}/api/v1/state")[1]["tick"], 20, "the first tick")
        frames, lidar_frames = [], 0
        with websockets.sync.client.connect(ws_url, open_timeout=10) as ws:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3.0:
                f = json.loads(ws.recv(timeout=2.0))
                frames.append(f)
                lidar_frames += "lidar_points_world_xy_m" in f and len(f["lidar_points_world_xy_m"]) > 0
            elapsed = time.monotonic() - t0
        rate = len(frames) / elapsed
        assert rate >= 30, f"{rate:.1f} frames/s"
        last = frames[-1]
        for key in (
            "tick",
            "t_s",
            "mode",
            "estimate",
            "truth",
            "forces",
            "walls",
            "command",
            "mpc",
            "publish_unix_time_s",
        ):
            assert key in last, key
        assert last["forces"]["left_foot_n"] + last["forces"]["right_foot_n"] > 100, "the feet carry the robot"
        assert len(last["walls"]) == 2
        assert lidar_frames >= 30, f"LiDAR points in {lidar_frames} frames of {len(frames)} (20 Hz scans)"
        ticks = [f["tick"] for f in frames]
        assert ticks == sorted(ticks) and ticks[-1] > ticks[0]
        # Perception's walls (the robot's own view) ride along: the corridor's two, near 0.5 m.
        detected = last["detected_walls"]
        assert sorted(w["side"] for w in detected) == ["left", "right"], detected
        assert all(abs(w["distance_m"] - 0.5) < 0.02 for w in detected), detected


def test_health_names_the_3d_views_bound_url_and_it_serves(tmp_path):
    with running_stack(tmp_path, viewer=True) as up:
        health = wait_for(
            lambda: (h := call("GET", f"{up.url}/api/v1/health")[1])["viser_url"] and h, 40, "the viewer's URL"
        )
        assert health["services"]["viewer"]["alive"]
        with urllib.request.urlopen(health["viser_url"], timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()


def test_fuzzing_the_api_against_its_openapi_document_gives_no_server_error(tmp_path):
    with running_stack(tmp_path, "--scenario", "walk", "--controller", "hlip") as up:
        wait_for(lambda: call("GET", f"{up.url}/api/v1/state")[1]["tick"], 20, "the first tick")
        out = subprocess.run(
            [
                str(ROOT / ".venv/bin/schemathesis"),
                "run",
                f"{up.url}/api/v1/openapi.json",
                "--checks",
                "not_a_server_error",
                "--max-examples",
                os.environ.get("BRACE_FUZZ_EXAMPLES", "40"),
                "--phases",
                "examples,coverage,fuzzing",
                "--seed",
                "1",
                "--workers",
                "1",
                "--request-timeout",
                "40",
                "--max-time",
                os.environ.get("BRACE_FUZZ_SECONDS", "60"),
            ],
            capture_output=True,
            text=True,
            timeout=400,
            cwd=tmp_path,  # schemathesis keeps its example database in the working directory
        )
        tail = (out.stdout + out.stderr)[-4000:]
        assert out.returncode == 0, tail
        # The stack is still up and answering after the fuzz.
        assert call("GET", f"{up.url}/api/v1/health")[0] == 200, tail


def test_the_dashboard_in_headless_chromium_shows_the_push_in_its_chart(tmp_path):
    chromium = os.environ.get("BRACE_CHROMIUM", "/usr/bin/chromium")
    node_modules = ROOT / "dashboard" / "node_modules"
    if not (shutil.which("node") and pathlib.Path(chromium).exists() and (node_modules / "playwright-core").exists()):
        if os.environ.get("BRACE_SKIP_BROWSER") == "1":
            pytest.skip("BRACE_SKIP_BROWSER=1 and no Chromium / playwright-core")
        raise AssertionError(
            f"the browser test needs node, {chromium} and dashboard/node_modules (scripts/test.sh installs them)"
        )
    with running_stack(tmp_path, "--scenario", "stand") as up:
        wait_for(lambda: call("GET", f"{up.url}/api/v1/state")[1]["tick"], 20, "the first tick")
        out_dir = ARTIFACTS / "dashboard"
        out = subprocess.run(
            ["node", str(ROOT / "dashboard/tests/dashboard.test.mjs"), up.url + "/", str(out_dir)],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=ROOT / "dashboard",
            env={**os.environ, "NODE_PATH": str(node_modules)},
        )
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        result = json.loads(out.stdout.strip().splitlines()[-1])
        assert (out_dir / "dashboard.png").stat().st_size > 10_000
        print("dashboard test:", result)
