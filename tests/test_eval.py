"""Eval mode: phase checkpoints proposed from the simulator's environment state line up with the
scripted phases that produce them, and `sai-console eval`'s runner records N rollouts with
checkpoints, partner pauses and outcomes."""

from __future__ import annotations

import bisect
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from datastore.catalog import list_episodes
from harness.processes import PolicyStack, policy_stack, recorded_events, run_in_world, wait_until
from policies.interface import Observation
from policies.node import PolicyNode
from policies.scripted import ScriptedPolicy
from server.eval.background import BackgroundEval
from server.eval.checkpoints import PAINTING_TABLE_HALF_M, CheckpointTracker, Reached, checkpoints
from server.eval.config import EvalConfig, PausePlan
from server.eval.proposals import propose
from server.eval.runner import EvalError, EvalRunner
from server.protocol import messages as m
from server.sim.backend import env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld

TICK_S = 0.02
# The scripted phase during which each checkpoint must first hold.
EXPECTED_PHASE = {
    "painting": {"grasp": "grasp", "lift": "lift", "enter_path": "carry", "transport": "carry", "place": "release"},
    "tablecloth": {"grasp": "grasp", "spread": "lift", "place": "release"},
}


def scripted_rollout(task: str, seed: int, knobs: dict[str, dict[str, object]]) -> list[tuple[Reached, str]]:
    """Each checkpoint reached, with robot A's scripted phase at that tick."""
    build = build_scene(task)
    world = SimWorld(build.xml, build.spec)
    world.reset(seed)
    policies = {robot: ScriptedPolicy(task, robot, **knobs.get(robot, {})) for robot in "AB"}  # type: ignore[arg-type]
    tracker = CheckpointTracker(task)
    out: list[tuple[Reached, str]] = []
    for tick in run_in_world(world, policies, 12.0):
        phase = policies["A"].phase_at(policies["A"]._clock_s)[0]
        out += [(reached, phase) for reached in tracker.update(env_state_of(world, tick, tick))]
    return out


@pytest.mark.parametrize(("task", "seed"), [("painting", 0), ("painting", 2), ("tablecloth", 1)])
def test_checkpoints_are_reached_in_order_during_the_scripted_phases_that_make_them(task: str, seed: int) -> None:
    reached = scripted_rollout(task, seed, {})
    names = [r.name for r, _ in reached]
    assert names == [c.name for c in checkpoints(task)], names
    assert [r.index for r, _ in reached] == list(range(1, len(names) + 1))
    for r, phase in reached:
        assert phase == EXPECTED_PHASE[task][r.name], f"{r.name} reached during {phase}"


def test_a_pair_that_falls_out_of_phase_reaches_no_later_checkpoints() -> None:
    # A does not wait for a partner 3 s late: the painting is never held by both.
    knobs: dict[str, dict[str, object]] = {"A": {"ignore_partner": True}, "B": {"delay_s": 3.0}}
    assert [r.name for r, _ in scripted_rollout("painting", 1, knobs)] == []


def board_states(carried_y: float) -> list[m.EnvState]:
    """A painting carried together to `carried_y` and let go there at table height."""
    both = [m.Grasp(gripper=f"{robot}/left", target=f"board/{robot}_left") for robot in "AB"]
    poses = [(0.0, 0.0, 0.62, both), (0.0, 0.0, 0.72, both), (0.0, 0.1, 0.72, both), (0.0, carried_y, 0.72, both)]
    poses += [(0.0, carried_y, 0.62, both), (0.0, carried_y, 0.62, [])]
    header = m.Header(stamp_ns=0, seq=0, robot=m.ENV_ID)
    return [m.EnvState(header, "painting", [x, y, z, 1.0, 0.0, 0.0, 0.0], [], [], grasps) for x, y, z, grasps in poses]


def test_a_painting_let_go_past_the_tables_edge_is_not_placed() -> None:
    """Released at table height with its centre beyond the table top, the board tips off and falls:
    no placing (the painting's table is 0.72 m long in y; its demonstrations carry 0.26 m)."""
    for carried_y, placed in ((0.3, True), (0.5, False), (-0.5, False)):
        tracker = CheckpointTracker("painting")
        reached = [r.name for state in board_states(carried_y) for r in tracker.update(state)]
        assert ("place" in reached) == placed, (carried_y, reached)
        assert reached[:4] == ["grasp", "lift", "enter_path", "transport"]
    scene = build_scene("painting")
    model = mujoco.MjModel.from_xml_string(scene.xml)
    table_top = model.geom("table_top")
    assert tuple(table_top.size[:2]) == pytest.approx(PAINTING_TABLE_HALF_M)
    assert table_top.pos[:2] == pytest.approx([0.0, 0.0])


