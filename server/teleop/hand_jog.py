"""From what a hand-held device asks for to the held robot's 17-dim command.

A device (gamepad, space mouse) says, each tick, whether its deadman is held, the base velocity it
wants, a jog velocity for each hand it moves (metres per second in the robot's frame: x forward,
y left, z up) and its gripper settings: a `DeviceIntent`. `DeviceCommander` turns that into the
command. The arm joints are latched from the robot's measured state when the deadman is pressed
and held there (not re-read each tick: an arm that sags under a load would otherwise be commanded
lower and lower); a hand being jogged moves a target in the robot's frame, solved by the same IK
as the browser's hand gizmos (`ArmIK`), with the hand's orientation held as it was. A target the
arm cannot reach is pulled back to where the arm got, so reversing moves the hand at once.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import mujoco
import numpy as np

from server.protocol import messages as m
from server.protocol.layout import ACTION_DIM, BASE, LEFT_ARM, LEFT_GRIPPER, RIGHT_ARM, RIGHT_GRIPPER
from server.sim.model_view import RobotPoser

from .arm_ik import ArmChain, ArmIK

log = logging.getLogger("sai.teleop")

ARM_SLOTS = {"left": list(LEFT_ARM), "right": list(RIGHT_ARM)}
GRIPPER_SLOT = {"left": LEFT_GRIPPER, "right": RIGHT_GRIPPER}
MAX_LAG_M = 0.01  # a jog target further than this from what IK reaches is pulled back to it


@dataclass(frozen=True)
class DeviceIntent:
    armed: bool = False  # the deadman is held
    base: tuple[float, float, float] = (0.0, 0.0, 0.0)  # vx [m/s], vy [m/s], omega [rad/s]
    hands: dict[str, np.ndarray] = field(default_factory=dict)  # side -> (3,) jog [m/s]; absent: held
    grippers: dict[str, float] = field(default_factory=dict)  # side -> 0..1; absent: as measured


class HandIK:
    """One robot's two hands, from the scene description: where each is, in the robot's frame, for
    given joints, and the joints that put it at a target there."""

    def __init__(self, description: m.DescriptionReply, robot: str) -> None:
        mine = [r for r in description.robots if r.robot == robot]
        if not mine or len(mine[0].grip_sites) != 2:
            raise ValueError(f"the scene description has no two-handed robot {robot!r}")
        self.model = mujoco.MjModel.from_xml_string(description.mjcf, description.assets)
        self.data = mujoco.MjData(self.model)
        self.robot = robot
        self.ik = ArmIK(self.model)
        self.poser = RobotPoser(self.model, description)
        joints = mine[0].state_joints
        self.chains = {
            side: ArmChain(site=site, joints=tuple(joints[i] for i in ARM_SLOTS[side]))
            for side, site in zip(ARM_SLOTS, mine[0].grip_sites, strict=True)
        }
        # The robot's frame: the body the base's yaw joint turns.
        self._base_body = int(self.model.jnt_bodyid[self.model.joint(joints[BASE[2]]).id])

    def pose(self, position: np.ndarray) -> None:
        self.poser.pose_robot(self.data, self.robot, position)
        mujoco.mj_kinematics(self.model, self.data)

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        body = self.data.body(self._base_body)
        return body.xpos.copy(), body.xquat.copy()

    def hand(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """The posed hand's position and wxyz in the robot's frame."""
        origin, frame = self._frame()
        site = self.data.site(self.chains[side].site)
        world_quat = np.zeros(4)
        mujoco.mju_mat2Quat(world_quat, site.xmat)
        inverse = np.zeros(4)
        mujoco.mju_negQuat(inverse, frame)
        local = np.zeros(3)
        mujoco.mju_rotVecQuat(local, site.xpos - origin, inverse)
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, inverse, world_quat)
        return local, quat

    def solve(self, side: str, position: np.ndarray, wxyz: np.ndarray) -> tuple[np.ndarray, float]:
        """The posed arm's joints that bring the hand to a pose in the robot's frame; the residual [m]."""
        origin, frame = self._frame()
        world = np.zeros(3)
        mujoco.mju_rotVecQuat(world, position, frame)
        world_quat = np.zeros(4)
        mujoco.mju_mulQuat(world_quat, frame, wxyz)
        return self.ik.solve(self.data.qpos.copy(), self.chains[side], origin + world, world_quat)


class DeviceCommander:
    """Intents in, commands out, for one engagement of the deadman at a time."""

    def __init__(self, ik: HandIK | None = None) -> None:
        self.ik = ik
        self._latched: np.ndarray | None = None  # the command's arm joints while the deadman is held
        self._targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # side -> hand pose being jogged
        self._warned = False

    def command(self, intent: DeviceIntent, measured: np.ndarray, dt: float) -> np.ndarray:
        action = np.asarray(measured, dtype=float).copy()
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"a measured position has {ACTION_DIM} dims, not {action.shape}")
        if self._latched is None:
            self._latched = action.copy()
        arms = ARM_SLOTS["left"] + ARM_SLOTS["right"]
        action[arms] = self._latched[arms]
        action[list(BASE)] = intent.base if intent.armed else (0.0, 0.0, 0.0)
        for side, value in intent.grippers.items():
            action[GRIPPER_SLOT[side]] = value
        jogs = intent.hands if intent.armed else {}
        for side in [s for s in self._targets if s not in jogs]:
            del self._targets[side]  # a hand no longer jogged holds where it got
        if jogs:
            self._jog(action, measured, jogs, dt)
        return action

    def _jog(self, action: np.ndarray, measured: np.ndarray, jogs: dict[str, np.ndarray], dt: float) -> None:
        if self.ik is None:
            if not self._warned:
                log.warning("hand jogs ignored: no scene description to solve IK with")
                self._warned = True
            return
        posed = np.asarray(measured, dtype=float).copy()
        arms = ARM_SLOTS["left"] + ARM_SLOTS["right"]
        posed[arms] = action[arms]
        self.ik.pose(posed)
        for side, velocity in jogs.items():
            if side not in self._targets:
                self._targets[side] = self.ik.hand(side)
            position, wxyz = self._targets[side]
            position = position + np.asarray(velocity, dtype=float) * dt
            joints, residual = self.ik.solve(side, position, wxyz)
            action[ARM_SLOTS[side]] = joints
            assert self._latched is not None
            self._latched[ARM_SLOTS[side]] = joints
            if residual > MAX_LAG_M:  # out of reach: the target stays where the hand got
                posed[ARM_SLOTS[side]] = joints
                self.ik.pose(posed)
                position = self.ik.hand(side)[0]
            self._targets[side] = (position, wxyz)

    def release(self) -> None:
        """The deadman was let go: the next engagement latches the arms afresh."""
        self._latched = None
        self._targets.clear()
