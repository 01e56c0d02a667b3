"""A scripted stand-in for the person who demonstrates one robot's side of a task (Stage 1).

It decides, each control tick, the 17-dim teleop target a person at the console would send:
reach for the object's grasp points, close the grippers, wait until the grasp holds and the
load is shared, lift, carry (painting) or back away to spread (tablecloth), settle, lower,
release, retreat. Like a person watching the scene it gates each step on what it sees (the
robot's own joint positions, and the simulator's privileged EnvState for grasps and the object);
what the console records stays the robot's own data.

No two demonstrations are alike: a seeded DemoStyle scales the speed, delays the start, adds
hand tremor (smoothed noise on the arm joints) and makes the demonstrator hesitate now and
then at a step. Pure logic: the bus client that sends its targets is ScriptedOperator.

Stage 2 (teleoperating B against A's deployed policy): given the lead robot's state, the
demonstrator follows the lead's actual progress instead of its own clock. It lifts once the
lead holds its side (the load is shared), carries at the lead's measured base velocity (so it
waits while the lead lags and keeps up when it leads; mirrored on the tablecloth, where both
back away), lowers once the object starts down or the lead's arms come down, and
releases once it is back on the table. Leading or following, it carries the painting no further
than near the table's edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from policies.scripted import CARRY, LIFT_RAD, PHASES, SHOULDER, TICK_S
from server.eval.checkpoints import OBJECT_PREFIX, holding_sides, table_edge_margin
from server.protocol import messages as m
from server.protocol.layout import (
    ACTION_HIGH,
    ACTION_LOW,
    BASE,
    GRASP_ARM,
    LEFT_ARM,
    LEFT_GRIPPER,
    RIGHT_ARM,
    RIGHT_GRIPPER,
)

AT_TARGET_RAD = 0.04  # arm joints this close to the reach target: the hands are at the object
GATE_TIMEOUT_S = 4.0  # a step whose condition never comes goes on anyway (the recording shows it)
RISEN_M = 0.015  # the object this far above (below) where it was: the lead lifts (lowers) it
LEAD_MOVING = 0.02  # m/s of lead base speed that counts as carrying
LEAD_STOPPED_S = 0.5  # the lead still this long after moving: the carry is over
LEAD_LOWERED_RAD = 0.03  # the lead's shoulders this far down from their highest: it lowers
# The painting's carry ends with the board's centre this close to the table's edge, wherever the
# lead goes: a person stops there rather than carry the board off the table (demonstrations carry
# it 0.26 m, to about 0.10 m from the edge; pi_A(1) has carried it 0.56 m).
TABLE_EDGE_STOP_M = 0.06
# Nominal seconds of each timed step at speed 1: the scripted policy's phases (the pair that
# is the experiment's reference row), so demonstrations and reference move alike.
SECONDS = {task: {phase.name: phase.seconds for phase in phases} for task, phases in PHASES.items()}
STEPS = ("wait", "reach", "grasp", "share", "lift", "carry", "settle", "lower", "release", "retreat", "done")


def object_height(env: m.EnvState) -> float:
    """The board's height, or the cloth's highest vertex (0 when the scene has neither)."""
    if len(env.object_pose) == 7:
        return float(env.object_pose[2])
    if env.cloth_vertices:
        return float(np.max(np.asarray(env.cloth_vertices).reshape(-1, 3)[:, 2]))
    return 0.0


# How a robot moves with its partner while both hold the object: painting, the same way (they
# carry it together); tablecloth, mirrored across the table's centre line (both back away from
# the table to spread the cloth, world x of opposite sign, the same world y).
MIRROR_X = {"painting": False, "tablecloth": True}


def partner_base_command(task: str, position: np.ndarray | list[float], other: m.RobotState) -> np.ndarray:
    """The base command, in the frame of a robot at `position` (base x, y, yaw first), that
    moves with `other` (its base velocity is in its own frame) as the task asks."""
    other_yaw, vx, vy = other.position[2], other.velocity[0], other.velocity[1]
    wx = np.cos(other_yaw) * vx - np.sin(other_yaw) * vy
    wy = np.sin(other_yaw) * vx + np.cos(other_yaw) * vy
    if MIRROR_X[task]:
        wx = -wx
    yaw = position[2]
    return np.array([np.cos(yaw) * wx + np.sin(yaw) * wy, -np.sin(yaw) * wx + np.cos(yaw) * wy, 0.0])


@dataclass(frozen=True)
class DemoStyle:
    """How one demonstration differs from another, as people's do."""

    speed: float = 1.0  # time scale of every step
    start_delay_s: float = 0.0
    tremor_std: float = 0.0  # rad, smoothed noise on the arm joints
    hesitation_p: float = 0.0  # chance of a pause at the start of each step
    hesitation_s: float = 0.4  # longest such pause
    seed: int = 0

    @classmethod
    def draw(cls, seed: int) -> DemoStyle:
        rng = np.random.default_rng(seed)
        return cls(
            speed=float(rng.uniform(0.8, 1.2)),
            start_delay_s=float(rng.uniform(0.0, 0.6)),
            tremor_std=float(rng.uniform(0.002, 0.008)),
            hesitation_p=0.25,
            hesitation_s=0.6,
            seed=seed,
        )


