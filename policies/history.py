"""The live history a policy sees, built exactly as the training reader builds it
(datastore.reader): one entry per robot control tick; history slots log-spaced over the last
`history` ticks, oldest first; the previous action of a slot is the action applied on the tick
before it; slots before the first entry repeat it and are marked invalid, or with `start="held"`
read as the robot standing still there, holding (valid, previous action the hold)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from datastore.reader import HistoryStart, check_history_start, held_action, log_offsets
from server.protocol.layout import ACTION_DIM, TORQUE_DIM

from .interface import Observation


@dataclass(frozen=True)
class Entry:
    tick: int
    position: np.ndarray
    velocity: np.ndarray
    torques: np.ndarray
    action: np.ndarray  # applied on this tick
    images: dict[str, np.ndarray]


class HistoryBuffer:
    def __init__(self, history: int = 30, frames: int = 12, start: HistoryStart = "invalid") -> None:
        check_history_start(start)
        self.history = history
        self.start = start
        self.offsets = log_offsets(history, frames)
        self._entries: deque[Entry] = deque(maxlen=history + 1)  # +1: the action before the oldest slot

    def reset(self) -> None:
        self._entries.clear()

    def push(
        self,
        tick: int,
        position: np.ndarray,
        velocity: np.ndarray,
        action: np.ndarray,
        torques: np.ndarray | None = None,
        images: dict[str, np.ndarray] | None = None,
    ) -> None:
        if self._entries and tick <= self._entries[-1].tick:
            raise ValueError(f"history ticks must increase: {tick} after {self._entries[-1].tick}")
        torques = np.zeros(TORQUE_DIM) if torques is None else np.asarray(torques, dtype=np.float64)
        self._entries.append(
            Entry(
                tick,
                np.asarray(position, float),
                np.asarray(velocity, float),
                torques,
                np.asarray(action, float),
                images or {},
            )
        )

    def __len__(self) -> int:
        return len(self._entries)

    def observation(self) -> Observation:
        if not self._entries:
            raise ValueError("no history yet")
        entries = list(self._entries)
        newest = len(entries) - 1
        slots = newest - self.offsets[::-1]  # oldest first
        valid = slots >= 0 if self.start == "invalid" else np.ones(len(slots), dtype=bool)
        before = np.zeros(ACTION_DIM) if self.start == "invalid" else held_action(entries[0].position)
        at = np.clip(slots, 0, None)
        state = np.stack([np.concatenate([entries[i].position, entries[i].velocity]) for i in at])
        torques = np.stack([entries[i].torques for i in at])
        prev = np.stack(
            [entries[i - 1].action if i - 1 >= 0 and s - 1 >= 0 else before for i, s in zip(at, slots, strict=True)]
        )
        cameras = entries[newest].images.keys()
        images = {name: np.stack([entries[i].images[name] for i in at]) for name in cameras}
        return Observation(entries[newest].tick, state, torques, prev, valid, images)
