"""The simulator core without any transport: motor drivers, input checks, pushes, walls, sensors."""

import dataclasses
import json
import math
import subprocess

import numpy as np
import pytest
from conftest import brace_env

from brace_sim.config import SimConfig, load_document
from brace_sim.core import InvalidCommand, MotorCommand, Simulator
from brace_sim.proto import brace_pb2 as pb
from brace_sim.world import WallSpec, wall_pose

GAINS_KP = np.array([800, 800, 800, 900, 250] * 2 + [60, 60, 30, 40] * 2, dtype=float)
GAINS_KD = np.array([8, 8, 8, 8, 2] * 2 + [1, 1, 0.5, 0.8] * 2, dtype=float)


def make_sim(**scenario) -> Simulator:
    sim = Simulator(SimConfig())
    sim.reset(pb.Scenario(name="t", duration_s=5.0, seed=3, **scenario))
    return sim


def hold(sim: Simulator) -> MotorCommand:
    n = sim.njoints
    return MotorCommand(0, sim.nominal_q.copy(), np.zeros(n), GAINS_KP, GAINS_KD, np.zeros(n))


def joint_command(n: int, **override) -> pb.JointCommand:
    fields = dict(
        q_des_rad=[0.0] * n,
        qd_des_rad_s=[0.0] * n,
        kp_nm_per_rad=[1.0] * n,
        kd_nm_s_per_rad=[0.1] * n,
        tau_ff_nm=[0.0] * n,
    )
    fields.update(override)
    return pb.JointCommand(**fields)


def test_model_proportions():
    sim = make_sim()
    m = sim.model
    assert abs(m.body_subtreemass[1] - 20.0) <= 0.5
    assert abs(sim.nominal_com_height_m - 0.70) <= 0.02
    assert m.nu == 18 and sim.njoints == 18
    assert m.opt.timestep == 0.001
    head = m.geom("head_geom")
    top = sim.data.geom_xpos[head.id][2] + m.geom_size[head.id][0]
    assert top >= sim.nominal_com_height_m + 0.5, "every push height of the paper must land on the body"


def test_motor_command_rejects_wrong_sizes_nan_and_negative_gains():
    assert MotorCommand.from_proto(joint_command(18), 18).q_des.shape == (18,)
    with pytest.raises(InvalidCommand, match="q_des_rad: expected 18 values, got 17"):
        MotorCommand.from_proto(joint_command(17), 18)
    with pytest.raises(InvalidCommand, match=r"tau_ff_nm\[4\] is not finite"):
        MotorCommand.from_proto(joint_command(18, tau_ff_nm=[0.0] * 4 + [math.nan] + [0.0] * 13), 18)
    with pytest.raises(InvalidCommand, match="negative"):
        MotorCommand.from_proto(joint_command(18, kp_nm_per_rad=[-1.0] * 18), 18)


def test_motor_driver_applies_pd_clipped_to_limits():
    sim = make_sim()
    n = sim.njoints
    cmd = MotorCommand(0, sim.nominal_q + 10.0, np.zeros(n), np.full(n, 1000.0), np.zeros(n), np.zeros(n))
    sim.advance(cmd)
    np.testing.assert_allclose(sim.applied_torque, sim.torque_limit)


def test_pd_stance_holds_and_a_15n_push_shows_in_the_velocity():
    sim = make_sim()
    cmd = hold(sim)
    for _ in range(500):
        sim.advance(cmd)
    vy_before = sim.data.subtree_linvel[sim.torso][1]
    push = pb.PushCommand(id="p", height_above_com_m=0.0, duration_s=0.2)
    push.force_world_n.y = 15.0
    start_tick = sim.add_push(push)
    assert start_tick == sim.tick
    peak = 0.0
    for _ in range(300):
        sim.advance(cmd)
        import mujoco

        mujoco.mj_subtreeVel(sim.model, sim.data)
        peak = max(peak, sim.data.subtree_linvel[sim.torso][1])
    assert abs(vy_before) < 0.01
    assert peak > 0.03, f"15 N for 0.2 s on 20 kg should move the CoM sideways (peak {peak})"
    truth = pb.GroundTruth()
    sim.truth(truth)
    assert truth.base_position_world_m.z > 0.8 and not truth.contacts.torso_ground


def test_push_limits_are_enforced():
    sim = make_sim()
    push = pb.PushCommand(id="p", duration_s=0.2)
    push.force_world_n.x = math.nan
    with pytest.raises(ValueError):
        sim.add_push(push)


def test_walls_turn_and_lean_as_documented():
    # Left wall, tilted 5 deg: its face's top leans toward the robot (smaller y).
    centre, quat, half = wall_pose(WallSpec("left", 0.5, tilt_deg=5.0, length_m=20.0, height_m=1.2))
    import mujoco

    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    rot = rot.reshape(3, 3)
    face_normal = rot @ np.array([0, -1.0, 0])
    assert face_normal[2] < 0, "a wall leaning over the robot faces slightly down"
    bottom_face = centre + rot @ np.array([0, -half[1], -half[2]])
    top_face = centre + rot @ np.array([0, -half[1], half[2]])
    assert abs(bottom_face[1] - 0.5) < 1e-9
    assert top_face[1] < 0.5 - 1.2 * math.sin(math.radians(5)) + 1e-6
    # Right wall, yawed 10 deg: the far end comes toward the robot (larger y, i.e. closer to 0).
    centre, quat, half = wall_pose(WallSpec("right", 0.5, yaw_deg=10.0))
    mujoco.mju_quat2Mat(rot := np.zeros(9), quat)
    far_face = centre + rot.reshape(3, 3) @ np.array([half[0], half[1], 0])
    assert far_face[1] > -0.5


