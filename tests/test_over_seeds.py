"""`sai-console experiment --train-seeds`: the curriculum once per training seed, and the report that
compares the pipelines over the seeds."""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from policies.training import load_model
from server.experiment.config import ExperimentConfig
from server.experiment.over_seeds import run_over_seeds
from server.experiment.run import Experiment
from server.experiment.run_report import command_line
from server.experiment.seed_report import SeedRun, t_quantile_975, write_seed_report


def test_t_quantiles_match_the_published_table() -> None:
    table = {1: 12.706, 2: 4.303, 4: 2.776, 9: 2.262, 29: 2.045}
    for df, value in table.items():
        assert t_quantile_975(df) == pytest.approx(value, abs=5e-4)
    with pytest.raises(ValueError):
        t_quantile_975(0)


def record(success: dict[str, int], rollouts: int = 30) -> dict[str, object]:
    """A report.json as one seed's run writes it: success counts per pipeline, the other metrics alike."""
    return {
        "task": "painting",
        "pipelines": {
            key: {
                metric: {
                    "count": count * (5 if metric == "phase_sync" else 1),
                    "total": rollouts * (5 if metric == "phase_sync" else 1),
                }
                for metric in ("success", "phase_sync", "yield_wait")
            }
            for key, count in success.items()
        },
    }


def test_the_ordering_over_seeds_holds_beyond_the_intervals_only_when_every_seed_agrees(tmp_path: Path) -> None:
    """Paired differences per seed: SAI - PC and PC - Independent; beyond the intervals when both
    95% t-intervals over the seeds lie above zero. One seed against it is enough to say no."""
    seeds = {
        0: {"independent": 5, "partner": 12, "sai": 20},
        1: {"independent": 6, "partner": 14, "sai": 22},
        2: {"independent": 7, "partner": 15, "sai": 24},
    }
    runs = [SeedRun(seed, tmp_path / f"train-seed-{seed}", record(counts)) for seed, counts in seeds.items()]
    result = write_seed_report(tmp_path, "painting", runs, ["# test"])
    ordering = result["ordering"]["success"]  # type: ignore[index]
    assert ordering["holds_in_seeds"] == [0, 1, 2] and ordering["beyond_seed_intervals"]
    differences = [100 * (s["sai"] - s["partner"]) / 30 for s in seeds.values()]
    half = t_quantile_975(2) * statistics.stdev(differences) / math.sqrt(3)
    step = ordering["sai_minus_partner"]
    assert step["mean"] == pytest.approx(statistics.fmean(differences))
    assert step["t95"] == pytest.approx([step["mean"] - half, step["mean"] + half])
    sai = result["pipelines"]["sai"]["success"]  # type: ignore[index]
    assert sai["pooled"] == {"count": 66, "total": 90}
    assert sai["per_seed"]["1"] == {"count": 22, "total": 30}
    text = (tmp_path / "report.md").read_text()
    assert "73.3% (66/90)" in text and "| Success | 3 of 3 seeds |" in text
    assert "[seed 1](train-seed-1/report.md)" in text
    assert (tmp_path / "success.svg").read_text().count("<circle") == 9  # 3 pipelines x 3 seeds

    seeds[1]["sai"] = 10  # one training of SAI lands below its PC: no longer beyond the intervals
    runs = [SeedRun(seed, tmp_path / f"train-seed-{seed}", record(counts)) for seed, counts in seeds.items()]
    ordering = write_seed_report(tmp_path, "painting", runs, ["# test"])["ordering"]["success"]  # type: ignore[index]
    assert ordering["holds_in_seeds"] == [0, 2] and not ordering["beyond_seed_intervals"]

    del runs[2].record["pipelines"]["sai"]  # type: ignore[attr-defined]  # not evaluated (yet) in seed 2
    result = write_seed_report(tmp_path, "painting", runs, ["# test"])
    assert result["ordering"]["success"]["measured_seeds"] == [0, 1]  # type: ignore[index]
    assert result["pipelines"]["sai"]["success"]["pooled"] == {"count": 30, "total": 60}  # type: ignore[index]


