"""Episodes recorded by a real console from the real simulator, read back with mcap's own reader."""

from __future__ import annotations

import json
import os
import signal
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import check_file, list_episodes, read_info
from datastore.episode_arrays import load_episode
from datastore.layout import DatasetLayout
from datastore.reader import DatasetReader, ReaderConfig
from harness.processes import (
    ConsoleProcess,
    OperatorClient,
    RobotClient,
    console_process,
    read_log,
    sim_process,
    spawn_cli,
    wait_until,
)

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime


def drive_for(operator: OperatorClient, robots: RobotClient, seconds: float) -> None:
    """Rock robot A's left waist from the bus teleop device "rig" at 50 Hz."""
    start = robots.hold_pose_action("A")
    end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < end:
        i += 1
        action = start.copy()
        action[3] += 0.2 * np.sin(i * 0.05)
        operator.teleop("rig", "A", action)
        time.sleep(0.02)


def take_a(operator: OperatorClient) -> None:
    assert operator.call("take_control", robot="A", operator="Ada").ok
    assert operator.call("select_source", source="bus:rig").ok


def start_episode(operator: OperatorClient, stage: str = "stage1") -> int:
    assert wait_until(lambda: operator.call("episode_start", stage=stage, seed=7).ok, 20.0, 0.2), operator.call(
        "episode_start", stage=stage
    ).error
    status = operator.call("status").status
    assert status.episode > 0 and status.episode_stage == stage
    return status.episode


