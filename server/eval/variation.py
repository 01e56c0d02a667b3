"""Deployment variation drawn from a seed: the same seed gives every pipeline the same partner
speeds, start offsets and noise, as the paper's matched evaluation protocol needs."""

from __future__ import annotations

import zlib

import numpy as np

from server.protocol import messages as m


def draw_variation(
    seed: int, robot: str, speed_spread: float = 0.0, max_delay_ticks: int = 0, noise_std: float = 0.0
) -> m.DeploymentVariation:
    """Speed uniform in 1 +- speed_spread, a start offset of 0..max_delay_ticks ticks and action
    noise of noise_std, for `robot` in the episode reset with `seed`."""
    rng = np.random.default_rng([seed, zlib.crc32(robot.encode())])
    speed = 1.0 + float(rng.uniform(-speed_spread, speed_spread)) if speed_spread > 0 else 1.0
    delay = int(rng.integers(0, max_delay_ticks + 1)) if max_delay_ticks > 0 else 0
    return m.DeploymentVariation(speed=round(speed, 4), noise_std=noise_std, delay_ticks=delay, seed=seed)
