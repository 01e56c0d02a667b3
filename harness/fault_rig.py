"""The rig every fault is injected into: a recorded Stage-3 episode as a user runs one. The real-time
simulator, a recording console and two scripted policy nodes (`sai-console policy --scripted`),
each its own process; both policies deployed; an operator holding robot A and correcting its base
dims from a bus teleop device at 50 Hz (the policy keeps A's arms), in an episode.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from server.protocol import topics as t

from .clock_step import SteppableClock
from .processes import (
    BackendProcess,
    ConsoleProcess,
    OperatorClient,
    RobotClient,
    console_process,
    recorded_events,
    sim_process,
    spawn_cli,
    stop_process,
    wait_until,
)

TICK_MS = 20.0
SETTLE_S = 1.5  # of the episode before a fault, and of watching after it
DEVICE = "rig"
BASE_DIMS = [0, 1, 2]
CORRECTION_VX = 0.05  # the operator's base correction: slow enough to stay in the scene for the run


@dataclass(frozen=True)
class FaultResult:
    fault: str
    happened: str  # what the robots and the console did, in words with the figure
    figure_ms: float  # the time that figure is
    bound_ms: float  # what the docs promise it within
    lost: str  # what the recording lost of what came before the fault
    moved_on_bad_input: bool  # a robot moved on stale or invalid input, or after its driver went
    records_why: bool = True  # the episode's events say what happened

    @property
    def within(self) -> bool:
        return self.figure_ms <= self.bound_ms


@dataclass
class Intervener:
    """The operator's device: robot A's hold pose with the base creeping forward, at 50 Hz."""

    operator: OperatorClient
    action: np.ndarray
    last_sent_ns: int = 0
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="intervener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.last_sent_ns = time.time_ns()
            self.operator.teleop(DEVICE, "A", self.action, stamp_ns=self.last_sent_ns)
            self._stop.wait(0.02)

    def stop(self) -> int:
        """Fall silent; returns the stamp of the last command sent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        return self.last_sent_ns


@dataclass
class FaultRig:
    backend: BackendProcess
    console: ConsoleProcess
    policies: dict[str, subprocess.Popen[bytes]]  # robot -> its policy node's process
    robots: RobotClient
    operator: OperatorClient
    device: Intervener
    tmp: Path
    clock: SteppableClock  # steps the wall clock of the node stage3_rig was told to

    def episode_events(self) -> list[dict]:
        """The events of the (one) finished episode of this rig's dataset."""
        (episode,) = sorted(Path(self.console.dataset, "episodes").glob("*.mcap"))
        return recorded_events(episode)


def policy_name(robot: str) -> str:
    return f"pi-{robot}"


@contextlib.contextmanager
def stage3_rig(tmp_path: Path, stepped: str = "", dataset: Path | None = None) -> Iterator[FaultRig]:
    """`stepped`: the node ("simulator", "console" or a robot's policy node, "A" or "B") whose
    wall clock the rig's `clock` steps ("": none); `dataset`: where the console records (a
    fresh directory under tmp_path by default)."""
    tmp = str(tmp_path)
    clock = SteppableClock(tmp_path / "clock-offset")
    clock.step(0.0)
    env = {node: clock.env() if node == stepped else {} for node in ("simulator", "console", "A", "B")}
    with (
        sim_process("--cameras.no-enabled", tmp_path=tmp, extra_env=env["simulator"]) as backend,
        console_process(
            backend, tmp_path=tmp, extra_env=env["console"], dataset=str(dataset) if dataset else None
        ) as console,
    ):
        policies: dict[str, subprocess.Popen[bytes]] = {}
        robots = RobotClient(backend)
        device: Intervener | None = None
        try:
            for robot in ("A", "B"):
                argv = ["policy", "--robot", robot, "--scripted", "painting", "--name", policy_name(robot)]
                log_path, node_env = f"{tmp}/policy-{robot}.log", dict(os.environ, **env[robot])
                policies[robot] = spawn_cli([*argv, "--bus.connect", backend.endpoint], log_path, node_env)
            robots.wait_ready()
            operator = OperatorClient(robots.bus, "fault-operator")
            operator.wait_console()
            for robot in ("A", "B"):
                name = policy_name(robot)
                assert wait_until(lambda n=name: robots.bus.alive(t.Role.POLICY, n), 30.0, 0.1), f"{name} never came"
            _call(operator, "set_stage", stage="stage3")
            for robot in ("A", "B"):
                _call(operator, "run_policy", robot=robot, source=policy_name(robot))
            _call(operator, "take_control", robot="A", operator="Fay", dims=BASE_DIMS)
            _call(operator, "select_source", source=f"bus:{DEVICE}")
            action = robots.hold_pose_action("A")
            action[0] = CORRECTION_VX
            device = Intervener(operator, action)
            device.start()
            _call(operator, "episode_start", seed=1)
            yield FaultRig(backend, console, policies, robots, operator, device, tmp_path, clock)
        finally:
            if device is not None:
                device.stop()
            robots.close()
            for process in policies.values():
                stop_process(process)


def _call(client: OperatorClient, action: str, **request: object) -> None:
    reply = client.call(action, **request)  # type: ignore[arg-type]
    assert reply.ok, f"{action}: {reply.error}"


def stop_episode(rig: FaultRig) -> list[dict]:
    reply = rig.operator.call("episode_stop", outcome="failure")
    assert reply.ok, reply.error
    return rig.episode_events()
