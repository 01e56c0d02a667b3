"""Configuration of `sai-console export`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro


@dataclass
class ExportConfig:
    """Write a dataset's episodes for the training ecosystem (one robot's view per export)."""

    dataset: tyro.conf.Positional[Path]
    out: Path
    """The new dataset directory (must not exist, or be empty)."""
    format: Literal["lerobot"] = "lerobot"
    """lerobot: a LeRobot v3.0 dataset (parquet + mp4)."""
    robot: str = "A"
    """Whose observations and actions the frames are."""
    stages: tuple[str, ...] = ()
    """Only these stages (empty: all)."""
    outcomes: tuple[str, ...] = ()
    """Only these outcomes (empty: all)."""
    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist")
    """Cameras to export as videos: the robot's own (the simulator's left_wrist, right_wrist) or
    shared ones (top). A name no selected episode has is an error listing those they have;
    `--cameras` with no names exports none."""
    fps: int = 50
    """Frames per second: the 50 Hz control rate, or a divisor of it (ticks are subsampled)."""
    robot_type: str = "sai_bimanual_mobile"

    def __post_init__(self) -> None:
        if self.fps <= 0 or 50 % self.fps:
            raise ValueError(f"fps {self.fps} must divide the 50 Hz control rate (50, 25, 10, 5, ...)")
        if self.robot not in ("A", "B"):
            raise ValueError(f"robot must be A or B, not {self.robot!r}")
