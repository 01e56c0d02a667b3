"""Configuration of `sai-console review`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro


@dataclass
class ReviewConfig:
    """Browse, replay and label a dataset's episodes in the browser."""

    dataset: tyro.conf.Positional[Path]
    host: str = "127.0.0.1"
    port: int = 8090
    duration_s: float = 0.0
    """Stop after this long; 0 runs until interrupted."""
