"""Both robots, link by link, and the shared object in Foxglove's 3D panel, from the recording alone.

From the backend's own MJCF (its description, recorded with every episode) the recorder writes:
- /scene/geometry once per episode: a foxglove.SceneUpdate with one entity per body, in the
  body's own frame, holding its visible geoms (boxes, spheres, cylinders, capsules as a cylinder
  and two spheres, meshes as triangle lists);
- /tf/links with every state: a foxglove.FrameTransforms of each of that robot's bodies (the
  object's with every EnvState) from its parent body, MuJoCo's kinematics of the recorded
  joints. Bodies are frames named as in the MJCF; the world body is the frame "world";
- /env/cloth at CLOTH_HZ: the cloth's triangles (a foxglove.SceneUpdate in "world").
"""

from __future__ import annotations

import struct

import mujoco
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from server.protocol import messages as m
from server.sim.model_view import VISIBLE_GROUPS, RobotPoser, cloth_faces, geom_color

from .channels import WORLD_FRAME

OBJECT = "object"
CLOTH_HZ = 10.0  # the cloth's triangles, at the rate of the simulator's top camera (SimConfig.top_hz)
CLOTH_COLOR = (0.92, 0.92, 0.96, 1.0)
G = mujoco.mjtGeom


CONJUGATE = np.array([1.0, -1.0, -1.0, -1.0])
VECTOR3 = struct.Struct("<BdBdBd")  # foxglove.Vector3: x = 1, y = 2, z = 3 (doubles)
QUATERNION = struct.Struct("<BdBdBdBd")  # foxglove.Quaternion: x = 1, y = 2, z = 3, w = 4
POSE_BYTES = 2 + VECTOR3.size + 2 + QUATERNION.size  # a transform's translation and rotation fields


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2): a nested message or a string."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternion products a_i b_i of (N, 4) wxyz arrays."""
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=1,
    )


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v_i rotated by the unit quaternion q_i ((N, 4) wxyz, (N, 3))."""
    u = q[:, 1:]
    t = 2.0 * _cross(u, v)
    return v + q[:, :1] * t + _cross(u, t)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (N, 3) arrays (np.cross costs more than the rest for N = 16)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def _pose(out: Pose, position: np.ndarray, wxyz: np.ndarray) -> None:
    out.position.x, out.position.y, out.position.z = (float(v) for v in position)
    out.orientation.w, out.orientation.x, out.orientation.y, out.orientation.z = (float(v) for v in wxyz)


def _color(out: Color, rgba: np.ndarray | tuple[float, ...]) -> None:
    out.r, out.g, out.b, out.a = (float(v) for v in rgba)


class FoxgloveScene:
    def __init__(self, description: m.DescriptionReply) -> None:
        self.model = mujoco.MjModel.from_xml_string(description.mjcf, description.assets)
        self.data = mujoco.MjData(self.model)
        self.poser = RobotPoser(self.model, description)
        mujoco.mj_kinematics(self.model, self.data)
        self._frames = [WORLD_FRAME, *(self.model.body(b).name for b in range(1, self.model.nbody))]
        # Each body's parent_frame_id and child_frame_id fields, encoded once.
        parent_ids = self.model.body_parentid
        self._names = [
            _field(2, self._frames[int(parent_ids[b])].encode()) + _field(3, self._frames[b].encode())
            for b in range(self.model.nbody)
        ]
        self._cloth_faces = cloth_faces(self.model)
        self._states: dict[str, m.RobotState] = {}
        self._env: m.EnvState | None = None
        model = self.model
        roots = {robot: self._root_of(description, robot) for robot in self.poser.robots}
        if self.poser.object_joint >= 0:  # the object EnvState.object_pose poses
            roots[OBJECT] = int(model.body_rootid[model.jnt_bodyid[self.poser.object_joint]])
        # Each robot's bodies, the object's, and the fixed scenery's (never moving). Bodies that
        # are cloth vertices have no geometry: the cloth is drawn from its triangles.
        self.bodies: dict[str, list[int]] = {owner: [] for owner in roots}
        self.static: list[int] = []
        for body in range(1, model.nbody):
            root = int(model.body_rootid[body])
            owner = next((name for name, r in roots.items() if r == root), None)
            if owner is not None:
                self.bodies[owner].append(body)
            elif model.body_dofnum[root] == 0:
                self.static.append(body)

    def _root_of(self, description: m.DescriptionReply, robot: str) -> int:
        first_joint = next(r for r in description.robots if r.robot == robot).state_joints[0]
        return int(self.model.body_rootid[self.model.jnt_bodyid[self.model.joint(first_joint).id]])

    def frame(self, body: int) -> str:
        return self._frames[body]

    def geometry(self, stamp_ns: int) -> SceneUpdate:
        """Every body's visible geoms in the body's frame (written once: they do not change)."""
        update = SceneUpdate()
        by_body: dict[int, SceneEntity] = {}
        for geom in range(self.model.ngeom):
            rgba = geom_color(self.model, geom)
            if int(self.model.geom_group[geom]) not in VISIBLE_GROUPS or rgba[3] <= 0.0:
                continue
            body = int(self.model.geom_bodyid[geom])
            entity = by_body.get(body)
            if entity is None:
                entity = by_body[body] = update.entities.add()
                entity.timestamp.FromNanoseconds(stamp_ns)
                entity.frame_id = self.frame(body)
                entity.id = f"body/{self.frame(body)}"
                entity.frame_locked = True  # moves with its frame
            self._add_geom(entity, geom, rgba)
        return update

    def _add_geom(self, entity: SceneEntity, geom: int, rgba: np.ndarray) -> None:
        model = self.model
        kind, size = int(model.geom_type[geom]), model.geom_size[geom]
        position, wxyz = model.geom_pos[geom], model.geom_quat[geom]
        if kind == G.mjGEOM_BOX:
            cube = entity.cubes.add()
            _pose(cube.pose, position, wxyz)
            cube.size.x, cube.size.y, cube.size.z = (2.0 * float(v) for v in size[:3])
            _color(cube.color, rgba)
        elif kind in (G.mjGEOM_SPHERE, G.mjGEOM_ELLIPSOID):
            sphere = entity.spheres.add()
            _pose(sphere.pose, position, wxyz)
            radii = size[:3] if kind == G.mjGEOM_ELLIPSOID else [size[0]] * 3
            sphere.size.x, sphere.size.y, sphere.size.z = (2.0 * float(v) for v in radii)
            _color(sphere.color, rgba)
        elif kind in (G.mjGEOM_CYLINDER, G.mjGEOM_CAPSULE):
            cylinder = entity.cylinders.add()
            _pose(cylinder.pose, position, wxyz)
            cylinder.size.x = cylinder.size.y = 2.0 * float(size[0])
            cylinder.size.z = 2.0 * float(size[1])
            cylinder.bottom_scale = cylinder.top_scale = 1.0
            _color(cylinder.color, rgba)
            if kind == G.mjGEOM_CAPSULE:  # and a sphere at each end of its axis (local z)
                rotation = np.zeros(9)
                mujoco.mju_quat2Mat(rotation, wxyz)
                axis = rotation.reshape(3, 3)[:, 2]
                for end in (-1.0, 1.0):
                    cap = entity.spheres.add()
                    _pose(cap.pose, position + end * float(size[1]) * axis, wxyz)
                    cap.size.x = cap.size.y = cap.size.z = 2.0 * float(size[0])
                    _color(cap.color, rgba)
        elif kind == G.mjGEOM_MESH:
            mesh = int(model.geom_dataid[geom])
            start, count = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
            faces = model.mesh_face[
                int(model.mesh_faceadr[mesh]) : int(model.mesh_faceadr[mesh] + model.mesh_facenum[mesh])
            ]
            vertices = model.mesh_vert[start : start + count]
            triangles = entity.triangles.add()
            _pose(triangles.pose, position, wxyz)
            for x, y, z in vertices[faces.reshape(-1)]:
                point = triangles.points.add()
                point.x, point.y, point.z = float(x), float(y), float(z)
            _color(triangles.color, rgba)
        # planes (the floor) and height fields are left to Foxglove's own grid

    def links(self, message: m.RobotState | m.EnvState) -> bytes | None:
        """The bodies a state moves, each from its parent body, posed by MuJoCo's kinematics."""
        if isinstance(message, m.RobotState):
            if message.header.robot not in self.bodies:
                return None
            self._states[message.header.robot] = message
            bodies = self.bodies[message.header.robot]
        else:
            self._env = message
            bodies = self.bodies.get(OBJECT, []) if message.object_pose else []
        if not bodies:
            return None
        self.poser.pose(self.data, self._states, self._env)
        return self._transforms(bodies, message.header.stamp_ns)

    def static_links(self, stamp_ns: int) -> bytes:
        """The fixed scenery's frames (the table), written once with the geometry."""
        return self._transforms(self.static, stamp_ns)

    def _transforms(self, bodies: list[int], stamp_ns: int) -> bytes:
        """Each body's pose in its parent's frame, from their world poses (xpos, xquat), as a
        serialized foxglove.FrameTransforms, encoded here in protobuf's wire format: building the
        message with the protobuf library cost 0.45 ms a state (16 bodies), this 0.13 ms
        (tests/test_foxglove.py decodes it with the schema the file carries)."""
        children = np.asarray(bodies, dtype=np.int64)
        parents = self.model.body_parentid[children]
        inverse = self.data.xquat[parents] * CONJUGATE
        positions = _rotate(inverse, self.data.xpos[children] - self.data.xpos[parents])
        rotations = _multiply(inverse, self.data.xquat[children])
        seconds, nanos = divmod(stamp_ns, 1_000_000_000)
        timestamp = _field(1, b"\x08" + _varint(seconds) + (b"\x10" + _varint(nanos) if nanos else b""))
        parts: list[bytes] = []
        for child, (px, py, pz), (qw, qx, qy, qz) in zip(bodies, positions.tolist(), rotations.tolist(), strict=True):
            names = self._names[child]
            parts += (
                b"\x0a" + _varint(len(timestamp) + len(names) + POSE_BYTES),  # FrameTransforms.transforms = 1
                timestamp,
                names,
                b"\x22\x1b" + VECTOR3.pack(0x09, px, 0x11, py, 0x19, pz),  # translation = 4, 27 bytes
                b"\x2a\x24" + QUATERNION.pack(0x09, qx, 0x11, qy, 0x19, qz, 0x21, qw),  # rotation = 5, 36 bytes
            )
        return b"".join(parts)

    def cloth(self, env: m.EnvState) -> SceneUpdate | None:
        """The cloth's triangles in the world frame (its flex elements over the recorded vertices)."""
        if not env.cloth_vertices or self.model.nflex == 0:
            return None
        vertices = np.asarray(env.cloth_vertices, dtype=np.float64).reshape(-1, 3)
        elements = self._cloth_faces
        if elements.size == 0 or int(elements.max()) >= len(vertices):
            return None
        update = SceneUpdate()
        entity = update.entities.add()
        entity.timestamp.FromNanoseconds(env.header.stamp_ns)
        entity.frame_id = WORLD_FRAME
        entity.id = "cloth"
        triangles = entity.triangles.add()
        triangles.pose.orientation.w = 1.0
        for x, y, z in vertices[elements.reshape(-1)]:
            point = triangles.points.add()
            point.x, point.y, point.z = float(x), float(y), float(z)
        _color(triangles.color, CLOTH_COLOR)
        return update
