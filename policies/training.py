"""Behaviour cloning for one robot from chosen stages of a dataset (SAI eq. 3): pi_A(1) from
stage 1, pi_B(2) from stage 2, pi_A(3) from stage 1 + stage 3. Intervention samples are
up-weighted, and each sample's K x 17 loss mask decides which dims are supervised (masked dims
get no gradient). The checkpoint carries the model config, the normalization (as model buffers),
the training config, and a manifest of the episodes it learned from (with their hashes)."""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from datastore.reader import DatasetReader, ReaderConfig

from .augment import PartnerMasking, mask_partner_in_batch
from .backbones import build_model, config_from_record, config_record
from .train_config import TrainConfig

log = logging.getLogger("sai.train")
CHECKPOINT_KIND = "sai-policy"


@dataclass(frozen=True)
class TrainResult:
    path: Path
    losses: list[float]
    samples: int


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def train(config: TrainConfig, progress: bool = True) -> TrainResult:
    torch.manual_seed(config.seed)
    model_config = config.model_config()
    reader = DatasetReader(
        config.dataset,
        ReaderConfig(
            history_frames=model_config.history_frames,
            chunk=config.chunk,
            intervention_weight=config.intervention_weight,
            stages=config.stages,
            robots=(config.robot,),
            tasks=config.tasks,
            outcomes=config.outcomes,
            cameras=config.cameras,
            partner_masks=config.partner_masking,
        ),
    )
    if len(reader) == 0:
        raise ValueError(
            f"no supervised samples of robot {config.robot} in stages {', '.join(config.stages)} of {config.dataset}"
        )
    data = {key: torch.from_numpy(value) for key, value in reader.arrays(images=True).items() if key != "robot"}
    model = build_model(config.backbone, model_config)
    model.fit_normalization(data)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    losses: list[float] = []
    model.train()
    columns = (
        TextColumn("training"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} loss {task.fields[loss]}"),
    )
    with Progress(*columns, TimeRemainingColumn(), disable=not progress) as bar:
        task = bar.add_task("train", total=config.steps, loss="-")
        for step in range(config.steps):
            pick = torch.randint(0, len(reader), (min(config.batch, len(reader)),), generator=generator)
            batch = {key: value[pick] for key, value in data.items()}
            if config.partner_masking:
                batch = _masked(batch, config.cameras, rng)
            total, action_loss = model.loss(batch)
            optimizer.zero_grad()
            total.backward()
            optimizer.step()
            losses.append(float(action_loss.detach()))
            if step % 10 == 0 or step == config.steps - 1:
                bar.update(task, completed=step + 1, loss=f"{np.mean(losses[-10:]):.4f}")
    manifest = [
        {"index": info.index, "path": str(info.path), "stage": info.stage, "sha256": file_sha256(info.path)}
        for info in reader.episodes
    ]
    config.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "kind": CHECKPOINT_KIND,
            "backbone": config.backbone,
            "model": config_record(model_config),
            "state_dict": model.state_dict(),
            "train": json.loads(json.dumps(asdict(config), default=str)),
            "robot": config.robot,
            "manifest": manifest,
            "created_ns": time.time_ns(),
        },
        config.out,
    )
    log.info("wrote %s (%d samples from %d episodes)", config.out, len(reader), len(manifest))
    return TrainResult(config.out, losses, len(reader))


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
    record = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(record, dict) or record.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path} is not an SAI policy checkpoint")
    model = build_model(record["backbone"], config_from_record(record["backbone"], record["model"]))
    model.load_state_dict(record["state_dict"])
    model.eval()
    return model, record
