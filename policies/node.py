"""`sai-console policy`: one robot's policy on the bus.

It subscribes to its own robot's state, torques and executed actions, and to the cameras the
policy uses: the robot's own, or shared ones (robot "env"). It never subscribes to the partner's
topics, nor to any other policy's. It also reads the console status, to learn when a person
hands control back, and then resets its ensembler.

Each of the robot's control ticks (its state, torques and executed command of one stamp, which
may arrive in any order) adds a history entry and submits an observation to asynchronous
inference; a tick whose state is the first after a scene reset starts the node afresh first.
The node then publishes the ensembled action for that tick as a PolicyProposal stamped with the
answered state's stamp. The console decides whether the proposal runs.

With `lockstep`, the node is a lockstep participant (protocol section 10): it answers every tick
on the spot (the model runs for each tick; nothing is superseded) and then acks it, so a
lockstep console steps only once the proposal is in, and a rollout repeats exactly.
"""

from __future__ import annotations

import logging
import threading
import time

import cv2
import numpy as np

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus
from server.protocol.layout import ACTION_HIGH, ACTION_LOW
from server.protocol.lockstep import LockstepParticipant

from .async_runner import AsyncPolicyRunner
from .executors import DEFAULT_ALPHA, TemporalEnsembler
from .history import HistoryBuffer
from .interface import Policy
from .node_config import PolicyNodeConfig
from .variation import VariationApplier

log = logging.getLogger("sai.policy")
TICK_PARTS = ("state", "torques", "executed")
MAX_ARRIVING = 8


class PolicyNode:
    def __init__(
        self,
        policy: Policy,
        robot: str,
        bus: Bus,
        name: str = "",
        cameras: tuple[str, ...] = (),
        console: str = "console",
        alpha: float = DEFAULT_ALPHA,
        checkpoint: str = "",
        sha256: str = "",
        backbone: str = "",
        lockstep: bool = False,
    ) -> None:
        self.policy = policy
        self.robot = robot
        self.name = name or f"policy-{robot}"
        self.bus = bus
        self.cameras = cameras
        self.console = console
        self.history = HistoryBuffer(start=policy.history_start)
        self.ensembler = TemporalEnsembler(policy.chunk, alpha)
        self.runner = AsyncPolicyRunner(policy)
        self.variation = VariationApplier()
        self._identity = (checkpoint, sha256, backbone or type(policy).__name__)
        self.received_keys: set[str] = set()  # every key this node was sent: the isolation proof
        self._lock = threading.Lock()
        self._tick_lock = threading.Lock()  # one tick at a time, in stamp order
        self._arriving: dict[int, dict[str, object]] = {}  # stamp -> the parts of that tick in so far
        self._last_stamp_ns = -1
        self._last_state: m.RobotState | None = None  # of the previous tick run (to see a reset)
        self.skipped = 0  # ticks that completed after a newer one had run
        self._frames: dict[str, np.ndarray] = {}
        self._tick = -1
        self._held = False
        self._proposals = bus.publisher(t.PROPOSAL, policy=self.name)
        self._proposal_key = t.PROPOSAL.key(policy=self.name)
        self.proposed = 0
        self.lockstep = lockstep
        self._participant: LockstepParticipant | None = None

    def start(self) -> None:
        robot = self.robot
        self.bus.subscribe(t.STATE, self._on_state, robot=robot, expected_robot=robot)
        self.bus.subscribe(t.TORQUES, self._on_torques, robot=robot, expected_robot=robot)
        self.bus.subscribe(t.EXECUTED, self._on_executed, robot=robot, expected_robot=robot)
        for camera in self.cameras:
            owner = m.ENV_ID if camera == "top" else robot
            self.bus.subscribe(t.CAMERA, self._on_frame, robot=owner, camera=camera)
        self.bus.subscribe(t.CONSOLE_STATUS, self._on_console, console=self.console)
        self.bus.serve(t.POLICY_CONFIGURE, self._on_configure, policy=self.name)
        self.bus.serve(t.POLICY_DESCRIBE, lambda _request: self.description(), policy=self.name)
        self.bus.declare_alive(t.Role.POLICY, self.name)
        if self.lockstep:
            self._participant = LockstepParticipant(self.bus, self.name)

    def description(self) -> m.PolicyDescription:
        checkpoint, sha256, backbone = self._identity
        return m.PolicyDescription(
            header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=self.robot),
            policy=self.name,
            robot=self.robot,
            checkpoint=checkpoint,
            sha256=sha256,
            backbone=backbone,
            variation=self.variation.variation,
        )

    def _on_configure(self, request: m.PolicyConfigure) -> m.PolicyDescription:
        """A deployment starts: the new variation, and a fresh start (the scene may have been
        reset since the last one: an old history or chunk would act on a world that is gone)."""
        self._start_afresh(request.variation)
        log.info("%s: deployed with variation %s", self.name, request.variation)
        return self.description()

    def _start_afresh(self, variation: m.DeploymentVariation) -> None:
        with self._lock:
            self.variation.configure(variation)
            self.history.reset()
            self.ensembler.reset()
        self.runner.restart(seed=variation.seed)

    def _seen(self, key: str) -> None:
        self.received_keys.add(key)

    def _on_state(self, state: m.RobotState, key: str) -> None:
        self._seen(key)
        self._arrive(state.header.stamp_ns, "state", state)

    def _on_torques(self, torques: m.ArmTorques, key: str) -> None:
        self._seen(key)
        self._arrive(torques.header.stamp_ns, "torques", torques)

    def _on_executed(self, executed: m.ExecutedCommand, key: str) -> None:
        self._seen(key)
        self._arrive(executed.header.stamp_ns, "executed", executed)

    def _arrive(self, stamp_ns: int, part: str, message: object) -> None:
        """A robot control tick is its state, torques and executed command of one stamp; they
        come on three keys and may arrive in any order. The tick runs once all three are in."""
        with self._lock:
            parts = self._arriving.setdefault(stamp_ns, {})
            parts[part] = message
            if len(parts) < len(TICK_PARTS):
                while len(self._arriving) > MAX_ARRIVING:  # parts of ticks that will never complete
                    self._arriving.pop(min(self._arriving))
                return
            del self._arriving[stamp_ns]
        with self._tick_lock:
            if stamp_ns <= self._last_stamp_ns:
                self.skipped += 1  # a newer tick already ran: this one is too late to answer
                return
            self._last_stamp_ns = stamp_ns
            sent = self._tick_once(parts["state"], parts["torques"], parts["executed"])  # type: ignore[arg-type]
            if self._participant is not None:
                self._participant.ack(stamp_ns, sent)

    def _on_frame(self, frame: m.CameraFrame, key: str) -> None:
        self._seen(key)
        image = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
        if image is not None:
            with self._lock:
                self._frames[frame.camera] = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def _on_console(self, status: m.ConsoleStatus, key: str) -> None:
        self._seen(key)
        held = status.held_robot == self.robot
        if self._held and not held:
            # A person handed control back: the chunks predicted before the intervention are
            # stale, so the ensembler and the pending answers go. The policy keeps its own state
            # (a stateful policy, such as a scripted one, carries on where it was rather than
            # starting the task over); only a new deployment resets it.
            with self._lock:
                self.ensembler.reset()
                self.variation.reset()
            self.runner.restart(reset_policy=False)
        self._held = held

    def _tick_once(self, state: m.RobotState, torques: m.ArmTorques, executed: m.ExecutedCommand) -> dict[str, int]:
        """One robot control tick: extend the history, ask the model, propose this tick's action.
        Returns what it published ({proposal key: seq}, or nothing)."""
        if m.first_after_reset(self._last_state, state):
            self._start_afresh(self.variation.variation)  # a new world: nothing of the old one applies
        self._last_state = state
        with self._lock:
            frames = dict(self._frames)
        if any(camera not in frames for camera in self.cameras):
            return {}
        self._tick += 1
        self.history.push(
            self._tick,
            np.array(state.position),
            np.array(state.velocity),
            np.array(executed.action),
            np.array(torques.torques),
            frames,
        )
        observation = self.history.observation()
        if self.lockstep:
            answered = self.runner.predict_now(observation, state.header.stamp_ns)
            predictions = [] if answered is None else [answered]
        else:
            self.runner.submit(observation, state.header.stamp_ns)
            predictions = self.runner.poll()
        latency_ms = 0.0
        with self._lock:
            for prediction in predictions:
                self.ensembler.add(prediction.tick, self.variation.warp(prediction.chunk))
                latency_ms = prediction.latency_s * 1e3
            action = self.ensembler.action(self._tick)
            if action is None:
                return {}  # no answer covers this tick yet: propose nothing, the console holds the robot
            delayed = self.variation.delay(state.header.stamp_ns, self.variation.perturb(action))
        if delayed is None:
            return {}
        stamp_ns, action = delayed
        header = m.Header(stamp_ns=stamp_ns, seq=self._proposals.seq.next(), robot=self.robot)
        self._proposals.put(
            m.PolicyProposal(
                header=header, action=np.clip(action, ACTION_LOW, ACTION_HIGH).tolist(), latency_ms=latency_ms
            )
        )
        self.proposed += 1
        return {self._proposal_key: header.seq}

    def close(self) -> None:
        if self._participant is not None:
            self._participant.close()
        self.runner.close()


