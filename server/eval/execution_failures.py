"""The execution failures of the SAI paper's policy ablations (its Table 2), judged from a
rollout's privileged environment state, each only in rollouts where its phase occurs:

- Premature lowering (the cascaded head's): once the object is lifted, it goes back down
  (painting: the board below its carrying height; tablecloth: the cloth back on the table)
  before the transport phase is complete (the task's checkpoint before `place`: painting
  `transport`, tablecloth `spread`). Its phase occurs when the object was lifted.
- Premature release (the history token's): a robot lets go of the object while it is still off
  the table (above the height `place` asks for). Its phase occurs, per robot, when the robot
  held the object while it was lifted.

Thresholds are the phase checkpoints' own (server.eval.checkpoints), the same for every method.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from datastore import channels as ch
from datastore.decode import decoded, episode_reader
from server.protocol import messages as m
from server.protocol.layout import ROBOT_IDS

from .checkpoints import (
    CARRYING_M,
    CLOTH_DOWN_M,
    CLOTH_LIFTED_M,
    DOWN_M,
    LIFTED_M,
    OBJECT_PREFIX,
    CheckpointTracker,
    Scene,
    checkpoints,
)


@dataclass
class ExecutionFailures:
    """One rollout's opportunities and failures."""

    lifted: bool = False  # the premature-lowering phase occurred
    premature_lowering: bool = False
    held_lifted: set[str] = field(default_factory=set)  # robots whose premature-release phase occurred
    premature_release: set[str] = field(default_factory=set)


class ExecutionFailureTracker:
    """Feed one rollout's EnvState stream in order; `result` says what happened."""

    def __init__(self, task: str) -> None:
        names = [c.name for c in checkpoints(task)]  # a clear error for an unknown task
        self.task = task
        self.prefix = OBJECT_PREFIX[task]
        self.transported = names[names.index("place") - 1]
        self.tracker = CheckpointTracker(task)
        self.rest: m.EnvState | None = None
        self.result = ExecutionFailures()
        self._holding: set[str] = set()

    def _heights(self, scene: Scene) -> tuple[float, float, float]:
        """(the object's rise now, the rise that counts as lifted, the one below which it is down)."""
        if self.task == "painting":
            return scene.rise(), LIFTED_M, CARRYING_M
        return scene.cloth_rise(), CLOTH_LIFTED_M, CLOTH_DOWN_M

    def update(self, env: m.EnvState) -> None:
        self.tracker.update(env)
        if self.rest is None:
            self.rest = env
            return
        scene = Scene(env, self.rest)
        rise, lifted_m, lowered_m = self._heights(scene)
        down_m = DOWN_M[self.task]
        transported = any(r.name == self.transported for r in self.tracker.reached)
        holding = scene.robots_holding(self.prefix) & set(ROBOT_IDS)
        result = self.result
        if rise > lifted_m:
            result.lifted = True
            result.held_lifted |= holding
        elif result.lifted and rise < lowered_m and not transported:
            result.premature_lowering = True
        for robot in self._holding - holding:  # let go since the last state
            if robot in result.held_lifted and rise > down_m:
                result.premature_release.add(robot)
        self._holding = holding


def execution_failures(path: Path, task: str) -> ExecutionFailures:
    """One recorded episode's execution failures, from its /env/state stream."""
    tracker = ExecutionFailureTracker(task)
    with open(path, "rb") as stream:
        for _, _, _, env in decoded(episode_reader(stream), [ch.ENV_STATE.key()]):
            tracker.update(env)
    return tracker.result
