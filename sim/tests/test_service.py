"""The simulator's Zenoh node on loopback: lockstep refuses bad commands and names a silent service;
real time keeps running on the last valid command and counts what it rejected."""

import math
import queue
import socket
import threading
import time

import pytest
import zenoh

from brace_sim.bus import zenoh_config
from brace_sim.config import SimConfig
from brace_sim.keys import Keys
from brace_sim.proto import brace_pb2 as pb
from brace_sim.service import SimNode


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """A hub session for the test and a SimNode in a thread, on a private loopback port."""

    def __init__(self, cfg: SimConfig):
        port = free_port()
        hub = zenoh.Config()
        hub.insert_json5("mode", '"peer"')
        hub.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
        hub.insert_json5("connect/endpoints", "[]")
        hub.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(hub)
        self.keys = Keys.for_robot(f"test{port}")
        self.sim_session = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
        self.node = SimNode(self.sim_session, self.keys, cfg)
        self.thread = threading.Thread(target=self.node.serve, daemon=True)
        self.thread.start()
        self.statuses: queue.SimpleQueue = queue.SimpleQueue()
        self.sensors: queue.SimpleQueue = queue.SimpleQueue()
        self._subs = [
            self.session.declare_subscriber(
                self.keys.sim_status, lambda s: self.statuses.put(pb.SimStatus.FromString(s.payload.to_bytes()))
            ),
            self.session.declare_subscriber(
                self.keys.sim_sensors, lambda s: self.sensors.put(pb.SensorFrame.FromString(s.payload.to_bytes()))
            ),
        ]
        time.sleep(0.3)

    def reset(self, mode: int, duration_s: float = 2.0) -> pb.ResetReply:
        req = pb.ResetRequest(scenario=pb.Scenario(name="t", duration_s=duration_s, seed=1), mode=mode)
        for reply in self.session.get(self.keys.sim_reset, payload=req.SerializeToString(), timeout=10.0):
            return pb.ResetReply.FromString(reply.ok.payload.to_bytes())
        raise AssertionError("no reply to reset")

    def command(self, tick: int, n: int = 18, **override) -> None:
        fields = dict(
            q_des_rad=[0.0] * n,
            qd_des_rad_s=[0.0] * n,
            kp_nm_per_rad=[0.0] * n,
            kd_nm_s_per_rad=[1.0] * n,
            tau_ff_nm=[0.0] * n,
        )
        fields.update(override)
        msg = pb.JointCommand(**fields)
        msg.header.tick = tick
        self.session.put(self.keys.joint_cmd, msg.SerializeToString())

    def final_status(self, timeout: float = 10.0) -> pb.SimStatus:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            st = self.statuses.get(timeout=end - time.monotonic())
            if st.state in (pb.SIM_STATE_ERROR, pb.SIM_STATE_FINISHED, pb.SIM_STATE_STOPPED):
                return st
        raise AssertionError("no final status")

    def close(self) -> None:
        self.node.shutdown = True
        req = pb.SimControlRequest(action=pb.SimControlRequest.ACTION_SHUTDOWN)
        list(self.session.get(self.keys.sim_control, payload=req.SerializeToString(), timeout=2.0))
        self.thread.join(5.0)
        self.node.close()
        self.sim_session.close()
        self.session.close()


@pytest.fixture
def stack():
    s = Stack(SimConfig(lockstep_timeout_s=1.0, lockstep_resend_s=0.1, status_period_s=0.1))
    yield s
    s.close()


def test_lockstep_ends_the_run_on_a_wrong_size_command(stack):
    assert stack.reset(pb.TIMING_MODE_LOCKSTEP).ok
    first = stack.sensors.get(timeout=5.0)
    assert first.header.tick == 0
    stack.command(0, n=17)
    st = stack.final_status()
    assert st.state == pb.SIM_STATE_ERROR
    assert "q_des_rad: expected 18 values, got 17" in st.error and stack.keys.joint_cmd in st.error
    assert st.rejected_commands == 1


def test_lockstep_ends_the_run_on_nan(stack):
    assert stack.reset(pb.TIMING_MODE_LOCKSTEP).ok
    stack.sensors.get(timeout=5.0)
    stack.command(0, tau_ff_nm=[math.nan] + [0.0] * 17)
    st = stack.final_status()
    assert st.state == pb.SIM_STATE_ERROR and "tau_ff_nm[0] is not finite" in st.error


def test_lockstep_names_the_silent_service(stack):
    assert stack.reset(pb.TIMING_MODE_LOCKSTEP).ok
    st = stack.final_status(timeout=10.0)
    assert st.state == pb.SIM_STATE_ERROR
    assert "service 'control' is not alive" in st.error and "tick 0" in st.error
    # It re-sent tick 0 while waiting (a subscriber that joins late still gets it).
    assert stack.sensors.qsize() >= 3


