"""A transform gizmo per hand of the held robot; dragging one solves IK for that arm and sets the
arm's joint targets in the core (position targets: the arm stops where the gizmo is left)."""

from __future__ import annotations

import contextlib
import threading

import mujoco
import numpy as np
import viser

from server.console.facade import CoreFacade
from server.protocol import messages as m
from server.protocol.layout import LEFT_ARM, RIGHT_ARM
from server.protocol.refusals import ControlError
from server.teleop.arm_ik import ArmChain, ArmIK
from server.teleop.sources import BROWSER

from .clients import browser_client_id
from .scene_view import ConsoleScene

SIDES = (("left", LEFT_ARM), ("right", RIGHT_ARM))
GIZMO_SCALE = 0.3


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


class HandGizmos:
    def __init__(
        self, server: viser.ViserServer, scene: ConsoleScene, console: CoreFacade, description: m.DescriptionReply
    ) -> None:
        self.scene = scene
        self.console = console
        self.ik = ArmIK(scene.model)
        self._lock = threading.Lock()
        self.chains: dict[tuple[str, str], ArmChain] = {}
        for robot in description.robots:
            if len(robot.grip_sites) != 2:
                continue
            for (side, dims), site in zip(SIDES, robot.grip_sites, strict=True):
                joints = tuple(robot.state_joints[i] for i in dims)
                self.chains[(robot.robot, side)] = ArmChain(site=site, joints=joints)
        self.handles: dict[str, viser.TransformControlsHandle] = {}
        self._dragging: set[str] = set()
        self._grab: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # side -> (gizmo, hand) wxyz at grab
        for side, dims in SIDES:
            handle = server.scene.add_transform_controls(
                f"/gizmo/{side}_hand", scale=GIZMO_SCALE, visible=False, disable_sliders=True
            )
            handle.on_update(lambda event, s=side, d=dims: self._on_drag(event, s, list(d)))
            self.handles[side] = handle

    def _on_drag(self, event: viser.TransformControlsEvent, side: str, dims: list[int]) -> None:
        holder = self.console.view().holder
        if holder is None or (holder.robot, side) not in self.chains:
            return
        chain = self.chains[(holder.robot, side)]
        target = event.target
        if event.phase == "start" or side not in self._grab:
            # The gizmo is drawn world-aligned; its rotation is applied relative to the hand's
            # orientation at the moment it was grabbed.
            self._grab[side] = (np.array(target.wxyz, dtype=float), self.scene.site_pose(chain.site)[1])
            self._dragging.add(side)
        gizmo_start, hand_start = self._grab[side]
        hand_target = quat_mul(quat_mul(np.array(target.wxyz, dtype=float), quat_conj(gizmo_start)), hand_start)
        if event.phase == "end":
            self._dragging.discard(side)
            self._grab.pop(side, None)
        with self._lock:
            q, _residual = self.ik.solve(self.scene.qpos(), chain, np.array(target.position), hand_target)
        with contextlib.suppress(ControlError):  # somebody else's drag: only the holder steers
            self.console.act.browser_targets(browser_client_id(event.client), dims, q)

    def refresh(self) -> None:
        view = self.console.view()
        holder = view.holder
        # The gizmos are a browser input: hidden while a bus device or a replay drives the robot.
        robot = holder.robot if holder and view.source == BROWSER else None
        for side, handle in self.handles.items():
            chain = self.chains.get((robot, side)) if robot else None
            if chain is None:
                if handle.visible:
                    handle.visible = False
                continue
            if side not in self._dragging:
                handle.position = self.scene.site_pose(chain.site)[0]
                handle.wxyz = (1.0, 0.0, 0.0, 0.0)
            if not handle.visible:
                handle.visible = True
