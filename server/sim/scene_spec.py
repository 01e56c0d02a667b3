"""What the simulator needs to know about a scene, whoever built the MJCF.

Our procedural scenes produce a SceneSpec next to their XML; a user's own MJCF comes with a
JSON mapping file that decodes into the same SceneSpec (see docs/protocol.md, "Your own MJCF").
"""

from __future__ import annotations

from pathlib import Path

import msgspec


class GripperSpec(msgspec.Struct, forbid_unknown_fields=True):
    name: str  # "left" or "right"
    site: str  # the grip point; grasps attach here
    body: str  # the body a grasp constraint attaches to
    ctrl_open: float  # actuator ctrl for a fully open gripper (action 0.0)
    ctrl_closed: float  # actuator ctrl for a fully closed gripper (action 1.0)
    joint: str  # joint whose qpos measures the opening
    qpos_open: float
    qpos_closed: float


class RobotSpec(msgspec.Struct, forbid_unknown_fields=True):
    robot: str
    actuators: list[str]  # 17, in action order; base ones are velocity actuators on base_joints
    base_joints: list[str]  # world-aligned slide x, slide y, hinge yaw: their qpos is the pose
    arm_joints: list[str]  # 12: left arm then right arm, layout.ARM_JOINTS order
    grippers: list[GripperSpec]  # left then right
    cameras: dict[str, str]  # bus camera name -> MJCF camera name
    initial_base: list[float]  # (x, y, yaw) at reset
    home: list[float]  # 17-dim action holding the home arm pose (base entries ignored)


class GraspSlot(msgspec.Struct, forbid_unknown_fields=True):
    """A switchable equality: active while `gripper` is closed and was near `target_site`."""

    equality: str
    kind: str  # "weld" (rigid objects) or "connect" (cloth vertices)
    gripper: str  # "A/left" ...
    target: str  # "board/A_left", "cloth/corner_7" ...
    target_site: str = ""  # grasp point for weld targets
    target_body: str = ""  # body that the equality's body2 is


class ClothSpec(msgspec.Struct, forbid_unknown_fields=True):
    flex: str
    rows: int
    cols: int
    vertex_body_prefix: str  # flexcomp names vertex bodies PREFIX_<index>


class PartnerSpec(msgspec.Struct, forbid_unknown_fields=True):
    """The compliant human-like partner of Stage 1, standing where the robot it replaces would."""

    base_joints: list[str]
    base_actuators: list[str]
    hand_bodies: list[str]
    hand_joints: list[list[str]]  # per hand: slide x, y, z relative to the torso
    hand_z_actuators: list[str]
    grasps: list[GraspSlot]  # always active: the partner never lets go
    body: str  # root body; every geom under it gets the partner segmentation id
    initial_base: list[float]
    mirror_targets: list[str]  # sites (or bodies) of the other robot's side whose height the partner matches


class SceneSpec(msgspec.Struct, forbid_unknown_fields=True):
    task: str
    robots: dict[str, RobotSpec]
    grasp_slots: list[GraspSlot]
    shared_cameras: dict[str, str]  # bus camera name -> MJCF camera name
    object_body: str = ""  # the rigid shared object, if any
    object_joint: str = ""  # its free joint
    cloth: ClothSpec | None = None
    partner: PartnerSpec | None = None
    grasp_radius: float = 0.04
    object_perturbation: list[float] = msgspec.field(
        default_factory=lambda: [0.02, 0.02, 0.05]
    )  # max |dx|, |dy| [m], |dyaw| [rad]


def load_scene_spec(path: Path) -> SceneSpec:
    try:
        return msgspec.json.decode(path.read_bytes(), type=SceneSpec)
    except msgspec.DecodeError as error:
        raise ValueError(f"{path}: invalid scene mapping: {error}") from None
