"""Leader arms as a teleop device, in the style of ALOHA and GELLO: a person moves a pair of small
kinematic copies of the robot's arms and the robot's arms follow, joint for joint.

The leader's joint readings (radians, in the leader's own order) become the 17-dim command
through a calibration file: for each arm dim, which reading drives it, with a sign and an offset
(the reading at the robot's zero pose, as GELLO calibrates), and for each gripper the readings
at open and closed (0 and 1, as ALOHA normalises its handles). The base gets no command from
the arms (zero velocity): drive it from another device. Out-of-range targets are clipped to the
robot's limits; the console's limits still apply.

Calibration file (JSON):
    {"robot": "A",
     "joints": {"left_waist": {"reading": 0, "sign": 1, "offset": 0.0}, ...every arm dim...},
     "grippers": {"left_gripper": {"reading": 6, "open": 0.1, "closed": 0.9}, "right_gripper": ...}}
Recorded readings (JSON lines): {"t": seconds, "positions": [radians, ...]}.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.protocol.layout import ACTION_DIM, ACTION_HIGH, ACTION_LOW, DIM_NAMES, LEFT_ARM, RIGHT_ARM

ARM_DIMS = tuple(DIM_NAMES[d] for d in (*LEFT_ARM, *RIGHT_ARM))
GRIPPER_DIMS = ("left_gripper", "right_gripper")


@dataclass(frozen=True)
class JointCalibration:
    reading: int  # index into the leader's readings
    sign: float = 1.0
    offset: float = 0.0  # the reading at the robot's zero pose for this joint


@dataclass(frozen=True)
class GripperCalibration:
    reading: int
    open: float  # the reading with the handle open (closure 0)
    closed: float  # ... and closed (closure 1)


@dataclass(frozen=True)
class LeaderArmCalibration:
    robot: str
    joints: dict[str, JointCalibration]
    grippers: dict[str, GripperCalibration]

    @classmethod
    def load(cls, path: Path) -> LeaderArmCalibration:
        """Read a calibration file; ValueError names what is missing or wrong."""
        try:
            record = json.loads(Path(path).read_text())
            joints = {name: JointCalibration(**spec) for name, spec in record["joints"].items()}
            grippers = {name: GripperCalibration(**spec) for name, spec in record["grippers"].items()}
            calibration = cls(str(record["robot"]), joints, grippers)
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{path}: not a leader-arm calibration ({error})") from None
        calibration.check()
        return calibration

    def check(self) -> None:
        missing = [d for d in ARM_DIMS if d not in self.joints] + [g for g in GRIPPER_DIMS if g not in self.grippers]
        unknown = [d for d in self.joints if d not in ARM_DIMS] + [g for g in self.grippers if g not in GRIPPER_DIMS]
        if missing or unknown:
            raise ValueError(
                f"calibration: missing {missing or 'nothing'}, not arm or gripper dims {unknown or 'none'}"
            )
        for name, gripper in self.grippers.items():
            if gripper.open == gripper.closed:
                raise ValueError(f"calibration: {name} open and closed readings are the same ({gripper.open})")

    @property
    def readings(self) -> int:
        """How many readings a frame must have."""
        used = [j.reading for j in self.joints.values()] + [g.reading for g in self.grippers.values()]
        return max(used) + 1

    def command(self, readings: np.ndarray) -> np.ndarray:
        """The 17-dim command for one frame of leader readings."""
        values = np.asarray(readings, dtype=float)
        if values.ndim != 1 or len(values) < self.readings:
            raise ValueError(f"a leader frame has {values.size} readings, the calibration uses {self.readings}")
        if not np.isfinite(values).all():
            raise ValueError("a leader frame has a non-finite reading")
        action = np.zeros(ACTION_DIM)
        for name, joint in self.joints.items():
            action[DIM_NAMES.index(name)] = joint.sign * (values[joint.reading] - joint.offset)
        for name, gripper in self.grippers.items():
            action[DIM_NAMES.index(name)] = (values[gripper.reading] - gripper.open) / (gripper.closed - gripper.open)
        return np.clip(action, ACTION_LOW, ACTION_HIGH)


def parse_frames(lines: Iterable[str], source: str) -> Iterator[tuple[float, np.ndarray]]:
    """(seconds, readings) per JSON line; ValueError names the line that is not a frame."""
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            yield float(record["t"]), np.array(record["positions"], dtype=float)
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{source}:{number}: not a leader frame ({error})") from None


def load_readings(path: Path) -> list[tuple[float, np.ndarray]]:
    """A recording of leader frames."""
    return list(parse_frames(Path(path).read_text().splitlines(), str(path)))


def stdin_readings() -> Iterator[tuple[float, np.ndarray]]:
    """A live reader's frames, one JSON line each on standard input (a servo script piped in)."""
    return parse_frames(sys.stdin, "stdin")
