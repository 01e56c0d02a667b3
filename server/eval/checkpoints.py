"""Phase checkpoints (the SAI paper's table 7) proposed from privileged environment state.

Each task has ordered checkpoints; a tracker fed the EnvState stream of one rollout marks each
the first time its condition holds, only after the one before it (a rollout that fails before a
checkpoint never reaches the later ones). Conditions are relative to the first state the tracker
sees: the scene at rest after a reset. Thresholds are fixed per task, the same for every method.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from server.protocol import messages as m

LIFTED_M = 0.04  # the board above its rest height: lifted
CARRYING_M = 0.03  # ... still off the table while it moves
LEVEL_RAD = 0.15  # tilt allowed while lifted
SET_DOWN_M = 0.015  # back on the table
ENTER_PATH_M = 0.05  # horizontal travel that enters the transport path
TRANSPORTED_M = 0.18  # horizontal travel of a completed transport
CLOTH_LIFTED_M = 0.05
CLOTH_SPREAD = 0.9  # the cloth's extent, as a fraction of its extent at rest (both axes)
CLOTH_DOWN_M = 0.02
# The painting's table top, centred on the world origin (server/sim/scenes.py builds it). A board
# let go at table height with its centre beyond it tips off the edge: that is no placing.
PAINTING_TABLE_HALF_M = (0.32, 0.36)
# Each task's object back on the table: below this rise, letting go of it is no premature release.
DOWN_M = {"painting": SET_DOWN_M, "tablecloth": CLOTH_DOWN_M}
# Largest gap between the two robots' grasps (or releases) of a synchronized checkpoint.
SYNC_TOLERANCE_S = {"painting": 1.0, "tablecloth": 1.0}
# What each task's shared object's grasp targets start with in EnvState.grasps ("board/left").
OBJECT_PREFIX = {"painting": "board", "tablecloth": "cloth"}
# The Stage-1 compliant helper's side in EnvState.grasps ("partner/left"): it holds its side from
# reset to the end, as a person helping would, so "placed" asks only that no robot still holds.
PARTNER = "partner"


@dataclass(frozen=True)
class Checkpoint:
    name: str
    description: str


@dataclass(frozen=True)
class Reached:
    index: int  # 1-based, as in the paper's table 7
    name: str
    stamp_ns: int  # the environment state that first met it


def holding_sides(env: m.EnvState, prefix: str) -> set[str]:
    """Sides (robot ids, or "partner") with a gripper on a target starting with `prefix`."""
    return {g.gripper.split("/")[0] for g in env.grasps if g.target.startswith(prefix)}


def table_edge_margin(object_pose: list[float]) -> float:
    """How far the board's centre is inside the painting's table top, to its nearest edge in x or
    y (negative once it is beyond one)."""
    half_x, half_y = PAINTING_TABLE_HALF_M
    return min(half_x - abs(object_pose[0]), half_y - abs(object_pose[1]))


def board_tilt(object_pose: list[float]) -> float:
    """Angle between the board's normal and the vertical (0 without a board pose): acos of the
    rotation matrix's zz entry, 1 - 2 (x^2 + y^2) for the unit quaternion (w, x, y, z)."""
    if len(object_pose) != 7:
        return 0.0
    _w, x, y, _z = np.asarray(object_pose[3:7], dtype=float) / np.linalg.norm(object_pose[3:7])
    return float(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))


class Scene:
    """What the conditions read from one EnvState, against the rest state."""

    def __init__(self, env: m.EnvState, rest: m.EnvState) -> None:
        self.env = env
        self.rest = rest

    def holders(self, prefix: str) -> set[str]:
        return holding_sides(self.env, prefix)

    def robots_holding(self, prefix: str) -> set[str]:
        """Robots (not the Stage-1 helper, which holds its side throughout) gripping the object."""
        return self.holders(prefix) - {PARTNER}

    def both_hold(self, prefix: str) -> bool:
        """Both sides of the object are held: by robots A and B, or by one of them and the Stage-1
        partner standing in for the other (there are only two sides)."""
        return len(self.holders(prefix) & {"A", "B", PARTNER}) >= 2

    # Board.
    def rise(self) -> float:
        return self.env.object_pose[2] - self.rest.object_pose[2]

    def travel(self) -> float:
        return float(np.hypot(*(np.array(self.env.object_pose[:2]) - self.rest.object_pose[:2])))

    def tilt(self) -> float:
        return board_tilt(self.env.object_pose)

    def over_table(self) -> bool:
        """The board's centre is above the table top (so the table carries it)."""
        return table_edge_margin(self.env.object_pose) >= 0.0

    # Cloth.
    def cloth(self, env: m.EnvState) -> np.ndarray:
        return np.asarray(env.cloth_vertices, dtype=float).reshape(-1, 3)

    def cloth_rise(self) -> float:
        return float(self.cloth(self.env)[:, 2].max() - self.cloth(self.rest)[:, 2].max())

    def spread(self) -> float:
        now, rest = self.cloth(self.env), self.cloth(self.rest)
        return float((np.ptp(now[:, :2], axis=0) / np.ptp(rest[:, :2], axis=0)).min())


