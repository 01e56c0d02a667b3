"""The Stage-1 compliant partner: holds its side of the object and follows it like a helper.

Its hands hang on springs from its torso (compliant in x/y), track the height of robot A's
side of the object (so the object stays level, as a human helper keeps it), and its body walks
after its hands when they are pulled away, as a person follows a carried load.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .scene_spec import PartnerSpec

WALK_GAIN = 3.0  # [1/s]: body speed per metre of mean hand displacement
MAX_WALK_SPEED = 0.45  # [m/s]
DEADBAND = 0.01  # [m]


class CompliantPartner:
    def __init__(self, model: mujoco.MjModel, spec: PartnerSpec) -> None:
        self.spec = spec
        self._base_act = [model.actuator(a).id for a in spec.base_actuators]
        self._hz_act = [model.actuator(a).id for a in spec.hand_z_actuators]
        self._hand_slide = [[model.joint(j).qposadr[0] for j in joints] for joints in spec.hand_joints]
        self._hand_body = [model.body(b).id for b in spec.hand_bodies]
        self._mirror_site = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n) for n in spec.mirror_targets]
        self._mirror_body = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in spec.mirror_targets]
        self._eq = [model.equality(g.equality).id for g in spec.grasps]
        self._rest_height = 0.0
        self.geom_ids = _subtree_geoms(model, model.body(spec.body).id)

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        for eq in self._eq:
            data.eq_active[eq] = 1
        self._rest_height = float(np.mean([data.xpos[b][2] for b in self._hand_body]))
        for act in self._hz_act:
            data.ctrl[act] = 0.0
        for act in self._base_act:
            data.ctrl[act] = 0.0

    def _mirror_height(self, data: mujoco.MjData) -> float:
        heights = [
            data.site_xpos[s][2] if s >= 0 else data.xpos[b][2]
            for s, b in zip(self._mirror_site, self._mirror_body, strict=True)
        ]
        return float(np.mean(heights))

    def control(self, data: mujoco.MjData) -> None:
        """Called once per control tick, before the physics substeps."""
        lift = self._mirror_height(data) - self._rest_height
        for act in self._hz_act:
            data.ctrl[act] = lift  # hand z slide target, relative to where the hands started
        offsets = np.array([[data.qpos[adr[0]], data.qpos[adr[1]]] for adr in self._hand_slide])
        pull = offsets.mean(axis=0)
        norm = float(np.linalg.norm(pull))
        velocity = np.zeros(2) if norm < DEADBAND else WALK_GAIN * pull
        speed = float(np.linalg.norm(velocity))
        if speed > MAX_WALK_SPEED:
            velocity *= MAX_WALK_SPEED / speed
        for act, value in zip(self._base_act, velocity, strict=True):
            data.ctrl[act] = value


def _subtree_geoms(model: mujoco.MjModel, root: int) -> frozenset[int]:
    bodies = {root}
    for body in range(model.nbody):
        parent = body
        while parent > 0:
            if parent == root:
                bodies.add(body)
                break
            parent = model.body_parentid[parent]
    return frozenset(g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies)
