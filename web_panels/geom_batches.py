"""A MuJoCo model drawn as a handful of instanced meshes, posed from MjData in one batch.

A software-WebGL browser (no GPU: SwiftShader) pays per mesh and per pixel for every frame it
draws. One node per body, even batched per unique body geometry, is ~35 meshes for two robots
and a table; drawing every primitive geom as an instance of one unit box, sphere or cylinder
(scaled per instance, coloured per instance) is three, plus one per distinct mesh asset. A
pose update is then one position and one orientation array per batch (measured: per-node
updates of 40 nodes cost 12-15 ms a cycle and reached the browser at 1-5 Hz).

Planes become thin line grids (an infinite-grid shader over most of the view halves such a
browser's frame rate). Textures are not drawn: each geom keeps its material or geom colour.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import mujoco
import numpy as np
import trimesh
import viser

from server.sim.model_view import VISIBLE_GROUPS, geom_color

log = logging.getLogger(__name__)

FLOOR_HALF = 4.0  # [m]
FLOOR_SPACING = 0.5  # [m]
FLOOR_COLOR = (175, 180, 188)
SPHERE_SUBDIVISIONS = 2
CYLINDER_SECTIONS = 24

G = mujoco.mjtGeom


def _unit_meshes() -> dict[str, trimesh.Trimesh]:
    """Unit primitives in MuJoCo's size convention: half-extents, radius, half-length."""
    return {
        "box": trimesh.creation.box(extents=(2.0, 2.0, 2.0)),
        "sphere": trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=1.0),
        "cylinder": trimesh.creation.cylinder(radius=1.0, height=2.0, sections=CYLINDER_SECTIONS),
    }


