"""Scene construction: the robot MJCF plus a floor and the scenario's walls.

Wall geometry (documented in scenarios/README.md): a wall is a box 0.1 m thick whose face toward the
robot lies `distance` from the start line y = 0 (left: y > 0, right: y < 0). It runs along x from
-1 m to `length` - 1 m. `yaw_deg` turns it about z around the point (x = 0, face): positive turns the
far end (x > 0) toward the robot. `tilt_deg` leans it about its long axis around the bottom edge of the
face: positive leans its top toward the robot. Walls are world geoms in group 0 (seen by the LiDAR).
"""

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from brace_sim import MODEL_PATH

WALL_THICKNESS_M = 0.1
WALL_START_X_M = -1.0


@dataclass(frozen=True)
class WallSpec:
    side: str  # "left" | "right"
    distance_m: float
    yaw_deg: float = 0.0
    tilt_deg: float = 0.0
    length_m: float = 20.0
    height_m: float = 1.2


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _axis_angle_quat(axis, angle: float) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_axisAngle2Quat(out, np.asarray(axis, dtype=float), angle)
    return out


def wall_pose(w: WallSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre (world), orientation quaternion (w, x, y, z) and half sizes of a wall box."""
    sign = 1.0 if w.side == "left" else -1.0
    # Left wall: top toward the robot (-y) is a positive rotation about +x; far end toward the robot
    # is a negative rotation about z. The right wall mirrors both.
    q_tilt = _axis_angle_quat([1, 0, 0], sign * math.radians(w.tilt_deg))
    q_yaw = _axis_angle_quat([0, 0, 1], -sign * math.radians(w.yaw_deg))
    quat = _quat_mul(q_yaw, q_tilt)
    half = np.array([w.length_m / 2, WALL_THICKNESS_M / 2, w.height_m / 2])
    pivot = np.array([0.0, sign * w.distance_m, 0.0])
    # Centre relative to the pivot (bottom edge of the face at x = 0) in the wall's own frame.
    offset = np.array([WALL_START_X_M + w.length_m / 2, sign * WALL_THICKNESS_M / 2, w.height_m / 2])
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    centre = pivot + rot.reshape(3, 3) @ offset
    return centre, quat, half


def build_model(walls: list[WallSpec]) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_file(str(MODEL_PATH))
    world = spec.worldbody
    floor = world.add_geom()
    floor.name = "floor"
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [50, 50, 0.1]
    floor.contype, floor.conaffinity, floor.group = 2, 1, 0
    floor.rgba = [0.55, 0.6, 0.55, 1]
    for i, w in enumerate(walls):
        centre, quat, half = wall_pose(w)
        g = world.add_geom()
        g.name = f"wall_{i}_{w.side}"
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = half.tolist()
        g.pos = centre.tolist()
        g.quat = quat.tolist()
        g.contype, g.conaffinity, g.group = 2, 1, 0
        g.rgba = [0.7, 0.65, 0.6, 0.6]
    return spec.compile()
