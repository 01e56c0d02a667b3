"""Takeover and hand-back on a policy rollout: the correction a holder chose, the command of a
held robot, and the events that bracket an intervention.

A person who takes a robot that runs a policy intervenes on it: from the first tick they drive
the dims of their correction (every dim until they choose) and the policy keeps the rest.
Letting go hands the robot back to its policy, whose next commands pass the per-step clamp from
where the person left it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from .correction import CorrectionMask


@dataclass(frozen=True)
class HeldCommand:
    desired: np.ndarray  # what the held robot is asked to do, before the per-step clamp
    human_dims: CorrectionMask  # the dims the person drove
    policy: np.ndarray | None  # the policy's action used (within bounds); None without a policy


class Interventions:
    def __init__(self, emit: Callable[..., None]) -> None:
        self._emit = emit
        self.correction = CorrectionMask.every_dim()  # dims the holder corrects (a policy keeps the rest)

    def new_holder(self, robot: str, dims: Iterable[int] | None) -> None:
        """A holder corrects every dim until they choose; `dims` chooses from the first tick."""
        self.correction = CorrectionMask.every_dim()
        if dims is not None:
            self.choose(robot, dims)

    def choose(self, robot: str, dims: Iterable[int]) -> None:
        self.correction = CorrectionMask.of_dims(dims)
        self._emit("correction_selected", robot=robot, dims=self.correction.csv())

    def taken_over(self, robot: str, operator: str) -> None:
        self._emit("intervention_started", robot=robot, operator=operator, dims=self.correction.csv())

    def handed_back(self, robot: str, operator: str) -> None:
        self._emit("intervention_ended", robot=robot, operator=operator)

    def command(self, person: np.ndarray, policy: np.ndarray | None) -> HeldCommand:
        """The held robot's command: the person's alone, or blended with its policy's proposal."""
        if policy is None:
            return HeldCommand(person, CorrectionMask.every_dim(), None)
        return HeldCommand(self.correction.blend(person, policy), self.correction, policy)