@dataclass
class GeomBatch:
    """Instances of one mesh: instance i is geom geoms[i], shifted offsets[i] along its local z
    (a capsule is one cylinder and two end spheres)."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    geoms: list[int] = field(default_factory=list)
    offsets: list[float] = field(default_factory=list)
    scales: list[np.ndarray] = field(default_factory=list)

    def add(self, geom: int, scale: np.ndarray, offset: float = 0.0) -> None:
        self.geoms.append(geom)
        self.scales.append(np.asarray(scale, dtype=np.float32))
        self.offsets.append(offset)


def plan_batches(model: mujoco.MjModel) -> tuple[list[GeomBatch], list[int], list[int]]:
    """Sort the visible geoms into batches. Returns (batches, plane geoms, skipped geoms)."""
    units = _unit_meshes()
    batches = {name: GeomBatch(name, np.asarray(m.vertices), np.asarray(m.faces)) for name, m in units.items()}
    planes: list[int] = []
    skipped: list[int] = []
    for geom in range(model.ngeom):
        if int(model.geom_group[geom]) not in VISIBLE_GROUPS or geom_color(model, geom)[3] <= 0.0:
            continue
        kind = int(model.geom_type[geom])
        size = model.geom_size[geom]
        if kind == G.mjGEOM_PLANE:
            planes.append(geom)
        elif kind == G.mjGEOM_BOX:
            batches["box"].add(geom, size)
        elif kind == G.mjGEOM_SPHERE:
            batches["sphere"].add(geom, np.full(3, size[0]))
        elif kind == G.mjGEOM_ELLIPSOID:
            batches["sphere"].add(geom, size)
        elif kind == G.mjGEOM_CYLINDER:
            batches["cylinder"].add(geom, np.array([size[0], size[0], size[1]]))
        elif kind == G.mjGEOM_CAPSULE:
            batches["cylinder"].add(geom, np.array([size[0], size[0], size[1]]))
            batches["sphere"].add(geom, np.full(3, size[0]), offset=float(size[1]))
            batches["sphere"].add(geom, np.full(3, size[0]), offset=-float(size[1]))
        elif kind == G.mjGEOM_MESH:
            mesh_id = int(model.geom_dataid[geom])
            key = f"mesh_{mesh_id}"
            if key not in batches:
                vert = model.mesh_vert[
                    model.mesh_vertadr[mesh_id] : model.mesh_vertadr[mesh_id] + model.mesh_vertnum[mesh_id]
                ]
                face = model.mesh_face[
                    model.mesh_faceadr[mesh_id] : model.mesh_faceadr[mesh_id] + model.mesh_facenum[mesh_id]
                ]
                batches[key] = GeomBatch(key, np.asarray(vert), np.asarray(face))
            batches[key].add(geom, np.ones(3))
        else:
            skipped.append(geom)
    return [b for b in batches.values() if b.geoms], planes, skipped


def _quats(xmat: np.ndarray) -> np.ndarray:
    out = np.empty((len(xmat), 4))
    for i, mat in enumerate(xmat):
        mujoco.mju_mat2Quat(out[i], mat)
    return out


class GeomBatchView:
    """Draws a model's geoms in a viser scene and re-poses them from MjData."""

    def __init__(
        self, server: viser.ViserServer, model: mujoco.MjModel, data: mujoco.MjData, root: str = "/model"
    ) -> None:
        self.server = server
        batches, planes, skipped = plan_batches(model)
        if skipped:
            kinds = sorted({mujoco.mjtGeom(int(model.geom_type[g])).name for g in skipped})
            log.warning("not drawing %d geoms of unsupported types %s", len(skipped), kinds)
        self._index = [np.array(b.geoms, dtype=np.int64) for b in batches]
        self._offsets = [np.array(b.offsets)[:, None] for b in batches]
        self._last: list[tuple[np.ndarray, np.ndarray]] = []  # what each batch last sent
        self.handles: dict[str, viser.BatchedMeshHandle] = {}  # by batch name
        for batch, index, offsets in zip(batches, self._index, self._offsets, strict=True):
            positions, wxyzs = self._poses(data, index, offsets)
            self._last.append((positions, wxyzs))
            rgba = np.array([geom_color(model, g) for g in batch.geoms])
            translucent = bool((rgba[:, 3] < 1.0).any())
            self.handles[batch.name] = server.scene.add_batched_meshes_simple(
                f"{root}/{batch.name}",
                batch.vertices.astype(np.float32),
                batch.faces.astype(np.int32),
                batched_wxyzs=wxyzs,
                batched_positions=positions,
                batched_scales=np.array(batch.scales, dtype=np.float32),
                batched_colors=np.round(rgba[:, :3] * 255).astype(np.uint8),
                batched_opacities=rgba[:, 3].astype(np.float32) if translucent else None,
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
            )
        for geom in planes:
            self._add_floor_grid(f"{root}/plane_{geom}", data, geom)

    @staticmethod
    def _poses(data: mujoco.MjData, index: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xmat = data.geom_xmat[index]
        positions = data.geom_xpos[index] + offsets * xmat[:, 2::3]  # along the geom's z axis (column 2)
        return positions, _quats(xmat)

    def update(self, data: mujoco.MjData) -> int:
        """Send the poses of every batch that moved (in one viser atomic block: a client never
        draws half an update). Returns how many batches were sent."""
        sent = 0
        with self.server.atomic():
            for i, (handle, index, offsets) in enumerate(
                zip(self.handles.values(), self._index, self._offsets, strict=True)
            ):
                positions, wxyzs = self._poses(data, index, offsets)
                last_positions, last_wxyzs = self._last[i]
                if np.array_equal(last_positions, positions) and np.array_equal(last_wxyzs, wxyzs):
                    continue
                handle.batched_positions = positions
                handle.batched_wxyzs = wxyzs
                self._last[i] = (positions, wxyzs)
                sent += 1
        return sent

    def _add_floor_grid(self, name: str, data: mujoco.MjData, geom: int) -> None:
        ticks = np.arange(-FLOOR_HALF, FLOOR_HALF + 1e-9, FLOOR_SPACING)
        lines = [[[x, -FLOOR_HALF, 0.0], [x, FLOOR_HALF, 0.0]] for x in ticks]
        lines += [[[-FLOOR_HALF, y, 0.0], [FLOOR_HALF, y, 0.0]] for y in ticks]
        self.server.scene.add_line_segments(
            name,
            points=np.array(lines, dtype=np.float32),
            colors=FLOOR_COLOR,
            thickness=1.0,
            thickness_units="screen",
            position=data.geom_xpos[geom],
            wxyz=_quats(data.geom_xmat[geom : geom + 1])[0],
        )
