"""`sai-console experiment --train-seeds A B ...`: the whole curriculum once per training seed, each
in OUT/train-seed-K (a run of its own: resumed, grown and redone like any other, on the same
scenes), then the report over the seeds in OUT (seed_report.py)."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

from rich.console import Console

from .config import ExperimentConfig
from .curriculum import RETRAINED
from .run import Experiment, shown
from .run_report import command_line, machine
from .run_state import STATE_FILE
from .seed_report import SeedRun, write_seed_report


def seed_folders(out: Path) -> list[Path]:
    return sorted(out.glob("train-seed-*"))


def run_over_seeds(config: ExperimentConfig, out: Console | None = None) -> dict[str, object]:
    console = out or Console(stderr=True)
    if (config.out / STATE_FILE).exists():
        raise ValueError(
            f"{config.out} holds the run of one training seed; give another --out (a finished run may be "
            f"moved to OUT/train-seed-K and is then reused as that seed's)"
        )
    experiments = [Experiment(config.replicate(seed), console) for seed in config.train_seeds]
    # A seed's folder keeps the training settings it has (RETRAINED, when not given): the seeds must
    # still agree, or the report would compare policies trained differently.
    settings = experiments[0].settings
    for experiment in experiments[1:]:
        differ = [name for name in RETRAINED if getattr(experiment.settings, name) != getattr(settings, name)]
        if differ:
            had = ", ".join(f"{name} {shown(getattr(settings, name))}" for name in differ)
            now = ", ".join(f"{name} {shown(getattr(experiment.settings, name))}" for name in differ)
            raise ValueError(
                f"{experiments[0].root} has {had} but {experiment.root} has {now}: give "
                + " ".join(f"--{name.replace('_', '-')}" for name in differ)
                + " to train every seed alike"
            )
    runs: list[SeedRun] = []
    wall_s = 0.0
    for k, (seed, experiment) in enumerate(zip(config.train_seeds, experiments, strict=True)):
        console.rule(f"training seed {seed} ({k + 1} of {len(config.train_seeds)})")
        record = experiment.run()
        runs.append(SeedRun(seed, experiment.root, record))
        wall_s += float(experiment.state.get("wall_s", 0.0))
    kept = experiments[0].resuming_config()
    command = command_line(replace(config, **{name: getattr(kept, name) for name in RETRAINED}))
    header = [
        f"# SAI curriculum over {len(runs)} training seeds: {config.task}, {config.backbone}, preset {config.preset}",
        "",
        f"- Command: `{command}`",
        f"- Machine: {machine()}",
        f"- Wall time: {wall_s / 60:.1f} min, the seeds' runs together",
        f"- Training seeds: {', '.join(str(run.seed) for run in runs)}; every other setting alike: "
        f"the same collection scenes, eval seeds {config.eval_seed}..{config.eval_seed + settings.rollouts - 1}, "
        f"variations and pauses",
        f"- Settings: {json.dumps(asdict(settings))}",
    ]
    record = write_seed_report(config.out, config.task, runs, header)
    console.print(f"experiment: wrote {config.out / 'report.md'}")
    for key, summary in record["pipelines"].items():  # type: ignore[union-attr]
        success = summary["success"]
        per_seed = " ".join(f"{c['count']}/{c['total']}" for c in success["per_seed"].values())
        print(f"experiment: {key}: success per seed {per_seed}", flush=True)
    return record
