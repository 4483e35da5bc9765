"""How the simulator's processes (the simulator, the 3D view, the liveliness check) join brace's Zenoh
network: connect to the endpoint, listen on loopback only in peer mode, no multicast scouting. Light
to import (no MuJoCo): the containers' healthcheck uses it."""

import zenoh


def zenoh_config(endpoint: str, mode: str = "peer", connect: list[str] | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", f'"{mode}"')
    conf.insert_json5("connect/endpoints", str([endpoint, *(connect or [])]).replace("'", '"'))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]' if mode == "peer" else "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf
