"""Export to a LeRobot v3.0 dataset: one robot's frames at the control rate (or a divisor).

Layout (LeRobot's `lerobot.datasets.utils` constants):
    meta/info.json, meta/stats.json, meta/tasks.parquet,
    meta/episodes/chunk-000/file-000.parquet,
    data/chunk-XXX/file-YYY.parquet,
    videos/observation.images.<camera>/chunk-XXX/file-YYY.mp4 (episodes concatenated).
Features: observation.state (17 joint positions), observation.velocity (17),
observation.effort (12 arm torques), action (17, what the robot applied), one video per
camera, and SAI's extras: intervention (a person drove a dim this tick, not a safety
override), loss_mask (the training reader's 17-dim loss mask: named so that LeRobot's feature
rules, which take every key starting with "action" for an action, do not), stage and robot_id.
Each episode's row carries its own stats (stats/<feature>/<stat>, as LeRobot's writer adds them),
so that LeRobot's tools that drop episodes can aggregate stats.json again from what is left.
A file rolls over once it passes its size limit, always at an episode boundary.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from rich.progress import Progress

from server.protocol.layout import ARM_DOF, DIM_NAMES

from . import channels as ch
from .catalog import EpisodeInfo, list_episodes
from .episode_arrays import EpisodeArrays, FrameStream, load_episode
from .export_config import ExportConfig
from .loss_mask import loss_mask_for

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 500
CONTROL_HZ = 50
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASK_TEXT = {
    "painting": "carry the painting together with the partner robot and set it down level",
    "tablecloth": "spread the tablecloth together with the partner robot",
}
TORQUE_NAMES = [f"{side}_{joint}" for side in ("left", "right") for joint in DIM_NAMES[3 : 3 + ARM_DOF]]


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


@dataclass
class _Rolling:
    """Which chunk/file the next episode goes to, rolling over at `limit_mb`."""

    limit_mb: float
    chunk: int = 0
    file: int = 0
    bytes_in_file: int = 0

    def place(self, size: int) -> tuple[int, int]:
        if self.bytes_in_file and self.bytes_in_file + size > self.limit_mb * 1024**2:
            self.file += 1
            if self.file == CHUNK_SIZE:
                self.chunk, self.file = self.chunk + 1, 0
            self.bytes_in_file = 0
        self.bytes_in_file += size
        return self.chunk, self.file


@dataclass
class _Video:
    """One camera's open mp4 file and how many frames it holds."""

    path: Path
    writer: cv2.VideoWriter
    frames: int = 0


@dataclass
class _Stats:
    values: dict[str, list[np.ndarray]] = field(default_factory=dict)
    images: dict[str, list[np.ndarray]] = field(default_factory=dict)  # sampled frames, RGB 0..1

    def add(self, key: str, column: np.ndarray) -> None:
        self.values.setdefault(key, []).append(np.asarray(column, dtype=np.float64))

    def add_all(self, columns: dict[str, np.ndarray]) -> None:
        for key, column in columns.items():
            self.add(key, column)

    def result(self) -> dict[str, dict[str, list]]:
        out: dict[str, dict[str, list]] = {}
        for key, parts in self.values.items():
            data = np.concatenate(parts).reshape(sum(len(p) for p in parts), -1)
            out[key] = _summary(data, axis=0)
        for key, frames in self.images.items():
            pixels = np.concatenate([f.reshape(-1, 3) for f in frames])
            summary = _summary(pixels, axis=0)
            out[key] = {k: np.asarray(v).reshape(3, 1, 1).tolist() for k, v in summary.items() if k != "count"}
            out[key]["count"] = [len(frames)]
        return out


def _summary(data: np.ndarray, axis: int) -> dict[str, list]:
    return {
        "min": data.min(axis=axis).tolist(),
        "max": data.max(axis=axis).tolist(),
        "mean": data.mean(axis=axis).tolist(),
        "std": data.std(axis=axis).tolist(),
        "count": [int(data.shape[0])],
    }


