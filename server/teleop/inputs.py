"""Teleop inputs: what each source wants the held robot to do, and for how long it counts.

No input can keep a robot moving on its own: a bus device's command expires after its
timeout; browser base velocities are nudges that expire; arm and gripper inputs are position
targets (once reached the robot stays there). Everything here is plain data and numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from server.protocol.layout import ACTION_DIM, BASE

DEVICE_TIMEOUT_S = 0.2  # a bus teleop device silent this long leaves its robot holding
NUDGE_S = 0.3  # a browser base-velocity nudge lasts this long unless renewed


@dataclass
class BusDeviceInput:
    """The latest 17-dim command of a teleop device on the bus."""

    device: str
    timeout_s: float = DEVICE_TIMEOUT_S
    action: np.ndarray | None = None
    received_s: float = -1e9
    stamp_ns: int = 0  # the source stamp of the latest command (a proposal: the state it answers)

    def offer(self, action: np.ndarray, now_s: float, stamp_ns: int = 0) -> None:
        self.action = np.asarray(action, dtype=float)
        self.received_s = now_s
        self.stamp_ns = stamp_ns

    def forget(self) -> None:
        """Drop the latest command (an e-stop: nothing sent before it may count after it)."""
        self.action = None
        self.received_s = -1e9
        self.stamp_ns = 0

    def fresh(self, now_s: float) -> bool:
        return self.action is not None and now_s - self.received_s <= self.timeout_s

    def desired(self, previous: np.ndarray, now_s: float) -> np.ndarray:
        if self.fresh(now_s):
            assert self.action is not None
            return self.action
        return stop_action(previous)


@dataclass
class BrowserInput:
    """Targets set from the browser: arm/gripper positions persist, base nudges expire."""

    targets: np.ndarray = field(default_factory=lambda: np.full(ACTION_DIM, np.nan))
    nudge: np.ndarray = field(default_factory=lambda: np.zeros(3))
    nudge_until_s: float = -1e9

    def reset_to(self, action: np.ndarray) -> None:
        self.targets = np.asarray(action, dtype=float).copy()
        self.targets[list(BASE)] = np.nan
        self.nudge[:] = 0.0
        self.nudge_until_s = -1e9

    def set_targets(self, indices: list[int], values: np.ndarray) -> None:
        if any(i in BASE for i in indices):
            raise ValueError("base dims take nudges (velocities that expire), not targets")
        self.targets[indices] = values

    def set_nudge(self, velocity: np.ndarray, now_s: float, duration_s: float = NUDGE_S) -> None:
        self.nudge = np.asarray(velocity, dtype=float).copy()
        self.nudge_until_s = now_s + min(duration_s, 1.0)

    def fresh(self, now_s: float) -> bool:
        return now_s <= self.nudge_until_s

    def desired(self, previous: np.ndarray, now_s: float) -> np.ndarray:
        out = np.where(np.isnan(self.targets), previous, self.targets)
        out[list(BASE)] = self.nudge if now_s <= self.nudge_until_s else 0.0
        return out


@dataclass
class ReplayInput:
    """Plays a command file (N x 17 actions at the control rate) once, then stops the base."""

    name: str
    actions: np.ndarray
    started_s: float | None = None
    control_dt: float = 0.02

    @classmethod
    def load(cls, path: Path) -> ReplayInput:
        actions = load_command_file(path)
        return cls(name=path.name, actions=actions)

    def start(self, now_s: float) -> None:
        self.started_s = now_s

    def index(self, now_s: float) -> int:
        if self.started_s is None:
            return -1
        return int((now_s - self.started_s) / self.control_dt)

    def fresh(self, now_s: float) -> bool:
        return 0 <= self.index(now_s) < len(self.actions)

    def desired(self, previous: np.ndarray, now_s: float) -> np.ndarray:
        i = self.index(now_s)
        if 0 <= i < len(self.actions):
            return self.actions[i]
        return stop_action(previous)


def stop_action(previous: np.ndarray) -> np.ndarray:
    """Stay where the last command put the arms, with the base stopped."""
    out = previous.copy()
    out[list(BASE)] = 0.0
    return out


def load_command_file(path: Path) -> np.ndarray:
    """A command file: .npy / .npz ('actions') of shape (N, 17), or CSV with 17 columns."""
    if not path.exists():
        raise FileNotFoundError(f"command file {path} does not exist")
    if path.suffix == ".npy":
        actions = np.load(path)
    elif path.suffix == ".npz":
        with np.load(path) as data:
            if "actions" not in data:
                raise ValueError(f"{path}: an .npz command file needs an 'actions' array")
            actions = data["actions"]
    else:
        actions = np.loadtxt(path, delimiter=",", ndmin=2)
    actions = np.asarray(actions, dtype=float)
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM or len(actions) == 0:
        raise ValueError(f"{path}: expected an (N, {ACTION_DIM}) array of actions, got {actions.shape}")
    if not np.isfinite(actions).all():
        raise ValueError(f"{path}: the command file contains NaN or Inf")
    return actions
