"""Stage 2 deployment variation (SAI paper, section 4.2), as the policy node applies it:
- speed: each chunk is resampled in time before it is ensembled. At speed s, tick j after the
  observation plays the chunk at j * s, interpolated, so 0.8 moves 20% slower.
- noise: Gaussian noise per dim, seeded, on each proposed action.
- delay: a proposal goes out `delay_ticks` robot ticks after the observation it answers, and
  keeps that observation's stamp.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from server.protocol import messages as m


def time_warp(chunk: np.ndarray, speed: float) -> np.ndarray:
    """Rows at real-time offsets j = 0, 1, ... of a chunk played at `speed` (linear interpolation)."""
    k = len(chunk)
    positions = np.arange(0.0, k - 1 + 1e-9, speed) if k > 1 else np.zeros(1)
    low = np.floor(positions).astype(int)
    high = np.minimum(low + 1, k - 1)
    frac = (positions - low)[:, None]
    return chunk[low] * (1.0 - frac) + chunk[high] * frac


class VariationApplier:
    def __init__(self, variation: m.DeploymentVariation | None = None) -> None:
        self.configure(variation or m.DeploymentVariation())

    def configure(self, variation: m.DeploymentVariation) -> None:
        self.variation = variation
        self._rng = np.random.default_rng(variation.seed)
        self._queue: deque[tuple[int, np.ndarray]] = deque()

    def reset(self) -> None:
        """Forget queued proposals (control came back from a person)."""
        self._queue.clear()

    def warp(self, chunk: np.ndarray) -> np.ndarray:
        return chunk if self.variation.speed == 1.0 else time_warp(chunk, self.variation.speed)

    def perturb(self, action: np.ndarray) -> np.ndarray:
        if self.variation.noise_std == 0.0:
            return action
        return action + self._rng.normal(0.0, self.variation.noise_std, size=action.shape)

    def delay(self, stamp_ns: int, action: np.ndarray) -> tuple[int, np.ndarray] | None:
        """The (stamp, action) to propose now: the one from `delay_ticks` ticks ago, if any."""
        self._queue.append((stamp_ns, action))
        if len(self._queue) <= self.variation.delay_ticks:
            return None
        return self._queue.popleft()
