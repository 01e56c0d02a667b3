"""`sai-console train` options (no torch import here: the CLI loads this on every start)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from .act import ActConfig
    from .diffusion import DiffusionConfig


@dataclass
class TrainConfig:
    dataset: Path
    """Dataset directory recorded by the console."""
    out: Path
    """Checkpoint file to write."""
    robot: str = "A"
    stages: tuple[str, ...] = ("stage1",)
    tasks: tuple[str, ...] = ()
    outcomes: tuple[str, ...] = ()
    backbone: str = "act"
    """Policy backbone: act (ACT-style, history token, cascaded head) or diffusion (DDIM)."""
    preset: str = "cpu"
    """Model size: cpu (default) or paper (d 512, 4/1 layers, 8 heads)."""
    chunk: int = 100
    cameras: tuple[str, ...] = ()
    """Camera names to learn from (e.g. top left_wrist right_wrist); none: state only."""
    partner_masking: bool = False
    """Stage 1 images: replace the recorded partner region (dilated) by RGB noise, blur or
    inpainting, chosen at random per image and step (SAI appendix B)."""
    steps: int = 2000
    batch: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-4
    intervention_weight: float = 5.0
    """Loss weight of a Stage-3 tick a person corrected, against 1 for any other label."""
    intervention_ticks: int = 0
    """> 0: an intervention (a run of corrected Stage-3 ticks) longer than this many ticks shares
    intervention_weight x this among its ticks, so a long hold weighs as much as a short
    correction; 0: every corrected tick weighs intervention_weight (the SAI paper)."""
    lead_in: bool = True
    """Stage 3: a sample at one of the policy's own ticks just before an intervention learns the
    labels its chunk reaches; --no-lead-in: only samples at ticks a person drove, each learning
    its own intervention to that intervention's end."""
    approved_weight: float = 0.0
    """Stage 3, > 0: a successful episode's own policy ticks are labels too (every dim, at this
    weight), as the watching person's implicit approval, except in the second before each
    intervention (datastore/reader.py); 0: a policy's own ticks are never labels (the SAI paper)."""
    seed: int = 0
    val_fraction: float = 0.1
    """Episodes held out (chosen by seed) for a held-out loss: floor(episodes x fraction) of each
    stage's episodes, so none of a stage below 10 episodes at 0.1; 0 holds out none."""
    patience: int = 0
    """Early stop: end once the held-out loss has not improved for this many reports in a row,
    and keep the weights of its best report; 0 trains all `steps`. Needs held-out episodes."""
    report_every: int = 0
    """Steps between progress lines (running loss, held-out loss, time left); 0: 20 per run."""
    d_model: int | None = None
    """Transformer width; default: the preset's."""
    use_cvae: bool = True
    """Train with ACT's CVAE latent (zero at inference)."""
    history_token: bool = True
    """ACT: the history token among the encoder's inputs (--no-history-token: the ablation)."""
    cascaded_head: bool = True
    """ACT: the base-then-arm head (--no-cascaded-head: one flat head, the ablation)."""
    history_start: Literal["held", "invalid"] | None = None
    """History slots before an episode's first tick: held (read as the robot standing still,
    holding, where it started) or invalid (flagged and zeroed, as checkpoints made before
    2026-12-19 were trained). Default: held, or --init's when fine-tuning."""
    image_downsample: int | None = None
    """Average-pool each camera image by this factor before the visual backbone (4: the top
    view's 320 x 240 becomes 80 x 60). Default: the preset's (cpu 4, paper 1), or --init's when
    fine-tuning."""
    init: Path | None = None
    """Fine-tune: start from this checkpoint's weights and normalization (pi_A(3) from pi_A(1));
    its backbone and model settings must be the ones given here."""

    def model_config(self) -> ActConfig | DiffusionConfig:
        from .backbones import model_config  # torch loads only when training starts

        overrides: dict[str, object] = {"chunk": self.chunk, "cameras": self.cameras}
        if self.history_start is not None:
            overrides["history_start"] = self.history_start
        if self.backbone == "act":
            overrides |= {"use_cvae": self.use_cvae, "history_token": self.history_token}
            overrides["cascaded_head"] = self.cascaded_head
        elif not (self.history_token and self.cascaded_head):
            raise ValueError("--no-history-token and --no-cascaded-head are ACT ablations (--backbone act)")
        if self.d_model is not None:
            overrides["d_model"] = self.d_model
        if self.image_downsample is not None:
            overrides["image_downsample"] = self.image_downsample
        return model_config(self.backbone, self.preset, **overrides)
