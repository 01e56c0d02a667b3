"""A scripted operator on the bus: drives the console exactly as a person's tools do.

It declares its operator-API liveliness token, takes control of a robot under an operator
name, selects its own bus teleop device as the source and streams TeleopCommand targets from a
Demonstrator, fed with the robot's published state and (as a person watching the scene would
see it) the simulator's EnvState. `tick()` sends one target, so a real-time loop (`run`) and a
lockstep driver use the same code: in lockstep the driver waits for each tick output
(`next_scene`), acts on it, and acks it naming what `sent()` says this operator published.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus
from server.protocol.lockstep import NEXT_OUTPUT_WAIT_S
from server.protocol.operator_client import OperatorClient

from .corrector import Corrector
from .demonstrator import TICK_S, Demonstrator


class OperatorError(RuntimeError):
    """The console refused what the scripted operator asked (the reply's error says why)."""


class ScriptedOperator:
    def __init__(self, bus: Bus, name: str, console: str = "console", token: str = "") -> None:
        self.bus = bus
        self.name = name
        self.device = f"{name}-rig"
        self.token = token
        self.client = OperatorClient(bus, name, console)
        self._lock = threading.Condition()
        self._states: dict[str, m.RobotState] = {}
        self._sent: dict[str, int] = {}  # teleop key -> seq, since the last sent()
        self._env: m.EnvState | None = None
        self._intervening = False  # correct_tick holds control
        self._subscriptions = [
            bus.subscribe(t.STATE, self._on_state, key=t.STATE.wildcard()),
            bus.subscribe(t.ENV_STATE, self._on_env),
        ]

    def _on_state(self, state: m.RobotState, _key: str) -> None:
        with self._lock:
            self._states[state.header.robot] = state
            self._lock.notify_all()

    def _on_env(self, env: m.EnvState, _key: str) -> None:
        with self._lock:
            self._env = env
            self._lock.notify_all()

    def call(self, action: str, **request: object) -> m.OperatorReply:
        reply = self.client.call(action, token=self.token, **request)  # type: ignore[arg-type]
        if not reply.ok:
            raise OperatorError(f"{action}: {reply.error}")
        return reply

    def take(self, robot: str, operator: str, dims: list[int] | None = None) -> None:
        """Take control of `robot` as `operator` (correcting `dims` only, on a policy rollout) and
        drive it from this operator's bus device."""
        self.call("take_control", robot=robot, operator=operator, dims=dims or [])
        self.call("select_source", source=f"bus:{self.device}")

    def release(self) -> None:
        self.call("release")
        self._intervening = False

    def latest(self, robot: str) -> m.RobotState | None:
        """The robot's newest published state, or None before its first."""
        with self._lock:
            return self._states.get(robot)

    def wait_state(self, robot: str, timeout_s: float = 10.0) -> m.RobotState:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                state = self._states.get(robot)
            if state is not None:
                return state
            time.sleep(0.01)
        raise OperatorError(f"no state from robot {robot} within {timeout_s:.0f} s")

    def wait_fresh(self, robots: tuple[str, ...], after_ns: int, timeout_s: float = 10.0) -> m.EnvState:
        """Wait until the robots' states and the scene are stamped at or after `after_ns` (on
        the backend's clock): after a reset, nothing from the world before it is acted on.
        Returns the scene."""
        with self._lock:
            if not self._lock.wait_for(lambda: self._fresh(robots, after_ns), timeout=timeout_s):
                raise OperatorError(
                    f"no state of robots {', '.join(robots)} since {after_ns} ns within {timeout_s:.0f} s"
                )
            assert self._env is not None
            return self._env

    def _fresh(self, robots: tuple[str, ...], after_ns: int) -> bool:
        stamps = [s.header.stamp_ns for r in robots if (s := self._states.get(r)) is not None]
        env = self._env
        scene_fresh = env is not None and env.header.stamp_ns >= after_ns
        return len(stamps) == len(robots) and min(stamps) >= after_ns and scene_fresh

    def next_scene(self, robots: tuple[str, ...], after_ns: int, timeout_s: float = NEXT_OUTPUT_WAIT_S) -> m.EnvState:
        """Lockstep: the first tick output newer than `after_ns`, once the scene and the robots'
        states of it are all in (they come on separate keys, in any order)."""
        with self._lock:
            if not self._lock.wait_for(lambda: self._scene_after(after_ns), timeout_s):
                raise OperatorError(f"no tick output after {after_ns} ns within {timeout_s:.0f} s")
            assert self._env is not None
            stamp_ns = self._env.header.stamp_ns
        return self.wait_fresh(robots, stamp_ns, timeout_s)

    def _scene_after(self, after_ns: int) -> bool:
        return self._env is not None and self._env.header.stamp_ns > after_ns

    def sent(self) -> dict[str, int]:
        """What this operator published since the last call (teleop key -> seq): a lockstep ack's `sent`."""
        with self._lock:
            sent, self._sent = self._sent, {}
            return sent

    def _teleop(self, robot: str, action: np.ndarray) -> None:
        key, seq = self.client.teleop(self.device, robot, action)
        with self._lock:
            self._sent[key] = seq

    def scene(self) -> m.EnvState | None:
        """The latest environment state (privileged: what a person watching the scene sees)."""
        with self._lock:
            return self._env

    def tick(self, robot: str, demonstrator: Demonstrator) -> np.ndarray:
        """One teleop target from the latest state and scene (and the lead robot's state, for a
        demonstrator that follows one), sent on this operator's device."""
        with self._lock:
            state, env = self._states.get(robot), self._env
            lead = self._states.get(demonstrator.lead) if demonstrator.lead else None
        if state is None:
            raise OperatorError(f"no state from robot {robot} yet")
        action = demonstrator.act(np.array(state.position), env, lead)
        self._teleop(robot, action)
        return action

    def run(self, robot: str, demonstrator: Demonstrator, timeout_s: float = 60.0) -> bool:
        """Stream the demonstration in real time at the control rate until it is done; False if
        it was still going after `timeout_s`."""
        self.wait_state(robot)
        next_tick = time.monotonic()
        deadline = next_tick + timeout_s
        while not demonstrator.done:
            if time.monotonic() > deadline:
                return False
            self.tick(robot, demonstrator)
            next_tick += TICK_S
            time.sleep(max(0.0, next_tick - time.monotonic()))
        return True

    def correct_tick(self, corrector: Corrector, operator: str, paused: bool = False) -> bool:
        """One tick of a Stage-3 operator watching the rollout: take control of the corrector's
        robot on exactly the dims it corrects when it steps in, send its target while it does,
        and release (hand back to the policy) when it is done. True while intervening."""
        robot, partner = corrector.robot, corrector.partner
        with self._lock:
            own, other, env = self._states.get(robot), self._states.get(partner), self._env
        if own is None or other is None or env is None:
            return False
        holding = self._intervening
        before = corrector.active
        correction = corrector.decide(own, other, env, paused)
        if correction is not None and not holding:
            self.take(robot, operator, dims=list(correction.dims))
        elif correction is not None and before is not None and correction.dims != before.dims:
            self.call("set_correction", dims=list(correction.dims))  # it took more dims on
        if correction is not None:
            self._teleop(robot, corrector.target())
        elif holding:
            self.release()
        self._intervening = correction is not None
        return self._intervening

    def close(self) -> None:
        for subscription in self._subscriptions:
            self.bus.undeclare(subscription)
        self.client.close()
