"""Entry point: `python -m brace_sim --robot-id ID --endpoint tcp/127.0.0.1:7447 [--config FILE]`.

The simulator connects to the launcher's endpoint, declares its queryables and liveliness token and
waits for a reset (sim/reset) that names a scenario and the timing mode.
"""

import argparse
import logging
import os
import signal
import sys
from pathlib import Path

import zenoh

from brace_sim.bus import zenoh_config
from brace_sim.config import SimConfig, load_document
from brace_sim.keys import Keys
from brace_sim.service import SimNode


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="brace_sim", description=__doc__)
    ap.add_argument("--config", type=Path, default=None, help="brace TOML config ([sim] section)")
    ap.add_argument("--robot-id", default=None)
    ap.add_argument("--endpoint", default=None, help="zenoh endpoint to connect to")
    ap.add_argument("--log-level", default=os.environ.get("BRACE_SIM_LOG", "INFO"))
    ap.add_argument(
        "--lockstep-spin-us",
        type=float,
        default=None,
        help="overrides [sim] lockstep_spin_us (brace sweep passes 0 where its trials outnumber the cores)",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    doc = {}
    try:
        if args.config is not None:
            doc = load_document(args.config)
        table = dict(doc.get("sim", {}))
        if args.lockstep_spin_us is not None:
            table["lockstep_spin_us"] = args.lockstep_spin_us
        cfg = SimConfig.from_table(table)
    except ValueError as e:
        print(f"brace_sim: config {args.config}: {e}", file=sys.stderr)
        return 2
    robot_id = args.robot_id or doc.get("robot_id", "brace")
    zcfg = doc.get("zenoh", {})
    endpoint = args.endpoint or os.environ.get("BRACE_ZENOH_ENDPOINT") or zcfg.get("endpoint", "tcp/127.0.0.1:7447")
    mode = os.environ.get("BRACE_ZENOH_MODE") or zcfg.get("mode", "peer")
    keys = Keys.for_robot(robot_id)
    session = zenoh.open(zenoh_config(endpoint, mode, zcfg.get("connect", [])))
    node = SimNode(session, keys, cfg)

    def stop(signum, frame):
        node.shutdown = True
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        node.serve()
    except KeyboardInterrupt:
        pass
    finally:
        node.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
