"""LeRobot's v3.0 dataset format as its documentation and its code define it, checked without
LeRobot installed (lerobot 0.4.4 declares torch < 2.11; this project pins 2.13).

`problems(root)` lists every way a dataset departs from the format: info.json's keys and values,
feature dtypes and shapes against the data files' columns, the episode and task tables, each
episode's stats (and that they aggregate to stats.json the way LeRobot aggregates them), and
each video frame's timestamp against frame_index / fps. `policy_feature_type` is LeRobot's rule
for which features a policy made from the dataset takes as inputs and outputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

INFO_KEYS = {
    "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features",
}  # fmt: skip
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
DEFAULT_FEATURES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
EPISODE_COLUMNS = {
    "episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
    "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index",
}  # fmt: skip
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
STATS = ("min", "max", "mean", "std", "count")
ARROW_TYPES = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}
TIMESTAMP_TOLERANCE_S = 1e-4


def policy_feature_type(key: str, feature: dict) -> str | None:
    """LeRobot's `dataset_to_policy_features`: VISUAL, ENV, STATE (keys starting "observation"),
    ACTION (keys starting "action"), or None for a feature no policy sees."""
    if feature["dtype"] in ("image", "video"):
        return "VISUAL"
    if key == "observation.environment_state":
        return "ENV"
    if key.startswith("observation"):
        return "STATE"
    if key.startswith("action"):
        return "ACTION"
    return None


def aggregate(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """LeRobot's `aggregate_feature_stats`: counts-weighted mean, pooled variance."""
    counts = np.array([float(np.asarray(e["count"]).reshape(-1)[0]) for e in episodes])
    shape = (-1, *[1] * (np.asarray(episodes[0]["mean"]).ndim))
    weights = counts.reshape(shape)
    means = np.stack([np.asarray(e["mean"], dtype=np.float64) for e in episodes])
    stds = np.stack([np.asarray(e["std"], dtype=np.float64) for e in episodes])
    mean = (means * weights).sum(axis=0) / counts.sum()
    variance = ((stds**2 + (means - mean) ** 2) * weights).sum(axis=0) / counts.sum()
    return {
        "min": np.min(np.stack([np.asarray(e["min"], dtype=np.float64) for e in episodes]), axis=0),
        "max": np.max(np.stack([np.asarray(e["max"], dtype=np.float64) for e in episodes]), axis=0),
        "mean": mean,
        "std": np.sqrt(variance),
        "count": np.array([counts.sum()]),
    }


def problems(root: Path) -> list[str]:
    found: list[str] = []
    info = json.loads((root / "meta/info.json").read_text())
    found += _info_problems(info)
    features: dict[str, dict] = info.get("features", {})
    found += _feature_problems(features)
    data = pa.concat_tables(pq.read_table(path) for path in sorted((root / "data").rglob("*.parquet")))
    found += _data_problems(data, features, info)
    episodes = pq.read_table(root / EPISODES_PATH).to_pylist()
    found += _episode_problems(episodes, data, features, info)
    stats = json.loads((root / "meta/stats.json").read_text())
    found += _stats_problems(episodes, stats, features)
    found += _task_problems(root, info)
    found += _video_problems(root, episodes, features, info)
    return found


def _info_problems(info: dict) -> list[str]:
    found = []
    if set(info) != INFO_KEYS:
        found.append(f"info.json keys: missing {sorted(INFO_KEYS - set(info))}, extra {sorted(set(info) - INFO_KEYS)}")
    if info.get("codebase_version") != "v3.0":
        found.append(f"codebase_version {info.get('codebase_version')!r}, not 'v3.0'")
    if not isinstance(info.get("fps"), int) or info["fps"] <= 0:
        found.append(f"fps {info.get('fps')!r} is not a positive integer")
    if info.get("splits") != {"train": f"0:{info.get('total_episodes')}"}:
        found.append(f"splits {info.get('splits')!r} do not cover the {info.get('total_episodes')} episodes")
    if info.get("data_path") != DATA_PATH:
        found.append(f"data_path {info.get('data_path')!r}")
    videos = any(f.get("dtype") == "video" for f in info.get("features", {}).values())
    if info.get("video_path") != (VIDEO_PATH if videos else None):
        found.append(f"video_path {info.get('video_path')!r}")
    for key in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "total_tasks"):
        if not isinstance(info.get(key), int | float) or info[key] < 0:
            found.append(f"{key} {info.get(key)!r} is not a count")
    return found


