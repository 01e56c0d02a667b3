"""Configuration of `sai-console sim` (one config object, LeRobot-style: tests run the real
loop for a fraction of a second by setting duration_s)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from server.protocol.bus_config import DEFAULT_ENDPOINT, BusConfig


@dataclass
class CameraConfig:
    """Defaults measured to keep the demo (sim + console + a browser) real time on 2 cores."""

    enabled: bool = True
    top_hz: float = 10.0
    top_width: int = 320
    top_height: int = 240
    wrist_hz: float = 5.0  # 0 disables the four wrist cameras
    wrist_width: int = 160
    wrist_height: int = 120
    jpeg_quality: int = 80
    partner_masks: bool = True  # Stage-1 partner: also publish PNG masks of its pixels


@dataclass
class SimConfig:
    task: Literal["painting", "tablecloth"] = "painting"
    partner: Literal["robot", "human"] = "robot"
    """robot: robots A and B. human: Stage 1, a compliant human-like partner replaces one robot."""
    human_for: Literal["A", "B"] = "B"
    """With --partner human: the robot the partner stands in for (B: demonstrate A; A: demonstrate B)."""
    lockstep: bool = False
    """Advance only on step queries (deterministic, faster than real time) instead of pacing."""
    seed: int = 0
    name: str = "sim"
    """Backend name in key expressions (sai/v1/backend/NAME/...)."""
    control_hz: float = 50.0
    watchdog_ms: float = 200.0
    """A robot holds when no valid command arrived for this long (backend clock)."""
    max_command_age_ms: float = 500.0
    """Reject commands whose source stamp is further than this from now; 0 disables (unsynced clocks)."""
    duration_s: float = 0.0
    """Stop after this much wall time; 0 runs until interrupted."""
    mjcf: Path | None = None
    """Your own scene MJCF instead of the built-in task (needs --mapping)."""
    mapping: Path | None = None
    """JSON mapping of your MJCF's actuators/joints to the 17 dims (docs/protocol.md)."""
    status_line: bool = True
    cameras: CameraConfig = field(default_factory=CameraConfig)
    bus: BusConfig = field(default_factory=lambda: BusConfig(listen=[DEFAULT_ENDPOINT]))


@dataclass
class ExportSceneConfig:
    out: Path
    """Folder to write scene.xml and mapping.json into (created if missing)."""
    task: Literal["painting", "tablecloth"] = "painting"
    partner: Literal["robot", "human"] = "robot"
    human_for: Literal["A", "B"] = "B"
    """With --partner human: the robot the partner stands in for."""
