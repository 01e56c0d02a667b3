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
from server.experiment.config import ExperimentConfig, Variation
from server.experiment.report import ABLATED, ABLATIONS, PIPELINES, SCRIPTED, SOLO, ordering, wilson
from server.experiment.run import Experiment, command_line
from server.experiment.step_graph import StepError, built_on, needed_for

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


def test_a_run_folder_refuses_other_options_and_the_command_line_repeats_the_run(tmp_path: Path) -> None:
    Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))._save()
    with pytest.raises(ValueError, match="other preset"):
        Experiment(ExperimentConfig(out=tmp_path, preset="tiny", train_steps=5))  # episodes may grow: not these
    with pytest.raises(ValueError, match="other variation"):
        Experiment(ExperimentConfig(out=tmp_path, preset="tiny", variation=Variation(noise_std=0.01)))
    with pytest.raises(ValueError, match="other preset"):
        Experiment(ExperimentConfig(out=tmp_path, preset="tiny", patience=2))
    # A run begun before early stopping (its preset has no patience: every step trained) resumes.
    state = json.loads((tmp_path / "experiment.json").read_text())
    del state["preset"]["patience"]
    (tmp_path / "experiment.json").write_text(json.dumps(state))
    Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))
    config = ExperimentConfig(out=tmp_path, task="tablecloth", preset="tiny", rollouts=3, pause=["grasp:A:0.5"])
    line = command_line(config)
    assert line.startswith(f"sai-console experiment --out {tmp_path} ")
    import tyro

    from server.cli import COMMANDS

    again = tyro.cli(COMMANDS["experiment"][0], args=line.split()[2:])
    assert again == config
    with pytest.raises(ValueError, match="checkpoints grasp, spread, place"):
        ExperimentConfig(out=tmp_path, task="tablecloth", pause=["lift:B:1.0"])


def test_stage3_pauses_b_after_each_checkpoint_in_turn_from_the_one_the_eval_tests(tmp_path: Path) -> None:
    painting = ExperimentConfig(out=tmp_path)
    assert painting.stage3_pause_checkpoints() == ["enter_path", "transport", "grasp", "lift"]
    assert ExperimentConfig(out=tmp_path, task="tablecloth").stage3_pause_checkpoints() == ["grasp", "spread"]
    # Only a pause of B counts (Stage 3 pauses B); with none, from the first checkpoint.
    moved = ExperimentConfig(out=tmp_path, pause=["lift:A:1.0", "transport:B:0.5"])
    assert moved.stage3_pause_checkpoints() == ["transport", "grasp", "lift", "enter_path"]
    assert ExperimentConfig(out=tmp_path, pause=["lift:A:1.0"]).stage3_pause_checkpoints()[0] == "grasp"


def test_with_cameras_the_demonstrations_hold_their_frames_and_the_policy_learns_from_them(tmp_path: Path) -> None:
    """--cameras top: the simulator of each step renders, the recorded Stage-1 episode holds the
    top camera's frames, the trained pi_A1 takes them as input (its policy node subscribes to the
    cameras its checkpoint names), and the report says so; a folder made without cameras refuses."""
    config = ExperimentConfig(out=tmp_path / "run", preset="tiny", cameras=["top"], lockstep=True)
    experiment = Experiment(config)
    experiment._collect_stage1("A", 1)
    (info,) = list_episodes(tmp_path / "run" / "dataset")[0]
    assert info.channels.get("/robot/env/camera/top", 0) > 20, info.channels
    experiment._train("pi_A1", 5)
    _, record = load_model(tmp_path / "run" / "checkpoints" / "pi_A1.pt")
    assert tuple(record["model"]["cameras"]) == ("top",)
    assert "- Observation: state and cameras top" in experiment._header()
    experiment._save()
    with pytest.raises(ValueError, match="other cameras"):
        Experiment(ExperimentConfig(out=tmp_path / "run", preset="tiny", lockstep=True))
    with pytest.raises(ValueError, match="cameras must be distinct names from top, left_wrist, right_wrist"):
        ExperimentConfig(out=tmp_path, cameras=["front"])


def test_more_rollouts_extend_the_finished_evals_and_fewer_are_refused(tmp_path: Path) -> None:
    """A finished eval of 2 rollouts is done for 2 and opens again for 5; the other steps stay."""
    first = Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))
    first._step("train pi_A1", lambda: {"samples": 1})
    first._step("eval solo-A", lambda: {"rollouts": 2})
    ran: list[str] = []
    more = Experiment(ExperimentConfig(out=tmp_path, preset="tiny", rollouts=5))
    for name in ("train pi_A1", "eval solo-A"):
        more._step(name, lambda n=name: ran.append(n) or {"rollouts": 5})
    assert ran == ["eval solo-A"]
    assert json.loads((tmp_path / "experiment.json").read_text())["preset"]["rollouts"] == 5
    with pytest.raises(ValueError, match="holds 5 rollouts per pipeline; --rollouts may grow, not shrink"):
        Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))


