"""The MuJoCo backend on the bus: commands in, state/torques/cameras/env state out.

One loop thread owns the world. Zenoh callbacks only validate and hand commands to each
robot's CommandGate; queries that change the world (reset, step) are queued to the loop.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, TypedPublisher
from server.protocol.codec import Rejected
from server.protocol.layout import ACTION_DIM, ACTION_HIGH, ACTION_LOW, BASE, max_step

from .cameras import CameraStream, CameraWorker, EncodedFrame, Snapshot
from .command_gate import CommandGate
from .config import SimConfig
from .scene_spec import SceneSpec, load_scene_spec
from .scenes import build_scene
from .status_line import StatusLine
from .world import SimWorld

log = logging.getLogger("sai.sim")
STEP_WAIT_S = 1.0  # lockstep: how long a step waits for the commands it names
_LOW, _HIGH = np.array(ACTION_LOW), np.array(ACTION_HIGH)


def load_world(config: SimConfig) -> SimWorld:
    if config.mjcf is not None:
        if config.mapping is None:
            raise ValueError("--mjcf needs --mapping: a JSON file mapping its actuators to the 17 dims")
        spec: SceneSpec = load_scene_spec(config.mapping)
        xml = config.mjcf.read_text()
        assets = _load_assets(config.mjcf.parent)
        return SimWorld(xml, spec, assets=assets, control_hz=config.control_hz)
    build = build_scene(config.task, human_for=config.human_for if config.partner == "human" else None)
    return SimWorld(build.xml, build.spec, control_hz=config.control_hz)


def _load_assets(folder: Path) -> dict[str, bytes]:
    suffixes = {".stl", ".obj", ".msh", ".png", ".xml"}
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in folder.rglob("*")
        if p.is_file() and p.suffix.lower() in suffixes and p.stat().st_size < 32 * 1024 * 1024
    }


def _camera_key(name: str, mask: bool) -> str:
    return f"{name}_partner_mask" if mask else name


@dataclass
class _RobotIO:
    gate: CommandGate
    state: TypedPublisher[m.RobotState]
    torques: TypedPublisher[m.ArmTorques]
    executed: TypedPublisher[m.ExecutedCommand]
    hold_action: np.ndarray | None = None
    holding: bool = True
    hold_reason: str = "startup"
    last_executed: np.ndarray | None = None  # what the previous tick executed (hold or command)
    step_limited: int = 0  # ticks on which a command was executed short of itself at the step limit


class SimBackend:
    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.world = load_world(config)
        self.name = config.name
        self.lockstep = config.lockstep
        self._output_ns = 0  # stamp of the newest tick output published (a step must follow it)
        self._clock_base_ns = 0  # lockstep: simulated time before the last reset (stamps never rewind)
        self.bus = Bus(config.bus)
        self._tasks: queue.Queue[tuple[Callable[[], Any], Future[Any]]] = queue.Queue()
        self._stop = threading.Event()
        self._assets = _load_assets(config.mjcf.parent) if config.mjcf else {}
        max_age = config.max_command_age_ms / 1e3 if config.max_command_age_ms > 0 and not config.lockstep else None
        self._max_step = np.array(max_step(config.control_hz))
        self._is_base = np.isin(np.arange(ACTION_DIM), BASE)
        self.robots: dict[str, _RobotIO] = {}
        for robot in self.world.robots:
            self.robots[robot] = _RobotIO(
                gate=CommandGate(watchdog_s=config.watchdog_ms / 1e3, max_age_s=max_age),
                state=self.bus.publisher(t.STATE, robot=robot),
                torques=self.bus.publisher(t.TORQUES, robot=robot),
                executed=self.bus.publisher(t.EXECUTED, robot=robot),
            )
        self.env_pub = self.bus.publisher(t.ENV_STATE)
        self.events_pub = self.bus.publisher(t.EVENTS, source=self.name)
        self.status_pub = self.bus.publisher(t.STATUS, backend=self.name)
        self.streams = self._camera_streams()
        self._camera_pubs = {
            (s.owner, s.name, mask): self.bus.publisher(
                t.CAMERA, robot=s.owner, camera=s.name + ("_partner_mask" if mask else "")
            )
            for s in self.streams
            for mask in ((False, True) if s.partner_mask else (False,))
        }
        partner_geoms = self.world.partner.geom_ids if self.world.partner else frozenset()
        self.cameras = CameraWorker(self.world.model, self._publish_frame, partner_geoms, config.cameras.jpeg_quality)
        self.status_line = StatusLine(enabled=config.status_line)
        self._rtf = 0.0
        self._started = False

    # ------------------------------------------------------------------ clocks
    def now(self) -> tuple[float, int]:
        """(seconds for watchdog ages, integer ns for stamps) on this backend's clock."""
        if self.lockstep:
            sim_ns = self._clock_base_ns + self.world.sim_time_ns
            return sim_ns / 1e9, sim_ns
        return time.monotonic(), time.time_ns()

    # ------------------------------------------------------------------ setup
    def _camera_streams(self) -> tuple[CameraStream, ...]:
        cc = self.config.cameras
        if not cc.enabled:
            return ()
        hz = self.config.control_hz
        masks = cc.partner_masks and self.world.partner is not None
        streams = []
        if cc.top_hz > 0:
            every = max(1, round(hz / cc.top_hz))
            for name, cam in self.world.spec.shared_cameras.items():
                streams.append(CameraStream(m.ENV_ID, name, cam, cc.top_width, cc.top_height, every, masks))
        if cc.wrist_hz > 0:
            every = max(1, round(hz / cc.wrist_hz))
            for robot, spec in self.world.spec.robots.items():
                for name, cam in spec.cameras.items():
                    streams.append(CameraStream(robot, name, cam, cc.wrist_width, cc.wrist_height, every, masks))
        return tuple(streams)

    def start(self) -> None:
        """Join the bus: subscribers, queryables, liveliness. Call once before run()."""
        for robot, io in self.robots.items():
            self.bus.subscribe(t.COMMAND, self._command_handler(robot, io.gate), expected_robot=robot, robot=robot)
        self.bus.serve(t.RESET, self._on_reset, backend=self.name)
        self.bus.serve(t.STEP, self._on_step, backend=self.name)
        self.bus.serve(t.STATUS_QUERY, lambda _req: self.status(), backend=self.name)
        self.bus.serve(t.DESCRIPTION, lambda _req: self.description(), backend=self.name)
        self.cameras.start(self.streams)  # warm before any robot is on the bus
        self.bus.declare_alive(t.Role.BACKEND, self.name)
        for robot in self.robots:
            self.bus.declare_alive(t.Role.ROBOT, robot)
        self._started = True
        self._event("backend_started", task=self.world.spec.task, pacing=self.pacing)

    @property
    def pacing(self) -> str:
        return "lockstep" if self.lockstep else "realtime"

    def _command_handler(self, robot: str, gate: CommandGate) -> Callable[[m.RobotCommand, str], None]:
        def handle(command: m.RobotCommand, key: str) -> None:
            now_s, now_ns = self.now()
            try:
                gate.offer(command, now_s, now_ns)
            except Rejected as rejection:
                self.bus.stats.record(key, rejection)

        return handle

    # ------------------------------------------------------------------ queries
    def _on_loop(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        future: Future[Any] = Future()
        self._tasks.put((fn, future))
        return future.result(timeout=timeout_s)

    def _reply(self, ok: bool = True, error: str = "") -> m.Reply:
        _, now_ns = self.now()
        return m.Reply(
            header=m.Header(stamp_ns=now_ns, seq=0, robot=m.ENV_ID),
            ok=ok,
            error=error,
            tick=self.world.tick,
            sim_time_ns=self.world.sim_time_ns,
        )

    def _on_reset(self, request: m.ResetRequest) -> m.Reply:
        def do_reset() -> m.Reply:
            self.reset(request.seed, request.perturbation)
            return self._reply()

        return self._on_loop(do_reset)

    def _on_step(self, request: m.StepRequest) -> m.Reply:
        if not self.lockstep:
            return self._reply(False, "not a lockstep backend: start it with --lockstep")
        unknown = set(request.after_seq) - set(self.robots)
        if unknown:
            return self._reply(False, f"unknown robots {sorted(unknown)}")
        deadline = time.monotonic() + STEP_WAIT_S
        while any(self.robots[r].gate.last_seq < seq for r, seq in request.after_seq.items()):
            if time.monotonic() > deadline:
                return self._reply(False, f"commands {request.after_seq} did not arrive within {STEP_WAIT_S} s")
            time.sleep(0.0002)

        def do_steps() -> m.Reply:
            # On the loop thread, so that a reset cannot come between this check and the ticks.
            if request.after_output_ns and request.after_output_ns != self._output_ns:
                newest = self._output_ns
                return self._reply(
                    False, f"{m.STALE_STEP}: it follows {request.after_output_ns}, the newest is {newest}"
                )
            for _ in range(request.ticks):
                self.tick()
            return self._reply()

        return self._on_loop(do_steps, timeout_s=5.0 + request.ticks * 0.1)

    def reset(self, seed: int, perturbation: float) -> None:
        """Reset the world and publish one tick output of it: every robot holds its reset pose.
        Lockstep time does not rewind: the reset takes one control tick, so every tick output
        has its own stamp."""
        if self.lockstep:
            self._clock_base_ns += self.world.sim_time_ns + round(self.world.control_dt * 1e9)
        self.world.reset(seed, perturbation)
        executed: dict[str, tuple[np.ndarray, int]] = {}
        for robot, io in self.robots.items():
            io.gate.clear("reset")
            hold = np.clip(self.world.hold_action(robot), _LOW, _HIGH)
            io.holding, io.hold_reason, io.hold_action, io.last_executed = True, "reset", hold, hold
            executed[robot] = (hold, -1)
        self._event("reset", seed=str(seed), perturbation=f"{perturbation:g}")
        self._publish_tick_outputs(self.now()[1], executed)

    def status(self, seq: int = 0) -> m.BackendStatus:
        """`seq`: the published status's next number; a query's reply carries 0 (protocol section 2)."""
        now_s, now_ns = self.now()
        robots = {}
        for robot, io in self.robots.items():
            age = io.gate.last_command_age_s(now_s)
            robots[robot] = m.RobotHealth(
                holding=io.holding,
                hold_reason=io.hold_reason,
                watchdog_holds=io.gate.watchdog_holds,
                commands_accepted=io.gate.accepted,
                step_limited=io.step_limited,
                last_command_age_ms=-1.0 if age is None else age * 1e3,
            )
        return m.BackendStatus(
            header=m.Header(stamp_ns=now_ns, seq=seq, robot=m.ENV_ID),
            backend=self.name,
            pacing=self.pacing,
            tick=self.world.tick,
            sim_time_ns=self.world.sim_time_ns,
            real_time_factor=self._rtf,
            robots=robots,
            rejected=self.bus.stats.snapshot(),
            frames_published=self.cameras.rendered,
            frames_dropped=self.cameras.dropped,
            camera_error=self.cameras.error or "",
        )

    def description(self) -> m.DescriptionReply:
        return describe_world(self.world, self.name, self._assets, self.now()[1])

    # ------------------------------------------------------------------ the loop
    def tick(self) -> None:
        now_s, _ = self.now()
        executed: dict[str, tuple[np.ndarray, int]] = {}
        for robot, io in self.robots.items():
            decision = io.gate.decide(now_s)
            if decision.action is None:
                if io.hold_action is None:
                    io.hold_action = np.clip(self.world.hold_action(robot), _LOW, _HIGH)
                if not io.holding or io.hold_reason != decision.hold_reason:
                    self._event("hold_start", robot=robot, reason=decision.hold_reason)
                io.holding, io.hold_reason = True, decision.hold_reason
                action, seq = io.hold_action, -1
            else:
                if io.holding:
                    self._event("hold_end", robot=robot)
                io.holding, io.hold_reason, io.hold_action = False, "", None
                action, seq = self._within_step_limit(io, decision.action), decision.command_seq
            self.world.apply(robot, action)
            io.last_executed = action
            executed[robot] = (action, seq)
        for change in self.world.step():
            self._event("grasp" if change.grasped else "release", gripper=change.gripper, target=change.target)
        _, stamp_ns = self.now()
        self._publish_tick_outputs(stamp_ns, executed)
        due = [s for s in self.streams if self.world.tick % s.every_n_ticks == 0]
        if due:
            self.cameras.submit(Snapshot(self.world.tick, stamp_ns, self.world.data.qpos.copy(), tuple(due)))
            if self.lockstep:  # lockstep renders every due frame before the next tick: none drop
                self.cameras.wait_idle()

    def _within_step_limit(self, io: _RobotIO, action: np.ndarray) -> np.ndarray:
        """Move at most one step limit from what the previous tick executed. The console's
        commands are already within it, but two can arrive within one tick of ours when the two
        loops' phases drift: executing the newer one would move two steps at once. Braking (a
        base velocity towards zero) is not limited, nor is a hold: a stop stops now."""
        if io.last_executed is None:
            return action
        previous = io.last_executed
        braking = self._is_base & (np.abs(action) <= np.abs(previous)) & (action * previous >= 0)
        if (braking | (np.abs(action - previous) <= self._max_step + 1e-9)).all():  # rounding is not a step
            return action
        io.step_limited += 1
        return np.where(braking, action, np.clip(action, previous - self._max_step, previous + self._max_step))

    def _publish_tick_outputs(self, stamp_ns: int, executed: dict[str, tuple[np.ndarray, int]]) -> None:
        for robot, io in self.robots.items():
            position, velocity = self.world.robot_state(robot)
            io.state.put(
                m.RobotState(
                    header=m.Header(stamp_ns=stamp_ns, seq=io.state.seq.next(), robot=robot),
                    position=position.tolist(),
                    velocity=velocity.tolist(),
                    holding=io.holding,
                    hold_reason=io.hold_reason,
                )
            )
            io.torques.put(
                m.ArmTorques(
                    header=m.Header(stamp_ns=stamp_ns, seq=io.torques.seq.next(), robot=robot),
                    torques=self.world.arm_torques(robot).tolist(),
                )
            )
            if robot in executed:
                action, seq = executed[robot]
                io.executed.put(
                    m.ExecutedCommand(
                        header=m.Header(stamp_ns=stamp_ns, seq=io.executed.seq.next(), robot=robot),
                        action=action.tolist(),
                        command_seq=seq,
                        holding=seq < 0,
                    )
                )
        self.env_pub.put(self.env_state(stamp_ns))
        self._output_ns = stamp_ns

    def env_state(self, stamp_ns: int) -> m.EnvState:
        return env_state_of(self.world, stamp_ns, self.env_pub.seq.next())

    def _publish_frame(self, frame: EncodedFrame) -> None:
        stream = frame.stream
        pub = self._camera_pubs[(stream.owner, stream.name, frame.mask)]
        pub.put(
            m.CameraFrame(
                header=m.Header(stamp_ns=frame.stamp_ns, seq=pub.seq.next(), robot=stream.owner),
                camera=stream.name + ("_partner_mask" if frame.mask else ""),
                encoding=frame.encoding,
                width=frame.width,
                height=frame.height,
                data=frame.data,
            )
        )

    def _event(self, kind: str, **detail: str) -> None:
        _, now_ns = self.now()
        self.events_pub.put(
            m.Event(
                header=m.Header(stamp_ns=now_ns, seq=self.events_pub.seq.next(), robot=m.ENV_ID),
                source=self.name,
                kind=kind,
                detail=detail,
            )
        )

    def _drain_tasks(self, block_s: float = 0.0) -> None:
        try:
            fn, future = self._tasks.get(timeout=block_s) if block_s > 0 else self._tasks.get_nowait()
        except queue.Empty:
            return
        while True:
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn())
                except Exception as error:
                    future.set_exception(error)
            try:
                fn, future = self._tasks.get_nowait()
            except queue.Empty:
                return

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> None:
        """Run until stop() or config.duration_s; then leave the bus."""
        if not self._started:
            self.start()
        wall_start = time.monotonic()
        deadline = wall_start + self.config.duration_s if self.config.duration_s > 0 else float("inf")
        next_tick = time.monotonic()
        next_status = wall_start + 1.0
        window = (time.monotonic(), self.world.data.time)
        try:
            while not self._stop.is_set() and time.monotonic() < deadline:
                if self.lockstep:
                    self._drain_tasks(block_s=0.05)
                else:
                    self._drain_tasks()
                    self.tick()
                    next_tick += self.world.control_dt
                    delay = next_tick - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    elif delay < -0.25:  # far behind (a stall): resynchronise, do not burst
                        next_tick = time.monotonic()
                now = time.monotonic()
                if now >= next_status:
                    self._rtf = (self.world.data.time - window[1]) / max(now - window[0], 1e-9)
                    window = (now, self.world.data.time)
                    next_status = now + 1.0
                    status = self.status(self.status_pub.seq.next())
                    self.status_pub.put(status)
                    self.status_line.show(status)
        finally:
            self.close()

    def close(self) -> None:
        self.status_line.finish()
        with contextlib.suppress(Exception):  # the session may already be closed
            self._event("backend_stopping")
        self.cameras.stop()
        self.bus.close()