Condition = Callable[[Scene], bool]

TASK_CHECKPOINTS: dict[str, tuple[tuple[Checkpoint, Condition], ...]] = {
    "painting": (
        (Checkpoint("grasp", "both robots establish stable grasps on the painting"), lambda s: s.both_hold("board")),
        (
            Checkpoint("lift", "they lift the painting together without excessive tilt"),
            lambda s: s.both_hold("board") and s.rise() > LIFTED_M and s.tilt() < LEVEL_RAD,
        ),
        (
            Checkpoint("enter_path", "they enter the transport path keeping compatible relative positions"),
            lambda s: s.both_hold("board") and s.rise() > CARRYING_M and s.travel() > ENTER_PATH_M,
        ),
        (
            Checkpoint("transport", "they transport the painting with stable coordination along the path"),
            lambda s: (
                s.both_hold("board") and s.rise() > CARRYING_M and s.travel() > TRANSPORTED_M and s.tilt() < LEVEL_RAD
            ),
        ),
        (
            Checkpoint("place", "they lower and place the painting at the target without premature release"),
            lambda s: (
                not s.robots_holding("board")
                and abs(s.rise()) < SET_DOWN_M
                and s.over_table()
                and s.travel() > TRANSPORTED_M
                and s.tilt() < LEVEL_RAD
            ),
        ),
    ),
    "tablecloth": (
        (Checkpoint("grasp", "both robots establish stable grasps before spreading"), lambda s: s.both_hold("cloth")),
        (
            Checkpoint("spread", "they spread the tablecloth with compatible timing, aligned and tensioned"),
            lambda s: s.both_hold("cloth") and s.cloth_rise() > CLOTH_LIFTED_M and s.spread() > CLOTH_SPREAD,
        ),
        (
            Checkpoint("place", "they complete the placement without premature release or disturbance"),
            lambda s: not s.robots_holding("cloth") and s.cloth_rise() < CLOTH_DOWN_M and s.spread() > CLOTH_SPREAD,
        ),
    ),
}


def checkpoints(task: str) -> tuple[Checkpoint, ...]:
    if task not in TASK_CHECKPOINTS:
        raise ValueError(f"no phase checkpoints for task {task!r}; tasks: {', '.join(TASK_CHECKPOINTS)}")
    return tuple(checkpoint for checkpoint, _ in TASK_CHECKPOINTS[task])


class CheckpointTracker:
    """Feed one rollout's EnvState stream; `update` returns the checkpoints reached by it."""

    def __init__(self, task: str) -> None:
        checkpoints(task)  # a clear error for an unknown task
        self.task = task
        self._steps = TASK_CHECKPOINTS[task]
        self._rest: m.EnvState | None = None
        self.reached: list[Reached] = []

    @property
    def done(self) -> bool:
        return len(self.reached) == len(self._steps)

    def update(self, env: m.EnvState) -> list[Reached]:
        if env.task != self.task:
            raise ValueError(f"environment state of task {env.task!r}, tracking {self.task!r}")
        if self._rest is None:
            self._rest = env
            return []
        scene = Scene(env, self._rest)
        new: list[Reached] = []
        while not self.done:
            checkpoint, condition = self._steps[len(self.reached)]
            if not condition(scene):
                break
            reached = Reached(len(self.reached) + 1, checkpoint.name, env.header.stamp_ns)
            self.reached.append(reached)
            new.append(reached)
        return new