def _feature_problems(features: dict[str, dict]) -> list[str]:
    found = []
    for key, dtype in DEFAULT_FEATURES.items():
        if features.get(key) != {"dtype": dtype, "shape": [1], "names": None}:
            found.append(f"default feature {key}: {features.get(key)!r}")
    for key, feature in features.items():
        if not {"dtype", "shape", "names"} <= set(feature):
            found.append(f"feature {key} lacks dtype, shape or names")
            continue
        shape = feature["shape"]
        if not (isinstance(shape, list) and shape and all(isinstance(n, int) and n > 0 for n in shape)):
            found.append(f"feature {key}: shape {shape!r}")
        names = feature["names"]
        if feature["dtype"] == "video":
            if len(shape) != 3 or shape[2] != 3 or names != ["height", "width", "channels"] or "info" not in feature:
                found.append(f"video feature {key}: shape {shape}, names {names}")
        elif feature["dtype"] not in (*ARROW_TYPES, "string"):
            found.append(f"feature {key}: dtype {feature['dtype']!r}")
        elif names is not None and len(names) != shape[0]:
            found.append(f"feature {key}: {len(names)} names for shape {shape}")
    return found


def _data_problems(data: pa.Table, features: dict[str, dict], info: dict) -> list[str]:
    found = []
    columns = {key for key, feature in features.items() if feature["dtype"] != "video"}
    if set(data.column_names) != columns:
        found.append(f"data columns {sorted(set(data.column_names) ^ columns)} differ from the features")
        return found
    for key in columns:
        feature, kind = features[key], data.schema.field(key).type
        expected = pa.string() if feature["dtype"] == "string" else ARROW_TYPES[feature["dtype"]]
        if feature["shape"] == [1]:
            ok = kind == expected
        else:
            ok = pa.types.is_fixed_size_list(kind) and kind.list_size == feature["shape"][0]
            ok = ok and kind.value_type == expected
        if not ok:
            found.append(f"data column {key}: {kind} for {feature['dtype']} {feature['shape']}")
    if data.num_rows != info["total_frames"]:
        found.append(f"{data.num_rows} rows, info says {info['total_frames']} frames")
    if data.column("index").to_pylist() != list(range(data.num_rows)):
        found.append("index is not 0..N-1 in order")
    frame_index = data.column("frame_index").to_numpy()
    timestamp = data.column("timestamp").to_numpy().astype(np.float64)
    worst = float(np.max(np.abs(timestamp - frame_index / info["fps"]), initial=0.0))
    if worst > TIMESTAMP_TOLERANCE_S:
        found.append(f"timestamp differs from frame_index / fps by up to {worst:.2e} s")
    return found


def _episode_problems(episodes: list[dict], data: pa.Table, features: dict[str, dict], info: dict) -> list[str]:
    found = []
    if len(episodes) != info["total_episodes"]:
        found.append(f"{len(episodes)} episode rows, info says {info['total_episodes']}")
    episode_index = data.column("episode_index").to_numpy()
    frame_index = data.column("frame_index").to_numpy()
    videos = [key for key, feature in features.items() if feature["dtype"] == "video"]
    for number, row in enumerate(episodes):
        needed = EPISODE_COLUMNS | {f"videos/{key}/{name}" for key in videos for name in VIDEO_COLUMNS}
        if not needed <= set(row):
            found.append(f"episode {number}: missing {sorted(needed - set(row))}")
            continue
        start, end = row["dataset_from_index"], row["dataset_to_index"]
        if row["episode_index"] != number or end - start != row["length"]:
            found.append(f"episode {number}: index {row['episode_index']}, rows {start}..{end}, length {row['length']}")
            continue
        if set(episode_index[start:end].tolist()) != {number} or frame_index[start:end].tolist() != list(
            range(row["length"])
        ):
            found.append(f"episode {number}: its rows are not its frames 0..{row['length'] - 1}")
        for key in videos:
            span = row[f"videos/{key}/to_timestamp"] - row[f"videos/{key}/from_timestamp"]
            if abs(span - row["length"] / info["fps"]) > TIMESTAMP_TOLERANCE_S:
                found.append(f"episode {number}: {key} spans {span:.4f} s for {row['length']} frames")
    return found