def test_lidar_sees_the_corridor_walls_at_their_distance():
    walls = [
        pb.Wall(side=pb.WALL_SIDE_LEFT, distance_m=0.5, length_m=20, height_m=1.2),
        pb.Wall(side=pb.WALL_SIDE_RIGHT, distance_m=0.6, length_m=20, height_m=1.2),
    ]
    sim = Simulator(SimConfig(lidar_range_noise_std_m=0.0))
    sim.reset(pb.Scenario(name="c", duration_s=1, seed=1, walls=walls))
    scan = pb.LidarScan()
    sim.lidar(scan)
    ranges = np.array(scan.ranges_m)
    angles = scan.angle_min_rad + np.arange(len(ranges)) * scan.angle_increment_rad
    left = ranges[np.argmin(np.abs(angles - math.pi / 2))]
    right = ranges[np.argmin(np.abs(angles + math.pi / 2))]
    lidar_y = sim.data.site_xpos[sim.model.site("lidar").id][1]
    assert abs(left - (0.5 - lidar_y)) < 1e-6
    assert abs(right - (0.6 + lidar_y)) < 1e-6
    assert len(ranges) == 360


def test_sensor_noise_is_seeded():
    a, b = make_sim(), make_sim()
    fa, fb = pb.SensorFrame(), pb.SensorFrame()
    a.sensor_frame(fa)
    b.sensor_frame(fb)
    assert fa.SerializeToString() == fb.SerializeToString()
    assert fa.imu.angular_velocity_body_rad_s.x != 0.0  # noise is on by default


def test_config_refuses_unknown_keys_and_bad_values():
    with pytest.raises(ValueError, match="unknown key"):
        SimConfig.from_table({"lidar_rate": 10})
    with pytest.raises(ValueError, match="control_decimation"):
        SimConfig.from_table({"control_decimation": 3})


def test_the_simulators_defaults_are_the_services_declared_ones(brace_bin):
    """The simulator's [sim] keys, their types and defaults are those the services declare
    (services/core/src/config, printed by `brace config --defaults`): one source for both."""
    out = subprocess.run(
        [str(brace_bin), "config", "--defaults", "--json"], env=brace_env(), capture_output=True, text=True, check=True
    )
    declared = json.loads(out.stdout)["sim"]
    ours = dataclasses.asdict(SimConfig())
    assert ours == declared
    assert {k: type(v) for k, v in ours.items()} == {k: type(v) for k, v in declared.items()}, "int and float kept"


def test_a_config_extends_its_base_key_by_key_as_the_services_read_it(tmp_path):
    (tmp_path / "base.toml").write_text('robot_id = "a"\n[sim]\nlidar_rate_hz = 10.0\nlidar_beams = 90\n')
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "over.toml").write_text('extends = "../base.toml"\n[sim]\nlidar_beams = 180\n')
    doc = load_document(tmp_path / "sub" / "over.toml")
    assert doc == {"robot_id": "a", "sim": {"lidar_rate_hz": 10.0, "lidar_beams": 180}}
    assert SimConfig.load(tmp_path / "sub" / "over.toml").lidar_beams == 180
    (tmp_path / "loop.toml").write_text('extends = "loop.toml"\n')
    with pytest.raises(ValueError, match="a loop"):
        load_document(tmp_path / "loop.toml")


def test_accelerometer_reports_the_ticks_mean_acceleration_through_foot_impacts():
    """Dropped 3 cm onto its feet, the robot's IMU reading times the tick must equal the IMU point's
    change of velocity over that tick (a delta-velocity IMU), impacts included: a single sample per
    tick would alias the impacts, which last a few physics steps."""
    import mujoco

    sim = make_sim()
    sim.cfg.imu_accel_noise_std_m_s2 = 0.0
    sim.data.qpos[2] += 0.03
    mujoco.mj_forward(sim.model, sim.data)
    site = sim.model.site("imu").id
    gravity = sim.model.opt.gravity

    def imu_velocity_world() -> np.ndarray:
        # After mj_step, cvel still describes the state the step started from: bring it up to date.
        # (This also overwrites sensordata, so the frame is read before.)
        mujoco.mj_forward(sim.model, sim.data)
        v = np.zeros(6)
        mujoco.mj_objectVelocity(sim.model, sim.data, mujoco.mjtObj.mjOBJ_SITE, site, v, 0)
        return v[3:].copy()

    worst, biggest = 0.0, 0.0
    v0 = imu_velocity_world()
    for _ in range(60):
        rot = sim.data.site_xmat[site].reshape(3, 3).copy()
        sim.advance(hold(sim))
        measured = pb.SensorFrame()
        sim.sensor_frame(measured)
        v1 = imu_velocity_world()
        a = measured.imu.linear_acceleration_body_m_s2
        accel_world = rot @ np.array([a.x, a.y, a.z]) + gravity
        actual = (v1 - v0) / sim.control_dt
        v0 = v1
        biggest = max(biggest, float(np.linalg.norm(actual)))
        worst = max(worst, float(np.linalg.norm(accel_world - actual)))
    assert biggest > 20.0, "the drop must produce a hard impact"
    assert worst <= 0.02 * biggest
