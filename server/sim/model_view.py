"""A backend's MJCF as something to show: which geoms are visible and in what colour, and how bus
messages pose it (each robot's 17 state joints, the object's free joint). The console's 3D view
and the recorder's Foxglove scene both draw the recorded model this way."""

from __future__ import annotations

import mujoco
import numpy as np

from server.protocol import messages as m
from server.protocol.layout import LEFT_GRIPPER, RIGHT_GRIPPER

VISIBLE_GROUPS = (0, 1, 2)  # what MuJoCo's own viewer shows by default


def geom_color(model: mujoco.MjModel, geom: int) -> np.ndarray:
    """RGBA in 0..1: the material's colour when the geom has a material, as MuJoCo draws it."""
    matid = int(model.geom_matid[geom])
    return np.array(model.mat_rgba[matid] if matid >= 0 else model.geom_rgba[geom], dtype=np.float64)


class RobotPoser:
    """Writes bus states into a model's qpos via the description's joint mapping."""

    def __init__(self, model: mujoco.MjModel, description: m.DescriptionReply) -> None:
        self.model = model
        self._qadr: dict[str, np.ndarray] = {}
        self._grip: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for robot in description.robots:
            self._qadr[robot.robot] = np.array([model.joint(j).qposadr[0] for j in robot.state_joints])
            self._grip[robot.robot] = (np.array(robot.gripper_qpos_open), np.array(robot.gripper_qpos_closed))
        free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        self.object_joint = free[0] if free else -1  # the joint EnvState.object_pose poses
        self._object_qadr = int(model.jnt_qposadr[free[0]]) if free else -1

    @property
    def robots(self) -> list[str]:
        return list(self._qadr)

    def qpos_for(self, robot: str) -> np.ndarray:
        return self._qadr[robot]

    def pose_robot(self, data: mujoco.MjData, robot: str, position: np.ndarray) -> None:
        """Write one robot's 17 state slots into qpos (grippers from 0..1 to their joints); no kinematics."""
        qpos = np.array(position, dtype=float)
        opened, closed = self._grip[robot]
        grippers = qpos[[LEFT_GRIPPER, RIGHT_GRIPPER]]
        qpos[[LEFT_GRIPPER, RIGHT_GRIPPER]] = opened + grippers * (closed - opened)
        data.qpos[self._qadr[robot]] = qpos

    def pose(self, data: mujoco.MjData, states: dict[str, m.RobotState], env: m.EnvState | None) -> None:
        for robot in self._qadr:
            state = states.get(robot)
            if state is not None:
                self.pose_robot(data, robot, np.array(state.position))
        if env is not None and env.object_pose and self._object_qadr >= 0:
            data.qpos[self._object_qadr : self._object_qadr + 7] = env.object_pose
        mujoco.mj_kinematics(self.model, data)


def cloth_faces(model: mujoco.MjModel) -> np.ndarray:
    """(F, 3) vertex indices of the first flex's triangles (a 2-D flex: the cloth); (0, 3) without one."""
    if model.nflex == 0 or int(model.flex_dim[0]) != 2:
        return np.zeros((0, 3), dtype=np.uint32)
    first = int(model.flex_elemdataadr[0])
    return model.flex_elem[first : first + 3 * int(model.flex_elemnum[0])].reshape(-1, 3).astype(np.uint32)
