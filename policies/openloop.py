"""Open loop: what a checkpoint would have done at recorded states. Each sample is read as the
model was trained to read it (its history frames and start, its chunk, its cameras), so an
analysis of a recording (docs/experiments) asks the model exactly what its policy node would."""

from __future__ import annotations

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
