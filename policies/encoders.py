"""What every backbone shares: normalizers, and the history encoder of the SAI paper
(appendix A): per history slot, a state MLP (proprio state, torques, previous action, a flag
for slots before the start) and pooled visual features are fused and run through a GRU; its
final hidden state is the history token. It also returns the newest frame's feature maps, for
backbones that attend to image tokens."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Self

import torch
from torch import nn
from torch.nn import functional

from datastore.reader import HistoryStart
from server.protocol.layout import ACTION_DIM, TORQUE_DIM

from .vision import make_backbone

STATE_DIM = 2 * ACTION_DIM  # position + velocity


def mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, outputs))


# The smallest scale a normalizer gives a feature (the ACT recipe: its qpos and action std are
# clipped at 1e-2). A dim that barely varies in the demonstrations (a base that never moves
# sideways: std 0.0006 m) would otherwise turn a 1.7 cm drift at deployment into 17 sigmas, and
# the policy, far out of its training distribution, carried a board on for a metre.
MIN_SCALE = 1e-2


class Normalizer(nn.Module):
    """Mean/std per feature (std at least MIN_SCALE), fitted on the training set and saved with
    the model."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def fit(self, values: torch.Tensor) -> None:
        flat = values.reshape(-1, values.shape[-1]).double()
        self.mean.copy_(flat.mean(0).float())
        self.std.copy_(flat.std(0).clamp_min(MIN_SCALE).float())

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        return (values - self.mean) / self.std

    def inverse(self, values: torch.Tensor) -> torch.Tensor:
        return values * self.std + self.mean


class MinMaxNormalizer(nn.Module):
    """Per feature to [-1, 1] over the training set's range (the diffusion recipe), widened to
    at least 2 MIN_SCALE around its middle."""

    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("low", -torch.ones(size))
        self.register_buffer("high", torch.ones(size))

    def fit(self, values: torch.Tensor) -> None:
        flat = values.reshape(-1, values.shape[-1]).float()
        low, high = flat.min(0).values, flat.max(0).values
        pad = (MIN_SCALE - (high - low) / 2).clamp_min(0.0)  # a constant dim still maps into range
        self.low.copy_(low - pad)
        self.high.copy_(high + pad)

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        return 2.0 * (values - self.low) / (self.high - self.low) - 1.0

    def inverse(self, values: torch.Tensor) -> torch.Tensor:
        return (values + 1.0) / 2.0 * (self.high - self.low) + self.low


@dataclass(frozen=True)
class BackboneConfig:
    """What every backbone's config has: sizes of the shared history encoder and the chunk."""

    chunk: int = 100
    d_model: int = 64
    heads: int = 4
    feedforward: int = 256
    state_latent: int = 64
    gru_hidden: int = 128
    history_frames: int = 12
    history_start: HistoryStart = "held"  # how history slots before the start read
    cameras: tuple[str, ...] = ()
    backbone: str = "small_cnn"  # or a local torch.export .pt2 file (frozen), never a download
    # Each image is average-pooled by this factor before the backbone: on a CPU the backbone over
    # every history frame is most of a training step (a 4x smaller top view, 80 x 60, is 16x
    # cheaper). Checkpoints from before it existed saw full images (1); a frozen backbone of
    # your own wants the size it was made for, usually 1.
    image_downsample: int = 4
    dropout: float = 0.1

    @classmethod
    def presets(cls) -> dict[str, dict[str, object]]:
        return {"cpu": {}}

    @classmethod
    def preset(cls, name: str, **overrides: object) -> Self:
        presets = cls.presets()
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return cls(**{**presets[name], **overrides})  # type: ignore[arg-type]


@dataclass
class Encoded:
    history: torch.Tensor  # (B, d) the history token
    current: torch.Tensor  # (B, state_latent) the newest slot's state latent
    maps: list[torch.Tensor]  # per camera, (B, C, h, w) of the newest frame


