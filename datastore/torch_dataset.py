"""The reader as a torch Dataset (torch is imported only here, not by the recorder)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from .reader import DatasetReader, ReaderConfig


class EpisodeDataset(Dataset[dict[str, torch.Tensor]]):
    def __init__(self, dataset: Path, config: ReaderConfig | None = None) -> None:
        self.reader = DatasetReader(dataset, config)

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        sample = self.reader.sample(i)
        sample.pop("robot")  # strings do not batch; "episode" and "tick" identify the sample
        return {key: torch.from_numpy(np.asarray(value)) for key, value in sample.items()}
