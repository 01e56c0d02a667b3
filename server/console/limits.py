"""The limits every command passes: per-dim bounds and a per-tick change clamp (like LeRobot's
max_relative_target), applied relative to the previous command the console sent."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from server.protocol.layout import ACTION_DIM, ACTION_HIGH, ACTION_LOW, CONTROL_HZ, DIM_NAMES, max_step


def default_max_step() -> np.ndarray:
    """Largest change per 50 Hz tick (the protocol's MAX_RATE over one tick)."""
    return np.array(max_step(CONTROL_HZ))


@dataclass
class CommandLimiter:
    max_step: np.ndarray = field(default_factory=default_max_step)
    low: np.ndarray = field(default_factory=lambda: np.array(ACTION_LOW))
    high: np.ndarray = field(default_factory=lambda: np.array(ACTION_HIGH))
    clamped: np.ndarray = field(default_factory=lambda: np.zeros(ACTION_DIM, dtype=np.int64))

    def apply(self, desired: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """Bounds first, then the step clamp; counts every clamped dim. NaN never passes."""
        desired = np.where(np.isfinite(desired), desired, previous)
        bounded = self.bound(desired, previous)
        stepped = np.clip(bounded, previous - self.max_step, previous + self.max_step)
        out = np.clip(stepped, self.low, self.high)
        self.clamped += np.abs(out - desired) > 1e-12
        return out

    def bound(self, desired: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """Within the per-dim bounds (non-finite values replaced by the previous command)."""
        return np.clip(np.where(np.isfinite(desired), desired, previous), self.low, self.high)

    def clamp_counts(self) -> dict[str, int]:
        return {name: int(n) for name, n in zip(DIM_NAMES, self.clamped, strict=True) if n}
