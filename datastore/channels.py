"""What an episode file holds: its MCAP topics, their message types, schemas and encodings.

Bus messages (server.protocol.messages) are stored as JSON with a JSON Schema generated from the
same msgspec Struct, so Foxglove shows every field and the training reader decodes with the same
types. Where a Foxglove well-known schema fits, it is used (protobuf; Foxglove cannot decode
msgpack): camera frames are foxglove.CompressedImage, robot bases and the board are
foxglove.FrameTransforms on /tf, derived from the states, and with the backend's model every
body's frame (/tf/links), its geometry (/scene/geometry) and the cloth (/env/cloth), so that
Foxglove's 3D panel shows both robots link by link (foxglove_scene.py).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from typing import Any

import msgspec
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.message import Message as ProtoMessage

from server.protocol import messages as m
from server.protocol.stages import STAGES as STAGE_RULES

PROFILE = "sai"  # MCAP header profile
JSON = "json"
PROTOBUF = "protobuf"
WORLD_FRAME = "world"

# Metadata record names.
EPISODE_METADATA = "episode"  # written when the episode starts
OUTCOME_METADATA = "episode_end"  # written when it ends (or by recovery: outcome "interrupted")
SESSION_METADATA = "session"
MODEL_ATTACHMENT = "robot_model.xml"  # the backend's MJCF; its assets as "assets/<name>"
SCENE_ATTACHMENT = "scene_description.json"  # the rest of its DescriptionReply: task, robots' 17-dim mapping

STAGES = tuple(STAGE_RULES)
STOP_OUTCOMES = ("success", "failure", "aborted")  # what an operator ends an episode with
RECOVERED_OUTCOME = "interrupted"  # recovery's alone: the console died while the episode recorded
OUTCOMES = (*STOP_OUTCOMES, RECOVERED_OUTCOME)


@dataclass(frozen=True)
class Channel:
    """One kind of recorded stream. `topic` may hold {robot} and {camera}. JSON channels carry
    `message`; Foxglove-schema channels carry the protobuf class `proto`."""

    topic: str
    message: type[msgspec.Struct] | None
    proto: type[ProtoMessage] | None = None

    def key(self, robot: str = "", camera: str = "") -> str:
        return self.topic.format(robot=robot, camera=camera)


STATE = Channel("/robot/{robot}/state", m.RobotState)
TORQUES = Channel("/robot/{robot}/torques", m.ArmTorques)
EXECUTED = Channel("/robot/{robot}/executed", m.ExecutedCommand)  # what the robot reports it applied
COMMAND = Channel("/robot/{robot}/command", m.RobotCommand)  # what the console sent it
TELEOP = Channel("/robot/{robot}/teleop", m.TeleopCommand)  # operator input: within bounds, before the step clamp
MASK = Channel("/robot/{robot}/mask", m.InterventionMask)  # per control tick
POLICY = Channel("/robot/{robot}/policy", m.PolicyProposal)  # a deployed policy node's proposals
POLICY_ACTION = Channel("/robot/{robot}/policy_action", m.PolicyProposal)  # the one used per tick
CAMERA = Channel("/robot/{robot}/camera/{camera}", None, CompressedImage)  # robot "env": shared cameras
TF = Channel("/tf", None, FrameTransforms)  # world -> "{robot}/base", world -> "board"
LINKS = Channel("/tf/links", None, FrameTransforms)  # every body from its parent body (foxglove_scene.py)
GEOMETRY = Channel("/scene/geometry", None, SceneUpdate)  # every body's geoms, once per episode
CLOTH = Channel("/env/cloth", None, SceneUpdate)  # the cloth's triangles
ENV_STATE = Channel("/env/state", m.EnvState)
EVENTS = Channel("/events", m.Event)
CONSOLE_STATUS = Channel("/console/status", m.ConsoleStatus)  # session log, 1 Hz
BACKEND_STATUS = Channel("/backend/status", m.BackendStatus)  # session log, 1 Hz

CHANNELS = (
    STATE,
    TORQUES,
    EXECUTED,
    COMMAND,
    POLICY_ACTION,
    TELEOP,
    MASK,
    POLICY,
    CAMERA,
    TF,
    LINKS,
    GEOMETRY,
    CLOTH,
    ENV_STATE,
    EVENTS,
    CONSOLE_STATUS,
    BACKEND_STATUS,
)


def channel_of(topic: str) -> Channel:
    """The Channel a recorded topic belongs to (by its fixed parts)."""
    parts = topic.split("/")
    for channel in CHANNELS:
        pattern = channel.topic.split("/")
        if len(pattern) == len(parts) and all(p == q or p.startswith("{") for p, q in zip(pattern, parts, strict=True)):
            return channel
    raise KeyError(f"not a recorded topic: {topic!r}")


@cache
def json_schema(message: type[msgspec.Struct]) -> bytes:
    return json.dumps(msgspec.json.schema(message)).encode()


def schema_name(message: type[msgspec.Struct]) -> str:
    return f"sai.{message.__name__}"


@cache
def proto_schema(proto: type[ProtoMessage]) -> bytes:
    """The FileDescriptorSet of a protobuf message's file and everything it imports."""
    files: list[FileDescriptor] = []

    def visit(file: Any) -> None:  # FileDescriptor (pure-python or upb: the stubs tell them apart)
        if file in files:
            return
        for dependency in file.dependencies:
            visit(dependency)
        files.append(file)

    visit(proto.DESCRIPTOR.file)
    descriptor_set = descriptor_pb2.FileDescriptorSet()
    for file in files:
        file.CopyToProto(descriptor_set.file.add())
    return descriptor_set.SerializeToString()


def encode_json(message: msgspec.Struct) -> bytes:
    return msgspec.json.encode(message)


def encode_image(frame: m.CameraFrame) -> bytes:
    image = CompressedImage(frame_id=frame.camera, data=frame.data, format=frame.encoding)
    image.timestamp.FromNanoseconds(frame.header.stamp_ns)
    return image.SerializeToString()


def decode_image(data: bytes) -> CompressedImage:
    image = CompressedImage()
    image.ParseFromString(data)
    return image


def transforms_of(message: msgspec.Struct) -> FrameTransforms | None:
    """A robot's base pose (x, y, yaw of its state) or the board's pose (EnvState), as Foxglove
    frame transforms from the world frame; None for anything else."""
    poses: list[tuple[str, tuple[float, float, float], tuple[float, float, float, float]]] = []
    if isinstance(message, m.RobotState):
        x, y, yaw = message.position[0], message.position[1], message.position[2]
        poses.append((f"{message.header.robot}/base", (x, y, 0.0), (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))))
    elif isinstance(message, m.EnvState) and len(message.object_pose) == 7:
        px, py, pz, qw, qx, qy, qz = message.object_pose
        poses.append(("board", (px, py, pz), (qx, qy, qz, qw)))
    if not poses:
        return None
    out = FrameTransforms()
    for child, (tx, ty, tz), (rx, ry, rz, rw) in poses:
        transform: FrameTransform = out.transforms.add()
        transform.timestamp.FromNanoseconds(message.header.stamp_ns)  # type: ignore[attr-defined]
        transform.parent_frame_id = WORLD_FRAME
        transform.child_frame_id = child
        transform.translation.x, transform.translation.y, transform.translation.z = tx, ty, tz
        transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w = rx, ry, rz, rw
    return out
