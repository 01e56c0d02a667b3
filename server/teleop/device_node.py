"""Teleop device nodes: a hand-held device's input events (gamepad, space mouse), or leader arms'
joint readings, in; TeleopCommand on the bus out.

While a hand-held device's deadman is held the node publishes its command at the control rate
(`hand_jog.DeviceCommander`: arms latched from the robot's measured joints at the press, hands
jogged through IK); on release it publishes one command with the base still at once, then
nothing, so the console's next tick takes the stop as the operator's input (the base then slows
at the protocol's step limit) and its device timeout holds the robot after. Nothing is sent
before the robot's first state arrives.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from typing import Protocol

import numpy as np

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusError

from .gamepad import InputEvent
from .hand_jog import DeviceCommander, DeviceIntent, HandIK
from .leader_arm import LeaderArmCalibration

log = logging.getLogger("sai.teleop")


def fetch_hand_ik(bus: Bus, backend: str, robot: str, timeout_s: float) -> HandIK | None:
    """The robot's hands from the backend's scene description, asked until `timeout_s`; None
    (logged) without one."""
    request = m.DescriptionRequest(header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID))
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            reply = bus.request(t.DESCRIPTION, request, m.DescriptionReply, timeout_s=2.0, backend=backend)
            return HandIK(reply, robot)
        except BusError as error:
            if time.monotonic() >= deadline:
                log.warning("no scene description from backend %r (%s): no hand jogs", backend, error)
                return None
            time.sleep(0.5)


class HandDevice(Protocol):
    """A gamepad or a space mouse as its events leave it (gamepad.GamepadState, spacemouse.SpaceMouseState)."""

    def apply(self, event: InputEvent) -> None: ...

    @property
    def armed(self) -> bool: ...

    def intent(self) -> DeviceIntent: ...


class HandDeviceNode:
    def __init__(
        self,
        bus: Bus,
        robot: str,
        name: str,
        device: HandDevice,
        commander: DeviceCommander | None = None,
        control_hz: float = 50.0,
    ) -> None:
        self.bus = bus
        self.robot = robot
        self.device = device
        self.commander = commander or DeviceCommander()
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
            was_armed = self.device.armed
            self.device.apply(event)
            if was_armed and not self.device.armed:
                if self._send():
                    self.released_ns.append(self._last_stamp_ns)
                self.commander.release()

    def tick(self) -> None:
        with self._lock:
            if self.device.armed:
                self._send()

    def _send(self) -> bool:
        if self._measured is None:
            return False
        action = self.commander.command(self.device.intent(), self._measured, self.period_s)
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
