"""The one table of key expressions: per topic, its message type and delivery policy."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Generic, TypeVar

import msgspec

from . import messages as m

PREFIX = "sai/v1"
T = TypeVar("T", bound=msgspec.Struct)


class Delivery(enum.Enum):
    # Commands, events and everything recorded: reliable, and a full queue blocks the sender
    # rather than dropping (measured here: the default DROP lost ~25% of 200 B messages under load).
    RELIABLE = "reliable"
    # Previews (camera frames): reliable transport, but a congested link drops the frame.
    PREVIEW = "preview"


@dataclass(frozen=True, slots=True)
class Topic(Generic[T]):
    name: str
    pattern: str  # key expression with {placeholders}
    message: type[T]
    delivery: Delivery
    doc: str

    def key(self, **parts: str) -> str:
        return self.pattern.format(**parts)

    def wildcard(self) -> str:
        """The pattern with every placeholder replaced by `*` (to subscribe to all of them)."""
        out = self.pattern
        while "{" in out:
            start = out.index("{")
            out = out[:start] + "*" + out[out.index("}", start) + 1 :]
        return out


@dataclass(frozen=True, slots=True)
class Query(Generic[T]):
    name: str
    pattern: str
    request: type[T]
    reply: type[msgspec.Struct]
    doc: str

    def key(self, **parts: str) -> str:
        return self.pattern.format(**parts)


STATE = Topic(
    "state", f"{PREFIX}/robot/{{robot}}/state", m.RobotState, Delivery.RELIABLE, "proprio state at the control rate"
)
TORQUES = Topic(
    "torques",
    f"{PREFIX}/robot/{{robot}}/torques",
    m.ArmTorques,
    Delivery.RELIABLE,
    "measured arm joint torques at the control rate",
)
COMMAND = Topic(
    "command",
    f"{PREFIX}/robot/{{robot}}/command",
    m.RobotCommand,
    Delivery.RELIABLE,
    "the command a robot executes; the console is its only publisher",
)
EXECUTED = Topic(
    "executed",
    f"{PREFIX}/robot/{{robot}}/executed",
    m.ExecutedCommand,
    Delivery.RELIABLE,
    "the action the robot applied on each control tick",
)
CAMERA = Topic(
    "camera",
    f"{PREFIX}/robot/{{robot}}/camera/{{camera}}",
    m.CameraFrame,
    Delivery.PREVIEW,
    "camera frames of a robot's cameras (robot 'env': shared cameras)",
)
ENV_STATE = Topic(
    "env_state",
    f"{PREFIX}/env/state",
    m.EnvState,
    Delivery.RELIABLE,
    "privileged object state: display and evaluation only, never policies",
)
EVENTS = Topic("events", f"{PREFIX}/events/{{source}}", m.Event, Delivery.RELIABLE, "discrete events from a node")
STATUS = Topic(
    "status", f"{PREFIX}/backend/{{backend}}/status", m.BackendStatus, Delivery.RELIABLE, "a backend's counters, 1 Hz"
)

TELEOP = Topic(
    "teleop",
    f"{PREFIX}/teleop/{{device}}/command",
    m.TeleopCommand,
    Delivery.RELIABLE,
    "a teleop device's 17-dim command, routed by the console to the held robot",
)
PROPOSAL = Topic(
    "proposal",
    f"{PREFIX}/policy/{{policy}}/proposal",
    m.PolicyProposal,
    Delivery.RELIABLE,
    "a policy node's action for its robot, run by the console when it deploys that policy",
)
CONSOLE_STATUS = Topic(
    "console_status",
    f"{PREFIX}/console/{{console}}/status",
    m.ConsoleStatus,
    Delivery.RELIABLE,
    "control lock, e-stop and source, 10 Hz",
)

LOCKSTEP_ACK = Topic(
    "lockstep_ack",
    f"{PREFIX}/lockstep/{{participant}}/ack",
    m.LockstepAck,
    Delivery.RELIABLE,
    "a lockstep participant is done with the tick stamped header.stamp_ns",
)

TOPICS: dict[str, Topic[msgspec.Struct]] = {
    t.name: t  # type: ignore[misc]
    for t in (
        STATE,
        TORQUES,
        COMMAND,
        EXECUTED,
        CAMERA,
        ENV_STATE,
        EVENTS,
        STATUS,
        TELEOP,
        PROPOSAL,
        CONSOLE_STATUS,
        LOCKSTEP_ACK,
    )
}

RESET = Query(
    "reset",
    f"{PREFIX}/backend/{{backend}}/query/reset",
    m.ResetRequest,
    m.Reply,
    "reset the scene with a seed; robots hold until commanded",
)
STEP = Query(
    "step",
    f"{PREFIX}/backend/{{backend}}/query/step",
    m.StepRequest,
    m.Reply,
    "lockstep backends only: advance N control ticks",
)
STATUS_QUERY = Query(
    "status_query",
    f"{PREFIX}/backend/{{backend}}/query/status",
    m.StatusRequest,
    m.BackendStatus,
    "the current BackendStatus",
)
DESCRIPTION = Query(
    "description",
    f"{PREFIX}/backend/{{backend}}/query/description",
    m.DescriptionRequest,
    m.DescriptionReply,
    "scene MJCF, assets and mapping",
)

POLICY_CONFIGURE = Query(
    "policy_configure",
    f"{PREFIX}/policy/{{policy}}/query/configure",
    m.PolicyConfigure,
    m.PolicyDescription,
    "set a policy node's deployment variation; answers with its description",
)
POLICY_DESCRIBE = Query(
    "policy_describe",
    f"{PREFIX}/policy/{{policy}}/query/describe",
    m.DescriptionRequest,
    m.PolicyDescription,
    "a policy node's robot, checkpoint (with hash), backbone and variation",
)

OPERATOR_ACTIONS = (
    "take_control",
    "release",
    "estop",
    "reset_estop",
    "select_source",
    "set_stage",
    "episode_start",
    "episode_stop",
    "run_policy",
    "stop_policy",
    "set_correction",
    "pause",
    "resume",
    "status",
)
OPERATOR_API = {
    action: Query(
        f"operator_{action}",
        f"{PREFIX}/console/{{console}}/api/{action}",
        m.OperatorRequest,
        m.OperatorReply,
        f"operator API: {action}",
    )
    for action in OPERATOR_ACTIONS
}

# Experiment hosts (`sai-console host`): outside any stack's namespace.
HOST_UPLOAD = Query(
    "host_upload",
    f"{PREFIX}/host/{{host}}/query/upload",
    m.CheckpointUpload,
    m.Reply,
    "keep a checkpoint on a host under its sha256",
)
HOST_START_SIM = Query(
    "host_start_sim",
    f"{PREFIX}/host/{{host}}/query/start_sim",
    m.HostStartSim,
    m.Reply,
    "start a simulator in a stack's namespace on a host",
)
HOST_START_POLICY = Query(
    "host_start_policy",
    f"{PREFIX}/host/{{host}}/query/start_policy",
    m.HostStartPolicy,
    m.Reply,
    "start a policy node in a stack's namespace on a host",
)
HOST_STOP = Query("host_stop", f"{PREFIX}/host/{{host}}/query/stop", m.HostStop, m.Reply, "stop a stack on a host")

QUERIES: dict[str, Query[msgspec.Struct]] = {
    q.name: q  # type: ignore[misc]
    for q in (
        RESET,
        STEP,
        STATUS_QUERY,
        DESCRIPTION,
        POLICY_CONFIGURE,
        POLICY_DESCRIBE,
        *OPERATOR_API.values(),
        HOST_UPLOAD,
        HOST_START_SIM,
        HOST_START_POLICY,
        HOST_STOP,
    )
}


class Role(enum.Enum):
    BACKEND = "backend"  # a simulator or a robot bridge
    ROBOT = "robot"  # one per robot a backend drives; its loss means the robot is gone
    CONSOLE = "console"
    POLICY = "policy"
    TELEOP = "teleop"
    OPERATOR = "operator"  # an operator API client (script, test rig); its loss releases its control
    LOCKSTEP = "lockstep"  # a lockstep participant: a lockstep console waits for its ack of every tick
    HOST = "host"  # `sai-console host`: runs experiment stacks on its machine
    EXPERIMENT = "experiment"  # an experiment using hosts: its loss stops its stacks there


def liveliness_key(role: Role, name: str) -> str:
    return f"{PREFIX}/alive/{role.value}/{name}"


def liveliness_wildcard(role: Role | None = None) -> str:
    return f"{PREFIX}/alive/{role.value if role else '*'}/*"
