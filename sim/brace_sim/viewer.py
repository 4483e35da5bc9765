"""The 3D view: the robot and its walls, live in the browser through viser.

`python -m brace_sim.viewer --robot-id ID --endpoint tcp/127.0.0.1:7447 [--port 8081]`

A companion of the simulator, not part of it: it builds the same MuJoCo scene (robot MJCF, floor and
the current scenario's walls, from the simulator's sim/scene queryable), takes the simulator's
ground-truth joint state from sim/truth and poses every geom by forward kinematics at `--rate-hz`.
It is a display: nothing it computes goes back to the robot. It answers viewer/info with the URL it
actually bound (viser takes the next free port when the asked one is busy) and holds the liveliness
token alive/viewer.
"""

import argparse
import json
import logging
import signal
import sys
import threading
import time

import mujoco
import numpy as np
import trimesh
import viser
import zenoh

from brace_sim import world
from brace_sim.bus import zenoh_config
from brace_sim.keys import Keys
from brace_sim.proto import brace_pb2 as pb

log = logging.getLogger("brace.viewer")


def walls_of(scenario: "pb.Scenario") -> list[world.WallSpec]:
    side = {pb.WALL_SIDE_LEFT: "left", pb.WALL_SIDE_RIGHT: "right"}
    return [
        world.WallSpec(side[w.side], w.distance_m, w.yaw_deg, w.tilt_deg, w.length_m, w.height_m)
        for w in scenario.walls
        if w.side in side
    ]


class Viewer:
    def __init__(self, session: zenoh.Session, keys: Keys, host: str, port: int):
        self.session, self.keys = session, keys
        self.server = viser.ViserServer(host=host, port=port, label="brace", verbose=False)
        self.url = f"http://{host}:{self.server.get_port()}"
        self._latest: bytes | None = None
        self._lock = threading.Lock()
        self._last_tick = -1
        self._handles: list = []
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.server.scene.add_grid("/floor", width=20.0, height=6.0, position=(9.0, 0.0, 0.0))
        self.sub = session.declare_subscriber(keys.sim_truth, self._on_truth)
        self.info = session.declare_queryable(keys.viewer_info, self._on_info)
        self.token = session.liveliness().declare_token(keys.alive("viewer"))
        self.closed = threading.Event()

    def _on_truth(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._latest = sample.payload.to_bytes()

    def _on_info(self, query: zenoh.Query) -> None:
        query.reply(self.keys.viewer_info, json.dumps({"url": self.url}).encode())

    def _scene(self) -> "pb.Scenario":
        for reply in self.session.get(self.keys.sim_scene, timeout=2.0):
            if reply.ok is not None:
                return pb.Scenario.FromString(reply.ok.payload.to_bytes())
        return pb.Scenario()

    def rebuild(self, scenario: "pb.Scenario") -> None:
        """A handle per geom of the scene, robot and walls (the floor is the grid)."""
        for h in self._handles:
            if h is not None:  # the floor and unsupported geoms have no handle
                h.remove()
        self.model = world.build_model(walls_of(scenario))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._handles = []
        for i in range(m.ngeom):
            kind, size, rgba = m.geom_type[i], m.geom_size[i], m.geom_rgba[i]
            color = tuple(int(255 * c) for c in rgba[:3])
            name = f"/scene/geom_{i}"
            if kind == mujoco.mjtGeom.mjGEOM_PLANE:
                self._handles.append(None)
                continue
            if kind == mujoco.mjtGeom.mjGEOM_BOX:
                h = self.server.scene.add_box(name, dimensions=tuple(2 * size), color=color, opacity=float(rgba[3]))
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                h = self.server.scene.add_icosphere(name, radius=float(size[0]), color=color)
            elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
                mesh = trimesh.creation.capsule(height=2 * float(size[1]), radius=float(size[0]), count=[10, 10])
                mesh.visual.vertex_colors = np.array([*color, 255], dtype=np.uint8)
                h = self.server.scene.add_mesh_trimesh(name, mesh)
            else:
                self._handles.append(None)
                continue
            self._handles.append(h)
        self._pose(np.asarray(m.qpos0))

    def _pose(self, qpos: np.ndarray) -> None:
        m, d = self.model, self.data
        n = min(len(qpos), m.nq)
        d.qpos[:n] = qpos[:n]
        mujoco.mj_kinematics(m, d)
        quat = np.zeros(4)
        with self.server.atomic():
            for i, h in enumerate(self._handles):
                if h is None:
                    continue
                mujoco.mju_mat2Quat(quat, d.geom_xmat[i])
                h.position = tuple(d.geom_xpos[i])
                h.wxyz = tuple(quat)

    def run(self, rate_hz: float) -> None:
        self.rebuild(self._scene())
        period = 1.0 / rate_hz
        while not self.closed.is_set():
            t0 = time.perf_counter()
            with self._lock:
                raw, self._latest = self._latest, None
            if raw is not None:
                truth = pb.GroundTruth.FromString(raw)
                if truth.header.tick < self._last_tick:
                    self.rebuild(self._scene())  # a new run: its walls may differ
                self._last_tick = truth.header.tick
                if len(truth.qpos):
                    self._pose(np.asarray(truth.qpos))
            self.closed.wait(max(0.0, period - (time.perf_counter() - t0)))

    def close(self) -> None:
        self.closed.set()
        self.token.undeclare()
        self.server.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="brace_sim.viewer", description=__doc__)
    ap.add_argument("--robot-id", default="brace")
    ap.add_argument("--endpoint", default="tcp/127.0.0.1:7447")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8081, help="asked port; the next free one if taken")
    ap.add_argument("--rate-hz", type=float, default=30.0)
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    session = zenoh.open(zenoh_config(args.endpoint))
    viewer = Viewer(session, Keys.for_robot(args.robot_id), args.host, args.port)
    log.info("3D view on %s", viewer.url)
    print(f"brace viewer: {viewer.url}", file=sys.stderr, flush=True)
    signal.signal(signal.SIGTERM, lambda *_: viewer.closed.set())
    try:
        viewer.run(args.rate_hz)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
