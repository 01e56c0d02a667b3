"""The console on the bus: feeds the core with robot states, liveliness and teleop devices, runs
the 50 Hz command loop (the only publisher of robot commands) and serves the operator API.

In a lockstep session (a LockstepClock given) the loop is driven by the backend's tick outputs
instead of the wall clock (lockstep.py): every stamp the console writes, and the core's clock,
are simulated time, and the recording's log times are the messages' own stamps."""

from __future__ import annotations

import logging
import threading
import time

import msgspec
import numpy as np

from datastore import channels as ch
from datastore.recorder import Recorder
from server.console.deploy import PolicyDeployer
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusError, TypedPublisher

from .config import ConsoleConfig
from .core import ConsoleCore, TickedCommand
from .episodes import EpisodeControl
from .health import StreamMonitor
from .lockstep import LockstepBarrier, LockstepClock, TickRecorder
from .operator_api import OperatorApi

log = logging.getLogger("sai.console")
ROBOT_PREFIX = t.liveliness_key(t.Role.ROBOT, "")


LOG_EVERY_S = 1.0  # console and backend status into the session log


class ConsoleNode:
    def __init__(
        self,
        config: ConsoleConfig,
        core: ConsoleCore,
        recorder: Recorder | None = None,
        clock: LockstepClock | None = None,
    ) -> None:
        self.config = config
        self.clock = clock
        self.core = core
        self.recorder = recorder
        self.episodes = EpisodeControl(core, recorder, config.name, config.backend)
        self.bus = Bus(config.bus)
        self.barrier = LockstepBarrier(self.bus, config.lockstep_wait_s) if clock is not None else None
        self.tick_recorder = TickRecorder(recorder) if recorder is not None and clock is not None else None
        self._latest_ns: dict[str, int] = {}  # tick-output topic -> newest stamp received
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
        loop = self._loop if self.barrier is None else self._lockstep_loop
        self._thread = threading.Thread(target=loop, name="console-control", daemon=True)
        self.ticks = 0
        self.loop_overruns = 0
        self.step_failures = 0  # lockstep: step queries that failed or were refused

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
        if self.barrier is not None:
            self.barrier.start()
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
        previous = self.states.get(state.header.robot)
        self.states[state.header.robot] = state
        if m.first_after_reset(previous, state):  # the reset's own output may arrive before its event
            self.core.scene_reset(state.header.stamp_ns)
        self.core.update_state(state.header.robot, np.array(state.position), state.header.stamp_ns)
        self._record(ch.STATE.key(state.header.robot), state)

    def _on_torques(self, torques: m.ArmTorques, key: str) -> None:
        self._record(ch.TORQUES.key(torques.header.robot), torques)

    def _on_executed(self, executed: m.ExecutedCommand, key: str) -> None:
        self._record(ch.EXECUTED.key(executed.header.robot), executed)

    def _on_env(self, env: m.EnvState, key: str) -> None:
        self.monitor.seen(key, env.header.stamp_ns)
        self.env = env
        self._record(ch.ENV_STATE.key(), env)
        if self.barrier is not None:
            self.barrier.on_output(env)

    def _on_event(self, event: m.Event, key: str) -> None:
        if event.kind == "reset" and event.source == self.config.backend:
            self.core.scene_reset(event.header.stamp_ns)
        if event.source != self.config.name and self.recorder is not None:  # ours are recorded as sent
            self.recorder.record_event(event, self._log_ns(event.header.stamp_ns))

    def _record(self, topic: str, message: msgspec.Struct) -> None:
        if self.recorder is None:
            return
        stamp_ns: int = message.header.stamp_ns  # type: ignore[attr-defined]
        if self.tick_recorder is not None:
            self._latest_ns[topic] = max(self._latest_ns.get(topic, -1), stamp_ns)
            self.tick_recorder.hold(topic, message, stamp_ns)
        else:
            self.recorder.record(topic, message)

    def _tick_output_in(self, stamp_ns: int) -> bool:
        """Every robot on the bus has delivered its state, torques and executed command of the tick
        output stamped `stamp_ns` (the EnvState, which closes it, is in: the barrier saw it)."""
        topics = [c.key(r) for r in self.core.ready_robots() for c in (ch.STATE, ch.TORQUES, ch.EXECUTED)]
        if self.tick_recorder is None:  # not recording: only the states matter (the core's measured pose)
            states = dict(self.states)
            return all(r in states and states[r].header.stamp_ns >= stamp_ns for r in self.core.ready_robots())
        return all(self._latest_ns.get(topic, -1) >= stamp_ns for topic in topics)

    def _log_ns(self, stamp_ns: int) -> int | None:
        """Lockstep recordings are on the simulated clock: a message's log time is its stamp.
        Real time: None, the recorder's receive time."""
        return stamp_ns if self.clock is not None else None

    def _stamp_ns(self) -> int:
        """The stamp of what the console sends now: the tick's simulated time in lockstep."""
        return self.clock.stamp_ns if self.clock is not None else time.time_ns()

    def _on_teleop(self, command: m.TeleopCommand, key: str) -> None:
        self.monitor.seen(key, command.header.stamp_ns)
        device = key.split("/")[-2]
        self.core.offer_device_command(device, command.header.robot, np.array(command.action))
        if self.barrier is not None:
            self.barrier.received(key, command.header.seq)

    def _on_proposal(self, proposal: m.PolicyProposal, key: str) -> None:
        self.monitor.seen(key, proposal.header.stamp_ns)
        policy = key.split("/")[-2]
        robot, stamp_ns = proposal.header.robot, proposal.header.stamp_ns
        if self.core.offer_policy_action(policy, robot, np.array(proposal.action), stamp_ns):
            self._record(ch.POLICY.key(robot), proposal)  # the deployed one's only
        if self.barrier is not None:
            self.barrier.received(key, proposal.header.seq)

    def _on_frame(self, frame: m.CameraFrame, key: str) -> None:
        self.monitor.seen(key, frame.header.stamp_ns)
        self.frames[key] = frame
        if self.recorder is not None:
            topic = ch.CAMERA.key(frame.header.robot, frame.camera)
            self.recorder.record_frame(topic, frame, self._log_ns(frame.header.stamp_ns))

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
            header=m.Header(stamp_ns=self._stamp_ns(), seq=self._status.seq.next(), robot=m.ENV_ID),
            console=self.config.name,
            holder_client=holder.client if holder else "",
            holder_operator=holder.operator if holder else "",
            held_robot=holder.robot if holder else "",
            source=core.source if holder else "",
            estop=core.estop,
            input_fresh=core.input_fresh(),
            robots_online=core.ready_robots(),
            clamped=core.limiter.clamp_counts(),
            token_required=core.access.token is not None,
            episode=episode.index,
            episode_stage=episode.stage,
            recording_error=episode.error,
            policies={robot: policy.device for robot, policy in core.policies.items()},
            correction=[int(d) for d in np.flatnonzero(core.correction)] if holder else [],
            paused=core.pause_left(),
            stage=core.stage_name,
            override=bool(holder and holder.override),
            lockstep=self.barrier.joined() if self.barrier is not None else [],
            task=self.episodes.task,
            bad_tokens=core.access.bad_tokens,
            rate_limited=core.access.rate_limited,
            rejected=self.bus.stats.snapshot(),
        )

    def _publish_commands(self, commands: dict[str, TickedCommand]) -> dict[str, int]:
        """Publish (and record) one tick's commands; returns each robot's command seq."""
        sent: dict[str, int] = {}
        for robot, ticked in commands.items():
            pub = self._commands[robot]
            header = m.Header(stamp_ns=self._stamp_ns(), seq=pub.seq.next(), robot=robot)
            command = m.RobotCommand(header=header, action=ticked.action.tolist())
            pub.put(command)
            sent[robot] = header.seq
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
        return sent

    def _publish_events(self) -> None:
        for event in self.core.drain_events():
            log.info("%s %s", event.kind, event.detail)
            message = m.Event(
                header=m.Header(stamp_ns=self._stamp_ns(), seq=self._events.seq.next(), robot=m.ENV_ID),
                source=self.config.name,
                kind=event.kind,
                detail=event.detail,
            )
            self._events.put(message)
            if self.recorder is not None:
                self.recorder.record_event(message)

    def _control_tick(self) -> dict[str, int]:
        """One tick of the core: commands and events out, the status every tenth of a second."""
        sent = self._publish_commands(self.core.tick_detailed())
        self._publish_events()
        self.ticks += 1
        status_every = max(1, round(self.config.control_hz / 10))
        if self.ticks % status_every == 0:
            status = self.status()
            self._status.put(status)
            if self.recorder is not None and self.ticks % max(1, round(self.config.control_hz * LOG_EVERY_S)) == 0:
                self.recorder.log(ch.CONSOLE_STATUS.key(), status)
        return sent

    def _lockstep_loop(self) -> None:
        """Each tick output of the backend, once every participant has answered it: tick the core
        at its simulated time, then step the backend after the commands just sent."""
        assert self.barrier is not None and self.clock is not None
        seen: int | None = None
        while not self._stop.is_set():
            output = self.barrier.next_output(seen, self._stop, lambda: self._step({}), self._tick_output_in)
            if output is None:
                return
            seen, self.clock.stamp_ns = output
            if self.tick_recorder is not None:
                self.tick_recorder.tick(self.clock.stamp_ns)
            sent = self._control_tick()
            # A failed step (backend gone, busy, or a lost reply) is asked again until the next
            # tick output shows up: the core never ticks twice on one output.
            stamp_ns = self.clock.stamp_ns
            while not self._step(sent, stamp_ns) and not self._stop.wait(0.2) and not self.barrier.output_after(seen):
                pass

    def _step(self, after_seq: dict[str, int], after_output_ns: int = 0) -> bool:
        """Step the backend once; True when done or not to be asked again (a reset has replaced
        the output it follows: the reset's output is the next to tick)."""
        request = m.StepRequest(
            header=m.Header(stamp_ns=self._stamp_ns(), seq=0, robot=m.ENV_ID),
            ticks=1,
            after_seq=after_seq,
            after_output_ns=after_output_ns,
        )
        try:
            reply = self.bus.request(t.STEP, request, m.Reply, timeout_s=5.0, backend=self.config.backend)
        except BusError as error:
            self.step_failures += 1
            log.warning("lockstep: step of backend %r failed: %s", self.config.backend, error)
            return False
        if not reply.ok and reply.error.startswith(m.STALE_STEP):
            log.info("lockstep: backend %r reset before the step after tick %d", self.config.backend, after_output_ns)
            return True
        if not reply.ok:
            self.step_failures += 1
            log.warning("lockstep: backend %r refused a step: %s", self.config.backend, reply.error)
        return reply.ok

    def _loop(self) -> None:
        period = 1.0 / self.config.control_hz
        next_tick = time.monotonic()
        while not self._stop.is_set():
            self._control_tick()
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
