"""Turning predicted chunks into one action per control tick.

TemporalEnsembler (ACT, LeRobot): every chunk that covers tick t votes for it; the votes are
averaged with weights exp(-alpha * i), i = 0 the OLDEST prediction (alpha = 0.01 by default,
so older predictions weigh slightly more, which smooths). Chunks are placed by the tick of the
observation they answer, so a chunk that arrives late (asynchronous inference) still lines up.

ChunkExecutor: plays one chunk to its end (or `steps` of it), then the newest one available.

Both hold nothing from before reset(): call it when control returns from a person, so no stale
prediction made before the takeover is executed.
"""

from __future__ import annotations

from collections import deque

import numpy as np

DEFAULT_ALPHA = 0.01  # temporal ensembling (ACT, the SAI paper)


class TemporalEnsembler:
    def __init__(self, chunk: int, alpha: float = DEFAULT_ALPHA) -> None:
        self.chunk = chunk
        self.alpha = alpha
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (start tick, (K, 17)), oldest first

    def reset(self) -> None:
        self._chunks.clear()

    def add(self, start_tick: int, chunk: np.ndarray) -> None:
        if self._chunks and start_tick <= self._chunks[-1][0]:
            return  # not newer than what we have (a reordered or repeated answer)
        self._chunks.append((start_tick, np.asarray(chunk, dtype=np.float64)))

    def action(self, tick: int) -> np.ndarray | None:
        """The ensembled action for `tick`, or None when no chunk covers it (then: hold)."""
        while self._chunks and self._chunks[0][0] + len(self._chunks[0][1]) <= tick:
            self._chunks.popleft()  # ends before this tick: never needed again
        votes = [chunk[tick - start] for start, chunk in self._chunks if start <= tick < start + len(chunk)]
        if not votes:
            return None
        weights = np.exp(-self.alpha * np.arange(len(votes)))  # votes are oldest first
        return np.average(np.stack(votes), axis=0, weights=weights)


class ChunkExecutor:
    def __init__(self, chunk: int, steps: int | None = None) -> None:
        self.chunk = chunk
        self.steps = steps or chunk  # how much of a chunk to play before switching
        self._current: tuple[int, np.ndarray] | None = None
        self._next: tuple[int, np.ndarray] | None = None

    def reset(self) -> None:
        self._current = self._next = None

    def add(self, start_tick: int, chunk: np.ndarray) -> None:
        entry = (start_tick, np.asarray(chunk, dtype=np.float64))
        if self._current is None:
            self._current = entry  # nothing playing: start at once
        elif start_tick > max(self._current[0], self._next[0] if self._next else -1):
            self._next = entry  # played when the current one is used up

    def action(self, tick: int) -> np.ndarray | None:
        current = self._current
        used_up = current is None or tick - current[0] >= self.steps
        if used_up and self._next is not None and self._next[0] <= tick < self._next[0] + self.chunk:
            self._current, self._next = self._next, None
            current = self._current
        if current is None or not current[0] <= tick < current[0] + self.chunk:
            return None
        return current[1][tick - current[0]]
