"""The 3D view rebuilds its scene when a new run starts (a reset, or the simulator restarted), with
the walls of the new scene, as often as runs start."""

import socket

import zenoh

from brace_sim.bus import zenoh_config
from brace_sim.keys import Keys
from brace_sim.proto import brace_pb2 as pb
from brace_sim.viewer import Viewer


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def corridor(*distances_m: float) -> pb.Scenario:
    sides = [pb.WALL_SIDE_LEFT, pb.WALL_SIDE_RIGHT]
    walls = [pb.Wall(side=sides[i % 2], distance_m=d, length_m=20.0, height_m=1.2) for i, d in enumerate(distances_m)]
    return pb.Scenario(name="corridor", walls=walls)


def test_the_view_rebuilds_its_scene_for_each_new_run_whatever_walls_it_has():
    session = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{free_port()}"))
    viewer = Viewer(session, Keys.for_robot("viewer-test"), "127.0.0.1", free_port())
    try:
        counts = []
        for scene in [pb.Scenario(), corridor(0.5, 0.5), corridor(0.4), pb.Scenario()]:
            viewer.rebuild(scene)
            counts.append(viewer.model.ngeom)
        # One wall geom each; the floor has no handle and is skipped when the scene is replaced.
        assert counts[1] == counts[0] + 2 and counts[2] == counts[0] + 1 and counts[3] == counts[0], counts
        assert sum(h is None for h in viewer._handles) >= 1, "the floor"
    finally:
        viewer.close()
        viewer.server.stop()
        session.close()
