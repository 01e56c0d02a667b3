"""Every message on the SAI bus, defined once.

Messages are msgspec Structs encoded as MessagePack maps (field name -> value), so a bridge
in any language can produce them with an ordinary msgpack library. Each carries a Header.
Validation runs inside decoding (``__post_init__``): a message that decodes is well formed,
finite, of the right size and within limits. Constructing an invalid message in Python raises
the same errors, so the project cannot publish what it would reject.

Error texts start with a reason tag (``wrong_size:``, ``non_finite:``, ``out_of_limits:``,
``invalid:``) that the codec turns into a counted rejection reason.
"""

from __future__ import annotations

import math

import msgspec

from .checks import ENV_ID, NAME, NAMESPACE, SHA256, check_pattern, check_robot, check_vector
from .layout import ACTION_DIM, ACTION_HIGH, ACTION_LOW, TORQUE_DIM

SCHEMA_VERSION = 1
MAX_CAMERA_BYTES = 8 * 1024 * 1024
CAMERA_ENCODINGS = ("jpeg", "png")
MAX_CHECKPOINT_BYTES = 512 * 1024 * 1024
STALE_STEP = "stale_step"  # a lockstep step refused: a reset came after the output it follows
EVENT_KINDS = (
    "backend_started",
    "backend_stopping",
    "reset",
    "hold_start",
    "hold_end",
    "grasp",
    "release",
    "rejected",
)