def test_a_pause_plan_is_checked_against_the_task() -> None:
    assert PausePlan.parse("lift:B:1.5", "painting") == PausePlan("lift", "B", 1.5)
    for bad, why in [("lift:B", "CHECKPOINT:ROBOT:SECONDS"), ("fold:B:1", "checkpoints grasp"), ("lift:C:1", "A or B")]:
        with pytest.raises(ValueError, match=why):
            PausePlan.parse(bad, "painting")
    with pytest.raises(ValueError, match="seconds"):
        PausePlan.parse("lift:B:nan", "painting")
    with pytest.raises(ValueError, match="no phase checkpoints"):
        checkpoints("laundry")


class LoggedScript(ScriptedPolicy):
    """A scripted policy that logs (wall clock, phase) at each prediction: the ground truth."""

    def __init__(self, task: str, robot: str, **knobs: object) -> None:
        self.log: list[tuple[int, str]] = []
        super().__init__(task, robot, **knobs)  # type: ignore[arg-type]

    def predict(self, observation: Observation) -> np.ndarray:
        chunk = super().predict(observation)
        self.log.append((time.time_ns(), self.phase_at(self._clock_s)[0]))
        return chunk

    def phase_then(self, stamp_ns: int) -> str:
        stamps = [stamp for stamp, _ in self.log]
        return self.log[max(0, bisect.bisect_right(stamps, stamp_ns) - 1)][1]


def run_eval(stack: PolicyStack, suffix: str, rollouts: int, **knobs: object) -> tuple[list, LoggedScript]:
    scripts = {robot: LoggedScript("painting", robot, **(knobs if robot == "A" else {})) for robot in "AB"}
    nodes = [PolicyNode(scripts[r], r, stack.bus, name=f"pi-{r}{suffix}") for r in "AB"]
    try:
        for node in nodes:
            node.start()
        assert wait_until(lambda: all(node.proposed > 0 for node in nodes), 20.0)
        config = EvalConfig(
            policy_a=f"pi-A{suffix}",
            policy_b=f"pi-B{suffix}",
            rollouts=rollouts,
            first_seed=3,
            pause=["enter_path:B:0.5"],
            timeout_s=20.0,
        )
        return EvalRunner(config, stack.bus).run(), scripts["A"]
    finally:
        for node in nodes:
            node.close()


@pytest.mark.realtime  # a real-time stack
def test_the_eval_runner_records_rollouts_with_checkpoints_pauses_and_outcomes(tmp_path: Path) -> None:
    with policy_stack(str(tmp_path)) as stack:
        results, script_a = run_eval(stack, "", rollouts=2)
        # A partner that does not wait: B's planned pause is an opportunity A misses.
        ignoring, _ = run_eval(stack, "-ignoring", rollouts=1, ignore_partner=True)
    assert [r.seed for r in results] == [3, 4]
    assert all(r.outcome == ("success" if len(r.reached) == 5 else "failure") for r in results)
    assert any(r.outcome == "success" for r in results), [(r.seed, [c.name for c in r.reached]) for r in results]
    infos, problems = list_episodes(Path(stack.console.dataset))
    assert not problems
    assert [(i.stage, i.outcome, i.meta["seed"]) for i in infos] == [
        ("eval", r.outcome, str(r.seed)) for r in [*results, *ignoring]
    ]
    for info, result in zip(infos, results, strict=False):
        assert set(info.policies) == {"A", "B"}
        events = recorded_events(info.path)
        marked = [e["detail"]["name"] for e in events if e["kind"] == "phase_checkpoint"]
        assert marked == [r.name for r in result.reached], "every checkpoint is in the episode, in order"
        pauses = [e for e in events if e["kind"] == "pause_ended"]
        if "enter_path" in marked:  # the planned partner pause happened there, and was recorded
            assert len(pauses) == 1 and pauses[0]["detail"]["robot"] == "B"
            assert pauses[0]["detail"]["planned_s"] == "0.500"
        # Proposed afterwards from the recording: the same checkpoints, each during the scripted
        # phase that makes it (the ground truth, logged by the policy itself).
        proposed = propose(info.path, info)
        assert [c.name for c in proposed.checkpoints if c.reached] == [r.name for r in result.reached]
        for checkpoint in proposed.checkpoints:
            if checkpoint.reached:
                phase = script_a.phase_then(info.start_ns + int(checkpoint.time_s * 1e9))
                assert phase == EXPECTED_PHASE["painting"][checkpoint.name], (checkpoint, phase)
        assert proposed.outcome == result.outcome
        if result.outcome == "success":
            assert [y.robot for y in proposed.yields] == ["A"] and proposed.yields[0].correct, "A waited for B"
    missed = propose(infos[-1].path, infos[-1])
    assert len(missed.yields) == 1 and not missed.yields[0].correct, "the ignoring A kept going"


