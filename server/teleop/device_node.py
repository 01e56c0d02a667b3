"""Teleop device nodes: a gamepad's events, or leader arms' joint readings, in; TeleopCommand on
the bus out.

While the deadman is held it publishes the pad's command at the control rate, arms held at the
robot's measured joints (from its state); on release it publishes one command with the base
still at once, then nothing, so the console's next tick takes the stop as the operator's input
(the base then slows at the protocol's step limit) and its device timeout holds the robot after.
Nothing is sent before the robot's first state arrives.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable

import numpy as np

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus

from .gamepad import GamepadState, InputEvent
from .leader_arm import LeaderArmCalibration

log = logging.getLogger("sai.teleop")


class GamepadNode:
    def __init__(self, bus: Bus, robot: str, name: str, pad: GamepadState, control_hz: float = 50.0) -> None:
        self.bus = bus
        self.robot = robot
        self.pad = pad
        self.period_s = 1.0 / control_hz
        self._lock = threading.Lock()
        self._measured: np.ndarray | None = None
        self._last_stamp_ns = 0
        self._publisher = bus.publisher(t.TELEOP, device=name)
        self.sent = 0
        self.released_ns: list[int] = []  # stamps of the stops sent on deadman releases
        self._stop = threading.Event()
        bus.subscribe(t.STATE, self._on_state, robot=robot)

    def _on_state(self, state: m.RobotState, _key: str) -> None:
        with self._lock:
            self._measured = np.array(state.position)

    def feed(self, event: InputEvent) -> None:
        """One input event; a deadman release sends the stop at once."""
        with self._lock:
            was_armed = self.pad.armed
            self.pad.apply(event)
            if was_armed and not self.pad.armed and self._send():
                self.released_ns.append(self._last_stamp_ns)

    def tick(self) -> None:
        with self._lock:
            if self.pad.armed:
                self._send()

    def _send(self) -> bool:
        if self._measured is None:
            return False
        action = self.pad.command(self._measured)
        header = m.Header(stamp_ns=time.time_ns(), seq=self._publisher.seq.next(), robot=self.robot)
        self._publisher.put(m.TeleopCommand(header=header, action=action.tolist()))
        self._last_stamp_ns = header.stamp_ns
        self.sent += 1
        return True

    def run(self, events: Iterable[InputEvent], paced: bool) -> None:
        """Feed `events` (a recording's at their own pace when `paced`) while ticking at the
        control rate; returns when they end and one tick has passed, or on stop()."""
        ticker = threading.Thread(target=self._tick_loop, name="teleop-tick", daemon=True)
        ticker.start()
        start, first = time.monotonic(), None
        try:
            for event in events:
                if self._stop.is_set():
                    break
                if paced:
                    first = event.time_s if first is None else first
                    self._stop.wait(max(0.0, start + (event.time_s - first) - time.monotonic()))
                self.feed(event)
            self._stop.wait(self.period_s)
        finally:
            self._stop.set()
            ticker.join(timeout=1.0)

    def _tick_loop(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            self.tick()
            next_tick += self.period_s
            self._stop.wait(max(0.0, next_tick - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()


class LeaderArmNode:
    """Leader arms on the bus: each frame of readings, through the calibration, as one
    TeleopCommand. No deadman: a leader that stops sending leaves the robot to the console's
    device timeout, which holds it."""

    def __init__(self, bus: Bus, robot: str, name: str, calibration: LeaderArmCalibration) -> None:
        self.robot = robot
        self.calibration = calibration
        self._publisher = bus.publisher(t.TELEOP, device=name)
        self.sent = 0
        self._stop = threading.Event()

    def send(self, readings: np.ndarray) -> None:
        action = self.calibration.command(readings)
        header = m.Header(stamp_ns=time.time_ns(), seq=self._publisher.seq.next(), robot=self.robot)
        self._publisher.put(m.TeleopCommand(header=header, action=action.tolist()))
        self.sent += 1

    def run(self, frames: Iterable[tuple[float, np.ndarray]], paced: bool) -> None:
        """Send `frames` (a recording's at their own pace when `paced`; a live reader's as they come)."""
        start, first = time.monotonic(), None
        for time_s, readings in frames:
            if self._stop.is_set():
                return
            if paced:
                first = time_s if first is None else first
                self._stop.wait(max(0.0, start + (time_s - first) - time.monotonic()))
            self.send(readings)

    def stop(self) -> None:
        self._stop.set()