def _fixed_list(values: np.ndarray, kind: pa.DataType) -> pa.Array:
    """(N, D) -> a fixed-size list column (what `datasets.Sequence(length=D)` writes)."""
    flat = pa.array(values.reshape(-1), type=kind)
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _pandas_column(name: str, pandas_type: str, numpy_type: str) -> dict:
    return {"name": name, "field_name": name, "pandas_type": pandas_type, "numpy_type": numpy_type, "metadata": None}


class LeRobotExporter:
    def __init__(self, config: ExportConfig) -> None:
        self.config = config
        self.out = config.out
        self.step = CONTROL_HZ // config.fps
        self.data = _Rolling(DATA_FILE_MB)
        self.videos: dict[str, _Video] = {}
        self.video_roll: dict[str, _Rolling] = {}
        self.video_shape: dict[str, tuple[int, int]] = {}
        self.episode_rows: list[dict] = []
        self.tasks: dict[str, int] = {}
        self.stats = _Stats()
        self.frames = 0
        self._table: list[pa.Table] = []
        self._data_place: tuple[int, int] | None = None

    # ------------------------------------------------------------------ selection
    def select(self) -> list[EpisodeInfo]:
        infos, problems = list_episodes(self.config.dataset)
        if problems:
            raise ValueError("; ".join(problems))
        chosen = [
            info
            for info in infos
            if (not self.config.stages or info.stage in self.config.stages)
            and (not self.config.outcomes or info.outcome in self.config.outcomes)
            and ch.EXECUTED.key(self.config.robot) in info.channels
        ]
        if not chosen:
            raise ValueError(f"{self.config.dataset}: no episode of robot {self.config.robot} matches the selection")
        self._check_cameras(chosen)
        return chosen

    def _check_cameras(self, chosen: list[EpisodeInfo]) -> None:
        """Every camera asked for must exist (the robot's own or a shared one) in the selected
        episodes: a misspelt name is an error, never a silently missing video."""
        present = {
            camera
            for info in chosen
            for owner in (self.config.robot, "env")
            for topic in info.channels
            if (camera := topic.removeprefix(ch.CAMERA.key(owner, ""))) != topic and "/" not in camera
        }
        missing = [camera for camera in self.config.cameras if camera not in present]
        if missing:
            have = ", ".join(sorted(present)) or "none"
            raise ValueError(
                f"camera {', '.join(missing)} is in no selected episode of robot {self.config.robot}"
                f" (they have: {have}); pass --cameras with those to export, or --cameras alone for none"
            )

    def cameras(self, episode: EpisodeArrays) -> dict[str, str]:
        """camera name -> topic, for the wanted cameras this episode has."""
        out = {}
        for camera in self.config.cameras:
            for owner in (self.config.robot, "env"):
                topic = ch.CAMERA.key(owner, camera)
                if topic in episode.frames:
                    out[camera] = topic
                    break
        return out

    # ------------------------------------------------------------------ writing
    def run(self, progress: bool = True) -> Path:
        if self.out.exists() and any(self.out.iterdir()):
            raise ValueError(f"{self.out}: exists and is not empty")
        infos = self.select()
        self.out.mkdir(parents=True, exist_ok=True)
        try:
            with Progress(disable=not progress, transient=True) as bar:
                task = bar.add_task("export", total=len(infos))
                first_cameras: list[str] | None = None
                index = 0
                for info in infos:
                    episode = load_episode(info.path, (self.config.robot,), images=True)
                    cameras = self.cameras(episode)
                    if first_cameras is None:
                        first_cameras = sorted(cameras)
                    elif sorted(cameras) != first_cameras:
                        raise ValueError(
                            f"episode {info.index} has cameras {sorted(cameras)}, the first had {first_cameras}:"
                            " export episodes recorded with the same cameras together"
                        )
                    # Each stretch between the robot's offline gaps becomes a LeRobot episode of its
                    # own, so that no delta_timestamps chunk spans a gap.
                    starts = episode.robots[self.config.robot].stretch_start
                    for part, first in enumerate(np.unique(starts)):
                        stretch = np.flatnonzero(starts == first)
                        self._episode(index, episode, cameras, stretch, part)
                        index += 1
                    bar.advance(task)
            self._flush_data()
            for video in self.videos.values():
                video.writer.release()
            self._write_meta(first_cameras or [])
        except BaseException:
            for video in self.videos.values():
                video.writer.release()
            shutil.rmtree(self.out, ignore_errors=True)  # never leave half a dataset behind
            raise
        return self.out

    def _episode(
        self, index: int, episode: EpisodeArrays, cameras: dict[str, str], stretch: np.ndarray, part: int
    ) -> None:
        """One LeRobot episode from `stretch`: the ticks of one stretch of a recorded episode."""
        robot, info = self.config.robot, episode.info
        arrays = episode.robots[robot]
        ticks = stretch[:: self.step]
        n = len(ticks)
        task_text = TASK_TEXT.get(info.task, info.task)
        task_index = self.tasks.setdefault(task_text, len(self.tasks))
        loss_mask = loss_mask_for(arrays.mask, arrays.override)[ticks]
        intervention = arrays.mask[ticks].any(axis=1) & ~arrays.override[ticks]
        columns = {
            "observation.state": arrays.position[ticks].astype(np.float32),
            "observation.velocity": arrays.velocity[ticks].astype(np.float32),
            "observation.effort": arrays.torques[ticks].astype(np.float32),
            "action": arrays.action[ticks].astype(np.float32),
        }
        timestamps = (np.arange(n) / self.config.fps).astype(np.float32)
        table = pa.table(
            {
                **{
                    key: pa.array(list(values), type=pa.list_(pa.float32(), values.shape[1]))
                    for key, values in columns.items()
                },
                "intervention": pa.array(intervention, type=pa.bool_()),
                "loss_mask": _fixed_list(loss_mask, pa.bool_()),
                "stage": pa.array([info.stage] * n, type=pa.string()),
                "robot_id": pa.array([robot] * n, type=pa.string()),
                "timestamp": pa.array(timestamps, type=pa.float32()),
                "frame_index": pa.array(np.arange(n), type=pa.int64()),
                "episode_index": pa.array(np.full(n, index), type=pa.int64()),
                "index": pa.array(np.arange(self.frames, self.frames + n), type=pa.int64()),
                "task_index": pa.array(np.full(n, task_index), type=pa.int64()),
            }
        )
        chunk, file = self.data.place(table.nbytes)
        if self._data_place is not None and self._data_place != (chunk, file):
            self._flush_data()
        self._data_place = (chunk, file)
        self._table.append(table)
        # stats.json and each episode's own stats: every feature but the mask and the strings.
        described = {
            **columns,
            "intervention": intervention.astype(np.float64),
            "timestamp": timestamps,
            **{key: table.column(key).to_numpy() for key in ("frame_index", "episode_index", "index", "task_index")},
        }
        episode_stats = _Stats()
        for stats in (self.stats, episode_stats):
            stats.add_all(described)
        row: dict = {
            "episode_index": index,
            "tasks": [task_text],
            "length": n,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": self.frames,
            "dataset_to_index": self.frames + n,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
            "sai/source_episode": info.path.name,
            "sai/stretch": part,
            "sai/stage": info.stage,
            "sai/outcome": info.outcome,
        }
        when = arrays.log_ns[ticks]
        for camera, topic in sorted(cameras.items()):
            row |= self._video(camera, episode.frames[topic], when, n, episode_stats)
        row |= {
            f"stats/{feature}/{name}": value
            for feature, summary in episode_stats.result().items()
            for name, value in summary.items()
        }
        self.episode_rows.append(row)
        self.frames += n

    def _flush_data(self) -> None:
        if not self._table or self._data_place is None:
            return
        chunk, file = self._data_place
        path = self.out / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(self._table), path)
        self._table = []

    def _video(self, camera: str, stream: FrameStream, when_ns: np.ndarray, n: int, episode_stats: _Stats) -> dict:
        key = video_key(camera)
        indices = stream.index_at(when_ns).tolist()
        images = {}
        for i in sorted(set(indices)):
            image = cv2.imdecode(np.frombuffer(stream.data[i], np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"{camera}: a frame does not decode")
            images[i] = image
        height, width = images[indices[0]].shape[:2]
        if self.video_shape.setdefault(key, (height, width)) != (height, width):
            raise ValueError(f"{camera}: frames of {width}x{height}, earlier episodes had another size")
        roll = self.video_roll.setdefault(key, _Rolling(VIDEO_FILE_MB))
        estimate = sum(len(stream.data[i]) for i in indices)  # JPEG size: close to an mp4's
        place = roll.place(estimate)
        video = self.videos.get(key)
        if video is None or video.path != self._video_path(key, *place):
            if video is not None:
                video.writer.release()
            path = self._video_path(key, *place)
            path.parent.mkdir(parents=True, exist_ok=True)
            writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), self.config.fps, (width, height))
            if not writer.isOpened():
                raise ValueError(f"cannot write {path}")
            video = self.videos[key] = _Video(path, writer)
        start = video.frames
        for i in indices:
            video.writer.write(images[i])
        video.frames += n
        sampled = [cv2.cvtColor(images[i], cv2.COLOR_BGR2RGB)[::8, ::8] / 255.0 for i in indices[:: max(1, n // 10)]]
        for stats in (self.stats, episode_stats):
            stats.images.setdefault(key, []).extend(sampled)
        return {
            f"videos/{key}/chunk_index": place[0],
            f"videos/{key}/file_index": place[1],
            f"videos/{key}/from_timestamp": start / self.config.fps,
            f"videos/{key}/to_timestamp": (start + n) / self.config.fps,
        }

    def _video_path(self, key: str, chunk: int, file: int) -> Path:
        return self.out / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)

    # ------------------------------------------------------------------ metadata
    def features(self, cameras: list[str]) -> dict[str, dict]:
        features: dict[str, dict] = {
            "observation.state": {"dtype": "float32", "shape": [17], "names": list(DIM_NAMES)},
            "observation.velocity": {"dtype": "float32", "shape": [17], "names": list(DIM_NAMES)},
            "observation.effort": {"dtype": "float32", "shape": [12], "names": TORQUE_NAMES},
            "action": {"dtype": "float32", "shape": [17], "names": list(DIM_NAMES)},
            "intervention": {"dtype": "bool", "shape": [1], "names": None},
            "loss_mask": {"dtype": "bool", "shape": [17], "names": list(DIM_NAMES)},
            "stage": {"dtype": "string", "shape": [1], "names": None},
            "robot_id": {"dtype": "string", "shape": [1], "names": None},
        }
        for camera in cameras:
            key = video_key(camera)
            height, width = self.video_shape[key]
            features[key] = {
                "dtype": "video",
                "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": height,
                    "video.width": width,
                    "video.codec": "mpeg4",
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": self.config.fps,
                    "video.channels": 3,
                    "has_audio": False,
                },
            }
        features |= {
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        }
        return features

    def _write_meta(self, cameras: list[str]) -> None:
        meta = self.out / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        episodes = len(self.episode_rows)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.config.robot_type,
            "total_episodes": episodes,
            "total_frames": self.frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNK_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": self.config.fps,
            "splits": {"train": f"0:{episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if cameras else None,
            "features": self.features(cameras),
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        (meta / "stats.json").write_text(json.dumps(self.stats.result(), indent=4))
        tasks = pa.table({"task_index": pa.array(list(self.tasks.values()), type=pa.int64()), "task": list(self.tasks)})
        # pandas writes the index as the `task` column with this metadata; LeRobot reads it back
        # with pandas.read_parquet, indexed by task.
        pandas_meta = {
            "index_columns": ["task"],
            "column_indexes": [],
            "columns": [
                {
                    "name": "task_index",
                    "field_name": "task_index",
                    "pandas_type": "int64",
                    "numpy_type": "int64",
                    "metadata": None,
                },
                {
                    "name": "task",
                    "field_name": "task",
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": None,
                },
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.0",
        }
        tasks = tasks.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
        pq.write_table(tasks, meta / "tasks.parquet")
        path = self.out / EPISODES_PATH
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episode_rows), path)


def run_export(config: ExportConfig) -> None:
    out = LeRobotExporter(config).run()
    info = json.loads((out / "meta" / "info.json").read_text())
    print(f"export: {info['total_episodes']} episodes, {info['total_frames']} frames of robot {config.robot} -> {out}")