def messages_by_topic(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    """topic -> [(log_time, publish_time, data)] read with mcap's reader."""
    out: dict[str, list[tuple[int, int, bytes]]] = defaultdict(list)
    with open(path, "rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages():
            out[channel.topic].append((message.log_time, message.publish_time, message.data))
    return out


def test_an_episode_has_every_channel_its_metadata_and_masks_aligned_with_commands(tmp_path: Path) -> None:
    with (
        sim_process("--cameras.top-hz", "5", "--cameras.wrist-hz", "5", tmp_path=str(tmp_path)) as backend,
        console_process(backend, tmp_path=str(tmp_path)) as console,
    ):
        robots = RobotClient(backend)
        try:
            robots.wait_ready()
            operator = OperatorClient(robots.bus, "script")
            operator.wait_console()
            take_a(operator)
            index = start_episode(operator)
            drive_for(operator, robots, 2.0)
            reply = operator.call("episode_stop", outcome="success", notes="level the whole way")
            assert reply.ok, reply.error
            assert reply.status.episode == 0
        finally:
            robots.close()
    path = DatasetLayout(Path(console.dataset)).episode_path(index)
    assert check_file(path) == []
    topics = messages_by_topic(path)
    for robot in "AB":
        for channel in (ch.STATE, ch.TORQUES, ch.EXECUTED):
            assert len(topics[channel.key(robot)]) > 50, channel.key(robot)
    for channel in (ch.COMMAND, ch.TELEOP, ch.MASK):
        assert len(topics[channel.key("A")]) > 50, channel.key("A")
        assert not topics[channel.key("B")], "nobody commanded B"
    assert topics[ch.ENV_STATE.key()]
    cameras = [topic for topic in topics if "/camera/" in topic]
    assert "/robot/env/camera/top" in cameras and any(topic.startswith("/robot/A/camera/") for topic in cameras)
    image = ch.decode_image(topics["/robot/env/camera/top"][0][2])
    assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8"
    # Foxglove's 3D panel: robot bases and the board as frame transforms, stamped as their states.
    first_state = json.loads(topics[ch.STATE.key("A")][0][2])
    children: dict[str, FrameTransforms] = {}
    for _, publish_ns, data in topics[ch.TF.key()]:
        transforms = FrameTransforms()
        transforms.ParseFromString(data)
        for transform in transforms.transforms:
            children.setdefault(transform.child_frame_id, transforms)
            if transform.child_frame_id == "A/base" and publish_ns == first_state["header"]["stamp_ns"]:
                assert transform.translation.x == first_state["position"][0]
                assert transform.translation.y == first_state["position"][1]
    assert set(children) == {"A/base", "B/base", "board"}
    kinds = [json.loads(data)["kind"] for _, _, data in topics[ch.EVENTS.key()]]
    assert "episode_started" in kinds

    # Receipt time as log time, the source's stamp as publish time: never derived from counts.
    for log_ns, publish_ns, _ in topics[ch.STATE.key("A")]:
        assert 0 <= log_ns - publish_ns < 1_000_000_000
    # One mask per command, stamped as that command, all 17 dims set while an operator drives A.
    commands = {publish_ns: json.loads(data) for _, publish_ns, data in topics[ch.COMMAND.key("A")]}
    masks = {publish_ns: json.loads(data) for _, publish_ns, data in topics[ch.MASK.key("A")]}
    teleop = {publish_ns: json.loads(data) for _, publish_ns, data in topics[ch.TELEOP.key("A")]}
    assert commands.keys() == masks.keys() == teleop.keys()
    for stamp, command in commands.items():
        assert masks[stamp]["header"]["seq"] == command["header"]["seq"]
        assert masks[stamp]["mask"] == [True] * 17
    waists = [command["action"][3] for command in commands.values()]
    assert max(waists) - min(waists) > 0.1, "the recorded commands follow the device"

    info = read_info(path)
    assert (info.stage, info.task, info.teleoperated, info.operator, info.outcome) == (
        "stage1",
        "painting",
        "A",
        "Ada",
        "success",
    )
    assert info.meta["seed"] == "7" and info.end["notes"] == "level the whole way"
    assert 1.5 < info.duration_s < 5.0
    with open(path, "rb") as stream:
        attachments = {a.name: a for a in make_reader(stream).iter_attachments()}
    assert b"<mujoco" in attachments[ch.MODEL_ATTACHMENT].data
    scene = json.loads(attachments[ch.SCENE_ATTACHMENT].data)
    assert [r["robot"] for r in scene["robots"]] == ["A", "B"] and len(scene["robots"][0]["state_joints"]) == 17

    # The training reader sees a stage 1 demonstration of A: supervised on every dim.
    reader = DatasetReader(Path(console.dataset), ReaderConfig(chunk=10, cameras=("top",)))
    assert len(reader) > 50
    sample = reader.sample(len(reader) // 2)
    assert str(sample["robot"]) == "A" and sample["loss_mask"].all() and sample["weight"] == 1.0
    assert sample["image_top"].shape[1:] == (240, 320, 3)


def kill_mid_episode(console: ConsoleProcess, operator: OperatorClient, robots: RobotClient) -> int:
    """Drive A for 2 s inside an episode, SIGKILL the console; returns the kill time (ns)."""
    take_a(operator)
    start_episode(operator)
    drive_for(operator, robots, 2.0)
    killed_ns = time.time_ns()
    os.kill(console.process.pid, signal.SIGKILL)
    console.process.wait(timeout=10)
    return killed_ns


def last_log_ns(path: Path) -> int:
    with open(path, "rb") as stream:
        return max(message.log_time for _, _, message in make_reader(stream).iter_messages(log_time_order=False))


def test_sigkill_mid_episode_loses_at_most_half_a_second_and_the_next_start_recovers(tmp_path: Path) -> None:
    dataset = str(tmp_path / "dataset")
    layout = DatasetLayout(Path(dataset))
    with sim_process("--cameras.top-hz", "5", "--cameras.wrist-hz", "0", tmp_path=str(tmp_path)) as backend:
        robots = RobotClient(backend)
        try:
            robots.wait_ready()
            # 1. Killed, then rebuilt by `sai-console data recover`.
            with console_process(backend, tmp_path=str(tmp_path), dataset=dataset) as console:
                operator = OperatorClient(robots.bus, "first")
                operator.wait_console()
                killed_ns = kill_mid_episode(console, operator, robots)
            partial = layout.partial_files()
            episodes = [p for p in partial if p.parent == layout.episodes]
            assert [p.name for p in episodes] == ["episode_000001.mcap.partial"]
            log_path = str(tmp_path / "recover.log")
            recover = spawn_cli(["data", "recover", str(episodes[0])], log_path)
            assert recover.wait(timeout=60) == 0, read_log(log_path)
            recovered = layout.episode_path(1)
            assert check_file(recovered) == []
            lost_s = (killed_ns - last_log_ns(recovered)) / 1e9
            print(f"SIGKILL lost the last {lost_s * 1e3:.0f} ms")
            assert lost_s <= 0.5, f"lost {lost_s:.3f} s"
            assert read_info(recovered).outcome == "interrupted"
            assert len(messages_by_topic(recovered)[ch.MASK.key("A")]) > 50

            # 2. Killed again; the next console on the dataset recovers it by itself and numbers on.
            with console_process(backend, tmp_path=str(tmp_path), dataset=dataset) as console:
                operator = OperatorClient(robots.bus, "second")
                operator.wait_console()
                kill_mid_episode(console, operator, robots)
            assert layout.partial_files()
            with console_process(backend, tmp_path=str(tmp_path), dataset=dataset) as console:
                assert "recovered episode_000002.mcap.partial" in console.log()
                operator = OperatorClient(robots.bus, "third")
                operator.wait_console()
                take_a(operator)
                started = time.perf_counter()
                assert start_episode(operator) == 3
                print(f"episode_start round trip {(time.perf_counter() - started) * 1e3:.1f} ms")
                assert operator.call("episode_stop", outcome="aborted").ok
        finally:
            robots.close()
    infos, problems = list_episodes(Path(dataset))
    assert [(i.index, i.outcome) for i in infos] == [(1, "interrupted"), (2, "interrupted"), (3, "aborted")]
    assert problems == []
    assert all(not p.name.endswith(".partial") for p in layout.sessions.iterdir()), "session logs recovered too"


def test_a_robot_off_the_bus_mid_episode_is_marked_and_no_sample_crosses_the_gap(tmp_path: Path) -> None:
    """The simulator frozen for 3 s (SIGSTOP: noticed at its 600 ms lease), then killed: the
    console keeps recording, marks each robot's offline and online moments, `data ls` / `info`
    show them, and the training reader builds no sample whose history or chunk spans a gap."""
    dataset = tmp_path / "dataset"
    with sim_process("--cameras.no-enabled", tmp_path=str(tmp_path)) as backend:
        robots = RobotClient(backend)
        try:
            robots.wait_ready()
            with console_process(backend, tmp_path=str(tmp_path), dataset=str(dataset)):
                operator = OperatorClient(robots.bus, "ada")
                operator.wait_console()
                take_a(operator)
                index = start_episode(operator)
                drive_for(operator, robots, 1.0)
                assert backend.process is not None
                backend.process.send_signal(signal.SIGSTOP)
                online = lambda: set(operator.call("status").status.robots_online)  # noqa: E731
                assert wait_until(lambda: not online(), 5.0, 0.05), "a frozen backend's robots go offline"
                time.sleep(3.0 - 0.6)
                backend.process.send_signal(signal.SIGCONT)
                assert wait_until(lambda: online() == {"A", "B"}, 10.0, 0.05)
                assert operator.call("status").status.episode == index, "the episode kept recording"
                take_a(operator)  # going offline ended the control: take it again
                drive_for(operator, robots, 1.0)
                backend.process.kill()
                assert wait_until(lambda: not online(), 5.0, 0.05), "a killed backend's robots go offline"
                time.sleep(0.5)
                assert operator.call("status").status.episode == index
                assert operator.call("episode_stop", outcome="aborted").ok
        finally:
            robots.close()
    info = read_info(DatasetLayout(dataset).episode_path(index))
    spans = [(s.robot, s.end_ns < 0, (s.end_ns - s.start_ns) / 1e9) for s in info.offline]
    frozen = [d for robot, still, d in spans if robot == "A" and not still]
    assert len(frozen) == 1 and 2.0 < frozen[0] < 3.5, spans
    assert sorted(robot for robot, still, _ in spans if still) == ["A", "B"], "killed: offline to the end"
    rc_log = str(tmp_path / "ls.log")
    assert spawn_cli(["data", "ls", str(dataset)], rc_log).wait(timeout=60) == 0
    assert "from" in read_log(rc_log) and "to the end" in read_log(rc_log), read_log(rc_log)

    config = ReaderConfig(chunk=50, history=30, history_frames=8, robots=("A",))
    reader = DatasetReader(dataset, config)
    arrays = load_episode(info.path, ("A",)).robots["A"]
    stamps = arrays.stamp_ns
    assert np.diff(stamps).max() > 2e9, "the recording has the frozen gap"
    offsets = reader.offsets
    assert len(reader) > 50
    for i in range(len(reader)):
        sample = reader.sample(i)
        t = int(sample["tick"])
        past = (t - offsets[::-1])[sample["history_valid"]]
        future = np.arange(t, t + config.chunk)[sample["loss_mask"].any(axis=1)]
        used = np.concatenate([past, future])
        span_s = (stamps[used.max()] - stamps[used.min()]) / 1e9
        assert span_s < (used.max() - used.min() + 1) * 0.02 + 0.25, f"sample at tick {t} spans a gap"
    # The export makes each stretch a LeRobot episode of its own: no delta_timestamps chunk spans a gap.
    out = tmp_path / "lerobot"
    export_log = str(tmp_path / "export.log")
    assert spawn_cli(["export", str(dataset), "--out", str(out), "--cameras"], export_log).wait(timeout=120) == 0
    exported = json.loads((out / "meta/info.json").read_text())
    assert exported["total_episodes"] == len(np.unique(arrays.stretch_start)) == 2, read_log(export_log)


def test_a_stage1_demonstration_of_b_with_the_partner_standing_in_for_a(tmp_path: Path) -> None:
    """Independent Imitation's pi_B(1) needs B's own unilateral demonstrations: the simulator's
    compliant partner takes A's place and the operator teleoperates B in stage 1."""
    dataset = tmp_path / "dataset"
    args = ("--cameras.no-enabled", "--partner", "human", "--human-for", "A")
    with sim_process(*args, tmp_path=str(tmp_path)) as backend:
        robots = RobotClient(backend, robots=("B",))
        try:
            robots.wait_ready()
            with console_process(backend, tmp_path=str(tmp_path), dataset=str(dataset)):
                operator = OperatorClient(robots.bus, "bea")
                operator.wait_console(robots=("B",))
                assert operator.call("set_stage", stage="stage1", robot="B").ok
                assert operator.call("take_control", robot="B", operator="Bea").ok
                assert operator.call("select_source", source="bus:rig").ok
                index = start_episode(operator)
                start = robots.hold_pose_action("B")
                for i in range(60):
                    action = start.copy()
                    action[3] += 0.2 * np.sin(i * 0.05)
                    operator.teleop("rig", "B", action)
                    time.sleep(0.02)
                assert operator.call("episode_stop", outcome="success").ok
        finally:
            robots.close()
    info = read_info(DatasetLayout(dataset).episode_path(index))
    assert (info.stage, info.teleoperated, info.operator) == ("stage1", "B", "Bea")
    assert ch.STATE.key("A") not in info.channels, "robot A's place is the partner's"
    reader = DatasetReader(dataset, ReaderConfig(chunk=10, history=5, history_frames=3, robots=("A", "B")))
    assert len(reader) > 20 and {str(reader.sample(i)["robot"]) for i in range(len(reader))} == {"B"}
