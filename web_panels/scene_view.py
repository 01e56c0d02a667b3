"""The 3D view: the backend's own MJCF (from its description query), posed from the bus.

Robots are posed from their RobotState through the description's 17 state joints; the board
from EnvState.object_pose; the cloth as a surface (its flex's triangles over EnvState.cloth_vertices,
not a cloud of points). Geometry goes to the
browser as a few instanced meshes re-posed in one batch per update (geom_batches.py).
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import viser

from server.protocol import messages as m
from server.sim.model_view import RobotPoser, cloth_faces

from .geom_batches import GeomBatchView

CLOTH_COLOR = (235, 235, 245)
MOTION_EPS = 1e-5  # [m, rad]: smaller changes are not worth a browser redraw


class ConsoleScene:
    def __init__(self, server: viser.ViserServer, description: m.DescriptionReply) -> None:
        self.server = server
        self.model = mujoco.MjModel.from_xml_string(description.mjcf, description.assets)
        self.data = mujoco.MjData(self.model)
        self.poser = RobotPoser(self.model, description)
        mujoco.mj_kinematics(self.model, self.data)
        self.view = GeomBatchView(server, self.model, self.data)
        # Operators' browsers often draw with software WebGL (no GPU): shadow maps and
        # image-based lighting cost most there, so the console draws with two plain lights.
        server.scene.configure_default_lights(enabled=False, cast_shadow=False)
        server.scene.configure_environment_map(hdri=None)
        server.scene.add_light_ambient("/lights/ambient", intensity=1.6)
        server.scene.add_light_directional("/lights/sun", intensity=1.8, position=(1.0, -2.0, 4.0))
        self._cloth: viser.MeshHandle | None = None
        self._cloth_faces = cloth_faces(self.model)
        self._lock = threading.Lock()
        self._last_qpos: np.ndarray | None = None
        self._last_cloth = np.zeros(0)
        self.updates = 0
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.0, -2.6, 2.0)
        server.initial_camera.look_at = (0.0, 0.0, 0.6)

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
                self.view.update(self.data)
                if env is not None and env.cloth_vertices:
                    self._update_cloth(np.array(env.cloth_vertices, dtype=np.float32).reshape(-1, 3))
            self.updates += 1
            return True

    def _update_cloth(self, vertices: np.ndarray) -> None:
        """The cloth as a surface: its flex's triangles over the vertices (both sides lit)."""
        faces = self._cloth_faces
        if faces.size == 0 or int(faces.max()) >= len(vertices):
            return  # a state whose vertices are not this model's cloth
        if self._cloth is None:
            self._cloth = self.server.scene.add_mesh_simple(
                "/cloth", vertices=vertices, faces=faces, color=CLOTH_COLOR, side="double", cast_shadow=False
            )
        else:
            self._cloth.vertices = vertices

    def site_pose(self, site: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and wxyz of a site in the currently posed model."""
        with self._lock:
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, self.data.site(site).xmat)
            return self.data.site(site).xpos.copy(), quat

    def qpos(self) -> np.ndarray:
        with self._lock:
            return self.data.qpos.copy()
