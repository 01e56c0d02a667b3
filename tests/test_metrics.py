"""Review labels and the SAI metrics on a synthetic labelled set, against values worked out by hand."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import pytest

from datastore.labels import CheckpointLabel, EpisodeLabels, YieldLabel, load_labels, merge, save_labels
from datastore.recorder import EpisodeMeta, Recorder
from harness.processes import read_log, spawn_cli

POLICIES = {
    "A": {"policy": "pi-A", "checkpoint": "runs/a3.pt", "sha256": "", "backbone": "act"},
    "B": {"policy": "pi-B", "checkpoint": "runs/b2.pt", "sha256": "", "backbone": "act"},
}


T, F = True, False


def reached(*synced: bool) -> list[CheckpointLabel]:
    """Checkpoints 1..len(synced) reached, each synchronized or not."""
    return [CheckpointLabel(i + 1, f"c{i + 1}", True, s, float(i)) for i, s in enumerate(synced)]


def yields(*correct: bool) -> list[YieldLabel]:
    return [YieldLabel(i + 1, "A", 1.0 + i, 2.0 + i, c) for i, c in enumerate(correct)]


def record(recorder: Recorder, task: str, outcome: str, labels: EpisodeLabels, stage: str = "eval") -> Path:
    recorder.start_episode(EpisodeMeta(stage=stage, task=task, policies=POLICIES))
    path = recorder.stop_episode(outcome).path
    save_labels(path, labels)
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("metrics")
    recorder = Recorder(root)
    try:
        # SAI on painting (K = 5), method named from the deployed checkpoints.
        record(recorder, "painting", "success", EpisodeLabels(checkpoints=reached(T, T, T, F, T), yields=yields(T, F)))
        # Fails after two checkpoints: the three it never reached count as failed.
        record(recorder, "painting", "failure", EpisodeLabels(checkpoints=reached(T, T), yields=yields(T)))
        # Aborted when recorded; a reviewer labelled it a success.
        record(recorder, "painting", "aborted", EpisodeLabels(outcome="success", checkpoints=reached(T, T, T, T, T)))
        # Aborted, nobody labelled its outcome: not a trial, left out.
        record(recorder, "painting", "aborted", EpisodeLabels(checkpoints=reached(T)))
        # A baseline on the tablecloth (K = 3); the reviewer overrides the recorded success.
        baseline = EpisodeLabels(
            outcome="failure", method="Independent Imit.", checkpoints=reached(T, F), yields=yields(F)
        )
        record(recorder, "tablecloth", "success", baseline)
        # Not a rollout: a Stage 3 collection episode.
        record(recorder, "painting", "success", EpisodeLabels(checkpoints=reached(T)), stage="stage3")
    finally:
        recorder.close()
    return root


def run_metrics(*args: str, tmp_path: Path) -> tuple[int, str]:
    log_path = str(tmp_path / f"metrics-{time.monotonic_ns()}.log")
    process = spawn_cli(["metrics", *args], log_path, env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"})
    return process.wait(timeout=120), read_log(log_path)


def test_metrics_match_hand_computed_success_phase_sync_and_yield_wait(dataset: Path, tmp_path: Path) -> None:
    out_csv = tmp_path / "table.csv"
    rc, out = run_metrics(str(dataset), "--csv", str(out_csv), tmp_path=tmp_path)
    assert rc == 0, out
    with open(out_csv) as stream:
        rows = {(row["task"], row["method"]): row for row in csv.DictReader(stream)}
    assert set(rows) == {("painting", "a3.pt + b2.pt"), ("tablecloth", "Independent Imit.")}
    sai = rows[("painting", "a3.pt + b2.pt")]
    # Success 2 of 3; Phase Sync (4 + 2 + 5) of 3 x 5; Yield/Wait 2 of 3.
    assert (sai["rollouts"], sai["successes"], sai["success_pct"]) == ("3", "2", "66.7")
    assert (sai["synced_checkpoints"], sai["checkpoints"], sai["phase_sync_pct"]) == ("11", "15", "73.3")
    assert (sai["opportunities"], sai["yielded"], sai["yield_wait_pct"]) == ("3", "2", "66.7")
    base = rows[("tablecloth", "Independent Imit.")]
    assert (base["successes"], base["synced_checkpoints"], base["checkpoints"], base["yielded"]) == ("0", "1", "3", "0")
    assert "66.7% (2/3)" in out and "73.3% (11/15)" in out and "33.3% (1/3)" in out
    assert "left out 1 rollout that did not finish" in out
    rc, _ = run_metrics(str(dataset), "--no-auto", "--csv", str(tmp_path / "b.csv"), tmp_path=tmp_path)
    assert rc == 0 and (tmp_path / "b.csv").read_text() == out_csv.read_text(), "no recording to propose from"
    rc, out = run_metrics(str(tmp_path / "nothing"), tmp_path=tmp_path)
    assert rc != 0 and "sai-console: error" in out and "Traceback" not in out


def test_labels_live_beside_the_episode_and_a_person_overrides_a_proposal(tmp_path: Path) -> None:
    episode = tmp_path / "episode_000001.mcap"
    assert load_labels(episode) == EpisodeLabels(), "no labels yet"
    human = EpisodeLabels(outcome="failure", checkpoints=[CheckpointLabel(2, "lift", True, False, 3.0)])
    path = save_labels(episode, human)
    assert path.name == "episode_000001.labels.json" and load_labels(episode) == human
    proposed = EpisodeLabels(
        outcome="success",
        method="auto method",
        checkpoints=[CheckpointLabel(i, n, True, True, float(i), "auto") for i, n in [(1, "grasp"), (2, "lift")]],
        yields=yields(T),
    )
    merged = merge(proposed, human)
    assert merged.outcome == "failure" and merged.method == "auto method"
    assert [(c.index, c.synced, c.source) for c in merged.checkpoints] == [(1, True, "auto"), (2, False, "human")]
    assert merged.yields == proposed.yields
    with pytest.raises(ValueError, match="unknown outcome"):
        EpisodeLabels(outcome="great")
    with pytest.raises(ValueError, match="without being reached"):
        EpisodeLabels(checkpoints=[CheckpointLabel(1, "grasp", False, True)])
    path.write_text("{not json")
    with pytest.raises(ValueError, match="unreadable labels"):
        load_labels(episode)
