"""A diffusion backbone behind the same interface as the ACT-style one.

The recipe follows the bimanual diffusion paper (seeds/002, section 2.1):
- DDIM sampling;
- a squared-cosine noise schedule;
- 100 training steps and 10 inference steps;
- the network predicts the clean sample;
- actions are min-max normalized to [-1, 1].

The observation is encoded by the shared history encoder (encoders.py). A transformer
denoises the K x 17 chunk, conditioned on the history token, the newest state and the
diffusion step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from server.protocol.layout import ACTION_DIM

from .encoders import BackboneConfig, HistoryEncoder, MinMaxNormalizer, evaluating, masked_mean, mlp


@dataclass(frozen=True)
class DiffusionConfig(BackboneConfig):
    layers: int = 2
    train_steps: int = 100
    inference_steps: int = 10
    dropout: float = 0.0

    @classmethod
    def presets(cls) -> dict[str, dict[str, object]]:
        return {
            "cpu": {},
            "paper": {
                "d_model": 256,
                "heads": 8,
                "layers": 4,
                "feedforward": 1024,
                "gru_hidden": 512,
                "image_downsample": 1,
            },
        }


def squared_cosine_alphas_cumprod(steps: int, s: float = 0.008) -> torch.Tensor:
    """alpha_bar(t) for t = 0 .. steps - 1 (Nichol & Dhariwal), betas clipped at 0.999."""
    t = torch.linspace(0, steps, steps + 1, dtype=torch.float64)
    f = torch.cos(((t / steps) + s) / (1 + s) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, dim=0).float()


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    angles = t.float()[:, None] * freq[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class DiffusionPolicyModel(nn.Module):
    alphas_cumprod: torch.Tensor

    def __init__(self, config: DiffusionConfig) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        self.encoder_history = HistoryEncoder(config)
        self.norm_action = MinMaxNormalizer(ACTION_DIM)
        self.register_buffer("alphas_cumprod", squared_cosine_alphas_cumprod(config.train_steps))
        self.action_in = nn.Linear(ACTION_DIM, d)
        self.time_mlp = mlp(d, d, d)
        self.current_proj = nn.Linear(config.state_latent, d)
        self.image_pool = nn.Linear(self.encoder_history.visual, d) if config.cameras else None
        self.positions = nn.Parameter(torch.zeros(config.chunk + 3 + len(config.cameras), d))
        layer = nn.TransformerEncoderLayer(d, config.heads, config.feedforward, config.dropout, batch_first=True)
        self.denoiser = nn.TransformerEncoder(layer, config.layers, enable_nested_tensor=False)
        self.action_out = nn.Linear(d, ACTION_DIM)

    def fit_normalization(self, data: dict[str, torch.Tensor]) -> None:
        actions = data["target"][data["loss_mask"].any(-1)]
        self.encoder_history.fit(data["state"], data["torques"], actions)
        self.norm_action.fit(actions)

    def _condition(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        encoded = self.encoder_history(batch)
        tokens = [encoded.history, self.current_proj(encoded.current)]
        image_pool = self.image_pool
        for maps in encoded.maps:
            assert image_pool is not None
            tokens.append(image_pool(maps.mean(dim=(2, 3))))
        return torch.stack(tokens, dim=1)  # (B, 2 + cameras, d)

    def denoise(self, noisy: torch.Tensor, t: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """The clean normalized chunk predicted from a noisy one at diffusion step t."""
        time_token = self.time_mlp(timestep_embedding(t, self.config.d_model)).unsqueeze(1)
        sequence = torch.cat([time_token, condition, self.action_in(noisy)], dim=1) + self.positions
        return self.action_out(self.denoiser(sequence)[:, -self.config.chunk :])

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        clean = self.norm_action(batch["target"])
        b = clean.shape[0]
        t = torch.randint(0, self.config.train_steps, (b,), device=clean.device)
        alpha_bar = self.alphas_cumprod[t].view(b, 1, 1)
        noisy = alpha_bar.sqrt() * clean + (1 - alpha_bar).sqrt() * torch.randn_like(clean)
        predicted = self.denoise(noisy, t, self._condition(batch))
        loss = masked_mean((predicted - clean) ** 2, batch["loss_mask"], batch["weight"])
        return loss, loss

    @torch.no_grad()
    def predict_actions(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """DDIM (eta 0) from noise in `inference_steps` steps; (B, K, 17) in robot units."""
        with evaluating(self):
            condition = self._condition(batch)
            b = condition.shape[0]
            x = torch.randn(b, self.config.chunk, ACTION_DIM, generator=generator)
            steps = torch.linspace(self.config.train_steps - 1, 0, self.config.inference_steps).round().long()
            for i, t in enumerate(steps):
                alpha_bar = self.alphas_cumprod[t]
                clean = self.denoise(x, t.repeat(b), condition).clamp(-1.0, 1.0)
                if i + 1 == len(steps):
                    x = clean
                    break
                alpha_prev = self.alphas_cumprod[steps[i + 1]]
                eps = (x - alpha_bar.sqrt() * clean) / (1 - alpha_bar).sqrt()
                x = alpha_prev.sqrt() * clean + (1 - alpha_prev).sqrt() * eps
        return self.norm_action.inverse(x)