class _Base(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class Header(_Base):
    stamp_ns: int  # source timestamp, integer nanoseconds (the sender's clock, see docs)
    seq: int  # per-publisher sequence number, strictly increasing
    robot: str  # "A", "B" or "env"
    version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.version != SCHEMA_VERSION:
            raise ValueError(f"unknown_version: schema version {self.version}, expected {SCHEMA_VERSION}")
        if self.stamp_ns < 0 or self.seq < 0:
            raise ValueError("invalid: stamp_ns and seq must be >= 0")


class RobotCommand(_Base):
    """What a robot executes: the 17-dim action (layout.py). Only the console publishes it."""

    header: Header
    action: list[float]

    def __post_init__(self) -> None:
        check_robot(self.header.robot, allow_env=False)
        check_vector("action", self.action, ACTION_DIM, ACTION_LOW, ACTION_HIGH)


class RobotState(_Base):
    """Proprio state: position = (base x, y, yaw, 14 joints), velocity = (vx, vy, omega, 14)."""

    header: Header
    position: list[float]
    velocity: list[float]
    holding: bool  # True while the robot holds (no fresh valid command, or reset)
    hold_reason: str = ""  # "startup", "watchdog", "reset", "" when active

    def __post_init__(self) -> None:
        check_robot(self.header.robot, allow_env=False)
        check_vector("position", self.position, ACTION_DIM)
        check_vector("velocity", self.velocity, ACTION_DIM)


def first_after_reset(previous: RobotState | None, state: RobotState) -> bool:
    """`state` is the first a robot published after a scene reset: it holds for the reset and
    the state before it did not (a robot nobody commands goes on holding for the reset)."""
    return state.hold_reason == "reset" and (previous is None or previous.hold_reason != "reset")


class ArmTorques(_Base):
    """Measured arm joint torques [N m], left arm then right arm (layout.TORQUE_NAMES)."""

    header: Header
    torques: list[float]

    def __post_init__(self) -> None:
        check_robot(self.header.robot, allow_env=False)
        check_vector("torques", self.torques, TORQUE_DIM)


class ExecutedCommand(_Base):
    """The action a robot actually applied on one control tick (zeros on the base while holding)."""

    header: Header
    action: list[float]
    command_seq: int  # seq of the RobotCommand applied, -1 while holding
    holding: bool

    def __post_init__(self) -> None:
        check_robot(self.header.robot, allow_env=False)
        check_vector("action", self.action, ACTION_DIM, ACTION_LOW, ACTION_HIGH)


class CameraFrame(_Base):
    """One encoded image. Header.robot is the robot carrying the camera, or "env"."""

    header: Header
    camera: str
    encoding: str  # "jpeg" (colour) or "png" (masks)
    width: int
    height: int
    data: bytes

    def __post_init__(self) -> None:
        check_robot(self.header.robot, allow_env=True)
        if self.encoding not in CAMERA_ENCODINGS:
            raise ValueError(f"invalid: encoding {self.encoding!r} not in {CAMERA_ENCODINGS}")
        if not (0 < self.width <= 8192 and 0 < self.height <= 8192):
            raise ValueError(f"invalid: image size {self.width}x{self.height}")
        if not 0 < len(self.data) <= MAX_CAMERA_BYTES:
            raise ValueError(f"wrong_size: image payload of {len(self.data)} bytes")


class Grasp(_Base):
    gripper: str  # "A/left", "B/right", "partner/left", ...
    target: str  # what it holds: "board/A_left", "cloth/corner_0", ...


class EnvState(_Base):
    """Privileged environment state: for display and evaluation only, never for policies."""

    header: Header
    task: str
    object_pose: list[float]  # board (x, y, z, qw, qx, qy, qz); empty when the task has none
    cloth_vertices: list[float]  # flattened (x, y, z) per vertex; empty when no cloth
    cloth_shape: list[int]  # (rows, cols) of the cloth grid; empty when no cloth
    grasps: list[Grasp]

    def __post_init__(self) -> None:
        if self.header.robot != ENV_ID:
            raise ValueError(f"invalid: env state must carry robot {ENV_ID!r}")
        if self.object_pose:
            check_vector("object_pose", self.object_pose, 7)
        if self.cloth_vertices or self.cloth_shape:
            if len(self.cloth_shape) != 2 or min(self.cloth_shape) <= 0:
                raise ValueError("invalid: cloth_shape must be (rows, cols)")
            n = 3 * self.cloth_shape[0] * self.cloth_shape[1]
            check_vector("cloth_vertices", self.cloth_vertices, n)


class Event(_Base):
    header: Header
    source: str  # the node that raised it, e.g. "sim"
    kind: str
    detail: dict[str, str] = {}

    def __post_init__(self) -> None:
        if not self.kind or len(self.kind) > 64:
            raise ValueError("invalid: event kind must be 1..64 characters")


class RobotHealth(_Base):
    holding: bool
    hold_reason: str
    watchdog_holds: int  # times the watchdog has made this robot hold
    commands_accepted: int
    last_command_age_ms: float  # -1 when no command has been received yet
    step_limited: int = 0  # ticks on which a command was executed at the per-tick step limit, short of itself


class BackendStatus(_Base):
    """A backend's counters, published once a second and served on request."""

    header: Header
    backend: str
    pacing: str  # "realtime" or "lockstep"
    tick: int
    sim_time_ns: int
    real_time_factor: float
    robots: dict[str, RobotHealth]
    rejected: dict[str, dict[str, int]]  # topic key -> reason -> count
    frames_published: int = 0  # camera frames rendered and published since start
    frames_dropped: int = 0  # camera frames skipped because the renderer was still busy
    camera_error: str = ""  # why cameras are off, when rendering failed


class ResetRequest(_Base):
    header: Header
    seed: int
    perturbation: float = 1.0  # scale of the seeded random object-pose perturbation, 0 = none

    def __post_init__(self) -> None:
        if not (math.isfinite(self.perturbation) and 0.0 <= self.perturbation <= 1.0):
            raise ValueError("out_of_limits: perturbation must be in [0, 1]")


class StepRequest(_Base):
    """Lockstep only: advance `ticks` control ticks, after commands up to `after_seq` arrived.
    `after_output_ns` names the tick output the step follows: a backend whose newest output has
    another stamp (a reset came in between) refuses it as stale, so that no step sent for the
    old scene runs on the new one."""

    header: Header
    ticks: int = 1
    after_seq: dict[str, int] = {}  # robot -> seq of the last command sent before this request
    after_output_ns: int = 0  # stamp of the tick output this step follows; 0: not checked

    def __post_init__(self) -> None:
        if not 1 <= self.ticks <= 100_000:
            raise ValueError("out_of_limits: ticks must be in [1, 100000]")


class StatusRequest(_Base):
    header: Header


class DescriptionRequest(_Base):
    header: Header


class Reply(_Base):
    """Reply to every query: ok plus a reason on failure, and the backend's tick/time."""

    header: Header
    ok: bool
    error: str = ""
    tick: int = 0
    sim_time_ns: int = 0


class RobotDescription(_Base):
    robot: str
    actuators: list[str]  # 17 actuator names in the order of layout.DIMS
    state_joints: list[str]  # 17 joint names giving the state (base x, y, yaw, then arm joints)
    cameras: list[str]
    grip_sites: list[str] = msgspec.field(default_factory=list)  # MJCF sites of the hands, left then right
    # Gripper joints' qpos at closure 0 (open) and 1 (closed), left then right: to pose a model.
    gripper_qpos_open: list[float] = msgspec.field(default_factory=lambda: [0.0, 0.0])
    gripper_qpos_closed: list[float] = msgspec.field(default_factory=lambda: [0.0, 0.0])


class DescriptionReply(_Base):
    """The scene a backend simulates or a robot has: MJCF text, its assets, the 17-dim mapping."""

    header: Header
    backend: str
    task: str
    mjcf: str
    assets: dict[str, bytes]
    robots: list[RobotDescription]
    control_hz: float


# ---------------------------------------------------------------------------- console side


class TeleopCommand(_Base):
    """A teleop device's joint-space 17-dim command (whole-body rig, leader arms, a script).
    The console routes it to the robot the operator holds, through its limits; it is never
    executed directly."""

    header: Header  # header.robot: the robot the device is meant for
    action: list[float]

    def __post_init__(self) -> None:
        check_robot(self.header.robot, allow_env=False)
        check_vector("action", self.action, ACTION_DIM, ACTION_LOW, ACTION_HIGH)


class DeploymentVariation(_Base):
    """Stage 2 deployment variation of a policy (SAI paper, section 4.2), applied by its node.
    The console refuses values beyond the bounds it is configured with."""

    speed: float = 1.0  # time scale of the executed chunks: 0.8 plays them 20% slower
    noise_std: float = 0.0  # Gaussian action noise per dim, in action units
    delay_ticks: int = 0  # proposals lag the observations they answer by this many robot ticks
    seed: int = 0  # of the noise

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and 0.1 <= self.speed <= 4.0):
            raise ValueError(f"out_of_limits: speed {self.speed} outside [0.1, 4]")
        if not (math.isfinite(self.noise_std) and 0.0 <= self.noise_std <= 0.5):
            raise ValueError(f"out_of_limits: noise_std {self.noise_std} outside [0, 0.5]")
        if not 0 <= self.delay_ticks <= 250:
            raise ValueError(f"out_of_limits: delay_ticks {self.delay_ticks} outside [0, 250]")


