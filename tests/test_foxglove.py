"""A recording in Foxglove: both robots link by link, the board or the cloth, from the file alone.

The new channels are decoded the way Foxglove decodes them, from the FileDescriptorSets the file
carries (not from this project's protobuf classes); every link's frame must chain to "world" and
sit where MuJoCo's forward kinematics of the recorded joints puts the body, computed here from
the recorded MJCF with the recorded mapping."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import check_file, list_episodes
from datastore.recorder import EpisodeMeta, Recorder
from harness.datasets import T0, TICK_NS
from server.protocol import messages as m
from server.protocol.layout import LEFT_GRIPPER, RIGHT_GRIPPER
from server.review.timeline import scene_description
from server.sim.backend import describe_world, env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld

TICKS = 40


def record(root: Path, task: str) -> Path:
    """TICKS ticks of both robots moving (base and arm joints sweeping), as the console records."""
    build = build_scene(task)
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    recorder = Recorder(root, model=describe_world(world, "sim", {}, T0))
    try:
        recorder.start_episode(EpisodeMeta(stage="stage1", task=task, teleoperated="A"))
        for i in range(TICKS):
            stamp = T0 + i * TICK_NS
            for k, robot in enumerate("AB"):
                position, velocity = world.robot_state(robot)
                position[0] += 0.01 * i  # the base drives and turns
                position[2] += 0.02 * i * (1 if k == 0 else -1)
                position[3:9] += 0.3 * np.sin(i / 7 + k)  # the left arm's joints sweep
                position[[LEFT_GRIPPER, RIGHT_GRIPPER]] = 0.5 + 0.5 * np.sin(i / 5)
                header = m.Header(stamp_ns=stamp, seq=i, robot=robot)
                state = m.RobotState(
                    header=header, position=position.tolist(), velocity=velocity.tolist(), holding=False
                )
                recorder.record(ch.STATE.key(robot), state, stamp)
            recorder.record(ch.ENV_STATE.key(), env_state_of(world, stamp, i), stamp)
        recorder.stop_episode("success")
    finally:
        recorder.close()
    (info,) = list_episodes(root)[0]
    return info.path


def decoded_from_the_file(path: Path, topic: str) -> list[tuple[int, Any]]:
    """(publish time, message) on `topic`, decoded with a class built from the file's own schema."""
    out = []
    with open(path, "rb") as stream:
        classes: dict[int, Any] = {}
        for schema, channel, message in make_reader(stream).iter_messages(topics=[topic], log_time_order=True):
            assert schema is not None and schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            if schema.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(file)
                classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            out.append((message.publish_time, classes[schema.id].FromString(message.data)))
    return out


def recorded_states(path: Path) -> tuple[dict[int, dict[str, list[float]]], dict[int, list[float]]]:
    states: dict[int, dict[str, list[float]]] = {}
    objects: dict[int, list[float]] = {}
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            if channel.topic in (ch.STATE.key("A"), ch.STATE.key("B")):
                state = json.loads(message.data)
                states.setdefault(message.publish_time, {})[state["header"]["robot"]] = state["position"]
            elif channel.topic == ch.ENV_STATE.key():
                objects[message.publish_time] = json.loads(message.data)["object_pose"]
    return states, objects


