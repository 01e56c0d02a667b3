"""`sai-console experiment`: the SAI curriculum end to end through the real simulator, console,
recorder, trainer and policy nodes, at the tiny preset; and the pieces of its report."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datastore.catalog import list_episodes
from harness.processes import recorded_events
from policies.training import load_model
from server.eval.execution_failures import execution_failures
from server.eval.proposals import method_of
from server.eval.variation import draw_variation
from server.experiment.config import ExperimentConfig
from server.experiment.report import ABLATED, ABLATIONS, PIPELINES, SCRIPTED, SOLO, ordering, wilson
from server.experiment.run import Experiment
from server.experiment.step_graph import built_on

TINY_TIMEOUT_S = 900
# One rollout per pipeline in the end-to-end run: its ten evals are most of its time (a failing
# rollout runs to the timeout), and more rollouts per eval have their own test (the fan-out's).
TINY_ROLLOUTS = 1
TINY_SEEDS = list(range(1000, 1000 + TINY_ROLLOUTS))


def test_wilson_intervals_match_the_published_formula() -> None:
    lo, hi = wilson(0, 2) or (0, 0)
    assert lo == 0.0 and hi == pytest.approx(65.76, abs=0.01)
    lo, hi = wilson(5, 10) or (0, 0)
    assert (lo, hi) == (pytest.approx(23.66, abs=0.01), pytest.approx(76.34, abs=0.01))
    lo, hi = wilson(30, 30) or (0, 0)
    assert lo == pytest.approx(88.65, abs=0.01) and hi == 100.0
    assert wilson(0, 0) is None


def test_the_ordering_line_says_whether_the_intervals_separate() -> None:
    from server.eval.metrics import MetricRow

    def row(successes: int, n: int) -> MetricRow:
        return MetricRow("painting", "m", rollouts=n, successes=successes)

    apart = {"independent": row(2, 30), "partner": row(15, 30), "sai": row(29, 30)}
    assert ordering(apart, "success").endswith("beyond the 95% intervals")
    close = {"independent": row(10, 30), "partner": row(12, 30), "sai": row(14, 30)}
    assert ordering(close, "success").endswith("intervals overlap")
    reversed_ = {"independent": row(14, 30), "partner": row(12, 30), "sai": row(10, 30)}
    assert ordering(reversed_, "success").startswith("the paper's ordering does not hold")
    assert ordering(apart, "yield_wait") == "not measured"


def test_variations_are_drawn_per_seed_and_robot_within_bounds() -> None:
    first = draw_variation(7, "A", speed_spread=0.15, max_delay_ticks=15)
    assert first == draw_variation(7, "A", speed_spread=0.15, max_delay_ticks=15), "the same for every pipeline"
    assert first != draw_variation(7, "B", speed_spread=0.15, max_delay_ticks=15)
    drawn = [draw_variation(seed, "A", 0.15, 15) for seed in range(200)]
    assert all(0.85 <= v.speed <= 1.15 and 0 <= v.delay_ticks <= 15 for v in drawn)
    assert len({v.delay_ticks for v in drawn}) == 16
    assert draw_variation(3, "A").speed == 1.0 and draw_variation(3, "A").delay_ticks == 0


def test_collection_and_evals_fanned_out_over_two_backends_record_what_one_records(tmp_path: Path) -> None:
    """--backends 2: two simulator stacks share each step's seeds and record into one dataset, in
    parallel; in lockstep every episode is the same, tick for tick, as one stack's. A step cut off
    with a seed missing in the middle (a share that was stopped) runs just that seed again."""
    from rich.console import Console

    from datastore.episode_arrays import EpisodeArrays, load_episode

    def run(out: Path, backends: int) -> dict[tuple[str, int], EpisodeArrays]:
        config = ExperimentConfig(
            out=out, preset="tiny", lockstep=True, backends=backends, rollouts=3, only=["stage1-A", "eval scripted"]
        )
        experiment = Experiment(config, out=Console(stderr=True, quiet=True))
        experiment.report = dict  # type: ignore[method-assign]  # the recordings are compared below
        experiment.run()
        infos, problems = list_episodes(out / "dataset")
        assert not problems
        return {(info.stage, int(info.meta["seed"])): load_episode(info.path) for info in infos}

    fanned, alone = run(tmp_path / "two", 2), run(tmp_path / "one", 1)
    assert (
        sorted(fanned)
        == sorted(alone)
        == [("eval", 1000), ("eval", 1001), ("eval", 1002), ("stage1", 0), ("stage1", 1)]
    )
    for key, episode in alone.items():
        assert set(fanned[key].robots) == set(episode.robots), key
        for robot, theirs in episode.robots.items():
            mine = fanned[key].robots[robot]
            assert len(mine.action) == len(theirs.action), key
            np.testing.assert_array_equal(mine.action, theirs.action)
        assert len(episode.robots["A"].action) > 100
    logs = {path.name for path in (tmp_path / "two" / "logs").iterdir()}
    assert {"eval-scripted-1-sim.log", "eval-scripted-2-sim.log", "stage1-A-1-console.log"} <= logs

    # Rollout 1001 moved aside as if its share had stopped before it: the eval runs it alone again.
    dataset = tmp_path / "two" / "dataset"
    (gone,) = [i.path for i in list_episodes(dataset)[0] if i.stage == "eval" and i.meta["seed"] == "1001"]
    gone.rename(tmp_path / gone.name)
    state = json.loads((tmp_path / "two" / "experiment.json").read_text())
    del state["steps"]["eval scripted"]
    (tmp_path / "two" / "experiment.json").write_text(json.dumps(state))
    again = run(tmp_path / "two", 2)
    assert sorted(seed for stage, seed in again if stage == "eval") == [1000, 1001, 1002]
    np.testing.assert_array_equal(again[("eval", 1001)].robots["A"].action, alone[("eval", 1001)].robots["A"].action)


def _episodes_by_stage(dataset: Path) -> dict[str, list]:
    infos, problems = list_episodes(dataset)
    assert not problems
    stages: dict[str, list] = {}
    for info in infos:
        stages.setdefault(info.stage, []).append(info)
    return stages


@pytest.mark.longest
def test_the_tiny_curriculum_runs_end_to_end_and_its_report_matches_the_metrics(tmp_path: Path) -> None:
    """Every stage through the console, all four models trained, all pipelines evaluated on the
    same seeds, and the report; the report's counts are `sai-console metrics`' counts, and a
    second run reuses everything."""
    out = tmp_path / "run"
    # In lockstep, as the committed runs are made (the real-time paths of each stage have their own
    # tests): deterministic, and about 2 minutes faster. On one simulator stack: a lockstep stack
    # keeps about one core busy, and the suite's other worker (pytest -n 2) needs the second for its
    # real-time tests (the fan-out over stacks and hosts has tests of its own).
    argv = [sys.executable, "-m", "server.cli", "experiment", "--out", str(out), "--preset", "tiny", "--ablations"]
    argv += ["--lockstep", "--rollouts", str(TINY_ROLLOUTS)]
    first = subprocess.run(argv, capture_output=True, text=True, timeout=TINY_TIMEOUT_S)
    assert first.returncode == 0, first.stderr[-4000:]
    record = json.loads((out / "report.json").read_text())
    assert set(record["pipelines"]) == {p.key for p in (*PIPELINES, SCRIPTED, *SOLO, *ABLATED)}
    assert all(row["success"]["total"] == TINY_ROLLOUTS for row in record["pipelines"].values())
    assert record["pipelines"]["scripted"]["success"]["count"] >= 1, "the scripted reference completes the task"
    for name in ("report.md", "metrics.csv", "success.svg", "phase_sync.svg", "yield_wait.svg"):
        assert (out / name).stat().st_size > 0
    for model in ("pi_A1", "pi_B1", "pi_B2", "pi_A3"):
        assert (out / "checkpoints" / f"{model}.pt").is_file()
    for model, off in ABLATIONS.items():
        record_model = load_model(out / "checkpoints" / f"{model}.pt")[1]["model"]
        assert all(record_model[key] is False for key in off), model

    # The ablation table counts each rollout's execution failures as judged from its env states,
    # for each ablation alone and with pi_B(2), beside pi_A(1) alone and with pi_B(2); Table 1
    # keeps to the three pipelines and the scripted pair.
    report = (out / "report.md").read_text()
    table = report.split("## Policy ablations (the paper's Table 2)")[1].split("##")[0]
    table1 = report.split("## Table 1")[1].split("##")[0]
    assert not any(p.method in table1 for p in ABLATED)
    assert {p.partner_for for p in ABLATED} == {"B", ""}
    for pipeline in (SOLO[0], PIPELINES[1], *ABLATED):
        judged = [
            execution_failures(i.path, "painting")
            for i in list_episodes(out / "dataset")[0]
            if i.stage == "eval" and method_of(i) == pipeline.method
        ]
        assert len(judged) == TINY_ROLLOUTS
        released = sum("A" in f.premature_release for f in judged), sum("A" in f.held_lifted for f in judged)
        lowered = sum(f.premature_lowering for f in judged), sum(f.lifted for f in judged)
        row = next(line for line in table.splitlines() if line.startswith(f"| {pipeline.title} | {pipeline.method} |"))
        for part, whole in (released, lowered):
            assert f"({part}/{whole})" in row, (row, released, lowered)

    # The report's counts are what `sai-console metrics` computes from the recorded rollouts.
    metrics_csv = tmp_path / "metrics.csv"
    metrics = subprocess.run(
        [sys.executable, "-m", "server.cli", "metrics", str(out / "dataset"), "--csv", str(metrics_csv)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert metrics.returncode == 0, metrics.stderr[-2000:]
    with open(metrics_csv) as stream:
        computed = {row["method"]: row for row in csv.DictReader(stream)}
    for row in record["pipelines"].values():
        mine = computed[row["method"]]
        assert (row["success"]["count"], row["success"]["total"]) == (int(mine["successes"]), int(mine["rollouts"]))
        assert (row["phase_sync"]["count"], row["phase_sync"]["total"]) == (
            int(mine["synced_checkpoints"]),
            int(mine["checkpoints"]),
        )
        assert (row["yield_wait"]["count"], row["yield_wait"]["total"]) == (
            int(mine["yielded"]),
            int(mine["opportunities"]),
        )

    # Each stage's episodes say who did what, with which policies and variation.
    stages = _episodes_by_stage(out / "dataset")
    stage1 = stages["stage1"]
    assert sorted(i.teleoperated for i in stage1) == ["A", "A", "B", "B"]
    assert {i.operator for i in stage1} == {"demonstrator-A", "demonstrator-B"}
    styles = [json.loads(i.meta["notes"])["style"] for i in stage1]
    assert len({json.dumps(s, sort_keys=True) for s in styles}) == 4, "no two demonstrations alike"
    assert all(not i.policies for i in stage1)
    for info in stages["stage2"]:
        assert (info.teleoperated, info.operator) == ("B", "demonstrator-B")
        assert Path(info.policies["A"]["checkpoint"]).name == "pi_A1.pt"
        assert set(json.loads(info.meta["variation"])) == {"A"}
    for info in stages["stage3"]:
        assert {r: Path(p["checkpoint"]).name for r, p in info.policies.items()} == {"A": "pi_A1.pt", "B": "pi_B2.pt"}
        pause = json.loads(info.meta["notes"])["pause"]
        assert (pause["robot"], pause["at"]) == ("B", "enter_path"), "the first pause is the eval's"
        assert (pause["known"], pause["reaction_s"]) == (True, 0.0), "told of the pause, stepping in at once"
        assert pause["while_moving"] is False, "paused on the checkpoint's tick"
        assert set(json.loads(info.meta["variation"])) == {"A", "B"}
        # The stop notes list the corrector's corrections: one dims choice recorded for each (at
        # its takeover, or when a correction under way takes more dims on).
        closing = info.end["notes"].split("; corrections: ")[1]
        corrections = [] if closing == "none" else closing.split(", ")
        chosen = [e for e in recorded_events(info.path) if e["kind"] == "correction_selected"]
        assert len(corrections) == len(chosen), (closing, chosen)
    seeds: dict[str, list[int]] = {}
    variations: dict[int, set[str]] = {}
    for info in stages["eval"]:
        method = " + ".join(Path(p["checkpoint"]).name or p["policy"] for _, p in sorted(info.policies.items()))
        seeds.setdefault(method, []).append(int(info.meta["seed"]))
        if len(info.policies) == 2:
            variations.setdefault(int(info.meta["seed"]), set()).add(info.meta["variation"])
        else:  # a Stage-1 policy alone: the compliant partner in the other robot's place
            assert {info.channels.get(f"/robot/{r}/state", 0) > 0 for r in "AB"} == {True, False}
    assert len(seeds) == 10 and all(sorted(s) == TINY_SEEDS for s in seeds.values()), seeds
    assert all(len(v) == 1 for v in variations.values()), "every pipeline met the same variation per seed"

    # Run again: every step is reused, nothing is collected, trained or evaluated twice.
    steps_before = json.loads((out / "experiment.json").read_text())["steps"]
    files = sorted(p.name for p in (out / "dataset").rglob("*.mcap"))
    again = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-4000:]
    assert again.stderr.count("done before, reused") == 20
    assert sorted(p.name for p in (out / "dataset").rglob("*.mcap")) == files
    assert json.loads((out / "report.json").read_text()) == record

    # Redo Stage 3: it and what was built on it are forgotten and their files moved aside, nothing
    # else; the report says so, with the code each step ran.
    redo = Experiment(
        ExperimentConfig(out=out, preset="tiny", ablations=True, lockstep=True, rollouts=TINY_ROLLOUTS, redo=["stage3"])
    )
    redo._redo(["stage3"], built_on(["stage3"], {name: needs for name, needs, _ in redo.plan(True)}))
    stale = {"stage3", "train pi_A3", "eval sai"}
    left = json.loads((out / "experiment.json").read_text())["steps"]
    assert set(left) == set(steps_before) - stale and all(left[step] == steps_before[step] for step in left)
    kept = _episodes_by_stage(out / "dataset")
    assert "stage3" not in kept and not any(method_of(i) == "pi_A3.pt + pi_B2.pt" for i in kept["eval"])
    assert not (out / "checkpoints" / "pi_A3.pt").exists()
    (superseded,) = (out / "superseded").iterdir()
    moved = [info.stage for info in list_episodes(superseded)[0]]
    assert sorted(moved) == ["eval"] * TINY_ROLLOUTS + ["stage3"], moved
    assert (superseded / "checkpoints" / "pi_A3.pt").is_file()
    assert set(json.loads((superseded / "steps.json").read_text())) == stale
    header = redo.report() and (out / "report.md").read_text().split("## ")[0]
    assert "- Redone: stage3, train pi_A3, eval sai (asked: stage3)" in header, header
    assert "- Code: " in header and "not recorded" not in header


def test_nodes_started_together_are_all_stopped_when_one_does_not_start(tmp_path: Path) -> None:
    """A stack's policy nodes start in parallel; one that exits before it is ready stops the
    others too, and the error names it with its log."""
    from server.experiment.processes import ProcessError, ProcessRig, free_port, policy_argv

    rig = ProcessRig(tmp_path / "logs")
    good = policy_argv(["--bus.listen", f"tcp/127.0.0.1:{free_port()}"], "A", "good", scripted="painting")
    bad = policy_argv(["--bus.listen", f"tcp/127.0.0.1:{free_port()}"], "B", "bad", tmp_path / "missing.pt")
    with pytest.raises(ProcessError, match=r"(?s)policy-bad did not start .*missing\.pt"):
        rig.spawn_all([("policy-good", good, "policy: "), ("policy-bad", bad, "policy: ")])
    assert rig.children == [], "the node that was starting fine is stopped too"
    assert "--threads 1" in (tmp_path / "logs" / "policy-good.log").read_text(), "experiment nodes: one torch thread"

    (child,) = rig.spawn_all([("policy-good", good, "policy: ")])
    assert child.process.poll() is None
    rig.close()
    assert child.process.poll() is not None


def test_a_killed_experiment_leaves_no_child_running(tmp_path: Path) -> None:
    """The experiment's simulator, console and policy nodes get SIGTERM from the kernel when the
    experiment dies, even by SIGKILL (a session limit, an OOM kill)."""
    import os
    import time

    script = (
        "import os, signal, sys\n"
        "from pathlib import Path\n"
        "from server.experiment.processes import ProcessRig, SimArgs\n"
        "rig = ProcessRig(Path(sys.argv[1]))\n"
        "child, _ = rig.spawn_on_port('sim', SimArgs('painting'), 'sim: task')\n"
        "print(child.process.pid, flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    parent = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert parent.returncode == -9, parent.stderr[-2000:]
    child = int(parent.stdout.split()[0])
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            return
        if state == "Z":  # exited; nobody has reaped it yet
            return
        time.sleep(0.1)
    os.kill(child, 9)
    raise AssertionError("the simulator outlived the experiment that started it")


def test_a_stopped_experiment_says_it_resumes_without_a_traceback(tmp_path: Path) -> None:
    """SIGTERM (a session's end, `kill`) or Ctrl-C mid-stage: exit 130 with one line, no trace."""
    import signal

    argv = [sys.executable, "-m", "server.cli", "experiment", "--out", str(tmp_path / "run"), "--preset", "tiny"]
    process = subprocess.Popen([*argv, "--lockstep"], stderr=subprocess.PIPE, text=True)
    try:
        assert process.stderr is not None
        seen = ""
        while "stage1-A: console at" not in seen:
            line = process.stderr.readline()
            assert line, f"the experiment ended before its first stage: {seen[-2000:]}"
            seen += line
        process.send_signal(signal.SIGTERM)
        rest = process.stderr.read()
        assert process.wait(timeout=60) == 130
    finally:
        process.kill()
    assert "sai-console experiment: stopped (the same command resumes from here)" in rest
    assert "Traceback" not in rest, rest[-3000:]


def test_an_eval_names_at_least_one_policy() -> None:
    from server.eval.config import EvalConfig

    with pytest.raises(ValueError, match="name a policy node"):
        EvalConfig(policy_a="", policy_b="")
    assert EvalConfig(policy_a="pi-A1", policy_b="").policy_b == ""


def test_the_training_seed_and_the_fine_tuning_rate_reach_the_trainer(tmp_path: Path, monkeypatch) -> None:
    """pi_A(3) fine-tunes at --finetune-lr (and without the lead-in, with approved ticks, when asked), every other
    policy at the trainer's default; all of them with the run's training seed."""
    import policies.training
    from policies.train_config import TrainConfig

    seen: dict[str, TrainConfig] = {}

    class Seen(Exception):
        pass

    def capture(config: TrainConfig) -> None:
        seen[config.out.stem] = config
        raise Seen

    monkeypatch.setattr(policies.training, "train", capture)
    config = ExperimentConfig(
        out=tmp_path, preset="tiny", train_seeds=[7], finetune_lr=2e-5, lead_in=False, approved_weight=0.5
    )
    experiment = Experiment(config)
    for model in ("pi_A1", "pi_A3"):
        with pytest.raises(Seen):
            experiment._train(model, 10)
    assert seen["pi_A1"].lr == TrainConfig.lr and seen["pi_A3"].lr == 2e-5
    assert seen["pi_A1"].seed == seen["pi_A3"].seed == 7
    assert seen["pi_A3"].init == tmp_path / "checkpoints" / "pi_A1.pt"
    assert seen["pi_A3"].lead_in is False
    assert seen["pi_A3"].approved_weight == 0.5
