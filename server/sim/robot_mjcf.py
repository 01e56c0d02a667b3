"""Procedural MJCF of one bimanual mobile manipulator (our own model, no downloaded assets).

Visual geoms are boxes, cylinders and spheres, not capsules: a capsule becomes ~4,000 triangles
in the browser view and software-WebGL browsers draw the whole scene several times slower.

A holonomic base (planar slide x, slide y, hinge yaw, driven by velocity actuators), a torso,
two 6-joint arms (joint names and limits from protocol.layout) and two parallel grippers, each
with a wrist camera. 17 actuators in the order of the 17-dim action.
"""

from __future__ import annotations

from dataclasses import dataclass

from server.protocol.layout import ARM_JOINT_LIMITS, ARM_JOINTS

# Link geometry [m]. The arm reaches ~0.75 m forward of the base centre at table height.
BASE_HALF = (0.26, 0.24, 0.10)
BASE_Z = 0.12
TORSO_HALF = (0.09, 0.16, 0.36)
ARM_MOUNT = (0.10, 0.22, 0.95)  # (forward, +-lateral, height) of each arm's waist joint
UPPER_ARM = 0.30
FOREARM = 0.28
WRIST = 0.07
GRIPPER_TIP = 0.11  # from wrist_rotate joint to the grip site between the fingertips
FINGER_OPEN = 0.035  # finger travel from closed to open [m]

# Actuator gains. Arms are gravity-compensated position servos; the base tracks velocity.
ARM_KP = 400.0
ARM_DAMPING = 8.0
ARM_FORCE = 120.0
BASE_KV = 4000.0
GRIPPER_KP = 300.0


@dataclass(frozen=True)
class RobotColors:
    body: str
    accent: str


ROBOT_COLORS = {
    "A": RobotColors(body="0.20 0.42 0.78 1", accent="0.85 0.88 0.92 1"),
    "B": RobotColors(body="0.90 0.50 0.15 1", accent="0.85 0.88 0.92 1"),
}


def _range(joint: str) -> str:
    low, high = ARM_JOINT_LIMITS[joint]
    return f"{low} {high}"


def _arm(prefix: str, side: str, sign: int, colors: RobotColors) -> str:
    """One arm as nested bodies; `sign` mirrors the mount laterally."""
    p = f"{prefix}{side}_"
    fx, fy, fz = ARM_MOUNT
    j = {name: f"{p}{name}" for name in ARM_JOINTS}
    return f"""
      <body name="{p}waist_link" pos="{fx} {sign * fy} {fz}" gravcomp="1">
        <joint name="{j["waist"]}" axis="0 0 1" range="{_range("waist")}" class="arm"/>
        <geom type="cylinder" size="0.045 0.03" rgba="{colors.accent}" class="visual" mass="0.6"/>
        <body name="{p}shoulder_link" pos="0 0 0.05" gravcomp="1">
          <joint name="{j["shoulder"]}" axis="0 1 0" range="{_range("shoulder")}" class="arm"/>
          <geom type="cylinder" fromto="0 0 0 {UPPER_ARM} 0 0" size="0.032" rgba="{colors.body}" class="visual" mass="1.2"/>
          <geom type="sphere" size="0.036" rgba="{colors.accent}" class="visual" mass="0.05"/>
          <body name="{p}elbow_link" pos="{UPPER_ARM} 0 0" gravcomp="1">
            <joint name="{j["elbow"]}" axis="0 1 0" range="{_range("elbow")}" class="arm"/>
            <geom type="cylinder" fromto="0 0 0 {FOREARM} 0 0" size="0.028" rgba="{colors.accent}" class="visual" mass="0.9"/>
            <geom type="sphere" size="0.034" rgba="{colors.body}" class="visual" mass="0.05"/>
            <joint name="{j["forearm_roll"]}" axis="1 0 0" range="{_range("forearm_roll")}" class="arm"/>
            <body name="{p}wrist_link" pos="{FOREARM} 0 0" gravcomp="1">
              <joint name="{j["wrist_angle"]}" axis="0 1 0" range="{_range("wrist_angle")}" class="arm"/>
              <geom type="cylinder" fromto="0 0 0 {WRIST} 0 0" size="0.025" rgba="{colors.body}" class="visual" mass="0.3"/>
              <body name="{p}gripper" pos="{WRIST} 0 0" gravcomp="1">
                <joint name="{j["wrist_rotate"]}" axis="1 0 0" range="{_range("wrist_rotate")}" class="arm"/>
                <geom type="box" size="0.02 0.045 0.02" pos="0.02 0 0" rgba="{colors.accent}" class="visual" mass="0.3"/>
                <site name="{p}grip_site" pos="{GRIPPER_TIP} 0 0" size="0.012" rgba="1 0.2 0.2 0.6" group="5"/>
                <camera name="{p}wrist_cam" pos="0.03 0 0.05" xyaxes="0 -1 0 0.342 0 0.940" fovy="75"/>
                <body name="{p}finger_l" pos="0.07 0.008 0" gravcomp="1">
                  <joint name="{p}finger_l" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" class="finger"/>
                  <geom type="box" size="0.04 0.006 0.015" pos="0.02 0 0" rgba="0.25 0.25 0.28 1" class="visual" mass="0.05"/>
                </body>
                <body name="{p}finger_r" pos="0.07 -0.008 0" gravcomp="1">
                  <joint name="{p}finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" class="finger"/>
                  <geom type="box" size="0.04 0.006 0.015" pos="0.02 0 0" rgba="0.25 0.25 0.28 1" class="visual" mass="0.05"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>"""


