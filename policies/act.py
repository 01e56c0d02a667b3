"""An ACT-style policy with a history token and a cascaded whole-body head (SAI paper, appendix A).

- A state MLP (64) encodes each history slot: proprio state, arm torques, previous action, and a
  flag for slots before the episode start.
- A visual backbone (a small CNN by default) gives feature maps. The newest frame of every
  camera becomes image tokens; every history frame is pooled into a vector.
- Per slot, the state and pooled visual latents are fused by an MLP and run through a GRU. Its
  final hidden state is the history token.
- A transformer encoder over [latent z, history token, current-state token, image tokens].
- A decoder with K action queries.
- The cascaded head: a base MLP predicts (vx, vy, omega); an arm MLP predicts the 14 arm and
  gripper dims from the query and the predicted base action.
- An optional CVAE latent over the target chunk (training only; zero at inference).
- The loss: L1 on the arm dims (ACT's), half the squared error on the base dims. Base commands
  are velocities that are exactly zero most of the time; under L1 that point mass pins the base
  output at its median (zero), so a base motion in a few percent of the samples (backing away to
  spread a cloth) is never learned. The squared error's pull at the target vanishes, so the rare
  moving samples steer (docs/experiments/tablecloth-act-small/findings.md).
Everything works in normalized units; the normalization statistics live in the model's buffers
so a checkpoint carries them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from server.protocol.layout import ACTION_DIM

from .encoders import BackboneConfig, HistoryEncoder, Normalizer, evaluating, masked_mean, mlp

BASE_DIMS = 3


@dataclass(frozen=True)
class ActConfig(BackboneConfig):
    encoder_layers: int = 2
    decoder_layers: int = 1
    use_cvae: bool = True
    latent: int = 16
    kl_weight: float = 10.0
    base_loss: Literal["l2", "l1"] = "l2"
    """The base dims' loss: half the squared error (default), or L1 like the arm dims."""
    history_token: bool = True
    """The GRU's history token among the encoder's inputs (off: the paper's ablation, only the
    current state and images are seen)."""
    cascaded_head: bool = True
    """Base-then-arm head; off: one flat MLP predicts all 17 dims (the paper's ablation)."""

    @classmethod
    def presets(cls) -> dict[str, dict[str, object]]:
        # "paper": the SAI paper's sizes (appendix A, table of hyperparameters).
        paper = {"d_model": 512, "heads": 8, "encoder_layers": 4, "decoder_layers": 1, "feedforward": 3200}
        return {"cpu": {}, "paper": {**paper, "gru_hidden": 512, "image_downsample": 1}}


