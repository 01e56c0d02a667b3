"""What each robot is commanded on each control tick, always from its last command and through
the command limits: a console-made stop first (sent once, as it is), then a partner pause's hold,
a deployed policy's proposal, and the held robot's input (blended with its policy's on an
intervention). A robot none of these drives gets nothing (its own watchdog holds it)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from server.intervention.correction import CorrectionMask
from server.intervention.pauses import PartnerPauses
from server.intervention.takeover import Interventions
from server.protocol.layout import BASE
from server.teleop.inputs import BrowserInput, BusDeviceInput, ReplayInput, stop_action

from .limits import CommandLimiter


@dataclass(frozen=True)
class TickedCommand:
    """One robot's command of one tick: what is sent, the operator's input it came from (within
    the per-dim bounds, before the per-step clamp; None for a console-made stop), and which dims
    a person drove (the intervention mask)."""

    action: np.ndarray
    operator: np.ndarray | None
    human_dims: CorrectionMask
    label: bool = True  # False while a safety override drives it
    policy: np.ndarray | None = None  # the deployed policy's action used (within bounds, before the clamp)


@dataclass(frozen=True)
class HeldRobot:
    robot: str
    source: BrowserInput | BusDeviceInput | ReplayInput  # the holder's chosen input
    label: bool  # False while a safety override drives it


class Commands:
    def __init__(self, limiter: CommandLimiter) -> None:
        self.limiter = limiter
        self.last: dict[str, np.ndarray] = {}  # robot -> its latest command
        self._pending_stop: set[str] = set()
        self.reset_ns = 0  # stamp of the backend's latest scene reset
        self._reseed: set[str] = set()  # robots whose next state is the first of a reset scene

    def start_from(self, robot: str, measured: np.ndarray) -> np.ndarray:
        """Commands resume from the robot's measured pose with the base still: no jump."""
        start = measured.copy()
        start[list(BASE)] = 0.0
        self.last[robot] = start
        return start

    def stop(self, robot: str) -> None:
        """Send one command that stops the base where the arms are, then nothing."""
        if robot in self.last:
            self._pending_stop.add(robot)

    def cancel_stop(self, robot: str) -> None:
        self._pending_stop.discard(robot)

    def scene_reset(self, stamp_ns: int, robots: tuple[str, ...]) -> bool:
        """The backend reset its scene at `stamp_ns`: each robot's next command starts from the
        pose its first state of the new world reports. False if not newer than the last reset."""
        if stamp_ns <= self.reset_ns:
            return False
        self.reset_ns = stamp_ns
        self._reseed = set(robots)
        return True

    def restarts_at(self, robot: str, stamp_ns: int) -> bool:
        """Whether a state stamped `stamp_ns` is `robot`'s first of a reset world, for a robot
        commanded before: its commands then start from that state."""
        if robot not in self._reseed or stamp_ns < self.reset_ns:
            return False
        self._reseed.discard(robot)
        return robot in self.last

    def tick(
        self,
        now: float,
        estopped: bool,
        pauses: PartnerPauses,
        policies: Mapping[str, BusDeviceInput],
        held: HeldRobot | None,
        interventions: Interventions,
    ) -> dict[str, TickedCommand]:
        out: dict[str, TickedCommand] = {}
        for robot in sorted(self._pending_stop):
            out[robot] = self._command(robot, stop_action(self.last[robot]), clamp=False)
        self._pending_stop.clear()
        if estopped:
            return out
        for robot in pauses.holding(now):
            if robot not in out and robot in self.last:
                out[robot] = self._command(robot, stop_action(self.last[robot]))
        for robot, policy in policies.items():
            if robot not in out and (held is None or held.robot != robot):
                previous = self.last[robot]
                proposed = policy.desired(previous, now)
                out[robot] = self._command(robot, proposed, policy=self.limiter.bound(proposed, previous))
        if held is None or held.robot in out:
            return out
        previous = self.last[held.robot]
        operator = held.source.desired(previous, now)
        policy = policies.get(held.robot)
        proposal = None if policy is None else self.limiter.bound(policy.desired(previous, now), previous)
        command = interventions.command(operator, proposal)
        out[held.robot] = self._command(
            held.robot,
            command.desired,
            operator=self.limiter.bound(operator, previous),
            human_dims=command.human_dims,
            label=held.label,
            policy=command.policy,
        )
        return out

    def _command(
        self,
        robot: str,
        desired: np.ndarray,
        clamp: bool = True,
        operator: np.ndarray | None = None,
        human_dims: CorrectionMask | None = None,
        label: bool = True,
        policy: np.ndarray | None = None,
    ) -> TickedCommand:
        action = self.limiter.apply(desired, self.last[robot]) if clamp else desired
        self.last[robot] = action
        return TickedCommand(action, operator, human_dims or CorrectionMask.no_dim(), label, policy)
