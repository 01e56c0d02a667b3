"""The console's 3D model: every visible geom drawn as an instance of a few batched meshes."""

from __future__ import annotations

from collections.abc import Iterator

import mujoco
import numpy as np
import pytest
import viser

from harness.processes import free_port
from server.sim.scenes import build_scene
from web_panels.geom_batches import GeomBatchView, plan_batches

MJCF = """
<mujoco>
  <asset>
    <mesh name="tetra" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/>
    <material name="red" rgba="0.9 0.1 0.1 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <geom name="hidden" type="box" size="0.1 0.1 0.1" group="3"/>
    <geom name="clear" type="box" size="0.1 0.1 0.1" rgba="1 1 1 0"/>
    <body name="link" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom name="box" type="box" size="0.1 0.2 0.3" material="red"/>
      <geom name="ball" type="sphere" size="0.05" pos="0.5 0 0"/>
      <geom name="egg" type="ellipsoid" size="0.05 0.06 0.07" pos="0 0.5 0"/>
      <geom name="can" type="cylinder" size="0.04 0.2" pos="0 0 0.5"/>
      <geom name="pill" type="capsule" size="0.03 0.25" pos="0.3 0.3 0" euler="0 90 0" rgba="0 0 1 0.5"/>
      <geom name="tetra" type="mesh" mesh="tetra" pos="-0.5 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        yield srv
    finally:
        srv.stop()


def geom_id(model: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def test_geoms_are_sorted_into_one_batch_per_primitive_and_mesh() -> None:
    model = mujoco.MjModel.from_xml_string(MJCF)
    batches, planes, skipped = plan_batches(model)
    by_name = {b.name: [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in b.geoms] for b in batches}
    assert by_name == {
        "box": ["box"],
        "sphere": ["ball", "egg", "pill", "pill"],  # a capsule's two end caps
        "cylinder": ["can", "pill"],
        "mesh_0": ["tetra"],
    }
    assert planes == [geom_id(model, "floor")] and skipped == []


def test_instances_follow_the_geoms_and_unchanged_batches_are_not_resent(server: viser.ViserServer) -> None:
    model = mujoco.MjModel.from_xml_string(MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    view = GeomBatchView(server, model, data)
    handles = view.handles
    box = handles["box"]
    # The material's colour wins over the geom's.
    np.testing.assert_allclose(box.batched_colors[0], [0.9 * 255, 0.1 * 255, 0.1 * 255], atol=1.0)
    assert box.batched_scales is not None
    np.testing.assert_allclose(box.batched_scales[0], [0.1, 0.2, 0.3])
    assert handles["sphere"].batched_opacities is not None  # the translucent capsule
    assert view.update(data) == 0  # nothing moved

    data.qpos[0] = 0.7
    mujoco.mj_kinematics(model, data)
    assert view.update(data) == 4
    pill = geom_id(model, "pill")
    axis = data.geom_xmat[pill].reshape(3, 3)[:, 2]
    caps = handles["sphere"].batched_positions[2:]
    np.testing.assert_allclose(
        caps, [data.geom_xpos[pill] + 0.25 * axis, data.geom_xpos[pill] - 0.25 * axis], atol=1e-6
    )
    can = geom_id(model, "can")
    np.testing.assert_allclose(handles["cylinder"].batched_positions[0], data.geom_xpos[can], atol=1e-6)
    wxyz = handles["cylinder"].batched_wxyzs[0]
    expected = np.zeros(4)
    mujoco.mju_mat2Quat(expected, data.geom_xmat[can])
    assert abs(float(np.dot(wxyz, expected))) == pytest.approx(1.0, abs=1e-6)


def test_the_simulator_scene_draws_in_a_handful_of_meshes() -> None:
    model = mujoco.MjModel.from_xml_string(build_scene("painting").xml)
    batches, planes, skipped = plan_batches(model)
    assert len(batches) <= 3 and len(planes) == 1 and skipped == []
    drawn = {g for b in batches for g in b.geoms}
    robot_geoms = [g for g in range(model.ngeom) if model.geom_group[g] <= 2 and model.geom_rgba[g, 3] > 0]
    assert drawn | set(planes) == set(robot_geoms)