class ActPolicyModel(nn.Module):
    def __init__(self, config: ActConfig) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        self.encoder_history = HistoryEncoder(config)
        self.norm_action = Normalizer(ACTION_DIM)
        visual = self.encoder_history.visual
        self.image_proj = nn.Conv2d(visual, d, 1) if config.cameras else None
        self.current_proj = nn.Linear(config.state_latent, d)
        self.latent_proj = nn.Linear(config.latent, d)
        self.token_pos = nn.Parameter(torch.zeros(3, d))
        self.image_pos = nn.Parameter(torch.zeros(1, d))  # plus a 2D sinusoid per feature cell
        layer = nn.TransformerEncoderLayer(d, config.heads, config.feedforward, config.dropout, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, config.encoder_layers, enable_nested_tensor=False)
        dec = nn.TransformerDecoderLayer(d, config.heads, config.feedforward, config.dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(dec, config.decoder_layers)
        self.queries = nn.Parameter(torch.randn(config.chunk, d) * 0.02)
        if config.cascaded_head:
            self.base_head = mlp(d, d, BASE_DIMS)
            self.arm_head = mlp(d + BASE_DIMS, d, ACTION_DIM - BASE_DIMS)
        else:
            self.flat_head = mlp(d, d, ACTION_DIM)
        # The CVAE encoder (used in training only, and only with use_cvae).
        self.cvae_action = nn.Linear(ACTION_DIM, d)
        self.cvae_cls = nn.Parameter(torch.zeros(1, 1, d))
        self.cvae_pos = nn.Parameter(torch.zeros(config.chunk + 2, d))
        self.cvae_encoder = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(d, config.heads, config.feedforward, config.dropout, batch_first=True),
            1,
            enable_nested_tensor=False,
        )
        self.cvae_out = nn.Linear(d, 2 * config.latent)

    def fit_normalization(self, data: dict[str, torch.Tensor]) -> None:
        """From the training set: state, torques, and the supervised target actions."""
        actions = data["target"][data["loss_mask"].any(-1)]
        self.encoder_history.fit(data["state"], data["torques"], actions)
        self.norm_action.fit(actions)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(normalized (B, K, 17) prediction, KL term). `batch` holds the reader's keys."""
        encoded = self.encoder_history(batch)
        b = encoded.history.shape[0]
        tokens: list[torch.Tensor] = []
        image_proj = self.image_proj
        for maps in encoded.maps:
            assert image_proj is not None
            newest = image_proj(maps)  # (B, d, h, w)
            tokens.append((newest + sinusoid_2d(newest)).flatten(2).transpose(1, 2) + self.image_pos)
        current_token = self.current_proj(encoded.current)
        z, kl = self._latent(batch, current_token)
        head = torch.stack([self.latent_proj(z), encoded.history, current_token], dim=1) + self.token_pos
        if not self.config.history_token:
            head = head[:, [0, 2]]
        memory = self.encoder(torch.cat([head, *tokens], dim=1))
        decoded = self.decoder(self.queries.expand(b, -1, -1), memory)
        if not self.config.cascaded_head:
            return self.flat_head(decoded), kl
        base = self.base_head(decoded)
        arm = self.arm_head(torch.cat([decoded, base], dim=-1))  # conditioned on the predicted base
        return torch.cat([base, arm], dim=-1), kl

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(the training objective, the masked action loss alone for reporting)."""
        prediction, kl = self(batch)
        error = action_error(prediction, self.norm_action(batch["target"]), self.config.base_loss)
        action_loss = masked_mean(error, batch["loss_mask"], batch["weight"])
        total = action_loss + self.config.kl_weight * kl if self.config.use_cvae else action_loss
        return total, action_loss

    def _latent(self, batch: dict[str, torch.Tensor], current_token: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = current_token.shape[0]
        zero = torch.zeros(b, self.config.latent, device=self.queries.device)
        if not self.config.use_cvae or "target" not in batch or not self.training:
            return zero, torch.zeros((), device=zero.device)
        actions = self.cvae_action(self.norm_action(batch["target"]))
        sequence = torch.cat([self.cvae_cls.expand(b, -1, -1), current_token.unsqueeze(1), actions], dim=1)
        sequence = sequence + self.cvae_pos
        stats = self.cvae_out(self.cvae_encoder(sequence)[:, 0])
        mu, logvar = stats.chunk(2, dim=-1)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        kl = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1).mean()
        return z, kl

    @torch.no_grad()
    def predict_actions(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, K, 17) actions in robot units."""
        with evaluating(self):
            normalized, _ = self(batch)
        return self.norm_action.inverse(normalized)


def sinusoid_2d(maps: torch.Tensor) -> torch.Tensor:
    """A fixed 2D sinusoidal position code shaped like `maps` (B, d, h, w)."""
    _, d, h, w = maps.shape
    quarter = max(d // 4, 1)
    freq = 1.0 / (10000 ** (torch.arange(quarter, device=maps.device) / quarter))
    ys = torch.arange(h, device=maps.device)[:, None] * freq  # (h, q)
    xs = torch.arange(w, device=maps.device)[:, None] * freq  # (w, q)
    code = torch.zeros(d, h, w, device=maps.device)
    parts = [ys.sin().T[:, :, None], ys.cos().T[:, :, None], xs.sin().T[:, None, :], xs.cos().T[:, None, :]]
    for i, part in enumerate(parts):
        code[i * quarter : (i + 1) * quarter] = part.expand(-1, h, w)
    return code.unsqueeze(0)


def action_error(prediction: torch.Tensor, target: torch.Tensor, base_loss: str) -> torch.Tensor:
    """Per entry: |error| on the arm dims; on the base dims the same, or half its square."""
    error = prediction - target
    if base_loss == "l1":
        return error.abs()
    return torch.cat([0.5 * error[..., :BASE_DIMS].square(), error[..., BASE_DIMS:].abs()], dim=-1)