def test_more_episodes_extend_a_finished_stage_and_redo_what_was_built_on_it(tmp_path: Path) -> None:
    """--stage3-episodes 3 on a run that collected 1: Stage 3 goes on from its episode, pi_A(3) and
    the SAI eval are done again (the old checkpoint moved aside, recorded as redone), nothing else;
    resuming then grows nothing, and fewer episodes are refused. Another --intervention-weight
    redoes pi_A(3) and the SAI eval."""
    first = Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))
    first._step = lambda name, _: first.state["steps"].setdefault(  # type: ignore[method-assign]
        name, {"done": True, "code": "abc1234", "seconds": 60.0}
    )
    first.report = dict  # type: ignore[method-assign]  # nothing was recorded to report on
    first.run()
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "pi_A3.pt").write_bytes(b"the first pi_A3")

    def resumed(
        stage3_episodes: int | None = None,
        intervention_weight: float | None = None,
        intervention_ticks: int | None = None,
        finetune_lr: float | None = None,
        lead_in: bool | None = None,
        stage3_pause_known: bool | None = None,
        stage3_reaction_s: float | None = None,
        stage3_pause_while_moving: bool | None = None,
        approved_weight: float | None = None,
    ) -> list[str]:
        ran: list[str] = []
        config = ExperimentConfig(
            out=tmp_path,
            preset="tiny",
            stage3_episodes=stage3_episodes,
            intervention_weight=intervention_weight,
            intervention_ticks=intervention_ticks,
            finetune_lr=finetune_lr,
            lead_in=lead_in,
            stage3_pause_known=stage3_pause_known,
            stage3_reaction_s=stage3_reaction_s,
            stage3_pause_while_moving=stage3_pause_while_moving,
            approved_weight=approved_weight,
        )
        more = Experiment(config)
        real_step = more._step
        more._step = lambda name, action: real_step(name, lambda: ran.append(name) or {})  # type: ignore[method-assign]
        more.report = dict  # type: ignore[method-assign]
        more.run()
        return ran

    assert resumed(stage3_episodes=3) == ["stage3", "train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["preset"]["stage3_episodes"] == 3
    grown = state["steps"]["stage3"]  # the report's Code line and minutes cover both parts
    assert grown["done"] and grown["code"].startswith("abc1234, then ") and grown["seconds"] >= 60.0
    (redone,) = state["redone"]
    assert redone["asked"] == ["stage3_episodes 1 -> 3"]
    assert redone["steps"] == ["train pi_A3", "eval sai"]
    assert (tmp_path / redone["superseded"] / "checkpoints" / "pi_A3.pt").read_bytes() == b"the first pi_A3"
    assert resumed(stage3_episodes=3) == []
    with pytest.raises(ValueError, match="holds 3 stage3 episodes; --stage3-episodes may grow, not shrink"):
        Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))

    # Another intervention weight trains pi_A(3) again, and evaluates SAI again, nothing else.
    assert resumed(stage3_episodes=3, intervention_weight=1.0) == ["train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["preset"]["intervention_weight"] == 1.0
    assert state["redone"][-1]["asked"] == ["intervention_weight 5 -> 1"]
    assert state["redone"][-1]["steps"] == ["train pi_A3", "eval sai"]
    assert resumed(stage3_episodes=3, intervention_weight=1.0) == []
    # So does another sharing of the weight per intervention.
    assert resumed(3, 1.0, intervention_ticks=25) == ["train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["preset"]["intervention_ticks"] == 25
    assert state["redone"][-1]["asked"] == ["intervention_ticks 50 -> 25"]
    assert resumed(3, 1.0, intervention_ticks=25) == []
    with pytest.raises(ValueError, match="intervention_ticks must be 0"):
        ExperimentConfig(out=tmp_path, intervention_ticks=-1)
    # So does another learning rate of the fine-tuning.
    assert resumed(3, 1.0, 25, finetune_lr=2e-5) == ["train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["redone"][-1]["asked"] == ["finetune_lr 1e-05 -> 2e-05"]
    assert resumed(3, 1.0, 25, finetune_lr=2e-5) == []
    with pytest.raises(ValueError, match="finetune_lr must be in"):
        ExperimentConfig(out=tmp_path, finetune_lr=float("nan"))
    # So does Stage 3 without the lead-in.
    assert resumed(3, 1.0, 25, 2e-5, lead_in=False) == ["train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["redone"][-1]["asked"] == ["lead_in True -> False"] and state["preset"]["lead_in"] is False
    assert resumed(3, 1.0, 25, 2e-5, lead_in=False) == []
    # A corrector not told of B's pause collects Stage 3 again, and what was built on it.
    assert resumed(3, 1.0, 25, 2e-5, False, stage3_pause_known=False) == ["stage3", "train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["redone"][-1]["asked"] == ["stage3_pause_known True -> False"]
    assert resumed(3, 1.0, 25, 2e-5, False, stage3_pause_known=False) == []
    # So does a corrector that reacts to a told pause later.
    assert resumed(3, 1.0, 25, 2e-5, False, False, stage3_reaction_s=0.3) == ["stage3", "train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["redone"][-1]["asked"] == ["stage3_reaction_s 0 -> 0.3"]
    assert resumed(3, 1.0, 25, 2e-5, False, False, 0.3) == []
    with pytest.raises(ValueError, match="stage3_reaction_s must be in"):
        ExperimentConfig(out=tmp_path, stage3_reaction_s=1.0)
    # So do pauses that wait for A to be under way.
    assert resumed(3, 1.0, 25, 2e-5, False, False, 0.3, True) == ["stage3", "train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["redone"][-1]["asked"] == ["stage3_pause_while_moving False -> True"]
    assert resumed(3, 1.0, 25, 2e-5, False, False, 0.3, True) == []
    # Approved policy ticks train pi_A(3) again, and evaluate SAI again, nothing else.
    assert resumed(3, 1.0, 25, 2e-5, False, False, 0.3, True, 0.5) == ["train pi_A3", "eval sai"]
    state = json.loads((tmp_path / "experiment.json").read_text())
    assert state["redone"][-1]["asked"] == ["approved_weight 0 -> 0.5"]
    assert resumed(3, 1.0, 25, 2e-5, False, False, 0.3, True, 0.5) == []
    with pytest.raises(ValueError, match="approved_weight must be 0"):
        ExperimentConfig(out=tmp_path, approved_weight=-1.0)
    # Not given again, the folder keeps what it was trained with (the preset's defaults are not
    # asked for), and the command its report gives makes the same run in a new folder.
    assert resumed(3) == []
    kept = Experiment(ExperimentConfig(out=tmp_path, preset="tiny", stage3_episodes=3))
    settings = kept.settings
    assert (settings.intervention_weight, settings.intervention_ticks, settings.finetune_lr, settings.lead_in) == (
        1.0,
        25,
        2e-5,
        False,
    )
    assert (settings.stage3_pause_known, settings.stage3_reaction_s, settings.stage3_pause_while_moving) == (
        False,
        0.3,
        True,
    )
    assert settings.approved_weight == 0.5
    line = command_line(kept.resuming_config())
    expected = "--intervention-weight 1.0 --intervention-ticks 25 --finetune-lr 2e-05 --lead-in False"
    stage3 = " --stage3-pause-known False --stage3-reaction-s 0.3 --stage3-pause-while-moving True"
    assert expected + stage3 + " --approved-weight 0.5" in line
    import tyro

    again = tyro.cli(ExperimentConfig, args=line.split()[2:])
    assert again.settings() == kept.settings


def test_a_run_from_before_the_defaults_changed_resumes_as_it_was_trained(tmp_path: Path) -> None:
    """A folder trained at the earlier defaults (1e-4, every corrected tick weighed alike) is not
    retrained on resume; its report's command says so, and asking for the new values retrains."""
    Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))._save()
    state = json.loads((tmp_path / "experiment.json").read_text())
    del state["preset"]["finetune_lr"], state["preset"]["intervention_ticks"]  # written before they existed
    del state["preset"]["lead_in"], state["preset"]["stage3_pause_known"], state["preset"]["stage3_reaction_s"]
    del state["preset"]["stage3_pause_while_moving"], state["preset"]["approved_weight"]
    (tmp_path / "experiment.json").write_text(json.dumps(state))
    old = Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))
    assert (old.settings.finetune_lr, old.settings.intervention_ticks) == (1e-4, 0) and not old._changed
    assert old.settings.lead_in is True  # trained with the lead-in, as every run before it
    assert (old.settings.stage3_pause_known, old.settings.stage3_reaction_s) == (True, 0.0)
    assert old.settings.stage3_pause_while_moving is False  # paused at the checkpoint, as every run before
    assert old.settings.approved_weight == 0.0  # no policy tick a label, likewise
    assert "--intervention-ticks 0 --finetune-lr 0.0001" in command_line(old.resuming_config())
    asked = Experiment(ExperimentConfig(out=tmp_path, preset="tiny", finetune_lr=1e-5, intervention_ticks=50))
    assert asked._changed == {"finetune_lr": 1e-4, "intervention_ticks": 0}


def test_a_session_that_is_killed_keeps_its_wall_time(tmp_path: Path) -> None:
    """Each finished step saves the wall time so far; a later session adds its own to it."""
    import time

    first = Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))
    first._step("a step", lambda: time.sleep(0.3))
    del first  # killed here: run() never reached its end
    second = Experiment(ExperimentConfig(out=tmp_path, preset="tiny"))
    assert second.state["wall_s"] >= 0.3
    second._step("another step", lambda: time.sleep(0.2))
    assert json.loads((tmp_path / "experiment.json").read_text())["wall_s"] >= 0.5


def test_a_redo_takes_every_step_built_on_the_asked_one(tmp_path: Path) -> None:
    """The run's own dependencies: a Stage-1 redo reaches every model of that robot, the ablations
    (trained on the same demonstrations) and each eval that deploys one; an unknown step is named."""
    needs = {name: step_needs for name, step_needs, _ in Experiment(ExperimentConfig(out=tmp_path)).plan(True)}
    assert built_on(["stage3"], needs) == ["stage3", "train pi_A3", "eval sai"]
    assert built_on(["train pi_B2"], needs) == [
        "train pi_B2",
        "stage3",
        "train pi_A3",
        "eval partner",
        "eval sai",
        "eval ablation-no-history-partner",
        "eval ablation-flat-head-partner",
    ]
    stale = built_on(["stage1-A"], needs)
    assert "eval scripted" not in stale and not any(step.endswith("pi_B1") or "solo-B" in step for step in stale)
    assert {"train pi_A1_flat_head", "eval ablation-no-history", "stage2", "eval independent"} <= set(stale)
    with pytest.raises(StepError, match=r"no step .train pi_A2.*.stage3."):
        built_on(["train pi_A2"], needs)
    assert "--redo" not in command_line(ExperimentConfig(out=tmp_path, redo=["stage3"]))


def test_a_solo_eval_cut_short_gets_no_verdict_until_every_rollout_is_in(tmp_path: Path) -> None:
    """The 90%-of-the-demonstrator column says yes or no only over the planned rollouts: 4 of 5
    successes so far is not yet a result."""
    from types import SimpleNamespace

    from server.eval.metrics import MetricRow

    experiment = Experiment(ExperimentConfig(out=tmp_path, preset="tiny", rollouts=5))
    experiment._finished = lambda key: [SimpleNamespace(outcome="success")] * 2  # type: ignore[method-assign]
    rows = [MetricRow("painting", "pi_A1.pt", rollouts=4, successes=4), MetricRow("painting", "pi_B1.pt", 5, 4)]
    table = "\n".join(experiment._solo_table(rows))
    assert "| 100.0% (2/2) | 1.00 | not yet: 4 of 5 rollouts |" in table
    assert "| 100.0% (2/2) | 0.80 | no |" in table
    experiment._finished = lambda key: []  # type: ignore[method-assign]  # Stage 1 not collected (--only)
    table = "\n".join(experiment._solo_table([]))
    assert "| pi_B(1) with the compliant partner | - | - | - | - |" in table, table


def test_only_runs_the_asked_steps_and_what_they_need(tmp_path: Path) -> None:
    """`--only "eval solo-A" "eval solo-B"`: Stage 1 of both robots, their two policies and the two
    solo evals, nothing of Stage 2 or 3; the command line keeps the option, so that the report's
    command makes the same run; an unknown step is a clear error before anything runs."""
    ran: list[str] = []
    experiment = Experiment(ExperimentConfig(out=tmp_path, preset="tiny", only=["eval solo-A", "eval solo-B"]))
    experiment._step = lambda name, _: ran.append(name)  # type: ignore[method-assign]
    experiment.report = dict  # type: ignore[method-assign]  # nothing was recorded to report on
    experiment.run()
    assert ran == ["stage1-A", "stage1-B", "train pi_A1", "train pi_B1", "eval solo-A", "eval solo-B"]
    needs = {name: step_needs for name, step_needs, _ in experiment.plan()}
    sai = ["stage1-A", "train pi_A1", "stage2", "train pi_B2", "stage3", "train pi_A3", "eval sai"]
    assert needed_for(["eval sai"], needs) == sai  # not stage1-B: it trains pi_B1, which SAI does not deploy
    assert "--only 'eval solo-A' 'eval solo-B'" in command_line(experiment.config)
    wrong = Experiment(ExperimentConfig(out=tmp_path / "wrong", preset="tiny", only=["eval solo-C"]))
    wrong._step = lambda name, _: ran.append(name)  # type: ignore[method-assign]
    with pytest.raises(StepError, match=r"no step .eval solo-C. to run"):
        wrong.run()
    assert len(ran) == 6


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
