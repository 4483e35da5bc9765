"""`brace up`: the real-time stack starts, takes a push over Zenoh, and Ctrl-C stops every process."""

import os
import signal
import socket
import subprocess
import time

import zenoh

from brace_sim.keys import Keys
from brace_sim.proto import brace_pb2 as pb
from brace_sim.service import zenoh_config

from .test_closed_loop import BRACE, env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children_of(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def test_up_runs_in_real_time_takes_a_push_and_stops_cleanly_on_sigint(tmp_path):
    port = free_port()
    e = env()
    e["BRACE_ZENOH_ENDPOINT"] = f"tcp/127.0.0.1:{port}"
    log = (tmp_path / "up.log").open("w+")
    proc = subprocess.Popen([str(BRACE), "up"], env=e, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while "running scenario" not in (tmp_path / "up.log").read_text():
            assert proc.poll() is None, (tmp_path / "up.log").read_text()
            assert time.monotonic() < deadline, "brace up did not start"
            time.sleep(0.2)
        sims = children_of(proc.pid)
        assert sims, "the simulator runs as a child process"

        keys = Keys.for_robot("brace")
        session = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
        pushes_seen, ticks = [], []

        def on_truth(sample):
            t = pb.GroundTruth.FromString(sample.payload.to_bytes())
            ticks.append(t.header.tick)
            if t.push_force_world_n.y > 0:
                pushes_seen.append(t.header.tick)

        sub = session.declare_subscriber(keys.sim_truth, on_truth)
        time.sleep(0.5)
        push = pb.PushCommand(id="test", height_above_com_m=0.0, duration_s=0.2)
        push.force_world_n.y = 15.0
        session.put(keys.cmd_push, push.SerializeToString())
        time.sleep(1.0)
        sub.undeclare()
        session.close()
        assert ticks and ticks[-1] > ticks[0], "truth flows in real time"
        assert pushes_seen, "the push reached the simulator and shows in the truth"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert code == 0, (tmp_path / "up.log").read_text()
    for pid in sims:
        assert not os.path.exists(f"/proc/{pid}") or "zombie" in open(f"/proc/{pid}/status").read().lower()
