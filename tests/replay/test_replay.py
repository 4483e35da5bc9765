"""Recordings (MCAP) and replay: a lockstep run recorded, read back as any MCAP user would, each
node replayed alone against it, a changed parameter caught at the tick it first shows, two
recordings of one run (one on a loaded machine) the same, and a live recorder stopped or killed."""

import contextlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from brace_sim.proto import brace_pb2 as pb

from ..test_closed_loop import BRACE, brace, env
from ..test_recovery import CORRIDOR, PUSH_FROM_LEFT, WALK
from ..test_up import free_port
from .recordings import decoded, first_difference, messages_by_key

NODES = ["estimator", "stepping", "mpc", "perception", "control"]


def record_run(tmp_path: Path, name: str, extra_env: dict | None = None) -> tuple[Path, dict]:
    """A braced push in the corridor (3 s at 0.5 m/s, 100 N from the left at 2 s), recorded."""
    scenario = tmp_path / "braced.toml"
    scenario.write_text(WALK.format(name="braced", walls=CORRIDOR, push=PUSH_FROM_LEFT, duration=3.0, vx=0.5))
    path = tmp_path / f"{name}.mcap"
    e = env() | (extra_env or {})
    out = subprocess.run(
        [str(BRACE), "run", "--scenario", str(scenario), "--record", str(path), "--json"],
        env=e,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return path, json.loads(out.stdout)


@pytest.fixture(scope="module")
def braced(tmp_path_factory):
    return record_run(tmp_path_factory.mktemp("replay"), "braced")


def test_a_recorded_run_decodes_on_every_channel_with_its_embedded_schemas(braced):
    path, run = braced
    assert run["recovery_reaches"] >= 1 and not run["fell"], "the recorded run braces"
    per_key = decoded(path)
    written = {"sim/sensors", "sim/lidar", "sim/truth", "sim/status", "sim/scene", "estimator/state"}
    written |= {"stepping/plan", "mpc/solution", "perception/walls", "control/joint_cmd", "control/recovery"}
    written |= {"control/gait"}
    assert written <= set(per_key), sorted(per_key)
    counts = {k: len(v) for k, v in per_key.items()}
    assert counts == {k.split("/", 2)[2]: n for k, n in run["recording"]["channels"].items()}
    assert counts["sim/sensors"] == counts["estimator/state"] == 1500, counts
    for key, messages in per_key.items():
        schema, channel, _, proto = messages[0]
        assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
        assert schema.name == "brace.v1." + type(proto).__name__
        assert (channel.metadata.get("truth") == "true") == (key == "sim/truth"), key
        for _, _, message, proto in messages:
            if "header" in proto.DESCRIPTOR.fields_by_name and proto.HasField("header"):
                assert message.publish_time == round(proto.header.sim_time_s * 1e9), key
    hands = [p.mode for *_, p in per_key["control/recovery"]]
    assert "bracing" in hands


@pytest.mark.parametrize("node", NODES)
def test_every_node_replays_its_recorded_inputs_to_the_recorded_outputs(braced, node):
    path, _ = braced
    out = brace("replay", str(path), "--node", node, "--json", check=False, timeout=120)
    report = json.loads(out.stdout)
    assert out.returncode == 0 and report["mismatches"] == 0, report
    assert report["ticks_replayed"] == 1500 and report["messages_compared"] > 0, report
    assert report["first_divergence"] is None and report["recording_complete"], report


@pytest.mark.parametrize(
    ("node", "section", "change", "key"),
    [
        ("estimator", "estimator", "accel_noise_m_s2 = 0.6", "estimator/state"),
        ("control", "control.recovery", "press_m = 0.05", "control/recovery"),
        ("mpc", "mpc", "r_force = 2e-4", "mpc/solution"),
    ],
)
def test_a_replay_with_one_parameter_changed_fails_and_names_the_first_diverging_tick(
    braced, tmp_path, node, section, change, key
):
    path, _ = braced
    config = tmp_path / "changed.toml"
    config.write_text(f'extends = "{Path(env()["BRACE_ROOT"]) / "config" / "brace.toml"}"\n[{section}]\n{change}\n')
    out = brace("--config", str(config), "replay", str(path), "--node", node, "--json", check=False, timeout=120)
    report = json.loads(out.stdout)
    assert out.returncode == 1 and report["mismatches"] > 0, report
    first = report["first_divergence"]
    assert first["key"] == key and first["field"] and first["recorded"] != first["replayed"], first
    assert isinstance(first["tick"], int)
    # The same config unchanged replays clean: the failure is the parameter's.
    same = tmp_path / "same.toml"
    same.write_text(f'extends = "{Path(env()["BRACE_ROOT"]) / "config" / "brace.toml"}"\n')
    again = brace("--config", str(same), "replay", str(path), "--node", node, "--json", check=False, timeout=120)
    assert again.returncode == 0, again.stdout


def test_two_recordings_of_one_lockstep_run_carry_the_same_messages_even_under_load(braced, tmp_path):
    first, _ = braced
    # Two busy processes on a 2-core machine while the second recording runs, bounded in time.
    hog = "import time\nend = time.monotonic() + 120\nwhile time.monotonic() < end:\n    pass\n"
    hogs = [subprocess.Popen(["python3", "-c", hog]) for _ in range(os.cpu_count() or 2)]
    try:
        second, run = record_run(tmp_path, "loaded")
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert messages_by_key(first), "the recording holds messages"
    assert first_difference(first, second) is None


class SensorPublisher:
    """A stand-in stack: a zenoh peer on a private loopback port publishing SensorFrame at 500 Hz."""

    def __init__(self, robot_id: str):
        self.port = free_port()
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{self.port}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.publisher = self.session.declare_publisher(f"brace/{robot_id}/sim/sensors")
        self.tick = 0

    def publish_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and self.tick < 100_000:
            frame = pb.SensorFrame(header=pb.Header(tick=self.tick, sim_time_s=self.tick * 0.002))
            self.publisher.put(frame.SerializeToString())
            self.tick += 1
            time.sleep(0.002)

    def close(self) -> None:
        self.session.close()


def start_recorder(path: Path, port: int, robot_id: str) -> subprocess.Popen:
    e = env() | {"BRACE_ZENOH_ENDPOINT": f"tcp/127.0.0.1:{port}"}
    cfg = path.with_suffix(".toml")
    cfg.write_text(f'extends = "{Path(e["BRACE_ROOT"]) / "config" / "brace.toml"}"\nrobot_id = "{robot_id}"\n')
    return subprocess.Popen(
        [str(BRACE), "--config", str(cfg), "record", "--out", str(path), "--json"],
        env=e,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_a_live_recorder_finishes_its_file_on_sigterm_and_a_killed_one_leaves_its_complete_chunks(tmp_path):
    robot = f"rec{os.getpid()}"
    stack = SensorPublisher(robot)
    try:
        finished = tmp_path / "finished.mcap"
        rec = start_recorder(finished, stack.port, robot)
        stack.publish_for(3.0)
        rec.send_signal(signal.SIGTERM)
        out, err = rec.communicate(timeout=30)
        assert rec.returncode == 0, err
        stats = json.loads(out)
        with finished.open("rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            assert summary is not None and summary.statistics.message_count == stats["messages"] > 500
            ticks = [proto.header.tick for *_, proto in reader.iter_decoded_messages()]
        assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)

        killed = tmp_path / "killed.mcap"
        rec = start_recorder(killed, stack.port, robot)
        first_killed_tick = stack.tick
        stack.publish_for(6.0)
        rec.kill()
        rec.communicate(timeout=30)
        read, cut_short = [], False
        with killed.open("rb") as f:
            try:
                for record in StreamReader(f).records:
                    if isinstance(record, Message):
                        read.append(pb.SensorFrame.FromString(record.data).header.tick)
            except Exception:
                cut_short = True  # the chunk open when it was killed
        # Chunks close at least every second: all but the last second of the 6 s published (and what
        # came before the recorder had subscribed) reads back.
        published = stack.tick - first_killed_tick
        assert published / 2 < len(read) <= published and read == sorted(read), (len(read), published, cut_short)
    finally:
        stack.close()


@contextlib.contextmanager
def played_to_a_gateway(path: Path, tmp_path: Path, speed: float):
    """`brace replay --to-stack` of `path` at `speed` on a private endpoint, with a gateway on it:
    yields (the environment, the player's process, the gateway's WebSocket URL)."""
    e = env() | {"BRACE_ZENOH_ENDPOINT": f"tcp/127.0.0.1:{free_port()}"}
    config = tmp_path / "gateway.toml"
    config.write_text(f'extends = "{Path(e["BRACE_ROOT"]) / "config" / "brace.toml"}"\n[gateway]\nport = 0\n')
    play = subprocess.Popen(
        [str(BRACE), "replay", str(path), "--to-stack", "--speed", str(speed), "--json"],
        env=e,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    gateway = subprocess.Popen(
        [str(BRACE), "--config", str(config), "service", "gateway"], env=e, stderr=subprocess.PIPE, text=True
    )
    try:
        lines = []
        while len(lines) < 50 and (not lines or "dashboard and REST API on http://" not in lines[-1]):
            lines.append(gateway.stderr.readline())
        line = lines[-1]
        assert "dashboard and REST API on http://" in line, lines
        yield e, play, line.split(" on ", 1)[1].strip().replace("http://", "ws://") + "api/v1/telemetry"
    finally:
        for p in (play, gateway):
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_recording_played_to_the_stack_shows_on_the_dashboard_marked_as_a_replay(braced, tmp_path):
    import websockets.sync.client

    path, _ = braced
    with played_to_a_gateway(path, tmp_path, speed=0.5) as (_, play, url):
        with websockets.sync.client.connect(url, open_timeout=10) as ws:
            frames = [json.loads(ws.recv(timeout=10)) for _ in range(30)]
        running = [f for f in frames if f["tick"] is not None]
        # A gateway that joins mid-way knows it is a replay from the player's next status (5 Hz),
        # and from then on every frame says so.
        marked = [f["replay"] for f in running]
        assert marked and marked[-1] and marked == sorted(marked), marked
        ticks = [f["tick"] for f in running]
        assert ticks == sorted(ticks) and ticks[-1] > ticks[0], ticks
        assert running[-1]["scenario"] == "braced" and len(running[-1]["walls"]) == 2, running[-1]
        out, err = play.communicate(timeout=60)
        assert play.returncode == 0, err
        report = json.loads(out)
        assert report["messages_published"] > 10_000 and abs(report["achieved_speed"] - 0.5) < 0.1, report


def test_the_gateways_recorded_telemetry_frames_replay_and_a_changed_fall_limit_is_caught_at_its_frame(
    braced, tmp_path
):
    path, _ = braced
    live = tmp_path / "live.mcap"
    # The braced push (3 s, pushed at 2 s) played at half speed; 4 s of it recorded live.
    with played_to_a_gateway(path, tmp_path, speed=0.5) as (e, _, _):
        out = subprocess.run(
            [str(BRACE), "record", "--out", str(live), "--duration", "4", "--json"],
            env=e,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0, out.stderr
    stats = json.loads(out.stdout)
    frames_key = next(k for k in stats["channels"] if k.endswith("/gateway/telemetry"))
    assert stats["channels"][frames_key] > 50 and any(k.endswith("/sim/scene") for k in stats["channels"]), stats

    report = json.loads(brace("replay", str(live), "--node", "gateway", "--json", timeout=60).stdout)
    assert report["mismatches"] == 0 and report["messages_compared"] > 50, report
    assert report["not_compared"] < 5, report

    # A fall limit at half the largest tilt the frames show: the replayed gateway calls a fall the
    # recorded one did not, first at the first compared frame past the limit.
    with live.open("rb") as f:
        frames = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[frames_key])]
    compared = [f for f in frames if f["truth"] is not None][report["not_compared"] :]
    tilts = [max(abs(f["truth"]["rpy_rad"][0]), abs(f["truth"]["rpy_rad"][1])) for f in compared]
    limit = max(tilts) / 2
    strict = tmp_path / "strict.toml"
    defaults = Path(env()["BRACE_ROOT"]) / "config" / "brace.toml"
    strict.write_text(f'extends = "{defaults}"\n[run]\nmax_abs_tilt_rad = {limit}\n')
    out = brace("--config", str(strict), "replay", str(live), "--node", "gateway", "--json", check=False, timeout=60)
    changed = json.loads(out.stdout)
    assert out.returncode == 1 and changed["mismatches"] > 0, changed
    first = changed["first_divergence"]
    expected_tick = next(f["tick"] for f, tilt in zip(compared, tilts, strict=True) if tilt > limit)
    assert (first["key"], first["field"], first["tick"]) == ("gateway/telemetry", "fallen", expected_tick), first
