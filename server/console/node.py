"""The console on the bus: feeds the core with robot states, liveliness and teleop devices, runs
the 50 Hz command loop (the only publisher of robot commands) and serves the operator API."""

from __future__ import annotations

import logging
import threading
import time

import msgspec
import numpy as np

from datastore import channels as ch
from datastore.recorder import Recorder
from server.intervention.deploy import PolicyDeployer
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusError, TypedPublisher

from .config import ConsoleConfig
from .core import ConsoleCore, TickedCommand
from .episodes import EpisodeControl
from .health import StreamMonitor
from .operator_api import OperatorApi

log = logging.getLogger("sai.console")
ROBOT_PREFIX = t.liveliness_key(t.Role.ROBOT, "")


LOG_EVERY_S = 1.0  # console and backend status into the session log


class ConsoleNode:
    def __init__(self, config: ConsoleConfig, core: ConsoleCore, recorder: Recorder | None = None) -> None:
        self.config = config
        self.core = core
        self.recorder = recorder
        self.episodes = EpisodeControl(core, recorder, config.name, config.backend)
        self.bus = Bus(config.bus)
        self.monitor = StreamMonitor()
        self.states: dict[str, m.RobotState] = {}
        self.env: m.EnvState | None = None
        self.backend_status: m.BackendStatus | None = None
        self.frames: dict[str, m.CameraFrame] = {}
        self._commands: dict[str, TypedPublisher[m.RobotCommand]] = {
            robot: self.bus.publisher(t.COMMAND, robot=robot) for robot in core.robots
        }
        self._events = self.bus.publisher(t.EVENTS, source=config.name)
        self._status = self.bus.publisher(t.CONSOLE_STATUS, console=config.name)
        self.deployer = PolicyDeployer(self.bus, core, config.variation)
        self.api = OperatorApi(self.bus, core, self.episodes, config.name, self.status, self.deployer)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="console-control", daemon=True)
        self.ticks = 0
        self.loop_overruns = 0

    # ------------------------------------------------------------------ bus inputs
    def start(self) -> None:
        self.bus.watch_alive(t.liveliness_wildcard(t.Role.ROBOT), self._on_robot_alive)
        for robot in self.core.robots:
            self.bus.subscribe(t.STATE, self._on_state, robot=robot, expected_robot=robot)
            self.bus.subscribe(t.TORQUES, self._on_torques, robot=robot, expected_robot=robot)
            self.bus.subscribe(t.EXECUTED, self._on_executed, robot=robot, expected_robot=robot)
        self.bus.subscribe(t.ENV_STATE, self._on_env)
        self.bus.subscribe(t.EVENTS, self._on_event, key=t.EVENTS.wildcard())
        self.bus.subscribe(t.TELEOP, self._on_teleop, key=t.TELEOP.wildcard())
        self.bus.subscribe(t.PROPOSAL, self._on_proposal, key=t.PROPOSAL.wildcard())
        self.bus.subscribe(t.CAMERA, self._on_frame, key=t.CAMERA.wildcard())
        self.bus.subscribe(t.STATUS, self._on_backend_status, backend=self.config.backend)
        self.deployer.start()
        self.api.start()
        self.bus.declare_alive(t.Role.CONSOLE, self.config.name)
        self._thread.start()

    def _on_robot_alive(self, key: str, alive: bool) -> None:
        robot = key.removeprefix(ROBOT_PREFIX)
        if robot in self.core.robots:
            self.core.robot_online(robot, alive)
            if not alive:
                self.states.pop(robot, None)

    def _on_state(self, state: m.RobotState, key: str) -> None:
        self.monitor.seen(key, state.header.stamp_ns)
        self.states[state.header.robot] = state
        self.core.update_state(state.header.robot, np.array(state.position))
        self._record(ch.STATE.key(state.header.robot), state)

    def _on_torques(self, torques: m.ArmTorques, key: str) -> None:
        self._record(ch.TORQUES.key(torques.header.robot), torques)

    def _on_executed(self, executed: m.ExecutedCommand, key: str) -> None:
        self._record(ch.EXECUTED.key(executed.header.robot), executed)

    def _on_env(self, env: m.EnvState, key: str) -> None:
        self.monitor.seen(key, env.header.stamp_ns)
        self.env = env
        self._record(ch.ENV_STATE.key(), env)

    def _on_event(self, event: m.Event, key: str) -> None:
        if event.source != self.config.name and self.recorder is not None:  # ours are recorded as sent
            self.recorder.record_event(event)

    def _record(self, topic: str, message: msgspec.Struct) -> None:
        if self.recorder is not None:
            self.recorder.record(topic, message)

    def _on_teleop(self, command: m.TeleopCommand, key: str) -> None:
        self.monitor.seen(key, command.header.stamp_ns)
        device = key.split("/")[-2]
        self.core.offer_device_command(device, command.header.robot, np.array(command.action))

    def _on_proposal(self, proposal: m.PolicyProposal, key: str) -> None:
        self.monitor.seen(key, proposal.header.stamp_ns)
        policy = key.split("/")[-2]
        if self.core.offer_policy_action(policy, proposal.header.robot, np.array(proposal.action)):
            self._record(ch.POLICY.key(proposal.header.robot), proposal)  # the deployed one's only

    def _on_frame(self, frame: m.CameraFrame, key: str) -> None:
        self.monitor.seen(key, frame.header.stamp_ns)
        self.frames[key] = frame
        if self.recorder is not None:
            self.recorder.record_frame(ch.CAMERA.key(frame.header.robot, frame.camera), frame)

    def _on_backend_status(self, status: m.BackendStatus, key: str) -> None:
        self.backend_status = status
        if self.recorder is not None:
            self.recorder.log(ch.BACKEND_STATUS.key(), status)

    # ------------------------------------------------------------------ outputs
    def status(self) -> m.ConsoleStatus:
        core = self.core
        holder = core.holder
        episode = self.episodes.state()
        return m.ConsoleStatus(
            header=m.Header(stamp_ns=time.time_ns(), seq=self._status.seq.next(), robot=m.ENV_ID),
            console=self.config.name,
            holder_client=holder.client if holder else "",
            holder_operator=holder.operator if holder else "",
            held_robot=holder.robot if holder else "",
            source=core.source if holder else "",
            estop=core.estop,
            input_fresh=core.input_fresh(),
            robots_online=core.ready_robots(),
            clamped=core.limiter.clamp_counts(),
            token_required=core.token is not None,
            episode=episode.index,
            episode_stage=episode.stage,
            recording_error=episode.error,
            policies={robot: policy.device for robot, policy in core.policies.items()},
            correction=[int(d) for d in np.flatnonzero(core.correction)] if holder else [],
            paused=core.pause_left(),
            stage=core.stage_name,
            override=bool(holder and holder.override),
        )

    def _publish_commands(self, commands: dict[str, TickedCommand]) -> None:
        for robot, ticked in commands.items():
            pub = self._commands[robot]
            header = m.Header(stamp_ns=time.time_ns(), seq=pub.seq.next(), robot=robot)
            command = m.RobotCommand(header=header, action=ticked.action.tolist())
            pub.put(command)
            if self.recorder is None:
                continue
            # The command, the mask and the operator's input share the command's stamp: one tick.
            self.recorder.record(ch.COMMAND.key(robot), command, header.stamp_ns)
            mask = m.InterventionMask(header=header, mask=ticked.human_dims.tolist(), label=ticked.label)
            self.recorder.record(ch.MASK.key(robot), mask, header.stamp_ns)
            if ticked.operator is not None:
                teleop = m.TeleopCommand(header=header, action=ticked.operator.tolist())
                self.recorder.record(ch.TELEOP.key(robot), teleop, header.stamp_ns)
            if ticked.policy is not None:
                used = m.PolicyProposal(header=header, action=ticked.policy.tolist())
                self.recorder.record(ch.POLICY_ACTION.key(robot), used, header.stamp_ns)

    def _publish_events(self) -> None:
        for event in self.core.drain_events():
            log.info("%s %s", event.kind, event.detail)
            message = m.Event(
                header=m.Header(stamp_ns=time.time_ns(), seq=self._events.seq.next(), robot=m.ENV_ID),
                source=self.config.name,
                kind=event.kind,
                detail=event.detail,
            )
            self._events.put(message)
            if self.recorder is not None:
                self.recorder.record_event(message)

    def _loop(self) -> None:
        period = 1.0 / self.config.control_hz
        next_tick = time.monotonic()
        status_every = max(1, round(self.config.control_hz / 10))
        log_every = max(1, round(self.config.control_hz * LOG_EVERY_S))
        while not self._stop.is_set():
            self._publish_commands(self.core.tick_detailed())
            self._publish_events()
            self.ticks += 1
            if self.ticks % status_every == 0:
                status = self.status()
                self._status.put(status)
                if self.recorder is not None and self.ticks % log_every == 0:
                    self.recorder.log(ch.CONSOLE_STATUS.key(), status)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                self.loop_overruns += 1
                if delay < -0.25:
                    next_tick = time.monotonic()

    def description(self, timeout_s: float = 2.0) -> m.DescriptionReply | None:
        request = m.DescriptionRequest(header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID))
        try:
            return self.bus.request(
                t.DESCRIPTION, request, m.DescriptionReply, timeout_s=timeout_s, backend=self.config.backend
            )
        except BusError as error:
            log.info("no scene description yet: %s", error)
            return None

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        # Leave nothing moving: one stop command for whatever was commanded last.
        self.core.estop_all("console", reason="console_stopping")
        self._publish_commands(self.core.tick_detailed())
        self._publish_events()
        self.bus.close()
        if self.recorder is not None:
            self.recorder.close()  # an episode still open ends as "aborted"