class Demonstrator:
    def __init__(self, task: str, robot: str, style: DemoStyle | None = None, lead: str = "") -> None:
        """`lead`: the robot whose progress to follow (Stage 2: "A"); "" follows its own clock."""
        if task not in SECONDS:
            raise ValueError(f"no demonstrator for task {task!r}; tasks: {sorted(SECONDS)}")
        if robot not in CARRY[task]:
            raise ValueError(f"unknown robot {robot!r}")
        self.task, self.robot = task, robot
        self.style = style or DemoStyle()
        self.rng = np.random.default_rng(self.style.seed)
        self.step_name = "wait"
        self.timeline: list[tuple[str, float]] = []  # (step, time it began): what this demonstration did
        self._time_s = 0.0
        self._step_s = 0.0  # time in the current step
        self._pause_s = 0.0  # hesitation left
        self._home: np.ndarray | None = None
        self._tremor = np.zeros(12)
        self._last: np.ndarray | None = None
        self.lead = lead
        self._lead: m.RobotState | None = None  # the lead's latest published state
        self._rest_z: float | None = None  # the object's height when this demonstration began
        self._carried_z = 0.0
        self._lead_top = np.inf  # the lead's highest shoulder lift since its lift (most negative)
        self._lead_moved = False
        self._lead_still_s = 0.0

    @property
    def done(self) -> bool:
        return self.step_name == "done"

    def act(self, position: np.ndarray, env: m.EnvState | None, lead: m.RobotState | None = None) -> np.ndarray:
        """The teleop target for this tick, from the robot's measured state (17), the scene and,
        when following, the lead robot's published state."""
        if lead is not None and self.lead:
            self._lead = lead
        if self._rest_z is None and env is not None:
            self._rest_z = object_height(env)
        if self._home is None:
            self._home = np.asarray(position, dtype=float).copy()
            self._home[list(BASE)] = 0.0
            self.timeline.append(("wait", 0.0))
        self._position = np.asarray(position, dtype=float)
        self._advance(self._position, env)
        if self._pause_s > 0 and self._last is not None:  # hesitating: hold still where it was
            self._pause_s -= TICK_S
            held = self._last.copy()
            held[list(BASE)] = 0.0
            return held
        action = self._target()
        arms = [*LEFT_ARM, *RIGHT_ARM]
        self._tremor = 0.9 * self._tremor + 0.1 * self.rng.normal(0.0, self.style.tremor_std * 4.4, 12)
        if self.step_name not in ("wait", "done"):
            action[arms] += self._tremor
        action = np.clip(action, ACTION_LOW, ACTION_HIGH)
        self._last = action
        return action

    # ------------------------------------------------------------------ steps
    def _duration(self, step: str) -> float:
        return SECONDS[self.task][step] / self.style.speed

    def _advance(self, position: np.ndarray, env: m.EnvState | None) -> None:
        self._time_s += TICK_S
        if self._pause_s > 0:
            return
        self._step_s += TICK_S
        if self._finished(position, env):
            following = STEPS[STEPS.index(self.step_name) + 1]
            self.step_name, self._step_s = following, 0.0
            self.timeline.append((following, self._time_s))
            if following != "done" and self.rng.random() < self.style.hesitation_p:
                self._pause_s = float(self.rng.uniform(0.1, self.style.hesitation_s))

    def _finished(self, position: np.ndarray, env: m.EnvState | None) -> bool:
        step, elapsed = self.step_name, self._step_s
        if step == "wait":
            return elapsed >= self.style.start_delay_s
        if step == "done":
            return False
        if step == "share":  # the load is shared: the other side is held too (untimed)
            return self._other_side_held(env) or elapsed >= GATE_TIMEOUT_S
        timed_out = elapsed >= self._duration(step) + GATE_TIMEOUT_S
        if step == "carry" and self._at_table_edge(env):
            return True
        if step == "reach":
            arms = [*LEFT_ARM, *RIGHT_ARM]
            there = np.abs(position[arms] - self._arms(0.0, 0.0)[arms]).max() < AT_TARGET_RAD
            return elapsed >= self._duration(step) and (there or timed_out)
        if step == "grasp":  # the grippers are closed and the scene shows both hands holding
            return elapsed >= self._duration(step) and (self._my_hands_hold(env) or timed_out)
        if step == "release":
            return elapsed >= self._duration(step) and (not self._my_hands_hold(env) or timed_out)
        if self.lead and step in ("lift", "carry", "settle", "lower"):
            return self._lead_finished(step, elapsed, env)
        return elapsed >= self._duration(step)

    def _lead_finished(self, step: str, elapsed: float, env: m.EnvState | None) -> bool:
        """Following the lead: each step ends when the lead has done its part of it."""
        rise = object_height(env) - (self._rest_z or 0.0) if env is not None else 0.0
        lead_shoulder = self._lead_shoulder()
        self._lead_top = min(self._lead_top, lead_shoulder)
        if step == "lift":
            self._carried_z = rise
            return elapsed >= self._duration(step)
        if step == "carry":
            moving = self._lead_speed() > LEAD_MOVING
            self._lead_moved |= moving
            self._lead_still_s = 0.0 if moving else self._lead_still_s + TICK_S
            return (self._lead_moved and self._lead_still_s >= LEAD_STOPPED_S) or elapsed >= 3 * GATE_TIMEOUT_S
        if step == "settle":  # lower once the object starts down, or the lead's arms do
            # (the cloth's highest point is this robot's own corners: it does not drop while only
            # the lead lowers, and the demonstrator held its side up until the timeout)
            lead_lowered = lead_shoulder > self._lead_top + LEAD_LOWERED_RAD
            return rise < self._carried_z - RISEN_M or lead_lowered or elapsed >= 2 * GATE_TIMEOUT_S
        return elapsed >= self._duration(step)

    def _at_table_edge(self, env: m.EnvState | None) -> bool:
        """The painting's board has come near the table's edge (the cloth stays over its table)."""
        pose = env.object_pose if env is not None else []
        return len(pose) == 7 and table_edge_margin(pose) < TABLE_EDGE_STOP_M

    def _lead_shoulder(self) -> float:
        """The lead's mean shoulder lift (rises as its hands come down); inf before it is seen."""
        if self._lead is None:
            return np.inf
        return float(np.mean([self._lead.position[arm[SHOULDER]] for arm in (LEFT_ARM, RIGHT_ARM)]))

    def _lead_speed(self) -> float:
        return float(np.hypot(self._lead.velocity[0], self._lead.velocity[1])) if self._lead is not None else 0.0

    def _holders(self, env: m.EnvState | None) -> list[str]:
        if env is None:
            return []
        prefix = OBJECT_PREFIX[self.task]
        return [g.gripper for g in env.grasps if g.target.startswith(prefix)]

    def _my_hands_hold(self, env: m.EnvState | None) -> bool:
        holders = self._holders(env)
        return all(f"{self.robot}/{hand}" in holders for hand in ("left", "right"))

    def _other_side_held(self, env: m.EnvState | None) -> bool:
        return env is not None and bool(holding_sides(env, OBJECT_PREFIX[self.task]) - {self.robot})

    # ------------------------------------------------------------------ targets
    def _arms(self, lift: float, closed: float) -> np.ndarray:
        assert self._home is not None
        action = self._home.copy()
        for arm in (LEFT_ARM, RIGHT_ARM):
            target = np.array(GRASP_ARM)
            target[SHOULDER] -= lift
            action[list(arm)] = target
        action[[LEFT_GRIPPER, RIGHT_GRIPPER]] = closed
        return action

    def _target(self) -> np.ndarray:
        assert self._home is not None
        step = self.step_name
        frac = min(self._step_s / self._duration(step), 1.0) if step not in ("wait", "share", "done") else 1.0
        ease = 0.5 - 0.5 * np.cos(np.pi * frac)
        if step == "wait":
            return self._home.copy()
        if step == "reach":
            return self._home + ease * (self._arms(0.0, 0.0) - self._home)
        if step == "grasp":
            return self._arms(0.0, ease)
        if step == "share":
            return self._arms(0.0, 1.0)
        if step == "lift":
            return self._arms(LIFT_RAD * ease, 1.0)
        if step in ("carry", "settle"):
            action = self._arms(LIFT_RAD, 1.0)
            if step == "carry" and self._lead is not None:
                action[list(BASE)] = partner_base_command(self.task, self._position, self._lead)
            elif step == "carry":
                action[list(BASE)] = np.array(CARRY[self.task][self.robot]) * self.style.speed
            return action
        if step == "lower":
            return self._arms(LIFT_RAD * (1.0 - ease), 1.0)
        if step == "release":
            return self._arms(0.0, 1.0 - ease)
        return self._arms(LIFT_RAD * ease if step == "retreat" else LIFT_RAD, 0.0)
