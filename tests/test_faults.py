"""Faults of single services on a real-time stack (`brace up --external NAME` leaves NAME to a
`brace service` process of its own, which the test kills with SIGKILL and starts again):

- losing the MPC or perception does not drop the walking robot: control falls back (the HLIP stance
  law; no wall in reach, so no hand), reports it on control/recovery (GET /api/v1/state's
  `recovery`), and takes the service up again when it returns;
- a slow node (each answer held back, `BRACE_FAULT_ANSWER_DELAY_US`): control's answers held up to
  1.6 ms of the 2 ms tick keep the robot walking (1 ms here); held longer, they queue up, the
  simulator counts deadline misses, and the robot falls (1.8 ms measured). A slow MPC only sends
  control to its fallback: the robot walks on;
- a service that restarts is told the controller in force by the gateway, not the one on its
  command line."""

import contextlib
import os
import signal
import subprocess
import time

from .test_closed_loop import BRACE, env
from .test_gateway import call, wait_for
from .test_up import free_port, running_stack

WALK = {"vx": 0.3, "vy": 0.0, "wz": 0.0}
FALLBACK_KEYS = ("mpc_lost", "mpc_fallbacks", "mpc_fallback_ticks", "walls_lost", "walls_fallbacks")


class External:
    """`brace service NAME --controller C` on the stack's endpoint, killed and started at will."""

    def __init__(self, name: str, zenoh_port: int, log_dir, controller: str = "srb-mpc-hlip"):
        self.name, self.controller, self.log_dir = name, controller, log_dir
        self.env = env() | {"BRACE_ZENOH_ENDPOINT": f"tcp/127.0.0.1:{zenoh_port}"}
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, answer_delay_us: int = 0) -> None:
        """Starts it; with `answer_delay_us`, each of its answers is held that long (a slow node)."""
        self.starts += 1
        log = (self.log_dir / f"{self.name}-{self.starts}.log").open("w")
        args = [str(BRACE), "service", self.name, "--controller", self.controller]
        e = self.env | {"BRACE_FAULT_ANSWER_DELAY_US": str(answer_delay_us)}
        self.proc = subprocess.Popen(args, env=e, stdout=log, stderr=subprocess.STDOUT)

    def kill(self) -> None:
        assert self.proc is not None and self.proc.poll() is None, f"{self.name} runs"
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@contextlib.contextmanager
def stack_with_external(tmp_path, names: list[str], *up_args: str):
    """`brace up --external NAMES` with each of NAMES started first as its own process."""
    zenoh_port = free_port()
    externals = {n: External(n, zenoh_port, tmp_path) for n in names}
    for e in externals.values():
        e.start()
    try:
        with running_stack(tmp_path, "--external", ",".join(names), *up_args, zenoh_port=zenoh_port) as up:
            yield up, externals
    finally:
        for e in externals.values():
            e.stop()


def state(up) -> dict:
    code, body = call("GET", f"{up.url}/api/v1/state")
    assert code == 200, body
    return body


def all_alive(up) -> bool:
    code, body = call("GET", f"{up.url}/api/v1/health")
    return code == 200 and body["all_alive"]


def walked(up, seconds: float) -> tuple[dict, dict]:
    """The state now and `seconds` later: the robot must stay up and walk on in the same run."""
    before = state(up)
    time.sleep(seconds)
    after = state(up)
    assert not after["fallen"] and after["mode"] == "walking", after
    assert after["tick"] - before["tick"] > 0.5 * seconds * 500, (before["tick"], after["tick"])
    dx = after["truth"]["com_world_m"][0] - before["truth"]["com_world_m"][0]
    assert dx > 0.3 * WALK["vx"] * seconds, f"walked {dx:.2f} m in {seconds} s"
    return before, after


