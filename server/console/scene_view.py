"""The 3D view: the backend's own MJCF (from its description query), posed from the bus.

Robots are posed from their RobotState through the description's 17 state joints; the board
from EnvState.object_pose; the cloth drawn from EnvState.cloth_vertices. Geometry and batched
pose updates come from mjviser (one batched handle per mesh group, FACTS.md: per-node updates
do not reach 25 Hz in a software-WebGL browser).
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import viser
from mjviser import ViserMujocoScene
from mjviser.conversions import get_body_name

from server.protocol import messages as m
from server.protocol.layout import LEFT_GRIPPER, RIGHT_GRIPPER

CLOTH_COLOR = (235, 235, 245)
FLOOR_HALF = 4.0  # [m]
FLOOR_SPACING = 0.5  # [m]
FLOOR_COLOR = (175, 180, 188)
MOTION_EPS = 1e-5  # [m, rad]: smaller changes are not worth a browser redraw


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
        self._object_qadr = int(model.jnt_qposadr[free[0]]) if free else -1

    @property
    def robots(self) -> list[str]:
        return list(self._qadr)

    def qpos_for(self, robot: str) -> np.ndarray:
        return self._qadr[robot]

    def pose(self, data: mujoco.MjData, states: dict[str, m.RobotState], env: m.EnvState | None) -> None:
        for robot, qadr in self._qadr.items():
            state = states.get(robot)
            if state is None:
                continue
            position = np.array(state.position)
            opened, closed = self._grip[robot]
            grippers = position[[LEFT_GRIPPER, RIGHT_GRIPPER]]
            position[[LEFT_GRIPPER, RIGHT_GRIPPER]] = opened + grippers * (closed - opened)
            data.qpos[qadr] = position
        if env is not None and env.object_pose and self._object_qadr >= 0:
            data.qpos[self._object_qadr : self._object_qadr + 7] = env.object_pose
        mujoco.mj_kinematics(self.model, data)


class ConsoleScene:
    def __init__(self, server: viser.ViserServer, description: m.DescriptionReply) -> None:
        self.server = server
        self.model = mujoco.MjModel.from_xml_string(description.mjcf, description.assets)
        self.data = mujoco.MjData(self.model)
        self.poser = RobotPoser(self.model, description)
        mujoco.mj_kinematics(self.model, self.data)
        self.view = ViserMujocoScene(server, self.model, num_envs=1)
        self.view.camera_tracking_enabled = False  # a fixed world frame: gizmos live in it
        # Operators' browsers often draw with software WebGL (no GPU): shadow maps are what costs
        # most there, so the console draws without them.
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        server.scene.configure_environment_map(hdri=None)  # image-based lighting is costly there too
        server.scene.add_light_ambient("/lights/ambient", intensity=1.6)
        server.scene.add_light_directional("/lights/sun", intensity=1.8, position=(1.0, -2.0, 4.0))
        self._replace_floor_grids()
        self._cloth: viser.PointCloudHandle | None = None
        self._lock = threading.Lock()
        self._last_qpos: np.ndarray | None = None
        self._last_cloth = np.zeros(0)
        self.updates = 0
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.0, -2.6, 2.0)
        server.initial_camera.look_at = (0.0, 0.0, 0.6)

    def _replace_floor_grids(self) -> None:
        """mjviser draws MJCF planes as an infinite grid, a per-pixel shader over most of the view
        that halves the frame rate of a software-WebGL browser; thin lines cost almost nothing."""
        ticks = np.arange(-FLOOR_HALF, FLOOR_HALF + 1e-9, FLOOR_SPACING)
        lines = [[[x, -FLOOR_HALF, 0.0], [x, FLOOR_HALF, 0.0]] for x in ticks]
        lines += [[[-FLOOR_HALF, y, 0.0], [FLOOR_HALF, y, 0.0]] for y in ticks]
        segments = np.array(lines, dtype=np.float32)
        for geom in range(self.model.ngeom):
            if self.model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_PLANE:
                continue
            name = f"/fixed_bodies/{get_body_name(self.model, int(self.model.geom_bodyid[geom]))}/"
            name += mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, geom) or f"geom_{geom}"
            self.server.scene.add_line_segments(
                name,
                points=segments,
                colors=FLOOR_COLOR,
                thickness=1.0,
                thickness_units="screen",
                position=self.model.geom_pos[geom],
                wxyz=self.model.geom_quat[geom],
            )

    def update(self, states: dict[str, m.RobotState], env: m.EnvState | None) -> bool:
        """Pose the model and send it; sends nothing when nothing moved (idle browsers stay idle).
        Returns whether an update was sent."""
        with self._lock:
            self.poser.pose(self.data, states, env)
            cloth = np.array(env.cloth_vertices) if env is not None and env.cloth_vertices else np.zeros(0)
            if (
                self._last_qpos is not None
                and np.abs(self.data.qpos - self._last_qpos).max(initial=0.0) < MOTION_EPS
                and cloth.shape == self._last_cloth.shape
                and np.abs(cloth - self._last_cloth).max(initial=0.0) < MOTION_EPS
            ):
                return False
            self._last_qpos = self.data.qpos.copy()
            self._last_cloth = cloth
            with self.server.atomic():
                self.view.update_from_mjdata(self.data)
                if env is not None and env.cloth_vertices:
                    self._update_cloth(np.array(env.cloth_vertices, dtype=np.float32).reshape(-1, 3))
            self.updates += 1
            return True

    def _update_cloth(self, vertices: np.ndarray) -> None:
        if self._cloth is None:
            self._cloth = self.server.scene.add_point_cloud(
                "/cloth", points=vertices, colors=CLOTH_COLOR, point_size=0.03, point_shape="circle"
            )
        else:
            self._cloth.points = vertices

    def site_pose(self, site: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and wxyz of a site in the currently posed model."""
        with self._lock:
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, self.data.site(site).xmat)
            return self.data.site(site).xpos.copy(), quat

    def qpos(self) -> np.ndarray:
        with self._lock:
            return self.data.qpos.copy()