def _stats_problems(episodes: list[dict], stats: dict, features: dict[str, dict]) -> list[str]:
    """Every feature of stats.json has per-episode stats of its shape, whose LeRobot aggregate
    is stats.json again (what LeRobot rebuilds after dropping episodes)."""
    found = []
    for key, overall in stats.items():
        per_episode = []
        for number, row in enumerate(episodes):
            columns = {name: row.get(f"stats/{key}/{name}") for name in STATS}
            if any(value is None for value in columns.values()):
                found.append(f"episode {number}: no stats/{key}/<{'|'.join(STATS)}> columns")
                break
            shape = (3, 1, 1) if features[key]["dtype"] == "video" else tuple(features[key]["shape"])
            if any(np.asarray(columns[name]).shape != shape for name in ("min", "max", "mean", "std")):
                found.append(f"episode {number}: stats/{key} not shaped {shape}")
                break
            if features[key]["dtype"] != "video" and columns["count"] != [row["length"]]:
                found.append(f"episode {number}: stats/{key}/count {columns['count']} for {row['length']} frames")
            per_episode.append(columns)
        else:
            rebuilt = aggregate(per_episode)
            for name in STATS:
                if not np.allclose(np.asarray(overall[name], dtype=np.float64), rebuilt[name], rtol=1e-5, atol=1e-6):
                    found.append(f"stats.json {key}/{name} is not the aggregate of the episodes' stats")
    return found


def _task_problems(root: Path, info: dict) -> list[str]:
    tasks = pq.read_table(root / "meta/tasks.parquet")
    found = []
    if tasks.column("task_index").to_pylist() != list(range(info["total_tasks"])):
        found.append("tasks.parquet: task_index is not 0..total_tasks-1")
    pandas = json.loads((tasks.schema.metadata or {}).get(b"pandas", b"{}"))
    if pandas.get("index_columns") != ["task"]:
        found.append("tasks.parquet: not indexed by task (LeRobot reads it with pandas, indexed by task)")
    return found


def _video_problems(root: Path, episodes: list[dict], features: dict[str, dict], info: dict) -> list[str]:
    """Each frame's presentation time in its file within TIMESTAMP_TOLERANCE_S of its place:
    an episode's frame i at from_timestamp + i / fps."""
    found = []
    fps = info["fps"]
    for key in (k for k, feature in features.items() if feature["dtype"] == "video"):
        files: dict[tuple[int, int], list[float]] = {}
        for number, row in enumerate(episodes):
            place = (row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"])
            if place not in files:
                files[place] = _frame_times(
                    root / VIDEO_PATH.format(video_key=key, chunk_index=place[0], file_index=place[1])
                )
            times = files[place]
            first = round(row[f"videos/{key}/from_timestamp"] * fps)
            mine = times[first : first + row["length"]]
            if len(mine) != row["length"]:
                found.append(f"episode {number}: {key} has {len(mine)} frames for {row['length']}")
                continue
            expected = row[f"videos/{key}/from_timestamp"] + np.arange(row["length"]) / fps
            worst = float(np.max(np.abs(np.array(mine) - expected), initial=0.0))
            if worst > TIMESTAMP_TOLERANCE_S:
                found.append(f"episode {number}: {key} frames up to {worst:.2e} s off frame_index / fps")
    return found


def _frame_times(path: Path) -> list[float]:
    capture = cv2.VideoCapture(str(path))
    times = []
    while capture.grab():
        times.append(capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
    capture.release()
    return times
