"""The simulated world: one MuJoCo model, stepped one control tick at a time.

No bus, no threads: the backend (backend.py) owns timing and I/O and calls into this. Every
robot action goes through `apply` (validated 17-dim actions) or `hold`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from server.protocol.layout import ACTION_DIM, ARM_DOF, BASE, CONTROL_HZ, LEFT_GRIPPER, RIGHT_GRIPPER

from .grasps import GraspChange, GraspManager
from .partner import CompliantPartner
from .scene_spec import RobotSpec, SceneSpec

ARM_SLOTS = (*range(3, 3 + ARM_DOF), *range(10, 10 + ARM_DOF))  # action indices of arm joints
GRIPPER_SLOTS = (LEFT_GRIPPER, RIGHT_GRIPPER)


def check_spec_names(model: mujoco.MjModel, spec: SceneSpec) -> None:
    """Every name the mapping uses must exist in the model: one clear error listing the missing."""
    wanted: list[tuple[mujoco.mjtObj, str]] = []
    for rs in spec.robots.values():
        if len(rs.actuators) != ACTION_DIM or len(rs.base_joints) != 3 or len(rs.arm_joints) != 2 * ARM_DOF:
            raise ValueError(
                f"robot {rs.robot}: the mapping needs 17 actuators, 3 base joints and 12 arm joints "
                f"(got {len(rs.actuators)}, {len(rs.base_joints)}, {len(rs.arm_joints)})"
            )
        if len(rs.grippers) != 2 or len(rs.home) != ACTION_DIM or len(rs.initial_base) != 3:
            raise ValueError(f"robot {rs.robot}: the mapping needs 2 grippers, a 17-dim home and a 3-dim initial_base")
        wanted += [(mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in rs.actuators]
        wanted += [(mujoco.mjtObj.mjOBJ_JOINT, j) for j in (*rs.base_joints, *rs.arm_joints)]
        for g in rs.grippers:
            wanted += [
                (mujoco.mjtObj.mjOBJ_SITE, g.site),
                (mujoco.mjtObj.mjOBJ_BODY, g.body),
                (mujoco.mjtObj.mjOBJ_JOINT, g.joint),
            ]
        wanted += [(mujoco.mjtObj.mjOBJ_CAMERA, c) for c in rs.cameras.values()]
    wanted += [(mujoco.mjtObj.mjOBJ_CAMERA, c) for c in spec.shared_cameras.values()]
    wanted += [(mujoco.mjtObj.mjOBJ_EQUALITY, g.equality) for g in spec.grasp_slots]
    if spec.object_joint:
        wanted.append((mujoco.mjtObj.mjOBJ_JOINT, spec.object_joint))
    missing = [
        f"{kind.name.removeprefix('mjOBJ_').lower()} {name!r}"
        for kind, name in wanted
        if mujoco.mj_name2id(model, kind, name) < 0
    ]
    if missing:
        raise ValueError(f"the scene mapping names what the MJCF does not have: {', '.join(missing)}")


@dataclass
class _RobotIndex:
    spec: RobotSpec
    actuators: np.ndarray  # 17 actuator ids
    base_qpos: np.ndarray  # 3 qpos addresses (x, y, yaw)
    base_dof: np.ndarray
    arm_qpos: np.ndarray  # 12
    arm_dof: np.ndarray
    gripper_qpos: np.ndarray  # 2
    gripper_dof: np.ndarray
    gripper_range: np.ndarray  # (2, 2): qpos open, closed
    gripper_ctrl: np.ndarray  # (2, 2): ctrl open, closed
    last_action: np.ndarray = field(default_factory=lambda: np.zeros(ACTION_DIM))


class SimWorld:
    def __init__(
        self, xml: str, spec: SceneSpec, assets: dict[str, bytes] | None = None, control_hz: float = CONTROL_HZ
    ) -> None:
        self.spec = spec
        self.xml = xml
        self.model = mujoco.MjModel.from_xml_string(xml, assets or {})
        check_spec_names(self.model, spec)
        self.data = mujoco.MjData(self.model)
        self.control_dt = 1.0 / control_hz
        self.n_substeps = max(1, round(self.control_dt / self.model.opt.timestep))
        self.robots = {name: self._index(rs) for name, rs in spec.robots.items()}
        self.grasps = GraspManager(self.model, spec)
        self.partner = CompliantPartner(self.model, spec.partner) if spec.partner else None
        self._object_qpos = self.model.joint(spec.object_joint).qposadr[0] if spec.object_joint else -1
        self._cloth_qpos = self._cloth_addresses()
        self.tick = 0
        self.reset(seed=0, perturbation=0.0)

    # ---------------------------------------------------------------- setup
    def _index(self, rs: RobotSpec) -> _RobotIndex:
        m = self.model
        joints = [m.joint(j) for j in rs.base_joints]
        arm = [m.joint(j) for j in rs.arm_joints]
        grippers = [m.joint(g.joint) for g in rs.grippers]
        return _RobotIndex(
            spec=rs,
            actuators=np.array([m.actuator(a).id for a in rs.actuators]),
            base_qpos=np.array([j.qposadr[0] for j in joints]),
            base_dof=np.array([j.dofadr[0] for j in joints]),
            arm_qpos=np.array([j.qposadr[0] for j in arm]),
            arm_dof=np.array([j.dofadr[0] for j in arm]),
            gripper_qpos=np.array([j.qposadr[0] for j in grippers]),
            gripper_dof=np.array([j.dofadr[0] for j in grippers]),
            gripper_range=np.array([[g.qpos_open, g.qpos_closed] for g in rs.grippers]),
            gripper_ctrl=np.array([[g.ctrl_open, g.ctrl_closed] for g in rs.grippers]),
        )

    def _cloth_addresses(self) -> np.ndarray:
        cloth = self.spec.cloth
        if cloth is None:
            return np.zeros((0, 3), dtype=int)
        rows = []
        for i in range(cloth.rows * cloth.cols):
            body = self.model.body(f"{cloth.vertex_body_prefix}_{i}")
            start = self.model.body_jntadr[body.id]
            count = self.model.body_jntnum[body.id]
            rows.append([self.model.jnt_qposadr[start + k] for k in range(count)][:3])
        return np.array(rows, dtype=int)

    # ---------------------------------------------------------------- reset
    def reset(self, seed: int, perturbation: float = 1.0) -> None:
        """Deterministic for a given seed: home pose, object pose perturbed within bounds."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for eq in range(m.neq):  # back to the MJCF's initial active flags
            d.eq_active[eq] = m.eq_active0[eq]
        self.grasps.release_all(d)
        rng = np.random.default_rng(seed)
        for robot in self.robots.values():
            d.qpos[robot.base_qpos] = robot.spec.initial_base
            home = np.array(robot.spec.home, dtype=float)
            d.qpos[robot.arm_qpos] = home[list(ARM_SLOTS)]
            d.qpos[robot.gripper_qpos] = self._gripper_qpos(robot, home[list(GRIPPER_SLOTS)])
            robot.last_action = home.copy()
            robot.last_action[list(BASE)] = 0.0
            self._write_ctrl(robot, robot.last_action)
        dx, dy, dyaw = rng.uniform(-1.0, 1.0, 3) * np.array(self.spec.object_perturbation) * perturbation
        if self._object_qpos >= 0:
            adr = self._object_qpos
            d.qpos[adr] += dx
            d.qpos[adr + 1] += dy
            quat = np.zeros(4)
            mujoco.mju_axisAngle2Quat(quat, np.array([0.0, 0.0, 1.0]), dyaw)
            d.qpos[adr + 3 : adr + 7] = quat
        if len(self._cloth_qpos):
            d.qpos[self._cloth_qpos[:, 0]] += dx
            d.qpos[self._cloth_qpos[:, 1]] += dy
        mujoco.mj_forward(m, d)
        if self.partner is not None:
            self.partner.reset(m, d)
        self.tick = 0

    # ---------------------------------------------------------------- control
    def _gripper_qpos(self, robot: _RobotIndex, closure: np.ndarray) -> np.ndarray:
        open_, closed = robot.gripper_range[:, 0], robot.gripper_range[:, 1]
        return open_ + np.clip(closure, 0.0, 1.0) * (closed - open_)

    def _write_ctrl(self, robot: _RobotIndex, action: np.ndarray) -> None:
        d = self.data
        ctrl = np.empty(ACTION_DIM)
        yaw = d.qpos[robot.base_qpos[2]]
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy, omega = action[0], action[1], action[2]
        ctrl[0:3] = (c * vx - s * vy, s * vx + c * vy, omega)  # robot frame -> world-aligned joints
        ctrl[list(ARM_SLOTS)] = action[list(ARM_SLOTS)]
        grip = np.clip(action[list(GRIPPER_SLOTS)], 0.0, 1.0)
        ctrl[list(GRIPPER_SLOTS)] = robot.gripper_ctrl[:, 0] + grip * (
            robot.gripper_ctrl[:, 1] - robot.gripper_ctrl[:, 0]
        )
        d.ctrl[robot.actuators] = ctrl

    def apply(self, robot: str, action: np.ndarray) -> None:
        """Set a robot's 17-dim action (already validated) for the next tick."""
        index = self.robots[robot]
        index.last_action = np.asarray(action, dtype=float).copy()
        self._write_ctrl(index, index.last_action)

    def hold_action(self, robot: str) -> np.ndarray:
        """The action that holds a robot where it is: zero base velocity, arms at their
        measured joint positions, grippers at their measured closure."""
        index = self.robots[robot]
        action = np.zeros(ACTION_DIM)
        action[list(ARM_SLOTS)] = self.data.qpos[index.arm_qpos]
        action[list(GRIPPER_SLOTS)] = self.gripper_closure(index)
        return action

    def gripper_closure(self, index: _RobotIndex) -> np.ndarray:
        open_, closed = index.gripper_range[:, 0], index.gripper_range[:, 1]
        return np.clip((self.data.qpos[index.gripper_qpos] - open_) / (closed - open_), 0.0, 1.0)

    def step(self) -> list[GraspChange]:
        """Advance one control tick (n_substeps physics steps)."""
        # The base command is in the robot frame: re-rotate it as the heading changes.
        for index in self.robots.values():
            self._write_ctrl(index, index.last_action)
        if self.partner is not None:
            self.partner.control(self.data)
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        self.tick += 1
        closure = {}
        for name, index in self.robots.items():
            left, right = self.gripper_closure(index)
            closure[f"{name}/left"], closure[f"{name}/right"] = float(left), float(right)
        return self.grasps.update(self.data, closure)

    # ---------------------------------------------------------------- readout
    @property
    def sim_time_ns(self) -> int:
        return round(self.data.time * 1e9)

    def robot_state(self, robot: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) in the 17-slot proprio layout."""
        index = self.robots[robot]
        d = self.data
        position = np.empty(ACTION_DIM)
        velocity = np.empty(ACTION_DIM)
        position[0:3] = d.qpos[index.base_qpos]
        position[2] = math.remainder(position[2], 2 * math.pi)
        yaw = d.qpos[index.base_qpos[2]]
        c, s = math.cos(yaw), math.sin(yaw)
        wx, wy, wz = d.qvel[index.base_dof]
        velocity[0:3] = (c * wx + s * wy, -s * wx + c * wy, wz)  # world -> robot frame
        position[list(ARM_SLOTS)] = d.qpos[index.arm_qpos]
        velocity[list(ARM_SLOTS)] = d.qvel[index.arm_dof]
        position[list(GRIPPER_SLOTS)] = self.gripper_closure(index)
        span = index.gripper_range[:, 1] - index.gripper_range[:, 0]
        velocity[list(GRIPPER_SLOTS)] = d.qvel[index.gripper_dof] / span
        return position, velocity

    def arm_torques(self, robot: str) -> np.ndarray:
        """Total joint torque of the 12 arm joints: servo torque plus gravity compensation."""
        index = self.robots[robot]
        return self.data.qfrc_actuator[index.arm_dof] + self.data.qfrc_gravcomp[index.arm_dof]

    def object_pose(self) -> np.ndarray:
        if self._object_qpos < 0:
            return np.zeros(0)
        return self.data.qpos[self._object_qpos : self._object_qpos + 7].copy()

    def cloth_vertices(self) -> np.ndarray:
        if self.spec.cloth is None:
            return np.zeros((0, 3))
        return self.data.flexvert_xpos.copy()

    def finite(self) -> bool:
        return bool(np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all())
