"""Behaviour cloning for one robot from chosen stages of a dataset (SAI eq. 3): pi_A(1) from
stage 1, pi_B(2) from stage 2, pi_A(3) from stage 1 + stage 3. Intervention samples are
up-weighted, and each sample's K x 17 loss mask decides which dims are supervised (masked dims
get no gradient). The checkpoint carries the model config, the normalization (as model buffers),
the training config, and a manifest of the episodes it learned from (with their hashes)."""

from __future__ import annotations

import hashlib
import json
import logging
import pickle
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from datastore.reader import DatasetReader, ReaderConfig

from .augment import PartnerMasking, mask_partner_in_batch
from .backbones import build_model, config_from_record, config_record
from .distributed import Workers, agree, join, leave, objective, weights_digest
from .encoders import prepare_images
from .train_config import TrainConfig

log = logging.getLogger("sai.train")
CHECKPOINT_KIND = "sai-policy"


@dataclass(frozen=True)
class TrainResult:
    path: Path
    losses: list[float]  # the action loss of every step
    samples: int  # training samples (held-out ones excluded)
    history: list[dict[str, float]]  # per report: step, running loss, held-out loss (NaN without held-out episodes)
    heldout_episodes: list[int]
    steps_run: int  # fewer than asked when the held-out loss stopped improving (patience)
    best_step: int  # the report whose weights were kept (the last one without patience)
    wrote: bool  # this process wrote the checkpoint (under torchrun only the main worker does)


HELDOUT_SAMPLES = 512  # at most this many held-out samples are scored per report (fixed, seeded)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def heldout_episodes(episodes: list[int], fraction: float, seed: int) -> list[int]:
    """floor(len x fraction) episode indices, chosen by seed (never all of them)."""
    count = min(int(len(episodes) * fraction), len(episodes) - 1) if fraction > 0 else 0
    if count <= 0:
        return []
    return sorted(int(i) for i in np.random.default_rng(seed).choice(episodes, size=count, replace=False))


def heldout_by_stage(stage_of: dict[int, str], fraction: float, seed: int) -> list[int]:
    """The held-out episodes chosen within each stage (`heldout_episodes` of its own episodes), so
    a stage of few episodes, like Stage 3's interventions beside Stage 1's demonstrations, is
    never lost to the held-out set: below 1/fraction episodes a stage holds out none."""
    stages = sorted(set(stage_of.values()))
    held = [heldout_episodes(sorted(i for i, s in stage_of.items() if s == stage), fraction, seed) for stage in stages]
    return sorted(index for chosen in held for index in chosen)


class ProgressReport:
    """Progress of a training run: a live bar on a terminal, and plain lines (step, running loss,
    held-out loss, time left) wherever output goes to a file or pipe, as a background run's does."""

    def __init__(self, steps: int, every: int, enabled: bool) -> None:
        self.steps = steps
        self.every = every
        self.started = time.monotonic()
        self.bar = Progress(
            TextColumn("training"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} loss {task.fields[loss]} held-out {task.fields[heldout]}"),
            TimeRemainingColumn(),
            disable=not (enabled and sys.stderr.isatty()),
        )
        self.task = self.bar.add_task("train", total=steps, loss="-", heldout="-")
        self.lines = enabled and not sys.stderr.isatty()

    def __enter__(self) -> ProgressReport:
        self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(None, None, None)

    def due(self, step: int) -> bool:
        return step == 0 or (step + 1) % self.every == 0 or step == self.steps - 1

    def report(self, step: int, loss: float, heldout: float) -> None:
        held = "-" if np.isnan(heldout) else f"{heldout:.4f}"
        self.bar.update(self.task, completed=step + 1, loss=f"{loss:.4f}", heldout=held)
        if self.lines:
            elapsed = time.monotonic() - self.started
            left = elapsed / (step + 1) * (self.steps - step - 1)
            print(
                f"train: step {step + 1}/{self.steps} loss {loss:.4f} held-out {held}"
                f" | {elapsed:.0f} s, ~{left:.0f} s left",
                flush=True,
            )


def train(config: TrainConfig, progress: bool = True) -> TrainResult:
    """Train and write the checkpoint. Under torchrun, every worker calls this: each draws its own
    batches, gradients are averaged, and the main worker reports and writes the checkpoint."""
    workers = join()
    try:
        return _train(config, progress, workers)
    finally:
        leave(workers)


# Model settings that a fine-tune takes from its init checkpoint when not given: their defaults
# changed, and the init's weights were trained with its own.
INHERITED_FROM_INIT = ("history_start", "image_downsample")