class PolicyConfigure(_Base):
    """Set a policy node's deployment variation (the console sends it when it deploys the node)."""

    header: Header
    variation: DeploymentVariation


class PolicyDescription(_Base):
    """What a policy node is: recorded with every episode it drives."""

    header: Header
    policy: str
    robot: str
    checkpoint: str  # path of the checkpoint file ("" for a scripted policy)
    sha256: str  # of the checkpoint file
    backbone: str  # act, diffusion, or the scripted policy's name
    variation: DeploymentVariation


class PolicyProposal(_Base):
    """A policy node's action for its robot on one control tick. The console decides whether it
    runs (only the console publishes commands); header.stamp_ns is the stamp of the robot state
    the action answers, header.robot the robot."""

    header: Header
    action: list[float]
    latency_ms: float = 0.0  # the forward pass that produced it (0 for an ensembled reuse)

    def __post_init__(self) -> None:
        check_robot(self.header.robot, allow_env=False)
        check_vector("action", self.action, ACTION_DIM, ACTION_LOW, ACTION_HIGH)
        if not math.isfinite(self.latency_ms) or self.latency_ms < 0:
            raise ValueError("invalid: latency_ms must be finite and >= 0")


class LockstepAck(_Base):
    """A lockstep participant has done its part of one tick: it has read the tick output stamped
    header.stamp_ns and sent whatever it sends for it (operator API calls before the ack; a
    proposal or teleop command named in `sent`). A lockstep console steps the backend only once
    every participant has acked and it has received what the acks name (messages on different
    keys may arrive in any order)."""

    header: Header
    sent: dict[str, int] = {}  # key expression -> seq of the message published on it for this tick


class InterventionMask(_Base):
    """Per control tick and robot: which of the 17 dims of the command the console sent came
    from a person (True) rather than from a policy or a hold (False). All True while an operator
    teleoperates the robot. Recorded with every command; the training reader's loss mask."""

    header: Header
    mask: list[bool]
    label: bool = True  # False: a safety override (a robot the stage does not teleoperate), never a label

    def __post_init__(self) -> None:
        check_robot(self.header.robot, allow_env=False)
        if len(self.mask) != ACTION_DIM:
            raise ValueError(f"wrong_size: mask has {len(self.mask)} values, expected {ACTION_DIM}")


