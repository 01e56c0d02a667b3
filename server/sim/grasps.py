"""Switchable grasp constraints: a closed gripper near a grasp point holds it; opening releases.

Grasps are MuJoCo equality constraints declared inactive in the MJCF and switched on at run
time with the current relative pose written into eq_data, so the object does not jump.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from .scene_spec import GraspSlot, SceneSpec

CLOSE_THRESHOLD = 0.6  # gripper closure (0 open .. 1 closed) that starts a grasp
OPEN_THRESHOLD = 0.4  # closure below which a held grasp is released (hysteresis)


@dataclass
class _Slot:
    spec: GraspSlot
    eq_id: int
    gripper_site_id: int
    gripper_body_id: int
    target_body_id: int
    target_site_id: int  # -1 for connect targets (the vertex body itself is the point)


@dataclass(frozen=True)
class GraspChange:
    gripper: str
    target: str
    grasped: bool


class GraspManager:
    def __init__(self, model: mujoco.MjModel, spec: SceneSpec) -> None:
        self.model = model
        self.radius = spec.grasp_radius
        sites = {f"{r}/{g.name}": (g.site, g.body) for r, rs in spec.robots.items() for g in rs.grippers}
        self._slots: list[_Slot] = []
        for slot in spec.grasp_slots:
            if slot.gripper not in sites:
                continue  # a slot for a robot that this scene variant does not have
            site, body = sites[slot.gripper]
            self._slots.append(
                _Slot(
                    spec=slot,
                    eq_id=_id(model, mujoco.mjtObj.mjOBJ_EQUALITY, slot.equality),
                    gripper_site_id=_id(model, mujoco.mjtObj.mjOBJ_SITE, site),
                    gripper_body_id=_id(model, mujoco.mjtObj.mjOBJ_BODY, body),
                    target_body_id=_id(model, mujoco.mjtObj.mjOBJ_BODY, slot.target_body),
                    target_site_id=_id(model, mujoco.mjtObj.mjOBJ_SITE, slot.target_site) if slot.target_site else -1,
                )
            )
        self.held: dict[str, str] = {}  # gripper -> target

    def release_all(self, data: mujoco.MjData) -> None:
        for slot in self._slots:
            data.eq_active[slot.eq_id] = 0
        self.held.clear()

    def update(self, data: mujoco.MjData, closure: dict[str, float]) -> list[GraspChange]:
        """Switch grasps from each gripper's closure (0..1); returns what changed."""
        changes: list[GraspChange] = []
        for gripper, target in list(self.held.items()):
            if closure.get(gripper, 0.0) < OPEN_THRESHOLD:
                for slot in self._slots:
                    if slot.spec.gripper == gripper and slot.spec.target == target:
                        data.eq_active[slot.eq_id] = 0
                del self.held[gripper]
                changes.append(GraspChange(gripper, target, grasped=False))
        held_targets = set(self.held.values())
        for slot in self._slots:
            gripper = slot.spec.gripper
            if gripper in self.held or closure.get(gripper, 0.0) < CLOSE_THRESHOLD:
                continue
            if slot.spec.target in held_targets:
                continue  # one gripper per grasp point
            if self._distance(data, slot) > self.radius:
                continue
            self._activate(data, slot)
            self.held[gripper] = slot.spec.target
            held_targets.add(slot.spec.target)
            changes.append(GraspChange(gripper, slot.spec.target, grasped=True))
        return changes

    def _distance(self, data: mujoco.MjData, slot: _Slot) -> float:
        point = data.site_xpos[slot.target_site_id] if slot.target_site_id >= 0 else data.xpos[slot.target_body_id]
        return float(np.linalg.norm(data.site_xpos[slot.gripper_site_id] - point))

    def _activate(self, data: mujoco.MjData, slot: _Slot) -> None:
        b1, b2 = slot.gripper_body_id, slot.target_body_id
        eq = self.model.eq_data[slot.eq_id]
        if slot.spec.kind == "weld":
            # eq_data: anchor (3, in body2's frame), relpose of body2 in body1's frame (pos 3,
            # quat 4), torque scale. Writing the current relative pose makes the grasp jump-free.
            rot1 = data.xmat[b1].reshape(3, 3)
            rel_pos = rot1.T @ (data.xpos[b2] - data.xpos[b1])
            rel_quat = np.zeros(4)
            inv1 = np.zeros(4)
            mujoco.mju_negQuat(inv1, data.xquat[b1])
            mujoco.mju_mulQuat(rel_quat, inv1, data.xquat[b2])
            eq[0:3] = 0.0
            eq[3:6] = rel_pos
            eq[6:10] = rel_quat
            eq[10] = 1.0
        else:
            # connect eq_data: anchor in body1's frame, then the same point in body2's frame.
            site = data.site_xpos[slot.gripper_site_id]
            rot1 = data.xmat[b1].reshape(3, 3)
            rot2 = data.xmat[b2].reshape(3, 3)
            eq[0:3] = rot1.T @ (site - data.xpos[b1])
            eq[3:6] = rot2.T @ (site - data.xpos[b2])
        data.eq_active[slot.eq_id] = 1


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    index = mujoco.mj_name2id(model, kind, name)
    if index < 0:
        raise ValueError(f"scene has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
    return index
