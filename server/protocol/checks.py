"""The checks every message's validation is made of (server.protocol.messages): vectors of the
right size, finite and within limits, known robot ids, and the names that become Zenoh key chunks.
Each error text starts with the reason tag the codec counts a rejection under."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

from .layout import ACTION_DIM, DIM_NAMES, ROBOT_IDS

ENV_ID = "env"  # Header.robot for messages that belong to no single robot
LIMIT_TOLERANCE = 1e-9
NAME_CHARACTERS = "A-Za-z0-9_.-"  # a Zenoh key chunk's, without wildcards
NAME_CHUNK = rf"[{NAME_CHARACTERS}]+"
NAME = re.compile(NAME_CHUNK)  # node, host, experiment, task and file names
NAMESPACE = re.compile(rf"{NAME_CHUNK}(/{NAME_CHUNK})*")  # a stack's Zenoh namespace
SHA256 = re.compile(r"[0-9a-f]{64}")


def as_name(text: str) -> str:
    """`text` made a NAME: every run of other characters becomes "-" ("-" if nothing is left)."""
    return re.sub(rf"[^{NAME_CHARACTERS}]+", "-", text) or "-"


def check_vector(
    field: str,
    values: Sequence[float],
    size: int,
    low: Sequence[float] | None = None,
    high: Sequence[float] | None = None,
) -> None:
    if len(values) != size:
        raise ValueError(f"wrong_size: {field} has {len(values)} values, expected {size}")
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise ValueError(f"non_finite: {field}[{i}] is {v}")
    if low is None or high is None:
        return
    for i, v in enumerate(values):
        if v < low[i] - LIMIT_TOLERANCE or v > high[i] + LIMIT_TOLERANCE:
            name = DIM_NAMES[i] if size == ACTION_DIM else str(i)
            raise ValueError(f"out_of_limits: {field}[{i}] ({name}) = {v:.6g} outside [{low[i]:.6g}, {high[i]:.6g}]")


def check_robot(robot: str, allow_env: bool) -> None:
    if robot in ROBOT_IDS or (allow_env and robot == ENV_ID):
        return
    raise ValueError(f"invalid: unknown robot id {robot!r}")


def check_pattern(field: str, value: str, pattern: re.Pattern[str]) -> None:
    if not pattern.fullmatch(value) or value in (".", ".."):
        raise ValueError(f"invalid: {field} {value!r} must match {pattern.pattern}")
