"""The simulator core: physics, motor drivers, pushes and sensors. No sockets and no clock: the Zenoh
node (service.py) drives it one control tick at a time, tests drive it directly.
"""

import itertools
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from brace_sim.config import SimConfig
from brace_sim.proto import brace_pb2 as pb
from brace_sim.world import WallSpec, build_model

NOMINAL_KEY = "nominal"
TORSO_GEOMS = ("torso_geom", "neck_geom", "head_geom")


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]), int(index[0]) + len(index))
    return index


class InvalidCommand(ValueError):
    """A joint command that the motor drivers refuse (wrong size, non-finite, negative gain)."""


@dataclass
class MotorCommand:
    """Validated motor-driver input, one entry per actuated joint."""

    tick: int
    q_des: np.ndarray
    qd_des: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray

    FIELDS = ("q_des_rad", "qd_des_rad_s", "kp_nm_per_rad", "kd_nm_s_per_rad", "tau_ff_nm")

    @staticmethod
    def from_proto(msg: "pb.JointCommand", njoints: int) -> "MotorCommand":
        fields = [getattr(msg, name) for name in MotorCommand.FIELDS]
        for name, values in zip(MotorCommand.FIELDS, fields, strict=True):
            if len(values) != njoints:
                raise InvalidCommand(f"{name}: expected {njoints} values, got {len(values)}")
        # One conversion for all five fields, by iterator: a third less time than np.array on the
        # repeated fields, on the lockstep loop's critical path every tick.
        values = itertools.chain.from_iterable(fields)
        table = np.fromiter(values, dtype=float, count=len(fields) * njoints).reshape(len(fields), njoints)
        finite = np.isfinite(table)
        if not finite.all():
            row, col = np.argwhere(~finite)[0]
            raise InvalidCommand(f"{MotorCommand.FIELDS[row]}[{col}] is not finite ({table[row, col]})")
        gains = table[2:4]
        if (gains < 0).any():
            row, col = np.argwhere(gains < 0)[0]
            raise InvalidCommand(f"{MotorCommand.FIELDS[2 + row]}[{col}] = {gains[row, col]} is negative")
        return MotorCommand(msg.header.tick, *table)


@dataclass
class ActivePush:
    push_id: str
    force_world_n: np.ndarray
    height_above_com_m: float
    start_step: int
    end_step: int  # exclusive


def scenario_walls(scenario: "pb.Scenario") -> list[WallSpec]:
    sides = {pb.WALL_SIDE_LEFT: "left", pb.WALL_SIDE_RIGHT: "right"}
    walls = []
    for w in scenario.walls:
        if w.side not in sides:
            raise ValueError(f"wall side {w.side} is not left or right")
        walls.append(WallSpec(sides[w.side], w.distance_m, w.yaw_deg, w.tilt_deg, w.length_m, w.height_m))
    return walls


