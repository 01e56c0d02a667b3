"""`sai-console teleop`: a teleop device on the bus (the console routes it to the robot held)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from server.protocol.bus_config import DEFAULT_ENDPOINT, BusConfig


@dataclass
class TeleopDeviceConfig:
    device: Literal["gamepad", "spacemouse", "leader"] = "gamepad"
    """gamepad or spacemouse: Linux input events (--path) or a recording of them; leader: leader
    arms' joint readings through --calibration, from a recording or a live reader on standard
    input (--replay -)."""
    robot: Literal["A", "B"] = "A"
    """The robot the device's commands are for (the console uses them while that robot is held
    with this device as its source: `bus:NAME`)."""
    name: str = ""
    """The device's name on the bus (sai/v1/teleop/NAME/command; the console's source bus:NAME);
    "" names it after the device: gamepad, spacemouse, leader."""
    path: str = ""
    """The Linux input device (/dev/input/eventN); "" with --replay."""
    replay: Path | None = None
    """A recorded stream (JSON lines) to play instead of a device, at its own pace; "-": a live
    reader's lines on standard input, as they come (leader arms)."""
    calibration: Path | None = None
    """Leader arms: the calibration file (server/teleop/leader_arm.py has its format)."""
    control_hz: float = 50.0
    backend: str = "sim"
    """The backend whose scene description (its MJCF and joint mapping) the hand jogs' IK uses."""
    description_timeout_s: float = 10.0
    """How long to wait for that description; without it a gamepad drives the base only."""
    bus: BusConfig = field(default_factory=lambda: BusConfig(connect=[DEFAULT_ENDPOINT]))

    @property
    def device_name(self) -> str:
        return self.name or self.device
