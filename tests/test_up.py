"""`brace up`: the real-time stack starts, takes a push over Zenoh, and Ctrl-C stops every process."""

import contextlib
import dataclasses
import os
import pathlib
import signal
import socket
import statistics
import subprocess
import time
from collections.abc import Iterator

import zenoh

from brace_sim.bus import zenoh_config
from brace_sim.keys import Keys
from brace_sim.proto import brace_pb2 as pb

from .test_closed_loop import BRACE, children_of, env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclasses.dataclass
class Up:
    zenoh_port: int
    http_port: int
    # Child processes of `brace up` (the simulator, and the 3D view when asked for).
    pids: list[int]
    log_path: pathlib.Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"


@contextlib.contextmanager
def running_stack(tmp_path, *args: str, viewer: bool = False, zenoh_port: int | None = None) -> Iterator[Up]:
    """`brace up ARGS` on private ports (Zenoh, `zenoh_port` if given, and the gateway) until the
    block ends, then SIGINT, which must stop every process with exit code 0. Without `viewer` the 3D
    view is not started."""
    port, http_port = zenoh_port or free_port(), free_port()
    e = env()
    e["BRACE_ZENOH_ENDPOINT"] = f"tcp/127.0.0.1:{port}"
    log_path = tmp_path / "up.log"
    log = log_path.open("w+")
    extra = ["--port", str(http_port)] + ([] if viewer else ["--no-viewer"])
    proc = subprocess.Popen([str(BRACE), "up", *extra, *args], env=e, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while "running scenario" not in log_path.read_text():
            assert proc.poll() is None, log_path.read_text()
            assert time.monotonic() < deadline, "brace up did not start"
            time.sleep(0.2)
        sims = children_of(proc.pid)
        assert sims, "the simulator runs as a child process"
        yield Up(port, http_port, sims, log_path)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert code == 0, log_path.read_text()


@contextlib.contextmanager
def running_up(tmp_path, *args: str) -> Iterator[tuple[int, list[int]]]:
    """`running_stack`, yielding (Zenoh port, child pids)."""
    with running_stack(tmp_path, *args) as up:
        yield up.zenoh_port, up.pids


def test_up_runs_in_real_time_takes_a_push_and_stops_cleanly_on_sigint(tmp_path):
    with running_up(tmp_path) as (port, sims):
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
    for pid in sims:
        assert not os.path.exists(f"/proc/{pid}") or "zombie" in open(f"/proc/{pid}/status").read().lower()


def test_live_velocity_and_gait_commands_steer_the_walk_and_bad_ones_are_counted(tmp_path):
    """Walking in real time: NaN and out-of-limit velocity commands are refused and counted in the
    step plan while the last valid command stays in force; cmd/gait switches to 1/5 s steps, and its
    hand force shortens the steps toward the wall that pushes."""
    with running_up(tmp_path, "--scenario", "walk", "--controller", "hlip") as (port, _):
        keys = Keys.for_robot("brace")
        session = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
        plans: list[pb.StepPlan] = []
        lowest_com = [10.0]
        sub = session.declare_subscriber(
            keys.step_plan, lambda s: plans.append(pb.StepPlan.FromString(s.payload.to_bytes()))
        )

        def on_truth(sample):
            lowest_com[0] = min(
                lowest_com[0], pb.GroundTruth.FromString(sample.payload.to_bytes()).com_position_world_m.z
            )

        truth_sub = session.declare_subscriber(keys.sim_truth, on_truth)

        def velocity(vx, vy=0.0, wz=0.0):
            session.put(keys.cmd_velocity, pb.VelocityCommand(vx_m_s=vx, vy_m_s=vy, wz_rad_s=wz).SerializeToString())

        time.sleep(0.5)
        velocity(0.2)
        time.sleep(1.0)
        velocity(float("nan"))
        velocity(0.2, vy=5.0)
        time.sleep(1.0)
        assert plans, "the stepping service publishes a plan every tick"
        newest = plans[-1]
        assert newest.rejected_velocity_commands == 2
        assert abs(newest.command.vx_m_s - 0.2) < 1e-9, "the last valid command stays in force"
        assert newest.step_period_s == 1.0 / 3.0 and not newest.fast_steps
        session.put(keys.cmd_gait, pb.GaitCommand(fast_steps=True).SerializeToString())
        time.sleep(1.0)
        newest = plans[-1]
        assert newest.fast_steps and newest.step_period_s == 0.2

        def left_steps(since: int) -> list[float]:
            # The left foot's planned step across the heading (the gait walks along +x), early in the
            # swing, where the rest of the step is long and a force counts most.
            return [
                p.foothold_world_m.y - p.stance_foot_world_m.y
                for p in plans[since:]
                if p.stance_foot == pb.FOOT_RIGHT and 0.2 <= p.phase <= 0.4
            ]

        # A bracing hand's wall force (60 N toward -y, as from a wall on the left) is in HLIP's
        # prediction: the left steps shrink (to the lateral minimum, 0.10 m); without it they are back.
        since = len(plans)
        session.put(
            keys.cmd_gait,
            pb.GaitCommand(fast_steps=True, hand_force_world_n=pb.Vec3(y=-60.0)).SerializeToString(),
        )
        time.sleep(0.6)
        braced = left_steps(since)
        since = len(plans)
        session.put(keys.cmd_gait, pb.GaitCommand(fast_steps=True).SerializeToString())
        time.sleep(1.0)
        free = left_steps(since + len(plans[since:]) // 2)
        assert braced and free, "left swings in both windows"
        assert statistics.median(braced) < 0.105, f"braced {braced}"
        assert statistics.median(free) > statistics.median(braced) + 0.03, f"braced {braced}, free {free}"
        sub.undeclare()
        truth_sub.undeclare()
        session.close()
        assert lowest_com[0] > 0.6, "it kept walking (no fall)"


def test_the_controller_switches_at_run_time_and_unknown_names_are_refused(tmp_path):
    """Walking with hlip in real time, cmd/controller switches to srb-mpc-hlip: the joint commands say
    so and the MPC starts answering; a name nobody knows changes nothing."""
    with running_up(tmp_path, "--scenario", "walk", "--controller", "hlip") as (port, _):
        keys = Keys.for_robot("brace")
        session = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
        names: list[str] = []
        solutions: list[pb.MpcSolution] = []
        lowest_com = [10.0]
        subs = [
            session.declare_subscriber(
                keys.joint_cmd, lambda s: names.append(pb.JointCommand.FromString(s.payload.to_bytes()).controller)
            ),
            session.declare_subscriber(
                keys.mpc_solution, lambda s: solutions.append(pb.MpcSolution.FromString(s.payload.to_bytes()))
            ),
            session.declare_subscriber(
                keys.sim_truth,
                lambda s: lowest_com.__setitem__(
                    0, min(lowest_com[0], pb.GroundTruth.FromString(s.payload.to_bytes()).com_position_world_m.z)
                ),
            ),
        ]

        def switch(name: str) -> None:
            session.put(keys.cmd_controller, pb.ControllerCommand(name=name).SerializeToString())

        time.sleep(1.0)
        assert names and set(names[-50:]) == {"hlip"}
        assert not solutions, "no MPC answers while nobody reads them"
        switch("srb-mpc-hlip")
        time.sleep(1.5)
        assert set(names[-50:]) == {"srb-mpc-hlip"}
        assert len(solutions) > 100
        # In real time a solve past mpc.time_limit_s (a loaded machine) is a failure with its reason,
        # answered by the fallback; most are answered.
        recent = solutions[-100:]
        assert sum(s.ok for s in recent) >= 80, [s.error for s in recent if not s.ok][:3]
        assert all(s.error for s in recent if not s.ok)
        switch("no-such-controller")
        time.sleep(0.5)
        assert set(names[-50:]) == {"srb-mpc-hlip"}, "an unknown name changes nothing"
        switch("hlip")
        time.sleep(1.0)
        assert set(names[-50:]) == {"hlip"}
        for s in subs:
            s.undeclare()
        session.close()
        assert lowest_com[0] > 0.6, "it kept walking through the switches"


def test_switching_away_from_srb_mpc_hlip_mid_recovery_hands_the_gait_back_plain(tmp_path):
    """A push toward the corridor's wall starts a recovery under srb-mpc-hlip (fast steps, a hand
    reaching); switching to hlip then ends it: the gait command goes back to plain steps (no fast
    steps, no hold-still) and the recovery state to walking, instead of staying as last sent."""
    with running_up(tmp_path, "--scenario", "corridor", "--controller", "srb-mpc-hlip") as (port, _):
        keys = Keys.for_robot("brace")
        session = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
        gaits: list[pb.GaitCommand] = []
        modes: list[str] = []
        subs = [
            session.declare_subscriber(
                keys.control_gait, lambda s: gaits.append(pb.GaitCommand.FromString(s.payload.to_bytes()))
            ),
            session.declare_subscriber(
                keys.control_recovery, lambda s: modes.append(pb.RecoveryState.FromString(s.payload.to_bytes()).mode)
            ),
        ]
        try:
            deadline = time.monotonic() + 10
            while not modes and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(1.5)
            assert modes, "the recovery state is published under srb-mpc-hlip"
            # (On a starved machine the real-time MPC's fallbacks can start a recovery by themselves:
            # any recovery in progress serves.)
            push = pb.PushCommand(id="toward-the-left-wall", height_above_com_m=0.1, duration_s=0.2)
            push.force_world_n.y = 100.0
            session.put(keys.cmd_push, push.SerializeToString())
            deadline = time.monotonic() + 5
            while not (gaits and gaits[-1].fast_steps) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert gaits and gaits[-1].fast_steps, "the push started a recovery"
            assert modes[-1] in ("reaching", "bracing", "releasing"), modes[-1]
            session.put(keys.cmd_controller, pb.ControllerCommand(name="hlip").SerializeToString())
            deadline = time.monotonic() + 5
            while gaits[-1].fast_steps and time.monotonic() < deadline:
                time.sleep(0.01)
            assert not gaits[-1].fast_steps and not gaits[-1].hold_still and not gaits[-1].clearances, gaits[-1]
            assert modes[-1] == "walking", modes[-5:]
            n = len(gaits), len(modes)
            time.sleep(0.5)
            assert (len(gaits), len(modes)) == n, "sent once, and nothing more under hlip"
        finally:
            for s in subs:
                s.undeclare()
            session.close()