class Simulator:
    """One robot in one scene. `reset` loads a scenario; `advance` runs one control tick."""

    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.scenario = pb.Scenario()

    # ------------------------------------------------------------------ setup

    def reset(self, scenario: "pb.Scenario") -> None:
        m = build_model(scenario_walls(scenario))
        d = mujoco.MjData(m)
        self.model, self.data, self.scenario = m, d, scenario
        self.decimation = self.cfg.control_decimation
        self.dt = m.opt.timestep
        self.control_dt = self.dt * self.decimation
        self.rng = np.random.default_rng(scenario.seed)
        self.njoints = m.nu
        self.act_qpos = np.array([m.jnt_qposadr[m.actuator_trnid[i, 0]] for i in range(m.nu)])
        self.act_dof = np.array([m.jnt_dofadr[m.actuator_trnid[i, 0]] for i in range(m.nu)])
        # The motor driver reads q and qd every physics step: use views when the joints are contiguous.
        self._q_index = _as_slice(self.act_qpos)
        self._qd_index = _as_slice(self.act_dof)
        self._xfrc_dirty = False
        self.torque_limit = m.actuator_ctrlrange[:, 1].copy()
        self._neg_torque_limit = -self.torque_limit
        self.joint_names = [m.joint(int(m.actuator_trnid[i, 0])).name for i in range(m.nu)]
        self.torso = m.body("torso").id
        self.step = 0
        self.pushes: list[ActivePush] = []
        self.pending_scenario_pushes = sorted(
            [(round(p.t_s / self.dt), p.push) for p in scenario.pushes], key=lambda x: x[0]
        )
        self.pushes_applied = 0
        self.applied_torque = np.zeros(m.nu)
        self.push_force_now = np.zeros(3)
        self._sensor_adr = {
            name: (m.sensor(name).adr[0], m.sensor(name).dim[0])
            for name in (
                "imu_quat",
                "imu_gyro",
                "imu_accel",
                "left_foot_touch",
                "right_foot_touch",
                "left_hand_touch",
                "right_hand_touch",
            )
        }
        self._geom_class = self._classify_geoms()
        self._lidar_site = m.site("lidar").id
        self._lidar_period_steps = max(1, round(1.0 / (self.cfg.lidar_rate_hz * self.dt)))
        n = self.cfg.lidar_beams
        self.lidar_angles = -math.pi + np.arange(n) * (2 * math.pi / n)
        self._lidar_dirs_local = np.stack([np.cos(self.lidar_angles), np.sin(self.lidar_angles), np.zeros(n)], axis=1)
        self._lidar_geomid = np.zeros(n, dtype=np.int32)
        self._lidar_dist = np.zeros(n)
        self._lidar_group = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)

        key = m.key(NOMINAL_KEY).id
        mujoco.mj_resetDataKeyframe(m, d, key)
        self.nominal_q = d.qpos[self.act_qpos].copy()
        mujoco.mj_kinematics(m, d)
        sole = min(
            d.geom_xpos[m.geom(g).id][2] - m.geom_size[m.geom(g).id][0]
            for g in ("left_toe_geom", "left_heel_geom", "right_toe_geom", "right_heel_geom")
        )
        d.qpos[2] -= sole  # soles exactly on the ground
        mujoco.mj_forward(m, d)
        mujoco.mj_subtreeVel(m, d)
        self.nominal_com_height_m = float(d.subtree_com[self.torso][2])
        self._accel_sum = self._sensor("imu_accel").copy()
        self._accel_steps = 1

    def _classify_geoms(self) -> np.ndarray:
        """Per geom: 0 other robot part, 1 torso/head, 2 left shoulder, 3 right shoulder, 4 left hand,
        5 right hand, 6 left foot, 7 right foot, 10 floor, 11 wall."""
        m = self.model
        cls = np.zeros(m.ngeom, dtype=np.int8)
        names = {
            **{g: 1 for g in TORSO_GEOMS},
            "left_shoulder_geom": 2,
            "right_shoulder_geom": 3,
            "left_hand_geom": 4,
            "right_hand_geom": 5,
            "left_toe_geom": 6,
            "left_heel_geom": 6,
            "right_toe_geom": 7,
            "right_heel_geom": 7,
            "floor": 10,
        }
        for i in range(m.ngeom):
            name = m.geom(i).name
            if name in names:
                cls[i] = names[name]
            elif name.startswith("wall_"):
                cls[i] = 11
        return cls

    # ------------------------------------------------------------------ time

    @property
    def tick(self) -> int:
        return self.step // self.decimation

    @property
    def sim_time_s(self) -> float:
        return self.step * self.dt

    def ticks_for(self, duration_s: float) -> int:
        return int(round(duration_s / self.control_dt))

    # ------------------------------------------------------------------ inputs

    def add_push(self, push: "pb.PushCommand", start_step: int | None = None) -> int:
        """Schedules a push; returns the control tick at which it starts."""
        f = push.force_world_n
        force = np.array([f.x, f.y, f.z])
        if not np.isfinite(force).all() or not math.isfinite(push.height_above_com_m):
            raise ValueError("push force and height must be finite")
        if not (0 < push.duration_s <= 5.0) or np.linalg.norm(force) > 1000.0:
            raise ValueError("push must last (0, 5] s with |F| <= 1000 N")
        start = self.step if start_step is None else start_step
        # Pushes from the network start at the next control tick boundary.
        start = -(-start // self.decimation) * self.decimation if start_step is None else start
        end = start + max(1, round(push.duration_s / self.dt))
        self.pushes.append(ActivePush(push.id, force, push.height_above_com_m, start, end))
        self.pushes_applied += 1
        return start // self.decimation

    def _apply_pushes(self) -> None:
        d = self.data
        while self.pending_scenario_pushes and self.pending_scenario_pushes[0][0] <= self.step:
            start, push = self.pending_scenario_pushes.pop(0)
            self.add_push(push, start_step=start)
        if not self.pushes and not self._xfrc_dirty:
            return
        d.xfrc_applied[self.torso] = 0.0
        self.push_force_now[:] = 0.0
        self._xfrc_dirty = False
        if not self.pushes:
            return
        self.pushes = [p for p in self.pushes if p.end_step > self.step]
        rot = d.xmat[self.torso].reshape(3, 3)
        for p in self.pushes:
            if p.start_step <= self.step:
                # Point on the torso's axis at the given height above the whole-body CoM.
                point = d.subtree_com[self.torso] + rot[:, 2] * p.height_above_com_m
                torque = np.cross(point - d.xipos[self.torso], p.force_world_n)
                d.xfrc_applied[self.torso, :3] += p.force_world_n
                d.xfrc_applied[self.torso, 3:] += torque
                self.push_force_now += p.force_world_n
                self._xfrc_dirty = True

    def advance(self, cmd: MotorCommand | None, damping_only: bool = False) -> None:
        """Runs one control tick (decimation physics steps) of the motor drivers:
        tau = kp (q_des - q) + kd (qd_des - qd) + tau_ff, clipped to the actuator limits, at every
        physics step. Without a command (or with damping_only) the drivers apply damping only."""
        m, d = self.model, self.data
        accel_steps = 0
        for _ in range(self.decimation):
            q = d.qpos[self._q_index]
            qd = d.qvel[self._qd_index]
            if cmd is None or damping_only:
                tau = -self.cfg.realtime_damping_nm_s_per_rad * qd
            else:
                tau = cmd.kp * (cmd.q_des - q) + cmd.kd * (cmd.qd_des - qd) + cmd.tau_ff
            # np.clip's wrapper costs three times these two ufuncs (the same values, NaN included).
            np.minimum(np.maximum(tau, self._neg_torque_limit, out=tau), self.torque_limit, out=tau)
            d.ctrl[:] = tau
            self.applied_torque = tau
            self._apply_pushes()
            mujoco.mj_step(m, d)
            self.step += 1
            # The accelerometer reads the state the step started from: summing it over the tick gives
            # the tick's mean acceleration, what an IMU's delta-velocity output reports. One 1 kHz sample
            # per tick would alias foot impacts (a few ms long) into a velocity bias.
            if accel_steps == 0:
                self._accel_sum[:] = 0.0
            self._accel_sum += self._sensor("imu_accel")
            accel_steps += 1
        self._accel_steps = accel_steps

    # ------------------------------------------------------------------ outputs

    def _sensor(self, name: str) -> np.ndarray:
        adr, dim = self._sensor_adr[name]
        return self.data.sensordata[adr : adr + dim]

    def sensor_frame(self, msg: "pb.SensorFrame") -> None:
        """Fills `msg` with what the robot's own sensors read now (noise from the scenario's seed)."""
        cfg, rng, d = self.cfg, self.rng, self.data
        msg.header.tick = self.tick
        msg.header.sim_time_s = self.sim_time_s
        quat = self._sensor("imu_quat").copy()
        if cfg.imu_orientation_noise_std_rad > 0:
            err = rng.normal(0.0, cfg.imu_orientation_noise_std_rad, 3)
            angle = math.sqrt(err.dot(err))  # np.linalg.norm's own arithmetic, without its wrapper
            dq = np.zeros(4)
            mujoco.mju_axisAngle2Quat(dq, err / (angle + 1e-300), angle)
            mujoco.mju_mulQuat(quat, dq, quat.copy())
        gyro = self._sensor("imu_gyro") + cfg.imu_gyro_bias_rad_s + rng.normal(0, cfg.imu_gyro_noise_std_rad_s, 3)
        acc_mean = self._accel_sum / self._accel_steps
        acc = acc_mean + cfg.imu_accel_bias_m_s2 + rng.normal(0, cfg.imu_accel_noise_std_m_s2, 3)
        o = msg.imu.orientation_world_wxyz
        o.w, o.x, o.y, o.z = quat.tolist()
        g = msg.imu.angular_velocity_body_rad_s
        g.x, g.y, g.z = gyro.tolist()
        a = msg.imu.linear_acceleration_body_m_s2
        a.x, a.y, a.z = acc.tolist()
        q = d.qpos[self.act_qpos]
        qd = d.qvel[self.act_dof]
        if cfg.joint_position_noise_std_rad > 0:
            q = q + rng.normal(0, cfg.joint_position_noise_std_rad, q.shape)
        if cfg.joint_velocity_noise_std_rad_s > 0:
            qd = qd + rng.normal(0, cfg.joint_velocity_noise_std_rad_s, qd.shape)
        j = msg.joints
        j.position_rad[:] = q.tolist()
        j.velocity_rad_s[:] = qd.tolist()
        j.applied_torque_nm[:] = self.applied_torque.tolist()
        c = msg.contacts
        c.left_foot_normal_force_n = float(self._sensor("left_foot_touch")[0])
        c.right_foot_normal_force_n = float(self._sensor("right_foot_touch")[0])
        c.left_hand_normal_force_n = float(self._sensor("left_hand_touch")[0])
        c.right_hand_normal_force_n = float(self._sensor("right_hand_touch")[0])

    def truth_contacts(self) -> dict[str, bool]:
        d = self.data
        flags = dict.fromkeys(
            (
                "torso_ground",
                "torso_wall",
                "left_shoulder_wall",
                "right_shoulder_wall",
                "left_hand_wall",
                "right_hand_wall",
                "left_foot_ground",
                "right_foot_ground",
            ),
            False,
        )
        if d.ncon == 0:
            return flags
        geoms = d.contact.geom[: d.ncon]
        a = self._geom_class[geoms[:, 0]]
        b = self._geom_class[geoms[:, 1]]
        robot = np.where(a >= 10, b, a)
        world = np.where(a >= 10, a, b)
        pairs = set(zip(robot.tolist(), world.tolist(), strict=True))
        flags["torso_ground"] = (1, 10) in pairs
        flags["torso_wall"] = (1, 11) in pairs
        flags["left_shoulder_wall"] = (2, 11) in pairs
        flags["right_shoulder_wall"] = (3, 11) in pairs
        flags["left_hand_wall"] = (4, 11) in pairs
        flags["right_hand_wall"] = (5, 11) in pairs
        flags["left_foot_ground"] = (6, 10) in pairs
        flags["right_foot_ground"] = (7, 10) in pairs
        return flags

    def truth(self, msg: "pb.GroundTruth") -> None:
        """Fills `msg` with the simulator's ground truth (evaluation only)."""
        m, d = self.model, self.data
        mujoco.mj_subtreeVel(m, d)
        msg.header.tick = self.tick
        msg.header.sim_time_s = self.sim_time_s
        p = msg.base_position_world_m
        p.x, p.y, p.z = d.qpos[0:3].tolist()
        o = msg.base_orientation_world_wxyz
        o.w, o.x, o.y, o.z = d.qpos[3:7].tolist()
        v = msg.base_linear_velocity_world_m_s
        v.x, v.y, v.z = d.qvel[0:3].tolist()
        w_world = d.xmat[self.torso].reshape(3, 3) @ d.qvel[3:6]
        w = msg.base_angular_velocity_world_rad_s
        w.x, w.y, w.z = w_world.tolist()
        c = msg.com_position_world_m
        c.x, c.y, c.z = d.subtree_com[self.torso].tolist()
        cv = msg.com_velocity_world_m_s
        cv.x, cv.y, cv.z = d.subtree_linvel[self.torso].tolist()
        for name, value in self.truth_contacts().items():
            setattr(msg.contacts, name, value)
        msg.qpos[:] = d.qpos.tolist()
        msg.qvel[:] = d.qvel.tolist()
        f = msg.push_force_world_n
        f.x, f.y, f.z = self.push_force_now.tolist()

    def lidar_due(self) -> bool:
        return self.step % self._lidar_period_steps == 0

    def lidar(self, msg: "pb.LidarScan") -> None:
        """A planar scan in the LiDAR's horizontal plane (it tilts with the torso)."""
        m, d, cfg = self.model, self.data, self.cfg
        rot = d.site_xmat[self._lidar_site].reshape(3, 3)
        dirs = (self._lidar_dirs_local @ rot.T).reshape(-1)
        n = cfg.lidar_beams
        mujoco.mj_multiRay(
            m,
            d,
            d.site_xpos[self._lidar_site],
            dirs,
            self._lidar_group,
            1,
            -1,
            self._lidar_geomid,
            self._lidar_dist,
            None,
            n,
            cfg.lidar_range_max_m,
        )
        r = self._lidar_dist.copy()
        miss = (self._lidar_geomid < 0) | (r < cfg.lidar_range_min_m) | (r > cfg.lidar_range_max_m)
        if cfg.lidar_range_noise_std_m > 0:
            r += self.rng.normal(0, cfg.lidar_range_noise_std_m, n)
        if cfg.lidar_dropout_fraction > 0:
            miss |= self.rng.random(n) < cfg.lidar_dropout_fraction
        r[miss] = math.inf
        msg.header.tick = self.tick
        msg.header.sim_time_s = self.sim_time_s
        msg.angle_min_rad = float(self.lidar_angles[0])
        msg.angle_increment_rad = 2 * math.pi / n
        msg.range_min_m = cfg.lidar_range_min_m
        msg.range_max_m = cfg.lidar_range_max_m
        msg.ranges_m[:] = r.tolist()
        s = msg.sensor_position_body_m
        s.x, s.y, s.z = m.site_pos[self._lidar_site].tolist()