def compose(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Frame a's pose of frame b's pose: (position, wxyz)."""
    position = np.zeros(3)
    mujoco.mju_rotVecQuat(position, b[0], a[1])
    wxyz = np.zeros(4)
    mujoco.mju_mulQuat(wxyz, a[1], b[1])
    return a[0] + position, wxyz


def same_rotation(q: np.ndarray, r: np.ndarray) -> bool:
    return abs(abs(float(np.dot(q / np.linalg.norm(q), r / np.linalg.norm(r)))) - 1.0) < 1e-6


@pytest.mark.parametrize("task", ["painting", "tablecloth"])
def test_every_link_chains_to_world_where_forward_kinematics_of_the_recorded_joints_puts_it(
    tmp_path: Path, task: str
) -> None:
    path = record(tmp_path, task)
    assert check_file(path) == []
    with open(path, "rb") as stream:
        description = scene_description(make_reader(stream))  # type: ignore[arg-type]
    assert description is not None
    model = mujoco.MjModel.from_xml_string(description.mjcf, description.assets)
    data = mujoco.MjData(model)
    robots = {r.robot: r for r in description.robots}
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]  # the board

    # The geometry, once, per body frame; the robots' bodies all have some.
    ((_, geometry),) = decoded_from_the_file(path, ch.GEOMETRY.key())
    frames_with_geometry = {entity.frame_id for entity in geometry.entities}
    for robot in "AB":
        root = model.body(f"{robot}_base").id
        bodies = {model.body(b).name for b in range(model.nbody) if model.body_rootid[b] == root}
        assert len(bodies) == 16 and bodies - {f"{robot}_base"} <= frames_with_geometry
    shapes = sum(len(e.cubes) + len(e.spheres) + len(e.cylinders) + len(e.triangles) for e in geometry.entities)
    assert shapes >= 50, shapes

    # Every link's frame at every tick: composed up its parents to "world", where MuJoCo puts it.
    tree: dict[str, tuple[str, tuple[np.ndarray, np.ndarray]]] = {}
    states, objects = recorded_states(path)
    checked = 0
    by_tick: dict[int, list[Any]] = {}
    for stamp, transforms in decoded_from_the_file(path, ch.LINKS.key()):
        by_tick.setdefault(stamp, []).append(transforms)
    for stamp, messages in by_tick.items():  # each tick's robots and object, then the check
        for transforms in messages:
            for t in transforms.transforms:
                pose = (
                    np.array([t.translation.x, t.translation.y, t.translation.z]),
                    np.array([t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z]),
                )
                tree[t.child_frame_id] = (t.parent_frame_id, pose)
        if stamp not in states:
            continue  # the episode's start: the fixed scenery's frames
        for robot, position in states[stamp].items():
            q = np.array(position)
            spec = robots[robot]
            opened, closed = np.array(spec.gripper_qpos_open), np.array(spec.gripper_qpos_closed)
            q[[LEFT_GRIPPER, RIGHT_GRIPPER]] = opened + q[[LEFT_GRIPPER, RIGHT_GRIPPER]] * (closed - opened)
            for joint, value in zip(spec.state_joints, q, strict=True):
                data.qpos[model.joint(joint).qposadr[0]] = value
        if free and objects.get(stamp):
            adr = model.jnt_qposadr[free[0]]
            data.qpos[adr : adr + 7] = objects[stamp]
        mujoco.mj_kinematics(model, data)
        for frame in tree:
            pose = (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
            chain, hops = frame, 0
            while chain != ch.WORLD_FRAME:
                assert chain in tree and hops < 50, f"{frame} does not chain to world (stuck at {chain})"
                parent, local = tree[chain]
                pose = compose(local, pose)
                chain, hops = parent, hops + 1
            body = model.body(frame)
            np.testing.assert_allclose(pose[0], data.xpos[body.id], atol=1e-5, err_msg=frame)
            assert same_rotation(pose[1], data.xquat[body.id]), frame
            checked += 1
    robot_bodies = sum(1 for b in range(model.nbody) if model.body(model.body_rootid[b]).name in ("A_base", "B_base"))
    assert robot_bodies == 32 and checked >= (TICKS - 1) * robot_bodies, checked
    assert {"table", "board"} <= set(tree) if task == "painting" else "table" in tree

    cloth = decoded_from_the_file(path, ch.CLOTH.key())
    if task == "tablecloth":
        # At CLOTH_HZ (10 Hz) over 0.78 s: every 100 ms of source time, all of the flex's triangles.
        assert [stamp - T0 for stamp, _ in cloth] == [k * 100_000_000 for k in range(8)]
        triangles = cloth[0][1].entities[0].triangles[0]
        assert len(triangles.points) == 3 * int(model.flex_elemnum[0])
        assert cloth[0][1].entities[0].frame_id == ch.WORLD_FRAME
    else:
        assert cloth == []


def test_the_layout_command_writes_a_foxglove_layout_of_the_recorded_channels(tmp_path: Path) -> None:
    out = tmp_path / "sai.layout.json"
    result = subprocess.run(
        [sys.executable, "-m", "server.cli", "data", "foxglove-layout", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    layout = json.loads(out.read_text())
    assert set(layout) >= {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"}
    panels = layout["configById"]
    kinds = sorted(panel.split("!")[0] for panel in panels)
    assert kinds.count("3D") == 1 and kinds.count("Image") == 3 and "Plot" in kinds and "RawMessages" in kinds
    (three_d,) = (config for panel, config in panels.items() if panel.startswith("3D"))
    assert three_d["followTf"] == ch.WORLD_FRAME
    assert set(three_d["topics"]) == {ch.GEOMETRY.key(), ch.CLOTH.key()}
    images = sorted(config["imageMode"]["imageTopic"] for panel, config in panels.items() if panel.startswith("Image"))
    assert images == [ch.CAMERA.key("A", "left_wrist"), ch.CAMERA.key("A", "right_wrist"), ch.CAMERA.key("env", "top")]
    plotted = [path["value"] for config in panels.values() for path in config.get("paths", [])]
    assert f"{ch.EXECUTED.key('A')}.action[0]" in plotted and f"{ch.MASK.key('A')}.mask[0]" in plotted
    (raw,) = (config for panel, config in panels.items() if panel.startswith("RawMessages"))
    assert raw["topicPath"] == ch.EVENTS.key()

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels), "every panel is placed, once"