def robot_body(prefix: str, colors: RobotColors) -> str:
    """The robot's body tree at the world origin. Its planar base joints are world-aligned, so
    their qpos (x, y, yaw) is the base pose; the simulator places the robot by writing them."""
    bx, by, bz = BASE_HALF
    tx, ty, tz = TORSO_HALF
    arms = _arm(prefix, "left", 1, colors) + _arm(prefix, "right", -1, colors)
    return f"""
    <body name="{prefix}base">
      <joint name="{prefix}base_x" type="slide" axis="1 0 0" damping="50"/>
      <joint name="{prefix}base_y" type="slide" axis="0 1 0" damping="50"/>
      <joint name="{prefix}base_yaw" type="hinge" axis="0 0 1" damping="50"/>
      <body name="{prefix}chassis">
        <geom type="box" size="{bx} {by} {bz}" pos="0 0 {BASE_Z}" rgba="0.18 0.18 0.2 1" class="visual" mass="40"/>
        <geom type="cylinder" size="0.06 0.02" pos="{bx - 0.06} {by} 0.06" euler="90 0 0" rgba="0.1 0.1 0.1 1" class="visual" mass="1"/>
        <geom type="cylinder" size="0.06 0.02" pos="{bx - 0.06} {-by} 0.06" euler="90 0 0" rgba="0.1 0.1 0.1 1" class="visual" mass="1"/>
        <geom type="cylinder" size="0.06 0.02" pos="{-bx + 0.06} {by} 0.06" euler="90 0 0" rgba="0.1 0.1 0.1 1" class="visual" mass="1"/>
        <geom type="cylinder" size="0.06 0.02" pos="{-bx + 0.06} {-by} 0.06" euler="90 0 0" rgba="0.1 0.1 0.1 1" class="visual" mass="1"/>
        <geom type="box" size="{tx} {ty} {tz}" pos="-0.04 0 {BASE_Z + bz + tz}" rgba="{colors.body}" class="visual" mass="15"/>
        <geom type="box" size="0.05 0.09 0.05" pos="-0.02 0 {BASE_Z + bz + 2 * tz + 0.07}" rgba="{colors.accent}" class="visual" mass="1"/>
        {arms}
      </body>
    </body>"""


def robot_actuators(prefix: str) -> str:
    """17 actuators in action order: base vx, vy, omega; left arm, left gripper; right ..."""
    lines = [
        f'<velocity name="{prefix}base_vx" joint="{prefix}base_x" kv="{BASE_KV}" ctrlrange="-1 1" forcerange="-2000 2000"/>',
        f'<velocity name="{prefix}base_vy" joint="{prefix}base_y" kv="{BASE_KV}" ctrlrange="-1 1" forcerange="-2000 2000"/>',
        f'<velocity name="{prefix}base_omega" joint="{prefix}base_yaw" kv="{BASE_KV}" ctrlrange="-2 2" forcerange="-2000 2000"/>',
    ]
    for side in ("left", "right"):
        for joint in ARM_JOINTS:
            name = f"{prefix}{side}_{joint}"
            lines.append(
                f'<position name="{name}" joint="{name}" kp="{ARM_KP}" ctrlrange="{_range(joint)}" '
                f'forcerange="{-ARM_FORCE} {ARM_FORCE}"/>'
            )
        lines.append(
            f'<position name="{prefix}{side}_gripper" joint="{prefix}{side}_finger_l" kp="{GRIPPER_KP}" '
            f'ctrlrange="0 {FINGER_OPEN}" forcerange="-40 40"/>'
        )
    return "\n    ".join(lines)


def robot_equalities(prefix: str) -> str:
    """Couple each gripper's second finger to its first (one actuator per gripper)."""
    return "\n    ".join(
        f'<joint joint1="{prefix}{side}_finger_r" joint2="{prefix}{side}_finger_l" polycoef="0 1 0 0 0"/>'
        for side in ("left", "right")
    )


def robot_defaults() -> str:
    return f"""
    <default class="arm">
      <joint damping="{ARM_DAMPING}" armature="0.05"/>
    </default>
    <default class="finger">
      <joint damping="2" armature="0.01"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0"/>
    </default>"""
