"""Visual backbones, by name (an explicit registry). The default is a small CNN trained from
scratch. A frozen pretrained backbone (e.g. a DINO ViT the user exported) is loaded only from a
local torch.export file the user supplies: nothing is ever downloaded."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn


class SmallCnn(nn.Module):
    """Four stride-2 convolutions: a 240x320 image becomes a 15x20 map of `channels` features."""

    def __init__(self, channels: int = 32) -> None:
        super().__init__()
        self.channels = channels
        layers: list[nn.Module] = []
        width = 3
        for out in (16, 32, 32, channels):
            layers += [nn.Conv2d(width, out, 3, stride=2, padding=1), nn.GroupNorm(4, out), nn.ReLU()]
            width = out
        self.net = nn.Sequential(*layers)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images)


class FrozenBackbone(nn.Module):
    """A local exported program (`torch.export.save`, .pt2) mapping (N, 3, H, W) in [0, 1] to
    (N, C, h, w), exported with N, H and W dynamic; never trained, never downloaded."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        if not path.is_file():
            raise FileNotFoundError(f"no visual backbone at {path} (a torch.export .pt2 file; nothing is downloaded)")
        try:
            self.net = torch.export.load(str(path)).module()
        except Exception as error:
            raise ValueError(f"{path} is not a torch.export program ({type(error).__name__}: {error})") from None
        for parameter in self.net.parameters():
            parameter.requires_grad_(False)
        with torch.no_grad():
            self.channels = int(self.net(torch.zeros(2, 3, 64, 64)).shape[1])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.net(images)


BACKBONES = {"small_cnn": SmallCnn}


def make_backbone(name: str) -> SmallCnn | FrozenBackbone:
    if name in BACKBONES:
        return BACKBONES[name]()
    return FrozenBackbone(Path(name))
