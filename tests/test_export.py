"""`sai-console export --format lerobot`: the LeRobot v3.0 layout, checked field by field, with
SAI's intervention flag, mask, stage and robot id; loaded with LeRobot itself where installed."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datastore import channels as ch
from datastore.recorder import EpisodeMeta, Recorder
from harness import lerobot_format
from harness.datasets import T0, TICK_NS, record_robot
from harness.processes import read_log, spawn_cli
from server.protocol import messages as m
from server.protocol.layout import BASE

TICKS = 30
FRAME_NS = 40_000_000  # the top camera at 25 Hz
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64"}


def shade(k: int) -> int:
    return 20 + 7 * k  # frame k of an episode is a flat grey of this level


def record_camera(recorder: Recorder, frames: int, owner: str = "env", camera: str = "top") -> None:
    for k in range(frames):
        image = np.full((48, 64, 3), shade(k), np.uint8)
        ok, jpeg = cv2.imencode(".jpg", image)
        assert ok
        stamp = T0 + k * FRAME_NS
        header = m.Header(stamp_ns=stamp, seq=k, robot=owner)
        frame = m.CameraFrame(header=header, camera=camera, encoding="jpeg", width=64, height=48, data=jpeg.tobytes())
        recorder.record_frame(ch.CAMERA.key(owner, camera), frame, stamp)
        time.sleep(0.002)  # within the recorder's frame queue


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("export")
    recorder = Recorder(root)
    try:
        recorder.start_episode(EpisodeMeta(stage="stage1", task="painting", teleoperated="A"))
        record_robot(recorder, "A", TICKS, {i: [True] * 17 for i in range(TICKS)})
        record_camera(recorder, 19)
        recorder.stop_episode("success")
        # Stage 3: the base corrected on ticks 10..14; a safety override of A on tick 20.
        recorder.start_episode(EpisodeMeta(stage="stage3", task="painting", teleoperated="A"))
        masks = {i: [False] * 17 for i in range(TICKS)} | {i: [d in BASE for d in range(17)] for i in range(10, 15)}
        masks[20] = [True] * 17
        record_robot(recorder, "A", TICKS, masks, overrides=frozenset({20}))
        record_robot(recorder, "B", TICKS, {})
        record_camera(recorder, 19)
        recorder.stop_episode("success")
    finally:
        recorder.close()
    return root


def export(dataset: Path, out: Path, *args: str) -> tuple[int, str]:
    log_path = str(out.parent / f"export-{time.monotonic_ns()}.log")
    process = spawn_cli(["export", str(dataset), "--out", str(out), "--cameras", "top", *args], log_path)
    return process.wait(timeout=120), read_log(log_path)


def test_the_export_follows_the_lerobot_v3_layout_field_by_field(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "lerobot"
    rc, log = export(dataset, out)
    assert rc == 0, log
    assert "2 episodes, 60 frames of robot A" in log
    info = json.loads((out / "meta/info.json").read_text())
    assert set(info) == {
        "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
        "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features",
    }  # fmt: skip
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 60, 1)
    assert info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    features = info["features"]
    for key, dtype in {**DEFAULT_FEATURES, "task_index": "int64"}.items():
        assert features[key] == {"dtype": dtype, "shape": [1], "names": None}
    assert features["action"]["shape"] == [17] and features["action"]["names"][0] == "base_vx"
    assert features["loss_mask"]["dtype"] == "bool" and features["loss_mask"]["shape"] == [17]
    video = features["observation.images.top"]
    assert video["dtype"] == "video" and video["shape"] == [48, 64, 3]
    assert video["names"] == ["height", "width", "channels"] and video["info"]["video.fps"] == 50

    # Data: one column per non-video feature, with its dtype and length; global frame order.
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    non_video = {k for k, f in features.items() if f["dtype"] != "video"}
    assert set(table.column_names) == non_video
    for key, feature in features.items():
        if key in non_video and feature["shape"] != [1]:
            assert table.schema.field(key).type.list_size == feature["shape"][0], key
    rows = table.to_pydict()
    assert rows["index"] == list(range(60))
    assert rows["episode_index"] == [0] * 30 + [1] * 30 and rows["frame_index"] == list(range(30)) * 2
    np.testing.assert_allclose(rows["timestamp"][:3], [0.0, 0.02, 0.04], atol=1e-6)
    np.testing.assert_allclose(rows["action"][33][0], 0.01 * 3, atol=1e-6)  # record_robot: action 0.01 i
    # SAI's extras: the intervention flag and mask of stage 3, never the safety override.
    second = slice(30, 60)
    assert [i for i, flag in enumerate(rows["intervention"][second]) if flag] == list(range(10, 15))
    assert rows["loss_mask"][30 + 12] == [d in BASE for d in range(17)]
    assert not any(rows["loss_mask"][30 + 20]), "a safety override is never a label"
    assert all(rows["loss_mask"][5]), "a stage 1 demonstration is supervised everywhere"
    assert set(rows["stage"][second]) == {"stage3"} and set(rows["robot_id"]) == {"A"}

    # Episodes and tasks metadata.
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for index, row in enumerate(episodes):
        assert row["episode_index"] == index and row["length"] == 30 and row["tasks"] == [rows_task(out)]
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (30 * index, 30 * index + 30)
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        assert row["videos/observation.images.top/from_timestamp"] == pytest.approx(0.6 * index)
        assert row["videos/observation.images.top/to_timestamp"] == pytest.approx(0.6 * index + 0.6)
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == non_video - {"loss_mask", "stage", "robot_id"} | {"observation.images.top"}
    assert len(stats["action"]["mean"]) == 17 and stats["action"]["count"] == [60]
    assert np.array(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)

    # The video holds every frame of both episodes, each the camera image of its tick.
    capture = cv2.VideoCapture(str(out / "videos/observation.images.top/chunk-000/file-000.mp4"))
    levels = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        levels.append(float(image.mean()))
    assert len(levels) == 60
    for tick in (0, 7, 29):  # tick t (20 ms) shows the last frame received (40 ms apart)
        frame_index = (tick * TICK_NS + 1_000_000) // FRAME_NS
        assert abs(levels[tick] - shade(frame_index)) < 4, (tick, levels[tick], shade(frame_index))


def test_the_export_conforms_to_lerobots_v3_format_and_its_feature_rules(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "lerobot"
    assert export(dataset, out)[0] == 0
    assert lerobot_format.problems(out) == []
    features = json.loads((out / "meta/info.json").read_text())["features"]
    kinds = {key: lerobot_format.policy_feature_type(key, feature) for key, feature in features.items()}
    assert [key for key, kind in kinds.items() if kind == "ACTION"] == ["action"], "the mask is no action"
    assert kinds["loss_mask"] is None and kinds["observation.images.top"] == "VISUAL"
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert episodes[1]["stats/intervention/mean"] == pytest.approx([5 / 30])  # ticks 10..14 of 30

    # The checker is not blind: an episode's stats that no longer add up, a timestamp off.
    path = out / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    column = table.column("stats/action/mean").to_pylist()
    column[0] = [value + 1.0 for value in column[0]]
    at = table.column_names.index("stats/action/mean")
    pq.write_table(table.set_column(at, "stats/action/mean", pa.array(column, table.schema.field(at).type)), path)
    data_path = out / "data/chunk-000/file-000.parquet"
    data = pq.read_table(data_path)
    stamps = data.column("timestamp").to_numpy().copy()
    stamps[3] += 0.001
    at = data.column_names.index("timestamp")
    pq.write_table(data.set_column(at, "timestamp", pa.array(stamps, pa.float32())), data_path)
    found = lerobot_format.problems(out)
    assert "stats.json action/mean is not the aggregate of the episodes' stats" in found
    assert any(problem.startswith("timestamp differs from frame_index / fps") for problem in found), found


def rows_task(out: Path) -> str:
    return pq.read_table(out / "meta/tasks.parquet").column("task").to_pylist()[0]


def test_export_refuses_what_it_cannot_do_cleanly(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    rc, log = export(dataset, out)
    assert rc != 0 and "not empty" in log and (out / "keep.txt").exists()
    rc, log = export(dataset, tmp_path / "none", "--stages", "eval")
    assert rc != 0 and "no episode of robot A" in log and not (tmp_path / "none").exists()
    rc, log = export(dataset, tmp_path / "odd", "--fps", "30")
    assert rc != 0 and "must divide" in log
    rc, log = export(dataset, tmp_path / "half", "--fps", "25", "--robot", "B")
    assert rc == 0, log
    assert json.loads((tmp_path / "half/meta/info.json").read_text())["total_frames"] == 15


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_the_default_export_has_the_simulators_wrist_cameras_and_a_wrong_name_is_an_error(tmp_path: Path) -> None:
    root = tmp_path / "cams"
    recorder = Recorder(root)
    try:
        recorder.start_episode(EpisodeMeta(stage="stage1", task="painting", teleoperated="A"))
        record_robot(recorder, "A", TICKS, {i: [True] * 17 for i in range(TICKS)})
        for owner, camera in (("env", "top"), ("A", "left_wrist"), ("A", "right_wrist"), ("B", "left_wrist")):
            record_camera(recorder, 10, owner, camera)
        recorder.stop_episode("success")
    finally:
        recorder.close()
    log_path = str(tmp_path / "default.log")
    rc = spawn_cli(["export", str(root), "--out", str(tmp_path / "all")], log_path).wait(timeout=120)
    assert rc == 0, read_log(log_path)
    features = json.loads((tmp_path / "all/meta/info.json").read_text())["features"]
    videos = sorted(key for key in features if key.startswith("observation.images."))
    assert videos == [f"observation.images.{c}" for c in ("left_wrist", "right_wrist", "top")]
    for camera in ("left_wrist", "right_wrist", "top"):
        assert list((tmp_path / "all/videos" / f"observation.images.{camera}").rglob("*.mp4"))
    rc, log = export(root, tmp_path / "misspelt", "--cameras", "top", "wrist_left")
    assert rc != 0 and "camera wrist_left is in no selected episode of robot A" in log
    assert "they have: left_wrist, right_wrist, top" in log and not (tmp_path / "misspelt").exists()


def test_lerobot_loads_the_export(dataset: Path, tmp_path: Path) -> None:
    lerobot = pytest.importorskip("lerobot.datasets.lerobot_dataset", reason="LeRobot is not installed here")
    out = tmp_path / "lerobot"
    assert export(dataset, out)[0] == 0
    loaded = lerobot.LeRobotDataset("local/sai", root=out)
    assert len(loaded) == 60 and loaded.num_episodes == 2
    item = loaded[42]
    assert item["observation.images.top"].shape == (3, 48, 64)
    assert bool(item["intervention"]) and item["stage"] == "stage3"
