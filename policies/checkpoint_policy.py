"""A trained checkpoint (any backbone) behind the Policy interface (what the runtime and node call)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .diffusion import DiffusionPolicyModel
from .interface import Observation
from .training import file_sha256, load_model


class CheckpointPolicy:
    def __init__(self, checkpoint: Path) -> None:
        self.model, self.record = load_model(checkpoint)
        self.chunk = self.model.config.chunk
        self.history_start = self.model.config.history_start
        self.cameras = self.model.config.cameras
        self.checkpoint = Path(checkpoint)
        self.sha256 = file_sha256(self.checkpoint)  # recorded with every episode it drives
        self._noise = torch.Generator()  # a diffusion model's sampling noise

    def reset(self, seed: int = 0) -> None:
        # Otherwise stateless between calls: the model's history comes in the observation.
        self._noise.manual_seed(seed)

    def predict(self, observation: Observation) -> np.ndarray:
        batch = {
            "state": torch.from_numpy(observation.state).float()[None],
            "torques": torch.from_numpy(observation.torques).float()[None],
            "prev_actions": torch.from_numpy(observation.prev_actions).float()[None],
            "history_valid": torch.from_numpy(observation.valid)[None],
        }
        for name in self.cameras:
            if name not in observation.images:
                raise ValueError(f"the policy needs camera {name!r}; the observation has {sorted(observation.images)}")
            batch[f"image_{name}"] = torch.from_numpy(observation.images[name])[None]
        if isinstance(self.model, DiffusionPolicyModel):
            return self.model.predict_actions(batch, generator=self._noise)[0].double().numpy()
        return self.model.predict_actions(batch)[0].double().numpy()
