"""The policy backbones by name (an explicit registry): each has a config with presets and a
model with fit_normalization(data), loss(batch) -> (objective, action loss) and
predict_actions(batch) -> (B, K, 17), so training, checkpoints and the node treat them alike."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from torch import nn

from .act import ActConfig, ActPolicyModel
from .diffusion import DiffusionConfig, DiffusionPolicyModel

BACKBONES: dict[str, tuple[Any, type[nn.Module]]] = {
    "act": (ActConfig, ActPolicyModel),
    "diffusion": (DiffusionConfig, DiffusionPolicyModel),
}


def _entry(backbone: str) -> tuple[Any, type[nn.Module]]:
    if backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {backbone!r}; choose one of {sorted(BACKBONES)}")
    return BACKBONES[backbone]


def model_config(backbone: str, preset: str, **overrides: object) -> ActConfig | DiffusionConfig:
    return _entry(backbone)[0].preset(preset, **overrides)


def build_model(backbone: str, config: ActConfig | DiffusionConfig) -> Any:
    return _entry(backbone)[1](config)


def config_from_record(backbone: str, record: dict[str, Any]) -> ActConfig | DiffusionConfig:
    config_type = _entry(backbone)[0]
    # Checkpoints from before history_start existed were trained with invalid starts, those from
    # before image_downsample with full images.
    legacy = {"history_start": "invalid", "image_downsample": 1}
    return config_type(**{**legacy, **record, "cameras": tuple(record["cameras"])})


def config_record(config: ActConfig | DiffusionConfig) -> dict[str, Any]:
    return asdict(config)
