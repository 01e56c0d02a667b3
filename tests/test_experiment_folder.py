"""An experiment's folder across sessions: the same command resumes it, other options are refused,
more rollouts or episodes extend it, a changed setting or a redo does again what it sets and what
was built on it, and --only runs just the asked steps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from datastore.catalog import list_episodes
from policies.training import load_model
from server.experiment.config import ExperimentConfig, Variation
from server.experiment.run import Experiment
from server.experiment.run_report import RunReport, command_line
from server.experiment.step_graph import StepError, built_on, needed_for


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
    assert "- Observation: state and cameras top" in RunReport(experiment).header()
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
    experiment.finished = lambda key: [SimpleNamespace(outcome="success")] * 2  # type: ignore[method-assign]
    rows = [MetricRow("painting", "pi_A1.pt", rollouts=4, successes=4), MetricRow("painting", "pi_B1.pt", 5, 4)]
    table = "\n".join(RunReport(experiment).solo_table(rows))
    assert "| 100.0% (2/2) | 1.00 | not yet: 4 of 5 rollouts |" in table
    assert "| 100.0% (2/2) | 0.80 | no |" in table
    experiment.finished = lambda key: []  # type: ignore[method-assign]  # Stage 1 not collected (--only)
    table = "\n".join(RunReport(experiment).solo_table([]))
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
