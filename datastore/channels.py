"""What an episode file holds: its MCAP topics, their message types, schemas and encodings.

Everything but camera frames is the bus message itself (server.protocol.messages) encoded as
JSON with a JSON Schema generated from the same msgspec Struct, so Foxglove shows every field
and the training reader decodes with the same types. Camera frames are foxglove.CompressedImage
(protobuf), a schema Foxglove draws as an image (it cannot decode msgpack, FACTS.md).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache

import msgspec
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor

from server.protocol import messages as m

PROFILE = "sai"  # MCAP header profile
JSON = "json"
PROTOBUF = "protobuf"
IMAGE_SCHEMA = "foxglove.CompressedImage"

# Metadata record names.
EPISODE_METADATA = "episode"  # written when the episode starts
OUTCOME_METADATA = "episode_end"  # written when it ends (or by recovery: outcome "interrupted")
SESSION_METADATA = "session"
MODEL_ATTACHMENT = "robot_model.xml"  # the backend's MJCF; its assets as "assets/<name>"

STAGES = ("stage1", "stage2", "stage3", "eval")
OUTCOMES = ("success", "failure", "aborted", "interrupted")


@dataclass(frozen=True)
class Channel:
    """One kind of recorded stream. `topic` may hold {robot} and {camera}."""

    topic: str
    message: type[msgspec.Struct] | None  # None: a camera frame (CompressedImage)

    def key(self, robot: str = "", camera: str = "") -> str:
        return self.topic.format(robot=robot, camera=camera)


STATE = Channel("/robot/{robot}/state", m.RobotState)
TORQUES = Channel("/robot/{robot}/torques", m.ArmTorques)
EXECUTED = Channel("/robot/{robot}/executed", m.ExecutedCommand)  # what the robot reports it applied
COMMAND = Channel("/robot/{robot}/command", m.RobotCommand)  # what the console sent it
TELEOP = Channel("/robot/{robot}/teleop", m.TeleopCommand)  # operator input: within bounds, before the step clamp
MASK = Channel("/robot/{robot}/mask", m.InterventionMask)  # per control tick
CAMERA = Channel("/robot/{robot}/camera/{camera}", None)  # robot "env" for the shared cameras
ENV_STATE = Channel("/env/state", m.EnvState)
EVENTS = Channel("/events", m.Event)
CONSOLE_STATUS = Channel("/console/status", m.ConsoleStatus)  # session log, 1 Hz
BACKEND_STATUS = Channel("/backend/status", m.BackendStatus)  # session log, 1 Hz

CHANNELS = (STATE, TORQUES, EXECUTED, COMMAND, TELEOP, MASK, CAMERA, ENV_STATE, EVENTS, CONSOLE_STATUS, BACKEND_STATUS)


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
def image_schema() -> bytes:
    """The FileDescriptorSet of foxglove.CompressedImage and what it imports."""
    files: list[FileDescriptor] = []

    def visit(file: FileDescriptor) -> None:
        if file in files:
            return
        for dependency in file.dependencies:
            visit(dependency)
        files.append(file)

    visit(CompressedImage.DESCRIPTOR.file)
    descriptor_set = descriptor_pb2.FileDescriptorSet()
    for file in files:
        proto = descriptor_set.file.add()
        file.CopyToProto(proto)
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
