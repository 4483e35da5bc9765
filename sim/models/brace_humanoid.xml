<!--
  brace humanoid: the one source of truth for the robot (masses, inertias, joint axes, ranges,
  torque limits). The MuJoCo simulator loads it; the Rust kinematics (services/core/src/model.rs)
  parse it. Written for brace with the proportions of the paper's robot (REFERENCE.md section 2),
  scaled to 20 kg: torso + head 11 kg, each leg 3.0 kg, each arm 1.5 kg.

  Frames: world z up, x forward (walking direction), y left. In the zero configuration every body
  frame is aligned with the world, so joint axes are given in world-aligned coordinates.

  Rules the Rust parser relies on (it refuses a file that breaks them): bodies carry `pos` and no
  rotation; every body has an explicit <inertial> with pos, mass and diaginertia; joints are one
  freejoint on the torso and hinges with explicit `axis` and `range`, anchored at the body origin.

  Contacts: robot geoms are contype 1 / conaffinity 2 and the scene's floor and walls are contype 2 /
  conaffinity 1, so the robot never collides with itself and every robot geom can touch the world.
  Robot collision geoms are in geom group 1 (the LiDAR ignores that group); the scene is group 0.
-->
<mujoco model="brace_humanoid">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" solver="Newton" iterations="50" gravity="0 0 -9.81"/>

  <default>
    <joint damping="0.1" frictionloss="0.3" armature="0.01"/>
    <geom contype="1" conaffinity="2" group="1" condim="3" friction="1.0 0.005 0.0001" rgba="0.75 0.78 0.82 1"/>
    <site group="3" rgba="1 0.3 0.3 0.3"/>
  </default>

  <worldbody>
    <body name="torso" pos="0 0 1.0">
      <freejoint name="root"/>
      <inertial pos="0.04 0 -0.16" mass="11.0" diaginertia="0.30 0.27 0.13"/>
      <geom name="torso_geom" type="box" pos="0 0 -0.14" size="0.10 0.13 0.22"/>
      <geom name="neck_geom" type="capsule" fromto="0 0 0.06 0 0 0.10" size="0.04"/>
      <geom name="head_geom" type="sphere" pos="0 0 0.17" size="0.09" rgba="0.3 0.35 0.45 1"/>
      <site name="imu" pos="0 0 -0.14" size="0.01"/>
      <site name="lidar" pos="0.06 0 -0.10" size="0.015"/>

      <!-- left leg (y > 0) -->
      <body name="left_hip_yaw_link" pos="0 0.09 -0.33">
        <joint name="left_hip_yaw" axis="0 0 1" range="-1.0 1.0"/>
        <inertial pos="0 0 -0.02" mass="0.5" diaginertia="0.0006 0.0006 0.0005"/>
        <body name="left_hip_roll_link" pos="0 0 -0.04">
          <joint name="left_hip_roll" axis="1 0 0" range="-1.0 1.0"/>
          <inertial pos="0 0 -0.02" mass="0.6" diaginertia="0.0008 0.0008 0.0006"/>
          <body name="left_thigh" pos="0 0 -0.04">
            <joint name="left_hip_pitch" axis="0 1 0" range="-1.5 0.5"/>
            <inertial pos="0 0 -0.11" mass="1.2" diaginertia="0.0085 0.0085 0.0012"/>
            <geom name="left_thigh_geom" type="capsule" fromto="0 0 -0.03 0 0 -0.245" size="0.035"/>
            <body name="left_shin" pos="0 0 -0.275">
              <joint name="left_knee" axis="0 1 0" range="0.0 2.0"/>
              <inertial pos="0 0 -0.12" mass="0.5" diaginertia="0.0035 0.0035 0.0004"/>
              <geom name="left_shin_geom" type="capsule" fromto="0 0 -0.03 0 0 -0.24" size="0.03"/>
              <body name="left_foot" pos="0 0 -0.275">
                <joint name="left_ankle" axis="0 1 0" range="-1.0 1.0"/>
                <inertial pos="0.03 0 -0.025" mass="0.2" diaginertia="0.0001 0.0004 0.0004"/>
                <geom name="left_toe_geom" type="sphere" pos="0.088 0 -0.018" size="0.02"/>
                <geom name="left_heel_geom" type="sphere" pos="-0.02 0 -0.018" size="0.02"/>
                <site name="left_foot" pos="0.034 0 -0.038" size="0.01"/>
                <site name="left_foot_touch" type="box" pos="0.034 0 -0.018" size="0.08 0.03 0.03"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- right leg (y < 0) -->
      <body name="right_hip_yaw_link" pos="0 -0.09 -0.33">
        <joint name="right_hip_yaw" axis="0 0 1" range="-1.0 1.0"/>
        <inertial pos="0 0 -0.02" mass="0.5" diaginertia="0.0006 0.0006 0.0005"/>
        <body name="right_hip_roll_link" pos="0 0 -0.04">
          <joint name="right_hip_roll" axis="1 0 0" range="-1.0 1.0"/>
          <inertial pos="0 0 -0.02" mass="0.6" diaginertia="0.0008 0.0008 0.0006"/>
          <body name="right_thigh" pos="0 0 -0.04">
            <joint name="right_hip_pitch" axis="0 1 0" range="-1.5 0.5"/>
            <inertial pos="0 0 -0.11" mass="1.2" diaginertia="0.0085 0.0085 0.0012"/>
            <geom name="right_thigh_geom" type="capsule" fromto="0 0 -0.03 0 0 -0.245" size="0.035"/>
            <body name="right_shin" pos="0 0 -0.275">
              <joint name="right_knee" axis="0 1 0" range="0.0 2.0"/>
              <inertial pos="0 0 -0.12" mass="0.5" diaginertia="0.0035 0.0035 0.0004"/>
              <geom name="right_shin_geom" type="capsule" fromto="0 0 -0.03 0 0 -0.24" size="0.03"/>
              <body name="right_foot" pos="0 0 -0.275">
                <joint name="right_ankle" axis="0 1 0" range="-1.0 1.0"/>
                <inertial pos="0.03 0 -0.025" mass="0.2" diaginertia="0.0001 0.0004 0.0004"/>
                <geom name="right_toe_geom" type="sphere" pos="0.088 0 -0.018" size="0.02"/>
                <geom name="right_heel_geom" type="sphere" pos="-0.02 0 -0.018" size="0.02"/>
                <site name="right_foot" pos="0.034 0 -0.038" size="0.01"/>
                <site name="right_foot_touch" type="box" pos="0.034 0 -0.018" size="0.08 0.03 0.03"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- left arm -->
      <body name="left_shoulder_pitch_link" pos="0 0.16 0">
        <joint name="left_shoulder_pitch" axis="0 1 0" range="-3.0 3.0"/>
        <inertial pos="0 0.03 0" mass="0.3" diaginertia="0.0003 0.0003 0.0003"/>
        <body name="left_shoulder_roll_link" pos="0 0.06 0">
          <joint name="left_shoulder_roll" axis="1 0 0" range="-0.5 2.6"/>
          <inertial pos="0 0 -0.02" mass="0.3" diaginertia="0.0003 0.0003 0.0003"/>
          <geom name="left_shoulder_geom" type="sphere" size="0.05"/>
          <site name="left_shoulder" size="0.01"/>
          <body name="left_upper_arm" pos="0 0 0">
            <joint name="left_shoulder_yaw" axis="0 0 1" range="-1.6 1.6"/>
            <inertial pos="0 0 -0.10" mass="0.5" diaginertia="0.0024 0.0024 0.0003"/>
            <geom name="left_upper_arm_geom" type="capsule" fromto="0 0 -0.05 0 0 -0.21" size="0.03"/>
            <body name="left_forearm" pos="0 0 -0.23">
              <joint name="left_elbow" axis="0 1 0" range="-2.5 0.1"/>
              <inertial pos="0 0 -0.12" mass="0.4" diaginertia="0.0022 0.0022 0.0002"/>
              <geom name="left_forearm_geom" type="capsule" fromto="0 0 -0.03 0 0 -0.20" size="0.025"/>
              <geom name="left_hand_geom" type="sphere" pos="0 0 -0.25" size="0.03" rgba="0.9 0.6 0.2 1"/>
              <site name="left_hand" pos="0 0 -0.25" size="0.01"/>
              <site name="left_hand_touch" type="sphere" pos="0 0 -0.25" size="0.04"/>
            </body>
          </body>
        </body>
      </body>

      <!-- right arm -->
      <body name="right_shoulder_pitch_link" pos="0 -0.16 0">
        <joint name="right_shoulder_pitch" axis="0 1 0" range="-3.0 3.0"/>
        <inertial pos="0 -0.03 0" mass="0.3" diaginertia="0.0003 0.0003 0.0003"/>
        <body name="right_shoulder_roll_link" pos="0 -0.06 0">
          <joint name="right_shoulder_roll" axis="1 0 0" range="-2.6 0.5"/>
          <inertial pos="0 0 -0.02" mass="0.3" diaginertia="0.0003 0.0003 0.0003"/>
          <geom name="right_shoulder_geom" type="sphere" size="0.05"/>
          <site name="right_shoulder" size="0.01"/>
          <body name="right_upper_arm" pos="0 0 0">
            <joint name="right_shoulder_yaw" axis="0 0 1" range="-1.6 1.6"/>
            <inertial pos="0 0 -0.10" mass="0.5" diaginertia="0.0024 0.0024 0.0003"/>
            <geom name="right_upper_arm_geom" type="capsule" fromto="0 0 -0.05 0 0 -0.21" size="0.03"/>
            <body name="right_forearm" pos="0 0 -0.23">
              <joint name="right_elbow" axis="0 1 0" range="-2.5 0.1"/>
              <inertial pos="0 0 -0.12" mass="0.4" diaginertia="0.0022 0.0022 0.0002"/>
              <geom name="right_forearm_geom" type="capsule" fromto="0 0 -0.03 0 0 -0.20" size="0.025"/>
              <geom name="right_hand_geom" type="sphere" pos="0 0 -0.25" size="0.03" rgba="0.9 0.6 0.2 1"/>
              <site name="right_hand" pos="0 0 -0.25" size="0.01"/>
              <site name="right_hand_touch" type="sphere" pos="0 0 -0.25" size="0.04"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- Torque motors; ctrlrange is the torque limit in N*m (REFERENCE.md section 2). The simulator's
       motor driver clips tau = kp (q_des - q) + kd (qd_des - qd) + tau_ff to it. Order = joint order. -->
  <actuator>
    <motor name="left_hip_yaw" joint="left_hip_yaw" ctrlrange="-35 35"/>
    <motor name="left_hip_roll" joint="left_hip_roll" ctrlrange="-70 70"/>
    <motor name="left_hip_pitch" joint="left_hip_pitch" ctrlrange="-35 35"/>
    <motor name="left_knee" joint="left_knee" ctrlrange="-70 70"/>
    <motor name="left_ankle" joint="left_ankle" ctrlrange="-35 35"/>
    <motor name="right_hip_yaw" joint="right_hip_yaw" ctrlrange="-35 35"/>
    <motor name="right_hip_roll" joint="right_hip_roll" ctrlrange="-70 70"/>
    <motor name="right_hip_pitch" joint="right_hip_pitch" ctrlrange="-35 35"/>
    <motor name="right_knee" joint="right_knee" ctrlrange="-70 70"/>
    <motor name="right_ankle" joint="right_ankle" ctrlrange="-35 35"/>
    <motor name="left_shoulder_pitch" joint="left_shoulder_pitch" ctrlrange="-35 35"/>
    <motor name="left_shoulder_roll" joint="left_shoulder_roll" ctrlrange="-12 12"/>
    <motor name="left_shoulder_yaw" joint="left_shoulder_yaw" ctrlrange="-12 12"/>
    <motor name="left_elbow" joint="left_elbow" ctrlrange="-24 24"/>
    <motor name="right_shoulder_pitch" joint="right_shoulder_pitch" ctrlrange="-35 35"/>
    <motor name="right_shoulder_roll" joint="right_shoulder_roll" ctrlrange="-12 12"/>
    <motor name="right_shoulder_yaw" joint="right_shoulder_yaw" ctrlrange="-12 12"/>
    <motor name="right_elbow" joint="right_elbow" ctrlrange="-24 24"/>
  </actuator>

  <sensor>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_accel" site="imu"/>
    <touch name="left_foot_touch" site="left_foot_touch"/>
    <touch name="right_foot_touch" site="right_foot_touch"/>
    <touch name="left_hand_touch" site="left_hand_touch"/>
    <touch name="right_hand_touch" site="right_hand_touch"/>
  </sensor>

  <!-- The nominal stance (knees bent) that `stand` holds; the simulator lowers the base so the
       soles touch the ground. Joint order as the actuators. -->
  <keyframe>
    <key name="nominal" qpos="0 0 1.0 1 0 0 0
      0 0 -0.35 0.7 -0.35
      0 0 -0.35 0.7 -0.35
      0 0.15 0 -0.3
      0 -0.15 0 -0.3"/>
  </keyframe>
</mujoco>