@pytest.mark.realtime  # a real-time stack
def test_a_background_eval_stopped_mid_rollout_records_it_as_aborted_and_leaves_the_bus_clean(
    tmp_path: Path,
) -> None:
    """The Eval panel's runner: on a long-lived session (the console's), stopped by the user."""
    with policy_stack(str(tmp_path)) as stack:
        nodes = [PolicyNode(ScriptedPolicy("painting", r), r, stack.bus, name=f"pi-{r}-bg") for r in "AB"]
        for node in nodes:
            node.start()
        try:
            assert wait_until(lambda: all(node.proposed > 0 for node in nodes), 20.0)
            declared = len(stack.bus._declared)
            background = BackgroundEval(stack.bus)
            background.start(EvalConfig(policy_a="pi-A-bg", policy_b="pi-B-bg", rollouts=3, client="bg"))
            with pytest.raises(EvalError, match="already under way"):
                background.start(EvalConfig(policy_a="pi-A-bg", policy_b="pi-B-bg", rollouts=1, client="bg2"))
            assert wait_until(lambda: (c := background.progress().current) is not None and len(c.reached) >= 1, 30.0)
            background.stop()
            progress = background.progress()
            assert not progress.running and [r.outcome for r in progress.done] == ["aborted"]
            assert progress.summary().startswith("1/3 rollouts, 0 succeeded") and progress.summary().endswith(
                "Stopped."
            )
            assert len(stack.bus._declared) == declared, "the runner undeclared its subscriber, publisher and token"
            status = stack.operator.call("status").status
            assert status.episode == 0 and not status.policies, "episode closed, policies stopped"
        finally:
            for node in nodes:
                node.close()
    (info,) = list_episodes(Path(stack.console.dataset))[0]
    assert (info.stage, info.outcome) == ("eval", "aborted")


@pytest.mark.parametrize("task", ["painting", "tablecloth"])
@pytest.mark.parametrize("human_for", ["A", "B"])
def test_the_compliant_partner_stands_in_for_either_robot(task: str, human_for: str) -> None:
    """Stage 1 demonstrates either robot: the scripted demonstrator of the other one, with the
    partner holding the replaced robot's side, reaches every checkpoint of the task in order."""
    robot = "B" if human_for == "A" else "A"
    build = build_scene(task, human_for=human_for)
    assert set(build.spec.robots) == {robot}
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    env = env_state_of(world, 0, 0)
    held = sorted(g.target for g in env.grasps if g.gripper.startswith("partner/"))
    prefix = "board" if task == "painting" else "cloth"
    assert held == [f"{prefix}/{human_for}_left", f"{prefix}/{human_for}_right"], "it holds the replaced robot's side"
    tracker = CheckpointTracker(task)
    reached: list[str] = []
    for tick in run_in_world(world, {robot: ScriptedPolicy(task, robot)}, 14.0):
        reached += [r.name for r in tracker.update(env_state_of(world, tick, tick))]
    assert reached == [c.name for c in checkpoints(task)]


def test_explicit_seeds_replace_the_first_seed_and_count_and_must_be_distinct() -> None:
    assert EvalConfig(policy_a="a", policy_b="b", rollouts=3, first_seed=10).seed_list() == [10, 11, 12]
    assert EvalConfig(policy_a="a", policy_b="b", rollouts=3, seeds=[1007, 1003]).seed_list() == [1007, 1003]
    for seeds in ([4, 4], [-1]):
        with pytest.raises(ValueError, match="seeds must be distinct and not negative"):
            EvalConfig(policy_a="a", policy_b="b", seeds=seeds)
