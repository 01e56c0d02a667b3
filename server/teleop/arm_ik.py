"""Hand-pose IK for one 6-joint arm: damped least squares on MuJoCo site Jacobians.

Only the six joints of the chosen arm move (base and other arm fixed), within their limits,
starting from the robot's current joint positions, so a gizmo drag yields a nearby solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

ITERATIONS = 40
DAMPING = 1e-2
ORIENTATION_WEIGHT = 0.3  # metres per radian: position matters more than hand orientation
MAX_STEP_RAD = 0.2


@dataclass(frozen=True)
class ArmChain:
    site: str
    joints: tuple[str, ...]  # the six arm joints, base to hand


class ArmIK:
    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)

    def solve(
        self,
        qpos: np.ndarray,
        chain: ArmChain,
        target_pos: np.ndarray,
        target_wxyz: np.ndarray | None = None,
    ) -> tuple[np.ndarray, float]:
        """Joint positions of `chain` that bring its site to the target; and the residual [m]."""
        m, d = self.model, self.data
        d.qpos[:] = qpos
        site = m.site(chain.site).id
        joints = [m.joint(j) for j in chain.joints]
        qadr = np.array([j.qposadr[0] for j in joints])
        dadr = np.array([j.dofadr[0] for j in joints])
        low = np.array([j.range[0] for j in joints])
        high = np.array([j.range[1] for j in joints])
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        target_quat = None if target_wxyz is None else np.asarray(target_wxyz, dtype=float)
        err = np.zeros(6)
        for _ in range(ITERATIONS):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err[:3] = target_pos - d.site_xpos[site]
            rows = 3
            if target_quat is not None:
                current = np.zeros(4)
                mujoco.mju_mat2Quat(current, d.site_xmat[site])
                inverse = np.zeros(4)
                mujoco.mju_negQuat(inverse, current)
                delta = np.zeros(4)
                mujoco.mju_mulQuat(delta, target_quat, inverse)
                rotvec = np.zeros(3)
                mujoco.mju_quat2Vel(rotvec, delta, 1.0)
                err[3:] = ORIENTATION_WEIGHT * rotvec
                rows = 6
            if np.linalg.norm(err[:rows]) < 1e-4:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, site)
            jac = np.vstack([jacp[:, dadr], ORIENTATION_WEIGHT * jacr[:, dadr]])[:rows]
            step = jac.T @ np.linalg.solve(jac @ jac.T + DAMPING * np.eye(rows), err[:rows])
            step = np.clip(step, -MAX_STEP_RAD, MAX_STEP_RAD)
            d.qpos[qadr] = np.clip(d.qpos[qadr] + step, low, high)
        mujoco.mj_kinematics(m, d)
        residual = float(np.linalg.norm(target_pos - d.site_xpos[site]))
        return d.qpos[qadr].copy(), residual
