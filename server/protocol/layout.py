"""The 17-dim action and proprio layout, written down once.

Every robot (simulated or real) acts on the same 17 dims, in this order:

    0..2   base   vx [m/s], vy [m/s], omega [rad/s]   (velocities in the robot frame)
    3..8   left arm joints  (waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate) [rad]
    9      left gripper     0.0 = fully open, 1.0 = fully closed (normalised)
    10..15 right arm joints (same order as the left arm) [rad]
    16     right gripper    0.0 = fully open, 1.0 = fully closed

The proprio state uses the same 17 slots: base (x [m], y [m], yaw [rad]) in the odometry /
world frame, then the measured arm joints and grippers.
"""

from __future__ import annotations

from dataclasses import dataclass

ACTION_DIM = 17
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
ARM_DOF = len(ARM_JOINTS)
# The arm pose (ARM_JOINTS order) with the grip point at the shared objects' grasp height: where
# the simulator's scenes, the scripted policy and the scripted people put the hands to grasp.
GRASP_ARM = (0.0, -0.15, 1.2, 0.0, 0.5, 0.0)
TORQUE_DIM = 2 * ARM_DOF
ROBOT_IDS = ("A", "B")


@dataclass(frozen=True, slots=True)
class Dim:
    index: int
    name: str
    group: str
    unit: str
    low: float
    high: float


# Joint limits of the arm (radians). The simulator's arm uses exactly these ranges, and a real
# robot bridge must map its own joint ranges onto them or publish tighter ones.
ARM_JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "waist": (-3.0, 3.0),
    "shoulder": (-1.9, 1.9),
    "elbow": (-2.3, 2.3),
    "forearm_roll": (-3.0, 3.0),
    "wrist_angle": (-2.0, 2.0),
    "wrist_rotate": (-3.0, 3.0),
}
BASE_LIMITS = {"vx": 0.5, "vy": 0.5, "omega": 1.0}


def _build_dims() -> tuple[Dim, ...]:
    dims: list[Dim] = [
        Dim(0, "base_vx", "base", "m/s", -BASE_LIMITS["vx"], BASE_LIMITS["vx"]),
        Dim(1, "base_vy", "base", "m/s", -BASE_LIMITS["vy"], BASE_LIMITS["vy"]),
        Dim(2, "base_omega", "base", "rad/s", -BASE_LIMITS["omega"], BASE_LIMITS["omega"]),
    ]
    for side in ("left", "right"):
        for joint in ARM_JOINTS:
            low, high = ARM_JOINT_LIMITS[joint]
            dims.append(Dim(len(dims), f"{side}_{joint}", f"{side}_arm", "rad", low, high))
        dims.append(Dim(len(dims), f"{side}_gripper", f"{side}_gripper", "1", 0.0, 1.0))
    return tuple(dims)


DIMS: tuple[Dim, ...] = _build_dims()
DIM_NAMES: tuple[str, ...] = tuple(d.name for d in DIMS)
ACTION_LOW: tuple[float, ...] = tuple(d.low for d in DIMS)
ACTION_HIGH: tuple[float, ...] = tuple(d.high for d in DIMS)

GROUP_NAMES = ("base", "left_arm", "left_gripper", "right_arm", "right_gripper")
GROUPS: dict[str, tuple[int, ...]] = {group: tuple(d.index for d in DIMS if d.group == group) for group in GROUP_NAMES}

BASE = GROUPS["base"]
LEFT_ARM = GROUPS["left_arm"]
LEFT_GRIPPER = GROUPS["left_gripper"][0]
RIGHT_ARM = GROUPS["right_arm"]
RIGHT_GRIPPER = GROUPS["right_gripper"][0]

# Proprio state slots 0..2 are a pose, not a velocity: (x, y, yaw) in the world/odometry frame.
STATE_NAMES: tuple[str, ...] = ("base_x", "base_y", "base_yaw", *DIM_NAMES[3:])
TORQUE_NAMES: tuple[str, ...] = tuple(f"{side}_{joint}" for side in ("left", "right") for joint in ARM_JOINTS)

assert len(DIMS) == ACTION_DIM

CONTROL_HZ = 50.0  # the protocol's control rate: one command and one state per 20 ms tick

# The fastest any dim's command may change, per second: base 2.5 m/s^2 (5 rad/s^2 turning),
# arm joints 2.5 rad/s, grippers fully open to closed in 0.2 s. The console clamps what it
# sends to this; a backend clamps what it executes to it as well (commands can bunch up).
MAX_RATE: tuple[float, ...] = tuple(
    {"base": 2.5, "left_arm": 2.5, "right_arm": 2.5, "left_gripper": 5.0, "right_gripper": 5.0}[d.group]
    * (2.0 if d.name == "base_omega" else 1.0)
    for d in DIMS
)


def max_step(control_hz: float = CONTROL_HZ) -> tuple[float, ...]:
    """The largest change per control tick at `control_hz` (0.05 m/s, 0.1 rad/s, 0.05 rad, 0.1 at 50 Hz)."""
    return tuple(rate / control_hz for rate in MAX_RATE)
