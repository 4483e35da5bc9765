"""Faults for the stack in containers (`./scripts/containers.sh faults`, and its test): while the robot
walks, each container's process in turn is killed (SIGKILL from the host, as a crash would end it),
and the figures are measured: how long until Docker has restarted it and the gateway reports every
service alive again, how many restarts Docker counted, and whether a REST reset then walks again.
The robot must walk on while the MPC or perception is down (control falls back), and walk again by
itself after the simulator's restart (the gateway restores the scene and the velocity); losing the
estimator, stepping or control may end the walk. Exit status 1 when the stack does not
come back to all alive by itself or a reset does not walk again. Standard library only: it runs on
the host's python3.

Usage: container_faults.py URL DOCKER PROJECT [--json]
"""

import json
import subprocess
import sys
import time
import urllib.error
import urllib.request

# Graph order after the router; the gateway last (its own health endpoint goes with it).
NODES = ["router", "sim", "estimator", "stepping", "mpc", "perception", "control", "viewer", "gateway"]
BACK_WITHIN_S = 60.0
# Losing these must not drop the robot: control falls back (the HLIP law; no walls, no hand).
STAY_UP = {"mpc", "perception"}
# The Docker client and the compose project (from the command line).
DOCKER, PROJECT = "docker", "brace"
WALK = {"vx": 0.3, "vy": 0.0, "wz": 0.0}


def api(url: str, method: str = "GET", body: dict | None = None, timeout: float = 5.0) -> dict | None:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"content-type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return json.loads(r.read())
    except (urllib.error.URLError, OSError, ValueError):
        return None


def docker(*args: str) -> str:
    return subprocess.run([DOCKER, *args], capture_output=True, text=True, check=True).stdout.strip()


def container(node: str) -> str:
    return docker(
        "ps",
        "-q",
        "--filter",
        f"label=com.docker.compose.project={PROJECT}",
        "--filter",
        f"label=com.docker.compose.service={node}",
    )


def restarts(node: str) -> int:
    return int(docker("inspect", "-f", "{{.RestartCount}}", container(node)) or 0)


def all_alive(base: str) -> bool:
    h = api(f"{base}/health", timeout=2.0)
    return bool(h and h.get("all_alive"))


def ticking(base: str, within_s: float = 10.0) -> bool:
    """Whether the gateway sees the simulator's ticks advance (a fresh run, not a stale state)."""
    deadline = time.monotonic() + within_s
    first = None
    while time.monotonic() < deadline:
        tick = (api(f"{base}/state", timeout=2.0) or {}).get("tick")
        if tick is not None and first is not None and tick > first:
            return True
        first = tick if first is None else first
        time.sleep(0.2)
    return False


def walk(base: str) -> bool:
    """A REST reset to the corridor and a walk at 0.3 m/s (retried while the stack comes back)."""
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        if api(f"{base}/reset", "POST", {"scenario": "corridor", "controller": "srb-mpc-hlip"}, timeout=10.0):
            return api(f"{base}/command/velocity", "PUT", WALK) is not None and ticking(base)
        time.sleep(0.5)
    return False


def walking(base: str, seconds: float) -> tuple[bool, float]:
    """Whether the robot walks on in the same run for `seconds` from now, without a fall, and how far
    it went, m: the ticks must advance by at least half the wall time (a restarted simulator waits
    idle, a reset starts again at tick 0)."""
    start = api(f"{base}/state")
    time.sleep(seconds)
    end = api(f"{base}/state")
    if not (start and end and start.get("truth") and end.get("truth")):
        return False, 0.0
    dx = end["truth"]["com_world_m"][0] - start["truth"]["com_world_m"][0]
    same_run = end["tick"] - start["tick"] >= 0.5 * seconds * 500
    return same_run and end["mode"] == "walking" and not end["fallen"] and dx > 0.1, dx


def stayed_up(start: dict | None, end: dict | None, seconds: float) -> bool:
    """Whether the robot walked on without a fall from `start` to `end` (`seconds` apart), in the
    same run."""
    if not (start and end and start.get("tick") is not None and end.get("tick") is not None):
        return False
    same_run = end["tick"] - start["tick"] >= 0.5 * seconds * 500
    return same_run and not end["fallen"] and end["mode"] == "walking"


def fault(base: str, node: str) -> dict:
    before = restarts(node)
    pid = docker("inspect", "-f", "{{.State.Pid}}", container(node))
    start = api(f"{base}/state")
    killed = time.monotonic()
    subprocess.run(["kill", "-9", pid], check=True)
    # Down first (the gateway needs a moment to see a token go), then back.
    deadline = killed + BACK_WITHIN_S
    seen_down = False
    while time.monotonic() < deadline:
        alive = all_alive(base)
        seen_down |= not alive
        if alive and (seen_down or time.monotonic() - killed > 3.0):
            break
        time.sleep(0.2)
    back_s = time.monotonic() - killed
    back = all_alive(base)
    row = {
        "node": node,
        "back_to_all_alive_s": round(back_s, 2) if back else None,
        "docker_restarts": restarts(node) - before,
    }
    if node in STAY_UP:
        end = api(f"{base}/state")
        row["stayed_up"] = stayed_up(start, end, time.monotonic() - killed)
        recovery = (end or {}).get("recovery") or {}
        row["fallbacks"] = {k: v for k, v in recovery.items() if "fallback" in k}
    if node == "sim" and back:
        # The gateway resets a simulator that comes back idle to the scene in force and sends the
        # velocity again: the robot walks again with no request.
        deadline = time.monotonic() + 10.0
        ok = False
        while not ok and time.monotonic() < deadline:
            ok, _ = walking(base, 2.0)
        row["walks_again_by_itself"] = ok
    if back:
        # A client reconnects on its own schedule after the router comes back: a few tries.
        for _ in range(3):
            ok, dx = walking(base, 3.0) if walk(base) else (False, 0.0)
            if ok:
                break
        row["walks_after_reset"], row["walked_after_reset_m"] = ok, round(dx, 2)
    return row


def main() -> int:
    global DOCKER, PROJECT
    url, DOCKER, PROJECT = sys.argv[1:4]
    as_json = "--json" in sys.argv
    base = url.rstrip("/")
    walk(base)
    time.sleep(2.0)
    rows, failed = [], []
    for node in NODES:
        deadline = time.monotonic() + BACK_WITHIN_S
        while not all_alive(base) and time.monotonic() < deadline:
            time.sleep(0.5)
        if not all_alive(base):
            failed.append(f"not all alive before killing {node}")
            break
        row = fault(base, node)
        rows.append(row)
        print(f"[faults] {json.dumps(row)}", file=sys.stderr)
        if row["back_to_all_alive_s"] is None:
            failed.append(f"{node}: not all alive {BACK_WITHIN_S:.0f} s after the kill")
        elif row.get("stayed_up") is False:
            failed.append(f"{node}: the robot did not walk on while {node} was down")
        elif row.get("walks_again_by_itself") is False:
            failed.append(f"{node}: the robot did not walk again by itself after the restart")
        elif row.get("walks_after_reset") is False:
            failed.append(f"{node}: a reset after the kill did not walk again")
    if as_json:
        print(json.dumps({"faults": rows, "failed": failed}, indent=2))
    for f in failed:
        print(f"[faults] FAILED: {f}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
