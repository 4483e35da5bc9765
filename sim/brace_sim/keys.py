"""The key-expression catalogue, read from proto/keys.toml (the same file the Rust services read)."""

import tomllib
from dataclasses import dataclass

from brace_sim import REPO_ROOT

CATALOGUE_PATH = REPO_ROOT / "proto" / "keys.toml"


@dataclass(frozen=True)
class Keys:
    robot_id: str
    sim_sensors: str
    sim_lidar: str
    sim_truth: str
    sim_status: str
    sim_reset: str
    sim_push: str
    sim_scene: str
    viewer_info: str
    sim_control: str
    estimator_state: str
    step_plan: str
    mpc_solution: str
    perception_walls: str
    joint_cmd: str
    control_recovery: str
    control_gait: str
    cmd_push: str
    cmd_velocity: str
    cmd_gait: str
    cmd_controller: str
    gateway_telemetry: str
    alive_prefix: str

    @staticmethod
    def for_robot(robot_id: str) -> "Keys":
        if not robot_id or any(c in robot_id for c in "/*$?#"):
            raise ValueError(f"robot id {robot_id!r} must be a non-empty key chunk without / * $ ? #")
        with open(CATALOGUE_PATH, "rb") as f:
            cat = tomllib.load(f)
        full = {name: f"brace/{robot_id}/{entry['key']}" for name, entry in cat.items()}
        return Keys(
            robot_id=robot_id,
            sim_sensors=full["sim_sensors"],
            sim_lidar=full["sim_lidar"],
            sim_truth=full["sim_truth"],
            sim_status=full["sim_status"],
            sim_reset=full["sim_reset"],
            sim_push=full["sim_push"],
            sim_scene=full["sim_scene"],
            viewer_info=full["viewer_info"],
            sim_control=full["sim_control"],
            estimator_state=full["estimator_state"],
            step_plan=full["step_plan"],
            mpc_solution=full["mpc_solution"],
            perception_walls=full["perception_walls"],
            joint_cmd=full["joint_cmd"],
            control_recovery=full["control_recovery"],
            control_gait=full["control_gait"],
            cmd_push=full["cmd_push"],
            cmd_velocity=full["cmd_velocity"],
            cmd_gait=full["cmd_gait"],
            cmd_controller=full["cmd_controller"],
            gateway_telemetry=full["gateway_telemetry"],
            alive_prefix=full["alive"],
        )

    def alive(self, service: str) -> str:
        return f"{self.alive_prefix}/{service}"

    def alive_all(self) -> str:
        return f"{self.alive_prefix}/*"
