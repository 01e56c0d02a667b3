"""`experiment --redo STEP`: forget finished steps so that the run does them again, after a fix to
the code they ran. A step is forgotten with every step built on it (step_graph.built_on: a re-collected Stage 3 makes
pi_A(3) and the SAI eval stale too); their episodes and checkpoints move to
OUT/superseded/TIME/ with the forgotten step records, so nothing recorded is lost."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from datastore.catalog import EpisodeInfo


@dataclass(frozen=True)
class Superseded:
    folder: Path
    steps: list[str]
    episodes: int
    checkpoints: int


def supersede(
    root: Path,
    steps: list[str],
    state: dict[str, Any],
    episodes: list[EpisodeInfo],
    belongs_to: Callable[[EpisodeInfo], str | None],
    checkpoint_of: Callable[[str], Path | None],
) -> Superseded:
    """Move the episodes and checkpoints of `steps` aside and drop their records from `state`
    (the caller saves it). `belongs_to` names the step that recorded an episode (None: no step's);
    `checkpoint_of` the file a step wrote (None: it wrote none)."""
    folder = root / "superseded" / time.strftime("%Y%m%d-%H%M%S")
    moved_episodes = moved_checkpoints = 0
    doomed = set(steps)
    for info in episodes:
        if belongs_to(info) in doomed:
            _move(info.path, folder / "episodes" / info.path.name)
            moved_episodes += 1
    for step in steps:
        checkpoint = checkpoint_of(step)
        if checkpoint is not None and checkpoint.exists():
            _move(checkpoint, folder / "checkpoints" / checkpoint.name)
            moved_checkpoints += 1
    forgotten = {step: state["steps"].pop(step) for step in steps if step in state["steps"]}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "steps.json").write_text(json.dumps(forgotten, indent=2) + "\n")
    return Superseded(folder, steps, moved_episodes, moved_checkpoints)


def _move(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(source, target)  # same file system: a rename, never a half-copied file
