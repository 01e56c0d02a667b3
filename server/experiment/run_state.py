"""An experiment folder's experiment.json: what each finished step recorded, and what the folder
was made with. Resuming checks the options against it, keeps the training settings a finished
run was trained with unless asked otherwise (and notes the ones asked to change), and lets the
rollouts and episode counts grow, never shrink."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from .config import PRESETS, ExperimentConfig, Preset
from .curriculum import GROWABLE, RETRAINED

STATE_FILE = "experiment.json"


@dataclass
class LoadedState:
    state: dict[str, Any]
    settings: Preset  # the preset, with the settings the folder keeps
    changed: dict[str, float] = field(default_factory=dict)  # RETRAINED field -> the value its steps had
    grown: dict[str, int] = field(default_factory=dict)  # GROWABLE field -> the episodes its stages had


def load_state(root: Path, config: ExperimentConfig, settings: Preset, train_seed: int) -> LoadedState:
    """The folder's state for this run (a new one if the folder has none); ValueError if the
    folder holds another experiment or fewer rollouts or episodes are asked for."""
    changed: dict[str, float] = {}
    grown: dict[str, int] = {}
    path = root / STATE_FILE
    record = {
        "task": config.task,
        "backbone": config.backbone,
        "preset": asdict(settings),
        "variation": asdict(config.variation),
        "lockstep": config.lockstep,
        "cameras": list(config.cameras),
        "train_seed": train_seed,
    }
    if not path.exists():
        return LoadedState({**record, "steps": {}}, settings, changed, grown)
    state = json.loads(path.read_text())
    state.setdefault("lockstep", False)  # written before lockstep existed
    state.setdefault("cameras", [])  # before cameras: state only
    state.setdefault("train_seed", 0)  # before it could be set: TrainConfig's default
    state.get("preset", {}).setdefault("patience", 0)  # before early stopping: every step trained
    state.get("preset", {}).setdefault("intervention_weight", 5.0)  # before it could be set: the default
    state.get("preset", {}).setdefault("intervention_ticks", 0)  # before it could be set: per tick
    state.get("preset", {}).setdefault("finetune_lr", 1e-4)  # before it could be set: the trainer's
    state.get("preset", {}).setdefault("lead_in", True)  # before it could be set: always
    state.get("preset", {}).setdefault("stage3_pause_known", True)  # likewise
    state.get("preset", {}).setdefault("stage3_reaction_s", 0.0)  # likewise: at the pause's first tick
    state.get("preset", {}).setdefault("stage3_pause_while_moving", False)  # likewise: at the checkpoint
    state.get("preset", {}).setdefault("approved_weight", 0.0)  # likewise: no policy tick a label
    for name in RETRAINED:
        had, now = state.get("preset", {})[name], getattr(settings, name)
        if getattr(config, name) is None:
            # Not asked for: the folder keeps what it was trained with, whatever the preset's
            # default is today, so resuming an older run never retrains it behind one's back.
            settings = replace(settings, **{name: had})
            record["preset"][name] = had
        elif now != had:
            changed[name] = had
            state["preset"][name] = now
    # More rollouts extend the evals of a finished run, more episodes a collection stage (and
    # what was built on it is done again, run()); fewer would not undo the recorded ones.
    for name in ("rollouts", *GROWABLE):
        had, now = state.get("preset", {}).get(name, getattr(settings, name)), getattr(settings, name)
        if now < had:
            what = "rollouts per pipeline" if name == "rollouts" else name.replace("_", " ")
            raise ValueError(f"{root} holds {had} {what}; --{name.replace('_', '-')} may grow, not shrink")
        if now > had and name in GROWABLE:
            grown[name] = had
        state.get("preset", {})[name] = now
    mismatched = [key for key, value in record.items() if json.loads(json.dumps(value)) != state.get(key)]
    if mismatched:
        raise ValueError(
            f"{root} holds an experiment with other {', '.join(mismatched)}: {state.get(mismatched[0])};"
            " give another --out or the same options"
        )
    return LoadedState(state, settings, changed, grown)


def save_state(root: Path, state: dict[str, Any]) -> None:
    """Written whole, then moved into place: a kill never leaves half a file."""
    path = root / STATE_FILE
    partial = path.with_suffix(".partial")
    partial.write_text(json.dumps(state, indent=2) + "\n")
    os.replace(partial, path)


def resuming_config(config: ExperimentConfig, settings: Preset) -> ExperimentConfig:
    """This run's options with the training settings it keeps from its folder (RETRAINED, not
    given this time) written out where they are not the preset's default: its command line then
    makes the same run in a new folder too."""
    default = PRESETS[config.preset]
    kept = {
        name: getattr(settings, name)
        for name in RETRAINED
        if getattr(config, name) is None and getattr(settings, name) != getattr(default, name)
    }
    return replace(config, **kept)
