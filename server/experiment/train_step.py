"""A training step of the curriculum: one model's TrainConfig from the run's settings (its stages,
outcomes, fine-tuning source and ablation), trained, and what experiment.json records of it."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from .curriculum import MODELS
from .report import ABLATIONS

if TYPE_CHECKING:
    from .run import Experiment


def train_model(run: Experiment, model: str, steps: int) -> dict[str, Any]:
    from policies.train_config import TrainConfig  # torch: imported when a model trains
    from policies.training import train

    robot, stages, outcomes, init = MODELS["pi_A1" if model in ABLATIONS else model]
    ablation = ABLATIONS.get(model, {})
    out = run.checkpoint(model)
    config = TrainConfig(
        dataset=run.dataset,
        out=out,
        robot=robot,
        stages=stages,
        tasks=(run.config.task,),
        outcomes=outcomes,
        backbone=run.config.backbone,
        cameras=tuple(run.config.cameras),
        chunk=run.settings.chunk,
        steps=steps,
        patience=run.settings.patience,
        d_model=run.settings.d_model,
        intervention_weight=run.settings.intervention_weight,
        intervention_ticks=run.settings.intervention_ticks,
        lead_in=run.settings.lead_in,
        approved_weight=run.settings.approved_weight,
        history_token=ablation.get("history_token", True),
        cascaded_head=ablation.get("cascaded_head", True),
        init=None if init is None else run.checkpoint(init),
        lr=TrainConfig.lr if init is None else run.settings.finetune_lr,  # the class default: training's
        seed=run.train_seed,
    )
    started = time.monotonic()
    result = train(config)
    last = result.history[-1]
    run.out.print(
        f"{model}: {result.samples} samples, {result.steps_run}/{steps} steps (kept {result.best_step}), "
        f"loss {last['loss']:.4f}, held-out {last['heldout_loss']:.4f}, {time.monotonic() - started:.0f} s"
    )
    return {
        "checkpoint": str(out),
        "samples": result.samples,
        "steps": steps,
        "steps_run": result.steps_run,
        "best_step": result.best_step,
        "loss": last["loss"],
        "heldout_loss": None if last["heldout_loss"] != last["heldout_loss"] else last["heldout_loss"],
        "heldout_episodes": result.heldout_episodes,
    }
