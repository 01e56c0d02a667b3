"""Where a partner pause is timed: a person holds a robot for a while, whatever drives it, to test
whether its partner yields.

A pause ends on the control tick nearest its planned end: it lasts its duration within half a
tick when ticks are on time, and within one when a tick is late. One without a duration lasts
until resumed. While paused the robot's base stops and its arms hold (the console sends
stop commands through the per-step clamp), and its pause_started / pause_ended events record
the planned and the actual duration.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from server.protocol.refusals import ControlError

MAX_PAUSE_S = 60.0


@dataclass(frozen=True)
class Pause:
    start_s: float
    until_s: float | None  # None: until resumed
    planned_s: float | None


class PartnerPauses:
    def __init__(self, tick_s: float, emit: Callable[..., None]) -> None:
        self.tick_s = tick_s
        self._emit = emit
        self.active: dict[str, Pause] = {}

    def start(self, robot: str, duration_s: float | None, now: float) -> None:
        if duration_s is not None and not (np.isfinite(duration_s) and 0 < duration_s <= MAX_PAUSE_S):
            raise ControlError("invalid", f"pause duration must be in (0, {MAX_PAUSE_S:g}] s")
        self.active[robot] = Pause(now, None if duration_s is None else now + duration_s, duration_s)
        self._emit("pause_started", robot=robot, planned_s="" if duration_s is None else f"{duration_s:.3f}")

    def resume(self, robot: str, now: float) -> None:
        if robot not in self.active:
            raise ControlError("not_paused", f"robot {robot} is not paused")
        self._end(robot, now)

    def left(self, now: float) -> dict[str, float]:
        """robot -> seconds of pause left (-1 until resumed)."""
        return {r: -1.0 if p.until_s is None else max(0.0, p.until_s - now) for r, p in self.active.items()}

    def holding(self, now: float) -> list[str]:
        """End the pauses due on this tick; the robots still paused, to hold."""
        held = []
        for robot, pause in list(self.active.items()):
            if pause.until_s is not None and now >= pause.until_s - self.tick_s / 2:
                self._end(robot, now)
            else:
                held.append(robot)
        return held

    def _end(self, robot: str, now: float) -> None:
        pause = self.active.pop(robot)
        planned = "" if pause.planned_s is None else f"{pause.planned_s:.3f}"
        self._emit("pause_ended", robot=robot, planned_s=planned, actual_s=f"{now - pause.start_s:.3f}")
