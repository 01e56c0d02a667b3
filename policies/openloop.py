"""Open loop: what a checkpoint would have done at recorded states. Each sample is read as the
model was trained to read it (its history frames and start, its chunk, its cameras), so an
analysis of a recording (docs/experiments) asks the model exactly what its policy node would."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from datastore.reader import DatasetReader, ReaderConfig


def reader_for(model: Any, dataset: Path, **selection: Any) -> DatasetReader:
    """A reader of `dataset` for `model`; `selection` takes any other ReaderConfig field (stages,
    robots, outcomes, supervised_only, ...)."""
    config = model.config
    return DatasetReader(
        Path(dataset),
        ReaderConfig(
            history_frames=config.history_frames,
            history_start=config.history_start,
            chunk=config.chunk,
            cameras=tuple(config.cameras),
            **selection,
        ),
    )


def predicted_chunk(model: Any, sample: dict[str, np.ndarray]) -> np.ndarray:
    """The model's (K, 17) action chunk at one sample of a reader_for(model) reader."""
    batch = {key: torch.from_numpy(np.asarray(value))[None] for key, value in sample.items() if key != "robot"}
    return model.predict_actions(batch)[0].numpy()


def checkpoint_labels(paths: list[Path]) -> list[str]:
    """A name for each checkpoint to compare: its file's stem, with as much of its run folder's
    path (RUN/checkpoints/NAME.pt) as tells it from another of them with that stem."""
    runs = [path.resolve().parent.parent for path in paths]
    labels = []
    for path, run in zip(paths, runs, strict=True):
        others = [r for p, r in zip(paths, runs, strict=True) if p.stem == path.stem and r != run]
        if not others:
            labels.append(path.stem)
            continue
        depth = 1
        while depth < len(run.parts) and any(r.parts[-depth:] == run.parts[-depth:] for r in others):
            depth += 1
        labels.append(f"{path.stem} ({'/'.join(run.parts[-depth:])})")
    return labels


def labelled_base_stops(reader: DatasetReader, stopped: float = 0.02) -> Iterator[tuple[dict[str, np.ndarray], int]]:
    """Each sample whose first label is a supervised base stop (base dims in the loss mask, the
    labelled base speed under `stopped` m/s), in reader order, with the first tick of the run of
    such samples it belongs to (how long the stop had been under way)."""
    run_start: dict[int, int] = {}  # episode -> first tick of the stop run under way
    previous: tuple[int, int] | None = None
    for i in range(len(reader)):
        sample = reader.sample(i)
        mask, target = sample["loss_mask"], sample["target"]
        if not (mask[0, 0] and mask[0, 1] and np.hypot(*target[0, :2]) < stopped):
            previous = None
            continue
        episode, tick = int(sample["episode"]), int(sample["tick"])
        if previous != (episode, tick - 1):
            run_start[episode] = tick
        previous = (episode, tick)
        yield sample, run_start[episode]


def load_compared(paths: list[Path]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The checkpoints to compare, each under its checkpoint_labels name, and their records."""
    from policies.training import load_model

    loaded = [load_model(path) for path in paths]
    models = {name: model for name, (model, _) in zip(checkpoint_labels(paths), loaded, strict=True)}
    return models, [record for _, record in loaded]


def held_out_episodes(record: dict[str, Any]) -> set[int]:
    """The episodes a checkpoint's training held out (its manifest)."""
    return {entry["index"] for entry in record["manifest"] if entry["split"] != "train"}
