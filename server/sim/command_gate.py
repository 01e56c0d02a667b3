"""Per-robot command gate: the latest valid command, its age, and the watchdog hold decision.

A robot moves only on a command that decoded and validated, is not stale, is newer than the
last one, and arrived less than `watchdog_s` ago on the backend's clock. Otherwise it holds.
Any backend (the simulator or a real-robot bridge) can use this class as it is.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from server.protocol.codec import Rejected
from server.protocol.messages import RobotCommand


@dataclass(frozen=True)
class GateDecision:
    action: np.ndarray | None  # None: hold
    command_seq: int  # -1 while holding
    hold_reason: str  # "" while active, else "startup", "watchdog", "reset"


class CommandGate:
    def __init__(self, watchdog_s: float = 0.2, max_age_s: float | None = 0.5) -> None:
        self.watchdog_s = watchdog_s
        self.max_age_s = max_age_s  # None: no staleness check (lockstep, unsynchronised clocks)
        self._lock = threading.Lock()
        self._action: np.ndarray | None = None
        self._seq = -1
        self._received_at = 0.0
        self._hold_reason = "startup"
        self.accepted = 0
        self.watchdog_holds = 0
        self._holding = True

    def offer(self, command: RobotCommand, now_s: float, now_ns: int) -> None:
        """Take a validated command; raises Rejected('stale' | 'out_of_order')."""
        if self.max_age_s is not None:
            age_s = (now_ns - command.header.stamp_ns) / 1e9
            if abs(age_s) > self.max_age_s:
                word = "old" if age_s > 0 else "in the future"
                raise Rejected("stale", f"command stamp {abs(age_s) * 1e3:.0f} ms {word}")
        with self._lock:
            live = self._action is not None and now_s - self._received_at <= self.watchdog_s
            # A lower seq is accepted once the stream has lapsed: a restarted console starts at 0.
            if live and command.header.seq <= self._seq:
                raise Rejected("out_of_order", f"seq {command.header.seq} after {self._seq}")
            self._action = np.asarray(command.action, dtype=float)
            self._seq = command.header.seq
            self._received_at = now_s
            self.accepted += 1

    def clear(self, reason: str) -> None:
        """Forget the current command (reset): the robot holds until a new one arrives."""
        with self._lock:
            self._action = None
            self._hold_reason = reason
            self._holding = True

    def decide(self, now_s: float) -> GateDecision:
        with self._lock:
            fresh = self._action is not None and now_s - self._received_at <= self.watchdog_s
            if fresh:
                assert self._action is not None
                self._holding = False
                self._hold_reason = ""
                return GateDecision(self._action, self._seq, "")
            if not self._holding:
                self._holding = True
                self._hold_reason = "watchdog"
                self.watchdog_holds += 1
            return GateDecision(None, -1, self._hold_reason)

    def last_command_age_s(self, now_s: float) -> float | None:
        with self._lock:
            return None if self._seq < 0 else now_s - self._received_at

    @property
    def last_seq(self) -> int:
        with self._lock:
            return self._seq