def run_policy_node(config: PolicyNodeConfig) -> None:
    from .checkpoint_policy import CheckpointPolicy
    from .scripted import ScriptedPolicy

    policy: Policy
    if config.checkpoint is not None:
        import torch

        if config.threads:
            torch.set_num_threads(config.threads)
        trained = CheckpointPolicy(config.checkpoint)
        policy, cameras = trained, trained.cameras
        identity = (str(config.checkpoint.resolve()), trained.sha256, str(trained.record["backbone"]))
        threads = torch.get_num_threads()
        source = f"{config.checkpoint} (sha256 {trained.sha256[:12]}, {threads} torch thread{'s' * (threads > 1)})"
    else:
        knobs = {
            "speed": config.script_speed,
            "delay_s": config.script_delay_s,
            "ignore_partner": config.ignore_partner,
        }
        policy, cameras = ScriptedPolicy(config.scripted, config.robot, **knobs), ()  # type: ignore[arg-type]
        identity = ("", "", f"scripted:{config.scripted}")
        source = f"the scripted {config.scripted} policy"
    bus = Bus(config.bus)
    node = PolicyNode(
        policy,
        config.robot,
        bus,
        config.name,
        cameras,
        console=config.console,
        alpha=config.alpha,
        checkpoint=identity[0],
        sha256=identity[1],
        backbone=identity[2],
        lockstep=config.lockstep,
    )
    node.start()
    print(f"policy: {node.name} drives robot {config.robot} from {source}", flush=True)
    deadline = time.monotonic() + config.duration_s if config.duration_s > 0 else float("inf")
    try:
        while time.monotonic() < deadline:
            time.sleep(0.5)
            latencies = list(node.runner.latencies_s)
            if latencies:
                log.debug("median inference %.1f ms", 1e3 * float(np.median(latencies)))
    except KeyboardInterrupt:
        pass
    finally:
        node.close()
        bus.close()