def test_one_seed_run_and_a_run_over_seeds_never_share_a_folder(tmp_path: Path) -> None:
    Experiment(ExperimentConfig(out=tmp_path / "one", preset="tiny"))._save()
    with pytest.raises(ValueError, match="holds the run of one training seed"):
        run_over_seeds(ExperimentConfig(out=tmp_path / "one", preset="tiny", train_seeds=[0, 1]))
    (tmp_path / "many" / "train-seed-0").mkdir(parents=True)
    with pytest.raises(ValueError, match="over training seeds"):
        Experiment(ExperimentConfig(out=tmp_path / "many", preset="tiny"))
    with pytest.raises(ValueError, match="an Experiment is one training seed"):
        Experiment(ExperimentConfig(out=tmp_path / "many", preset="tiny", train_seeds=[0, 1]))
    with pytest.raises(ValueError, match="distinct"):
        ExperimentConfig(out=tmp_path, train_seeds=[1, 1])
    # A run's training seed is part of what it is: another seed in its folder is refused.
    with pytest.raises(ValueError, match="other train_seed"):
        Experiment(ExperimentConfig(out=tmp_path / "one", preset="tiny", train_seeds=[3]))
    state = json.loads((tmp_path / "one" / "experiment.json").read_text())
    del state["train_seed"]  # a run from before the option: it trained with seed 0
    (tmp_path / "one" / "experiment.json").write_text(json.dumps(state))
    Experiment(ExperimentConfig(out=tmp_path / "one", preset="tiny"))
    assert "--train-seeds 2 5" in command_line(ExperimentConfig(out=tmp_path, train_seeds=[2, 5]))


def test_seeds_trained_at_other_settings_are_refused_before_anything_runs(tmp_path: Path) -> None:
    """A seed's folder keeps the fine-tuning settings it was trained with (a run copied in from
    before the defaults changed); the seeds must agree, or the report would compare policies
    trained differently: refused, naming the options that make them agree."""
    seed_0 = ExperimentConfig(out=tmp_path, preset="tiny", train_seeds=[0, 1]).replicate(0)
    Experiment(replace(seed_0, finetune_lr=1e-4, intervention_ticks=0))._save()
    with pytest.raises(ValueError, match="give --intervention-ticks --finetune-lr to train every seed alike"):
        run_over_seeds(ExperimentConfig(out=tmp_path, preset="tiny", train_seeds=[0, 1]))
    assert not (tmp_path / "train-seed-1" / "experiment.json").exists(), "nothing ran"


def test_two_training_seeds_train_two_policies_on_the_same_demonstrations(tmp_path: Path) -> None:
    """The user's command, cut to pi_A(1): each seed's run collects Stage 1 on the same scenes (in
    lockstep: the same recorded episodes) and trains with its own seed; the report over the seeds
    is written beside them."""
    argv = ["--out", str(tmp_path), "--preset", "tiny", "--lockstep", "--train-seeds", "0", "1"]
    command = [sys.executable, "-m", "server.cli", "experiment", *argv, "--only", "train pi_A1"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    weights = []
    for seed in (0, 1):
        run = tmp_path / f"train-seed-{seed}"
        assert json.loads((run / "experiment.json").read_text())["train_seed"] == seed
        _, checkpoint = load_model(run / "checkpoints" / "pi_A1.pt")
        assert checkpoint["train"]["seed"] == seed
        weights.append(torch.load(run / "checkpoints" / "pi_A1.pt", weights_only=True)["state_dict"])
        # Its command resumes that seed's run alone (seed 0 is the default).
        assert ("--train-seeds 1" in (run / "report.md").read_text()) == (seed == 1)
    assert any(not torch.equal(weights[0][name], weights[1][name]) for name in weights[0])
    for k in range(2):  # the demonstration of each Stage-1 seed, in each seed's run
        first, second = (
            load_episode(
                sorted(list_episodes(tmp_path / f"train-seed-{seed}" / "dataset")[0], key=lambda i: i.index)[k].path
            )
            for seed in (0, 1)
        )
        np.testing.assert_array_equal(first.robots["A"].action, second.robots["A"].action)
    report = (tmp_path / "report.md").read_text()
    assert "Training seeds: 0, 1" in report and "--train-seeds 0 1" in report
    assert json.loads((tmp_path / "report.json").read_text())["train_seeds"] == [0, 1]
