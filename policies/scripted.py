"""Scripted policies for the simulator's tasks, for either robot, behind the Policy interface.

Each follows a fixed sequence of phases, timed from its own first observation and computed
from its own observations only: reach, grasp, lift, carry or spread, lower, release, retreat.
Paired with a cooperative partner they complete the task. They stand in for operators and
trained policies in tests and demos.

Knobs that make an imperfect partner:
- `speed`: phase durations scale by 1 / speed;
- `delay_s`: a late start;
- `ignore_partner`: by default the robot waits while moving the shared object if its own arm
  torques move away from what they were once it held the object (a partner that is not
  moving along pulls on it); set this to move on regardless.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datastore.reader import HistoryStart
from server.protocol.layout import ACTION_DIM, BASE, GRASP_ARM, LEFT_ARM, LEFT_GRIPPER, RIGHT_ARM, RIGHT_GRIPPER

from .interface import Observation

TICK_S = 0.02
SHOULDER = 1  # index of the shoulder lift within an arm's six joints
LIFT_RAD = 0.35  # shoulders up: the hands rise ~10 cm
CARRY_SPEED = 0.12  # m/s
YIELD_TORQUE = 3.0  # N m of change in arm torque that makes a cooperative robot wait
STEADY_TICKS = 25  # 0.5 s of arm torques within YIELD_TORQUE / 2: the load has settled


@dataclass(frozen=True)
class Phase:
    name: str
    seconds: float


# Base motion while carrying, per task and robot, in the robot's own frame. Robot A faces +x
# and B faces -x, so "world +y" is A's left and B's right.
CARRY = {
    "painting": {"A": (0.0, CARRY_SPEED, 0.0), "B": (0.0, -CARRY_SPEED, 0.0)},
    "tablecloth": {"A": (-CARRY_SPEED / 2, 0.0, 0.0), "B": (-CARRY_SPEED / 2, 0.0, 0.0)},  # back away: spread taut
}
PHASES = {
    "painting": (
        Phase("reach", 2.0),
        Phase("grasp", 0.6),
        Phase("lift", 1.4),
        Phase("carry", 2.2),  # ~0.26 m sideways: the board lands on the table again
        Phase("settle", 1.0),
        Phase("lower", 1.4),
        Phase("release", 0.6),
        Phase("retreat", 1.0),
    ),
    "tablecloth": (
        Phase("reach", 2.0),
        Phase("grasp", 0.6),
        Phase("lift", 1.4),
        Phase("carry", 0.6),
        Phase("settle", 0.6),
        Phase("lower", 1.4),
        Phase("release", 0.6),
        Phase("retreat", 1.0),
    ),
}


class ScriptedPolicy:
    history_start: HistoryStart = "invalid"  # it reads only the newest slot

    def __init__(
        self,
        task: str,
        robot: str,
        chunk: int = 20,
        speed: float = 1.0,
        delay_s: float = 0.0,
        ignore_partner: bool = False,
    ) -> None:
        if task not in PHASES:
            raise ValueError(f"no scripted policy for task {task!r}; tasks: {sorted(PHASES)}")
        if robot not in CARRY[task]:
            raise ValueError(f"unknown robot {robot!r}")
        if not 0.2 <= speed <= 3.0:
            raise ValueError(f"speed {speed} outside [0.2, 3]")
        self.task, self.robot, self.chunk = task, robot, chunk
        self.speed, self.delay_s, self.ignore_partner = speed, delay_s, ignore_partner
        self.phases: tuple[Phase, ...] = PHASES[task]
        self.reset()

    def reset(self, seed: int = 0) -> None:
        del seed  # the script samples nothing
        self._home: np.ndarray | None = None
        self._held_torques: np.ndarray | None = None  # the steady load of the shared object
        self._clock_s = -self.delay_s * self.speed  # script time; a cooperative robot stops it while it waits
        self._last_tick = -1
        self._recent: list[np.ndarray] = []
        self._lagging = False
        self.waited_s = 0.0

    def phase_at(self, script_s: float) -> tuple[str, float]:
        """(phase, fraction done) at script time `script_s`; "done" after the last phase."""
        if script_s < 0:
            return "wait", 0.0
        t = script_s
        for phase in self.phases:
            if t < phase.seconds:
                return phase.name, t / phase.seconds
            t -= phase.seconds
        return "done", 1.0

    def _arms(self, lift: float, closed: float) -> np.ndarray:
        assert self._home is not None
        action = self._home.copy()
        action[list(BASE)] = 0.0
        for arm in (LEFT_ARM, RIGHT_ARM):
            target = np.array(GRASP_ARM)
            target[SHOULDER] -= lift
            action[list(arm)] = target
        action[LEFT_GRIPPER] = action[RIGHT_GRIPPER] = closed
        return action

    def _action(self, phase: str, frac: float) -> np.ndarray:
        assert self._home is not None
        ease = 0.5 - 0.5 * np.cos(np.pi * min(max(frac, 0.0), 1.0))  # smooth start and stop
        if phase == "wait":
            action = self._home.copy()
            action[list(BASE)] = 0.0
        elif phase == "reach":
            action = self._home + ease * (self._arms(0.0, 0.0) - self._home)
            action[list(BASE)] = 0.0
        elif phase == "grasp":
            action = self._arms(0.0, ease)
        elif phase == "lift":
            action = self._arms(LIFT_RAD * ease, 1.0)
        elif phase in ("carry", "settle"):
            action = self._arms(LIFT_RAD, 1.0)
        elif phase == "lower":
            action = self._arms(LIFT_RAD * (1.0 - ease), 1.0)
        elif phase == "release":
            action = self._arms(0.0, 1.0 - ease)
        else:  # retreat, done: arms back up and open
            action = self._arms(LIFT_RAD * ease if phase == "retreat" else LIFT_RAD, 0.0)
        return action

    def _partner_lags(self, torques: np.ndarray) -> bool:
        """While carrying: True while the arm torques are away from the steady load of a shared
        object (the partner is not moving along) or still changing (it is catching up). Once
        they are steady again the new load is the reference, so a partner that caught up is
        followed again."""
        self._recent.append(torques.copy())
        del self._recent[:-STEADY_TICKS]
        spread = float(np.ptp(np.array(self._recent), axis=0).max())
        steady = len(self._recent) == STEADY_TICKS and spread < YIELD_TORQUE / 2
        if self._held_torques is None or (steady and self._lagging):
            if not steady:
                return True
            self._held_torques = np.mean(self._recent, axis=0)
        self._lagging = float(np.abs(torques - self._held_torques).max()) > YIELD_TORQUE
        return self._lagging

    def predict(self, observation: Observation) -> np.ndarray:
        if self._home is None:
            self._home = np.concatenate([np.zeros(3), observation.state[-1, 3:ACTION_DIM]])
            self._last_tick = observation.tick
        elapsed = (observation.tick - self._last_tick) * TICK_S
        self._last_tick = observation.tick
        phase, _ = self.phase_at(self._clock_s)
        waiting = phase == "carry" and not self.ignore_partner and self._partner_lags(observation.torques[-1])
        if waiting:
            self.waited_s += elapsed
        else:
            self._clock_s += elapsed * self.speed
        chunk = np.empty((self.chunk, ACTION_DIM))
        for j in range(self.chunk):
            name, frac = self.phase_at(self._clock_s + (0.0 if waiting else j * TICK_S * self.speed))
            chunk[j] = self._action(name, frac)
            moving = name == "carry" and not waiting
            chunk[j, list(BASE)] = np.array(CARRY[self.task][self.robot]) * self.speed if moving else 0.0
        return chunk
