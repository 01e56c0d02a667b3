"""What a policy sees and what it returns, for every backbone (ACT-style, diffusion, scripted).

A policy sees only its own robot: a history of its proprio state, arm torques and previous
actions (and optionally its own and the shared cameras' images), sampled like the training
reader samples it (datastore.reader.log_offsets). It returns a K x 17 action chunk whose row 0
is the action for the tick of the newest observation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from datastore.reader import HistoryStart
from server.protocol.layout import ACTION_DIM


@dataclass(frozen=True)
class Observation:
    tick: int  # control tick of the newest history entry
    state: np.ndarray  # (F, 34) position + velocity, oldest first
    torques: np.ndarray  # (F, 12)
    prev_actions: np.ndarray  # (F, 17)
    valid: np.ndarray  # (F,) False for history slots before the first observation
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (F, H, W, 3) uint8


class Policy(Protocol):
    """Every backbone. `predict` may be slow (image models: 15-265 ms on 2 CPU cores):
    callers run it off the control loop (async_runner.AsyncPolicyRunner)."""

    chunk: int  # K
    history_start: HistoryStart  # how its history reads before the episode's first tick

    def reset(self, seed: int = 0) -> None:
        """Forget internal state (a new episode, or control handed back from a person). `seed`:
        the deployment's variation seed, from which a policy that samples (diffusion) draws its
        noise, so that a rollout repeats whatever ran before it on the node."""
        ...

    def predict(self, observation: Observation) -> np.ndarray:
        """(K, 17) actions for ticks observation.tick .. observation.tick + K - 1."""
        ...


def check_chunk(chunk: np.ndarray, k: int) -> np.ndarray:
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.shape != (k, ACTION_DIM):
        raise ValueError(f"a policy returned a chunk of shape {chunk.shape}, expected ({k}, {ACTION_DIM})")
    if not np.isfinite(chunk).all():
        raise ValueError("a policy returned a chunk with NaN or Inf")
    return chunk