class ConsoleStatus(_Base):
    """Who holds which robot, e-stop, the active teleop source; published at 10 Hz and in
    every operator API reply."""

    header: Header
    console: str
    holder_client: str  # "" when nobody holds control
    holder_operator: str
    held_robot: str  # "A", "B" or ""
    source: str  # "bus:<device>", "browser", "replay:<name>", or ""
    estop: bool
    input_fresh: bool  # the held robot's source delivered input within its timeout
    robots_online: list[str]  # robots on the bus whose state the console has: the ones that can be taken
    clamped: dict[str, int]  # dim name -> commands clamped on that dim since start
    token_required: bool
    episode: int = 0  # index of the episode being recorded, 0 when none
    episode_stage: str = ""  # its stage label
    recording_error: str = ""  # why the last episode stopped on its own or could not start
    policies: dict[str, str] = {}  # robot -> the policy node driving it
    correction: list[int] = []  # dims the holder corrects (the deployed policy keeps the others)
    paused: dict[str, float] = {}  # robot -> seconds of pause left (-1: until resumed)
    stage: str = ""  # the collection stage chosen (stage1, stage2, stage3, eval); "" before one is
    override: bool = False  # the holder took a robot the stage does not teleoperate (safety override)
    lockstep: list[str] = []  # a lockstep console: the participants each tick waits for
    task: str = ""  # the backend's scene task once its description has arrived ("": episodes cannot start yet)
    bad_tokens: int = 0  # operator requests refused for a wrong token, since the console started
    rate_limited: int = 0  # requests refused unchecked: their client got the token wrong too often
    rejected: dict[str, dict[str, int]] = {}  # key -> reason -> messages the console refused (docs section 6)


class OperatorRequest(_Base):
    """One operator API call. `client` names the caller; it should hold the liveliness token
    sai/v1/alive/operator/<client> so that the console releases its control if it dies."""

    header: Header
    client: str
    operator: str = ""  # the person's name, shown and recorded (take_control)
    robot: str = ""  # take_control, pause, run_policy, ...; set_stage: stage 1's teleoperated robot (A or B)
    force: bool = False  # take_control: take over from another holder
    override: bool = False  # take_control: take a robot the stage does not teleoperate (safety override)
    token: str = ""  # take_control, run_policy and reset_estop, when the console requires an operator token
    source: str = ""  # select_source
    stage: str = ""  # set_stage, episode_start (empty: the console's stage): stage1, stage2, stage3 or eval
    seed: int = 0  # episode_start: the seed the scene was reset with
    outcome: str = ""  # episode_stop: success, failure or aborted
    notes: str = ""  # episode_start / episode_stop: free text kept in the episode's metadata
    variation: DeploymentVariation | None = None  # run_policy: the deployment variation to apply
    dims: list[int] = []  # set_correction: the dims (0..16) the holder corrects
    duration_s: float = 0.0  # pause: how long; 0 holds until resume

    def __post_init__(self) -> None:
        # `robot` is checked by the console, which answers an unknown one with its refusal code
        # (unknown_robot) rather than a decode error.
        if not 0 < len(self.client) <= 128:
            raise ValueError("invalid: client must be 1..128 characters")


class OperatorReply(_Base):
    header: Header
    ok: bool
    error: str  # "" on success, else "<code>: <explanation>"
    status: ConsoleStatus


# ---------------------------------------------------------------- experiment hosts (section 11)
class _HostStart(_Base):
    header: Header
    stack: str  # the stack's Zenoh namespace: each of its nodes runs in it
    owner: str  # the asking experiment's name (its liveliness token): its stacks stop when it goes
    lockstep: bool = False

    def __post_init__(self) -> None:
        check_pattern("stack", self.stack, NAMESPACE)
        check_pattern("owner", self.owner, NAME)


class HostStartSim(_HostStart, kw_only=True):
    task: str
    human_for: str = ""  # "", "A" or "B": the compliant partner replaces that robot
    cameras: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        check_pattern("task", self.task, NAME)
        if self.human_for:
            check_robot(self.human_for, allow_env=False)


class HostStartPolicy(_HostStart, kw_only=True):
    robot: str
    name: str  # the policy node's bus name
    checkpoint_sha256: str = ""  # an uploaded checkpoint ...
    checkpoint_name: str = ""
    scripted: str = ""  # ... or a task's scripted policy

    def __post_init__(self) -> None:
        super().__post_init__()
        check_robot(self.robot, allow_env=False)
        check_pattern("name", self.name, NAME)
        if bool(self.checkpoint_sha256) == bool(self.scripted):
            raise ValueError("invalid: exactly one of checkpoint_sha256 and scripted")
        if self.checkpoint_sha256:
            check_pattern("checkpoint_sha256", self.checkpoint_sha256, SHA256)
            check_pattern("checkpoint_name", self.checkpoint_name, NAME)
        else:
            check_pattern("scripted", self.scripted, NAME)


class HostStop(_Base):
    header: Header
    stack: str

    def __post_init__(self) -> None:
        check_pattern("stack", self.stack, NAMESPACE)


class CheckpointUpload(_Base):
    header: Header
    sha256: str
    filename: str
    data: bytes

    def __post_init__(self) -> None:
        check_pattern("sha256", self.sha256, SHA256)
        check_pattern("filename", self.filename, NAME)
        if len(self.data) > MAX_CHECKPOINT_BYTES:
            raise ValueError(f"out_of_limits: checkpoint of {len(self.data)} bytes, at most {MAX_CHECKPOINT_BYTES}")
