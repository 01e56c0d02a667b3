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
Everything works in normalized units; the normalization statistics live in the model's buffers
so a checkpoint carries them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from server.protocol.layout import ACTION_DIM, TORQUE_DIM

from .vision import make_backbone

STATE_DIM = 2 * ACTION_DIM  # position + velocity
BASE_DIMS = 3


@dataclass(frozen=True)
class ActConfig:
    chunk: int = 100
    d_model: int = 64
    heads: int = 4
    encoder_layers: int = 2
    decoder_layers: int = 1
    feedforward: int = 256
    state_latent: int = 64
    gru_hidden: int = 128
    history_frames: int = 12
    cameras: tuple[str, ...] = ()
    backbone: str = "small_cnn"  # or a local path to a TorchScript backbone (frozen), never a download
    use_cvae: bool = True
    latent: int = 16
    kl_weight: float = 10.0
    dropout: float = 0.1

    @staticmethod
    def preset(name: str, **overrides: object) -> ActConfig:
        presets = {
            "cpu": ActConfig(),
            # The SAI paper's sizes (appendix A, table of hyperparameters).
            "paper": ActConfig(
                d_model=512, heads=8, encoder_layers=4, decoder_layers=1, feedforward=3200, gru_hidden=512
            ),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return ActConfig(**{**asdict(presets[name]), **overrides})  # type: ignore[arg-type]


def mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, outputs))


class Normalizer(nn.Module):
    """Mean/std per feature, fitted on the training set and saved with the model."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def fit(self, values: torch.Tensor) -> None:
        flat = values.reshape(-1, values.shape[-1]).double()
        self.mean.copy_(flat.mean(0).float())
        self.std.copy_(flat.std(0).clamp_min(1e-3).float())

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        return (values - self.mean) / self.std

    def inverse(self, values: torch.Tensor) -> torch.Tensor:
        return values * self.std + self.mean


class ActPolicyModel(nn.Module):
    def __init__(self, config: ActConfig) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        self.norm_state = Normalizer(STATE_DIM)
        self.norm_torques = Normalizer(TORQUE_DIM)
        self.norm_action = Normalizer(ACTION_DIM)
        slot = STATE_DIM + TORQUE_DIM + ACTION_DIM + 1
        self.state_mlp = mlp(slot, config.state_latent, config.state_latent)
        self.backbone = make_backbone(config.backbone) if config.cameras else None
        visual = self.backbone.channels if self.backbone is not None else 0
        self.image_proj = nn.Conv2d(visual, d, 1) if self.backbone is not None else None
        self.fusion = mlp(config.state_latent + visual * len(config.cameras), d, d)
        self.gru = nn.GRU(d, config.gru_hidden, batch_first=True)
        self.history_proj = nn.Linear(config.gru_hidden, d)
        self.current_proj = nn.Linear(config.state_latent, d)
        self.latent_proj = nn.Linear(config.latent, d)
        self.token_pos = nn.Parameter(torch.zeros(3, d))
        self.image_pos = nn.Parameter(torch.zeros(1, d))  # plus a 2D sinusoid per feature cell
        layer = nn.TransformerEncoderLayer(d, config.heads, config.feedforward, config.dropout, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, config.encoder_layers, enable_nested_tensor=False)
        dec = nn.TransformerDecoderLayer(d, config.heads, config.feedforward, config.dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(dec, config.decoder_layers)
        self.queries = nn.Parameter(torch.randn(config.chunk, d) * 0.02)
        self.base_head = mlp(d, d, BASE_DIMS)
        self.arm_head = mlp(d + BASE_DIMS, d, ACTION_DIM - BASE_DIMS)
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

    def fit_normalization(self, state: torch.Tensor, torques: torch.Tensor, actions: torch.Tensor) -> None:
        self.norm_state.fit(state)
        self.norm_torques.fit(torques)
        self.norm_action.fit(actions)

    def _slots(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        valid = batch["history_valid"].float().unsqueeze(-1)
        features = torch.cat(
            [
                self.norm_state(batch["state"]),
                self.norm_torques(batch["torques"]),
                self.norm_action(batch["prev_actions"]),
                valid,
            ],
            dim=-1,
        )
        return self.state_mlp(features)  # (B, F, latent); the validity flag is one of its inputs

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(normalized (B, K, 17) prediction, KL term). `batch` holds the reader's keys."""
        state_latent = self._slots(batch)
        b, f, _ = state_latent.shape
        tokens: list[torch.Tensor] = []
        pooled: list[torch.Tensor] = []
        backbone, image_proj = self.backbone, self.image_proj
        for name in self.config.cameras:
            assert backbone is not None and image_proj is not None
            images = batch[f"image_{name}"].float().div(255.0).permute(0, 1, 4, 2, 3)  # (B, F, 3, H, W)
            maps = backbone(images.flatten(0, 1))  # (B*F, C, h, w)
            pooled.append(maps.mean(dim=(2, 3)).view(b, f, -1))
            newest = image_proj(maps.view(b, f, *maps.shape[1:])[:, -1])  # (B, d, h, w)
            tokens.append((newest + sinusoid_2d(newest)).flatten(2).transpose(1, 2) + self.image_pos)
        fused = self.fusion(torch.cat([state_latent, *pooled], dim=-1))
        _, hidden = self.gru(fused * batch["history_valid"].float().unsqueeze(-1))
        history_token = self.history_proj(hidden[-1])
        current_token = self.current_proj(state_latent[:, -1])
        z, kl = self._latent(batch, b)
        head = torch.stack([self.latent_proj(z), history_token, current_token], dim=1) + self.token_pos
        memory = self.encoder(torch.cat([head, *tokens], dim=1))
        decoded = self.decoder(self.queries.expand(b, -1, -1), memory)
        base = self.base_head(decoded)
        arm = self.arm_head(torch.cat([decoded, base], dim=-1))  # conditioned on the predicted base
        return torch.cat([base, arm], dim=-1), kl

    def _latent(self, batch: dict[str, torch.Tensor], b: int) -> tuple[torch.Tensor, torch.Tensor]:
        zero = torch.zeros(b, self.config.latent, device=self.queries.device)
        if not self.config.use_cvae or "target" not in batch or not self.training:
            return zero, torch.zeros((), device=zero.device)
        actions = self.cvae_action(self.norm_action(batch["target"]))
        current = self.current_proj(self._slots(batch)[:, -1]).unsqueeze(1)
        sequence = torch.cat([self.cvae_cls.expand(b, -1, -1), current, actions], dim=1) + self.cvae_pos
        stats = self.cvae_out(self.cvae_encoder(sequence)[:, 0])
        mu, logvar = stats.chunk(2, dim=-1)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        kl = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1).mean()
        return z, kl

    @torch.no_grad()
    def predict_actions(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, K, 17) actions in robot units."""
        was_training = self.training
        self.eval()
        normalized, _ = self(batch)
        self.train(was_training)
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


def masked_l1(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Mean |prediction - target| over the supervised entries, each sample counted `weight` times.
    Unsupervised dims (mask 0) contribute exactly nothing, gradient included."""
    w = mask.float() * weight.float().view(-1, 1, 1)
    error = torch.where(mask, (prediction - target).abs(), torch.zeros_like(prediction))
    return (error * w).sum() / w.sum().clamp_min(1e-8)