def test_losing_the_mpc_or_perception_falls_back_reports_it_and_takes_it_up_again_without_a_fall(tmp_path):
    scenario = ("--scenario", "corridor", "--controller", "srb-mpc-hlip")
    with stack_with_external(tmp_path, ["mpc", "perception"], *scenario) as (up, externals):
        assert call("PUT", f"{up.url}/api/v1/command/velocity", WALK)[0] == 200
        _, walking = walked(up, 2.0)
        r = walking["recovery"]
        assert not r["mpc_lost"] and not r["walls_lost"], {k: r[k] for k in FALLBACK_KEYS}

        lost_inputs = [("mpc", "mpc_lost", "mpc_fallbacks"), ("perception", "walls_lost", "walls_fallbacks")]
        for name, lost, count in lost_inputs:
            before = state(up)["recovery"][count]
            externals[name].kill()
            wait_for(lambda lost=lost: state(up)["recovery"][lost], 5.0, f"{name} reported lost")
            _, during = walked(up, 3.0)
            assert during["recovery"][lost] and during["recovery"][count] == before + 1, during["recovery"]
            externals[name].start()
            wait_for(lambda: all_alive(up), 30.0, f"{name} alive again")
            wait_for(lambda lost=lost: not state(up)["recovery"][lost], 10.0, f"{name} taken up again")
            _, after = walked(up, 2.0)
            r = after["recovery"]
            assert not r[lost] and r[count] >= before + 1, {k: r[k] for k in FALLBACK_KEYS}
        log = up.log_path.read_text()
        assert "MPC lost: the HLIP stance law" in log and "perception lost: no wall in reach" in log, log[-3000:]


def test_a_restarted_service_is_told_the_controller_in_force_not_the_one_it_started_with(tmp_path):
    with stack_with_external(tmp_path, ["control"], "--scenario", "stand", "--controller", "srb-mpc-hlip") as (
        up,
        externals,
    ):
        assert call("PUT", f"{up.url}/api/v1/controller", {"name": "hlip"})[0] == 200
        wait_for(lambda: state(up)["controller"] == "hlip", 10.0, "hlip in force")
        # The restarted control starts with srb-mpc-hlip (its command line); the gateway tells it hlip.
        externals["control"].kill()
        externals["control"].start()
        wait_for(lambda: all_alive(up), 30.0, "control alive again")
        time.sleep(1.0)
        assert state(up)["controller"] == "hlip", state(up)
        assert "control came up: told it the controller in force, hlip" in up.log_path.read_text()


def deadline_misses(up) -> int:
    code, body = call("GET", f"{up.url}/api/v1/health")
    assert code == 200, body
    return body["deadline_misses"]


def walk_afresh(up) -> None:
    """A reset to the corridor and a walk at WALK: a run from standing, ticks from 0."""
    assert call("POST", f"{up.url}/api/v1/reset", {"scenario": "corridor"})[0] == 200
    assert call("PUT", f"{up.url}/api/v1/command/velocity", WALK)[0] == 200
    time.sleep(0.5)


def restarted_slow(up, external: External, answer_delay_us: int) -> None:
    external.kill()
    external.start(answer_delay_us)
    wait_for(lambda: all_alive(up), 30.0, f"{external.name} alive again")
    walk_afresh(up)


def test_a_slow_node_is_counted_in_deadline_misses_and_the_robot_walks_within_the_bound(tmp_path):
    scenario = ("--scenario", "corridor", "--controller", "srb-mpc-hlip")
    with stack_with_external(tmp_path, ["control", "mpc"], *scenario) as (up, externals):
        # Control 1 ms late every tick: within the bound, no miss, the robot walks.
        restarted_slow(up, externals["control"], 1000)
        misses = deadline_misses(up)
        walked(up, 4.0)
        assert deadline_misses(up) - misses < 20, "1 ms late is within the 20 ms command deadline"
        # 3 ms late: each answer takes longer than a tick, they queue up and go stale: counted.
        restarted_slow(up, externals["control"], 3000)
        misses = deadline_misses(up)
        time.sleep(3.0)
        assert deadline_misses(up) - misses > 100, "answers 3 ms late every 2 ms tick miss the deadline"
        # A slow MPC (20 ms an answer): control falls back to the HLIP law and the robot walks on.
        restarted_slow(up, externals["control"], 0)
        restarted_slow(up, externals["mpc"], 20_000)
        _, after = walked(up, 4.0)
        assert after["recovery"]["mpc_fallbacks"] >= 1 and after["recovery"]["mpc_fallback_ticks"] > 100, after