def test_lockstep_advances_only_with_the_command_for_each_tick(stack):
    assert stack.reset(pb.TIMING_MODE_LOCKSTEP, duration_s=0.02).ok
    for k in range(10):
        frame = stack.sensors.get(timeout=5.0)
        assert frame.header.tick == k
        stack.command(k)
    st = stack.final_status()
    assert st.state == pb.SIM_STATE_FINISHED and st.header.tick == 10
    assert st.command_round_trip.samples == 10


def test_real_time_keeps_running_on_the_last_valid_command_and_counts_rejections(stack):
    assert stack.reset(pb.TIMING_MODE_REAL_TIME).ok
    frame = stack.sensors.get(timeout=5.0)
    stack.command(frame.header.tick)
    stack.command(frame.header.tick, n=3)
    stack.command(frame.header.tick, kp_nm_per_rad=[math.inf] * 18)
    time.sleep(0.5)
    latest = None
    while not stack.statuses.empty():
        latest = stack.statuses.get()
    assert latest is not None and latest.state == pb.SIM_STATE_RUNNING
    assert latest.rejected_commands == 2
    assert latest.deadline_misses > 0, "no fresh commands after the first: the drivers damp and count"
    ticks_then = latest.header.tick
    time.sleep(0.3)
    while not stack.statuses.empty():
        latest = stack.statuses.get()
    assert latest.header.tick > ticks_then, "the simulator kept running"


def test_a_reset_during_a_run_ends_it_and_starts_the_new_one(stack):
    assert stack.reset(pb.TIMING_MODE_REAL_TIME).ok
    time.sleep(1.0)
    assert stack.reset(pb.TIMING_MODE_REAL_TIME).ok
    ended = stack.final_status()
    assert ended.state == pb.SIM_STATE_STOPPED and ended.header.tick > 0
    while not stack.sensors.empty():
        stack.sensors.get()
    time.sleep(0.3)
    ticks = []
    while not stack.sensors.empty():
        ticks.append(stack.sensors.get().header.tick)
    assert ticks, "the new run is running"
    assert max(ticks) < ended.header.tick, "its ticks started again from 0"


def test_a_push_query_names_its_start_tick_and_the_scene_query_returns_the_scenario(stack):
    def push(fy: float, duration_s: float = 0.2) -> pb.PushReply:
        p = pb.PushCommand(id="q", duration_s=duration_s)
        p.force_world_n.y = fy
        for reply in stack.session.get(stack.keys.sim_push, payload=p.SerializeToString(), timeout=5.0):
            return pb.PushReply.FromString(reply.ok.payload.to_bytes())
        raise AssertionError("no reply to the push")

    refused = push(10.0)
    assert not refused.ok and "not running" in refused.error
    assert stack.reset(pb.TIMING_MODE_REAL_TIME).ok
    truth_ticks: list[int] = []
    sub = stack.session.declare_subscriber(
        stack.keys.sim_truth,
        lambda s: (
            (t := pb.GroundTruth.FromString(s.payload.to_bytes())).push_force_world_n.y > 0
            and truth_ticks.append(t.header.tick)
        ),
    )
    time.sleep(0.3)
    ack = push(10.0)
    assert ack.ok and ack.id == "q" and ack.start_tick > 0, ack
    assert math.isclose(ack.start_time_s, ack.start_tick * 0.002)
    assert not push(10.0, duration_s=9.0).ok, "out-of-limit pushes are refused with a reason"
    time.sleep(0.5)
    sub.undeclare()
    assert truth_ticks and min(truth_ticks) == ack.start_tick + 1, (truth_ticks[:3], ack.start_tick)
    for reply in stack.session.get(stack.keys.sim_scene, timeout=5.0):
        assert pb.Scenario.FromString(reply.ok.payload.to_bytes()).name == "t"


def test_real_time_statuses_carry_every_round_trip_since_the_previous_one(stack):
    assert stack.reset(pb.TIMING_MODE_REAL_TIME).ok
    answered = 0
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        try:
            frame = stack.sensors.get(timeout=0.5)
        except queue.Empty:
            continue
        stack.command(frame.header.tick)
        answered += 1
    time.sleep(0.3)
    samples = []
    while not stack.statuses.empty():
        samples.extend(stack.statuses.get().command_round_trip_samples_us)
    assert answered > 100
    # Every answered tick is timed once (a few may still be in flight or beyond the last status).
    assert 0.8 * answered <= len(samples) <= answered, (len(samples), answered)
    assert all(0 < s < 200_000 for s in samples)
