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