def _train(config: TrainConfig, progress: bool, workers: Workers) -> TrainResult:
    torch.manual_seed(config.seed)
    if config.init is not None:  # a fine-tune reads its start and images as its init did, unless told
        inherited = load_model(config.init)[1]["model"]
        unset = [name for name in INHERITED_FROM_INIT if getattr(config, name) is None]
        config = replace(config, **{name: inherited[name] for name in unset})
    model_config = config.model_config()
    init = init_record(config, model_config)
    reader = DatasetReader(
        config.dataset,
        ReaderConfig(
            history_frames=model_config.history_frames,
            history_start=model_config.history_start,
            chunk=config.chunk,
            intervention_weight=config.intervention_weight,
            intervention_ticks=config.intervention_ticks,
            lead_in=config.lead_in,
            approved_weight=config.approved_weight,
            stages=config.stages,
            robots=(config.robot,),
            tasks=config.tasks,
            outcomes=config.outcomes,
            cameras=config.cameras,
            partner_masks=config.partner_masking,
        ),
    )
    if config.patience < 0:
        raise ValueError(f"patience {config.patience} is negative (0 trains all steps)")
    if len(reader) == 0:
        raise ValueError(
            f"no supervised samples of robot {config.robot} in stages {', '.join(config.stages)} of {config.dataset}"
        )
    samples, decoded = reader.frame_arrays()
    data = {key: torch.from_numpy(value) for key, value in samples.items() if key != "robot"}
    frames = {key: torch.from_numpy(value) for key, value in decoded.items()}
    if not config.partner_masking:  # masking edits the full images per step; else prepare each frame once
        frames = {key: prepare_images(value, model_config.image_downsample) for key, value in frames.items()}
    with_samples = sorted({int(i) for i in data["episode"].unique()})
    stage_of = {info.index: info.stage for info in reader.episodes if info.index in with_samples}
    heldout = heldout_by_stage(stage_of, config.val_fraction, config.seed)
    if config.patience and not heldout:
        raise ValueError(
            f"patience needs held-out episodes: {len(with_samples)} episodes at val_fraction"
            f" {config.val_fraction} hold out none (a tenth of each stage's, rounded down)"
        )
    is_heldout = torch.isin(data["episode"], torch.tensor(heldout, dtype=data["episode"].dtype))
    train_index = torch.nonzero(~is_heldout).squeeze(1)
    heldout_index = torch.nonzero(is_heldout).squeeze(1)
    if len(heldout_index) > HELDOUT_SAMPLES:
        scored = torch.randperm(len(heldout_index), generator=torch.Generator().manual_seed(config.seed))
        heldout_index = heldout_index[scored[:HELDOUT_SAMPLES]]
    model = build_model(config.backbone, model_config)
    if init is not None:
        model.load_state_dict(init["state_dict"])  # with the normalization the weights were trained with
    else:
        model.fit_normalization({key: value[train_index] for key, value in data.items() if key not in frames})
    loss_of = objective(model, workers)  # the same initial weights on every worker from here
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    seed = config.seed + workers.rank  # each worker its own batches, dropout and masking
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    losses: list[float] = []
    history: list[dict[str, float]] = []
    model.train()
    every = config.report_every or max(1, config.steps // 20)
    stopper = EarlyStop(config.patience)
    steps_run = 0
    with ProgressReport(config.steps, every, progress and workers.main) as report:
        for step in range(config.steps):
            pick = train_index[
                torch.randint(0, len(train_index), (min(config.batch, len(train_index)),), generator=generator)
            ]
            batch = gather(data, frames, pick)
            if config.partner_masking:
                batch = _masked(batch, config.cameras, rng)
            total, action_loss = loss_of(batch)
            optimizer.zero_grad()
            total.backward()
            optimizer.step()
            steps_run = step + 1
            losses.append(float(action_loss.detach()))
            if report.due(step):
                running = float(np.mean(losses[-every:]))
                held = heldout_loss(model, data, heldout_index, config.batch, frames)
                history.append({"step": step + 1, "loss": running, "heldout_loss": held})
                report.report(step, running, held)
                if agree(stopper.should_stop(step + 1, held, model), workers):
                    log.info("held-out loss has not improved for %d reports: stopped", config.patience)
                    break
    best_step = stopper.restore(model) or steps_run
    result = TrainResult(config.out, losses, len(train_index), history, heldout, steps_run, best_step, workers.main)
    if workers.world > 1:
        print(f"train: worker {workers.rank} of {workers.world}: weights {weights_digest(model)}", flush=True)
    if not workers.main:
        return result
    manifest = [
        {
            "index": info.index,
            "path": str(info.path),
            "stage": info.stage,
            "sha256": file_sha256(info.path),
            "split": "heldout" if info.index in heldout else "train",
        }
        for info in reader.episodes
    ]
    config.out.parent.mkdir(parents=True, exist_ok=True)
    partial = config.out.with_name(config.out.name + ".partial")  # a killed save leaves no checkpoint
    torch.save(
        {
            "kind": CHECKPOINT_KIND,
            "backbone": config.backbone,
            "model": config_record(model_config),
            "state_dict": model.state_dict(),
            "train": json.loads(json.dumps(asdict(config), default=str)),
            "robot": config.robot,
            "manifest": manifest,
            "init": None if config.init is None else {"path": str(config.init), "sha256": file_sha256(config.init)},
            "loss_history": history,
            "steps_run": steps_run,
            "best_step": best_step,
            "workers": workers.world,
            "created_ns": time.time_ns(),
        },
        partial,
    )
    partial.replace(config.out)
    log.info("wrote %s (%d samples from %d episodes)", config.out, len(train_index), len(manifest))
    return result


class EarlyStop:
    """Keeps the weights of the report with the lowest held-out loss; says stop once `patience`
    reports in a row have not beaten it. Patience 0 never stops and keeps nothing."""

    def __init__(self, patience: int) -> None:
        self.patience = patience
        self.best_loss = float("inf")
        self.best_step = 0
        self.best_state: dict[str, torch.Tensor] | None = None
        self.since_best = 0

    def should_stop(self, step: int, heldout_loss: float, model: torch.nn.Module) -> bool:
        if not self.patience:
            return False
        if heldout_loss < self.best_loss:
            self.best_loss, self.best_step, self.since_best = heldout_loss, step, 0
            self.best_state = {key: value.detach().clone() for key, value in model.state_dict().items()}
            return False
        self.since_best += 1
        return self.since_best >= self.patience

    def restore(self, model: torch.nn.Module) -> int:
        """Load the best report's weights into `model`; its step, or 0 with nothing kept."""
        if self.best_state is None:
            return 0
        model.load_state_dict(self.best_state)
        return self.best_step


def init_record(config: TrainConfig, model_config: Any) -> dict | None:
    """The checkpoint `config.init` names, checked before any data is read: one of another
    backbone, model shape or robot is refused (its weights would not mean the same thing)."""
    if config.init is None:
        return None
    _, record = load_model(config.init)
    if record["backbone"] != config.backbone or record["model"] != config_record(model_config):
        raise ValueError(
            f"--init {config.init}: a {record['backbone']} model {record['model']}, not the "
            f"{config.backbone} model {config_record(model_config)} asked for"
        )
    if record["robot"] != config.robot:
        raise ValueError(f"--init {config.init}: a policy for robot {record['robot']}, not {config.robot}")
    return record


def gather(
    data: dict[str, torch.Tensor], frames: dict[str, torch.Tensor], index: torch.Tensor
) -> dict[str, torch.Tensor]:
    """The samples at `index`, their images looked up: data's keys that `frames` also has hold
    frame indices (DatasetReader.frame_arrays)."""
    batch = {key: value[index] for key, value in data.items()}
    return batch | {key: frames[key][batch[key]] for key in frames}


@torch.no_grad()
def heldout_loss(
    model: Any,
    data: dict[str, torch.Tensor],
    index: torch.Tensor,
    batch: int,
    frames: dict[str, torch.Tensor] | None = None,
) -> float:
    """The masked action loss on held-out samples, as at inference (eval mode: no dropout, ACT's
    latent at zero); NaN when no episode is held out."""
    if len(index) == 0:
        return float("nan")
    model.eval()
    total = weight = 0.0
    for start in range(0, len(index), batch):
        chunk = index[start : start + batch]
        _, action_loss = model.loss(gather(data, frames or {}, chunk))
        total += float(action_loss) * len(chunk)
        weight += len(chunk)
    model.train()
    return total / weight


def _masked(
    batch: dict[str, torch.Tensor], cameras: tuple[str, ...], rng: np.random.Generator
) -> dict[str, torch.Tensor]:
    images = {key: value.numpy() for key, value in batch.items() if key.startswith(("image_", "partner_mask_"))}
    masked = mask_partner_in_batch(images, cameras, rng, PartnerMasking())
    return {**batch, **{f"image_{name}": torch.from_numpy(masked[f"image_{name}"]) for name in cameras}}


def load_model(path: Path) -> tuple[Any, dict]:
    """A trained model (eval mode) and its checkpoint record. Raises ValueError on a wrong file."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:  # tensors and plain data only: a checkpoint from elsewhere (a host's upload) runs no code
        record = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise ValueError(f"{path} is not an SAI policy checkpoint: {str(error).splitlines()[0]}") from None
    if not isinstance(record, dict) or record.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path} is not an SAI policy checkpoint")
    config = config_from_record(record["backbone"], record["model"])
    record["model"] = config_record(config)  # with the defaults of fields it predates
    model = build_model(record["backbone"], config)
    model.load_state_dict(record["state_dict"])
    model.eval()
    return model, record
