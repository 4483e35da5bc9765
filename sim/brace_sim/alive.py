"""`python -m brace_sim.alive NAME...`: exit status 0 when every named service holds its Zenoh
liveliness token (`brace alive` for the simulator's image, which has no brace binary: the
containers' healthcheck of the simulator and the 3D view)."""

import argparse
import os
import sys

import zenoh

from brace_sim.bus import zenoh_config
from brace_sim.keys import Keys


def alive_services(session: zenoh.Session, keys: Keys, timeout_s: float) -> set[str]:
    prefix = keys.alive_prefix + "/"
    names = set()
    for reply in session.liveliness().get(keys.alive_all(), timeout=timeout_s):
        if reply.ok is not None and str(reply.ok.key_expr).startswith(prefix):
            names.add(str(reply.ok.key_expr)[len(prefix) :])
    return names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="brace_sim.alive", description=__doc__)
    ap.add_argument("names", nargs="+")
    ap.add_argument("--robot-id", default="brace")
    ap.add_argument("--endpoint", default=os.environ.get("BRACE_ZENOH_ENDPOINT", "tcp/127.0.0.1:7447"))
    ap.add_argument("--timeout", type=float, default=2.0)
    args = ap.parse_args(argv)
    try:
        # A client: a probe that joined as a peer would have every peer connect to it and exchange
        # declarations, a stall of the control loop at each healthcheck.
        session = zenoh.open(zenoh_config(args.endpoint, "client"))
    except zenoh.ZError as e:
        print(f"brace_sim.alive: cannot reach {args.endpoint}: {e}", file=sys.stderr)
        return 1
    try:
        missing = sorted(set(args.names) - alive_services(session, Keys.for_robot(args.robot_id), args.timeout))
    finally:
        session.close()
    if missing:
        print(f"brace_sim.alive: not alive: {', '.join(missing)}", file=sys.stderr)
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