def env_state_of(world: SimWorld, stamp_ns: int, seq: int) -> m.EnvState:
    """The privileged environment state of the world now (for display and evaluation)."""
    spec = world.spec
    grasps = [m.Grasp(gripper=g, target=target) for g, target in sorted(world.grasps.held.items())]
    if spec.partner is not None:
        grasps += [m.Grasp(gripper=g.gripper, target=g.target) for g in spec.partner.grasps]
    cloth = world.cloth_vertices()
    return m.EnvState(
        header=m.Header(stamp_ns=stamp_ns, seq=seq, robot=m.ENV_ID),
        task=spec.task,
        object_pose=world.object_pose().tolist(),
        cloth_vertices=cloth.ravel().tolist(),
        cloth_shape=[spec.cloth.rows, spec.cloth.cols] if spec.cloth else [],
        grasps=grasps,
    )


def describe_world(world: SimWorld, backend: str, assets: dict[str, bytes], stamp_ns: int) -> m.DescriptionReply:
    """The scene as the description query answers it: MJCF, assets, each robot's 17-dim mapping."""
    spec = world.spec
    robots = [
        m.RobotDescription(
            robot=r,
            actuators=list(rs.actuators),
            state_joints=[
                *rs.base_joints,
                *rs.arm_joints[:6],
                rs.grippers[0].joint,
                *rs.arm_joints[6:],
                rs.grippers[1].joint,
            ],
            cameras=sorted(rs.cameras),
            grip_sites=[g.site for g in rs.grippers],
            gripper_qpos_open=[g.qpos_open for g in rs.grippers],
            gripper_qpos_closed=[g.qpos_closed for g in rs.grippers],
        )
        for r, rs in spec.robots.items()
    ]
    return m.DescriptionReply(
        header=m.Header(stamp_ns=stamp_ns, seq=0, robot=m.ENV_ID),
        backend=backend,
        task=spec.task,
        mjcf=world.xml,
        assets=assets,
        robots=robots,
        control_hz=1.0 / world.control_dt,
    )