class HistoryEncoder(nn.Module):
    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        d, state_latent, gru_hidden, cameras = config.d_model, config.state_latent, config.gru_hidden, config.cameras
        backbone = config.backbone
        self.cameras = cameras
        if config.image_downsample < 1:
            raise ValueError(f"image_downsample must be 1 (full images) or more; got {config.image_downsample}")
        self.image_downsample = config.image_downsample
        self.norm_state = Normalizer(STATE_DIM)
        self.norm_torques = Normalizer(TORQUE_DIM)
        self.norm_prev = Normalizer(ACTION_DIM)
        self.state_mlp = mlp(STATE_DIM + TORQUE_DIM + ACTION_DIM + 1, state_latent, state_latent)
        self.backbone = make_backbone(backbone) if cameras else None
        self.visual = self.backbone.channels if self.backbone is not None else 0
        self.fusion = mlp(state_latent + self.visual * len(cameras), d, d)
        self.gru = nn.GRU(d, gru_hidden, batch_first=True)
        self.history_proj = nn.Linear(gru_hidden, d)

    def fit(self, state: torch.Tensor, torques: torch.Tensor, actions: torch.Tensor) -> None:
        self.norm_state.fit(state)
        self.norm_torques.fit(torques)
        self.norm_prev.fit(actions)

    def forward(self, batch: dict[str, torch.Tensor]) -> Encoded:
        valid = batch["history_valid"].float().unsqueeze(-1)
        slots = torch.cat(
            [
                self.norm_state(batch["state"]),
                self.norm_torques(batch["torques"]),
                self.norm_prev(batch["prev_actions"]),
                valid,
            ],
            dim=-1,
        )
        state_latent = self.state_mlp(slots)  # (B, F, latent)
        pooled: list[torch.Tensor] = []
        maps_now: list[torch.Tensor] = []
        backbone = self.backbone
        for name in self.cameras:
            assert backbone is not None
            maps = self._frame_maps(backbone, batch[f"image_{name}"])  # (B, F, C, h, w)
            pooled.append(maps.mean(dim=(3, 4)))
            maps_now.append(maps[:, -1])
        fused = self.fusion(torch.cat([state_latent, *pooled], dim=-1))
        _, hidden = self.gru(fused * valid)  # slots before the start enter as zeros (and say so)
        return Encoded(self.history_proj(hidden[-1]), state_latent[:, -1], maps_now)

    def _frame_maps(self, backbone: nn.Module, images: torch.Tensor) -> torch.Tensor:
        """History frames, (B, F, H, W, 3) uint8 or already prepared (prepare_images), -> (B, F,
        C, h, w) feature maps. The cameras run slower than the control ticks the history slots
        are spaced by, so neighbouring slots often hold the same frame: the backbone sees each run
        of equal frames once."""
        b, f = images.shape[:2]
        new = torch.ones(b, f, dtype=torch.bool, device=images.device)
        new[:, 1:] = (images[:, 1:] != images[:, :-1]).flatten(2).any(-1)
        distinct = images[new]
        if distinct.dtype == torch.uint8:
            distinct = prepare_images(distinct, self.image_downsample)
        maps = backbone(distinct)  # (N, C, h, w)
        source = new.flatten().cumsum(0) - 1  # each slot's frame: the last distinct one up to it
        return maps[source].view(b, f, *maps.shape[1:])


def prepare_images(images: torch.Tensor, downsample: int, chunk: int = 64) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H / d, W / d) float in [0, 1], average-pooled by d: what
    the visual backbone sees. Training prepares each recorded frame once; `chunk` frames at a
    time bounds the full-size float copy."""
    parts = []
    for start in range(0, len(images), chunk):
        part = images[start : start + chunk].float().div(255.0).permute(0, 3, 1, 2)
        parts.append(functional.avg_pool2d(part, downsample) if downsample > 1 else part)
    return torch.cat(parts) if parts else images.new_zeros((0, 3, *images.shape[1:3]), dtype=torch.float32)


def masked_mean(error: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Mean of `error` over the supervised entries, each sample counted `weight` times. Entries
    with mask 0 contribute exactly nothing, gradient included."""
    w = mask.float() * weight.float().view(-1, 1, 1)
    kept = torch.where(mask, error, torch.zeros_like(error))
    return (kept * w).sum() / w.sum().clamp_min(1e-8)


@contextlib.contextmanager
def evaluating(model: nn.Module) -> Iterator[None]:
    """The model in eval mode for one prediction, as it was afterwards. A deployed model is in
    eval mode already: switching every submodule there and back cost a policy node about a
    fifth of its Python time per tick."""
    if not model.training:
        yield
        return
    model.eval()
    try:
        yield
    finally:
        model.train()
