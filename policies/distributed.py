"""Data-parallel training under torchrun: every process trains the same model on its own batches
and DistributedDataParallel averages the gradients, so all hold the same weights after each
step. Without torchrun (WORLD_SIZE unset or 1) training is one plain process, as before.

Gloo, the CPU backend, is used: the trainer runs on CPU (and so does every test here).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class Workers:
    rank: int
    world: int

    @property
    def main(self) -> bool:
        """The process that reports progress and writes the checkpoint."""
        return self.rank == 0


def join() -> Workers:
    """This process's place among torchrun's workers (joining their group), or a lone worker."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Workers(0, 1)
    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return Workers(dist.get_rank(), dist.get_world_size())


def leave(workers: Workers) -> None:
    """Wait for every worker (the main one is writing the checkpoint), then leave the group."""
    if workers.world > 1 and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


class Objective(nn.Module):
    """A model's training loss as its forward, so DistributedDataParallel can wrap it."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.loss(batch)  # type: ignore[operator]


def objective(model: nn.Module, workers: Workers) -> nn.Module:
    """The loss to call each step: gradient-averaging across workers when there are several.
    Unused parameters are allowed (ACT's CVAE encoder when the CVAE is off)."""
    wrapped = Objective(model)
    if workers.world == 1:
        return wrapped
    return DistributedDataParallel(wrapped, find_unused_parameters=True)


def agree(flag: bool, workers: Workers) -> bool:
    """The main worker's `flag` on every worker (an early stop must end all of them at once)."""
    if workers.world == 1:
        return flag
    value = torch.tensor([1 if flag else 0])
    dist.broadcast(value, src=0)
    return bool(value.item())


def weights_digest(model: nn.Module) -> str:
    """A short hash of the parameters and buffers: equal on every worker after each step."""
    digest = hashlib.sha256()
    for name, value in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(value.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]
