"""Premature lowering and premature release (the paper's Table 2 failures), judged from the
simulator's privileged state: the scripted pair commits neither, a pair that lowers before the
carry is done commits the first, and a robot letting go of a lifted board the second."""

from __future__ import annotations

import pytest

from harness.processes import run_in_world
from policies.scripted import Phase, ScriptedPolicy
from server.eval.execution_failures import ExecutionFailures, ExecutionFailureTracker
from server.protocol import messages as m
from server.sim.backend import env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld


def scripted_rollout(task: str, carry_s: float | None = None, seconds: float = 13.0) -> ExecutionFailures:
    build = build_scene(task)
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    policies = {robot: ScriptedPolicy(task, robot) for robot in "AB"}
    if carry_s is not None:
        for policy in policies.values():
            policy.phases = tuple(Phase(p.name, carry_s if p.name == "carry" else p.seconds) for p in policy.phases)
    tracker = ExecutionFailureTracker(task)
    tracker.update(env_state_of(world, 0, 0))
    for tick in run_in_world(world, policies, seconds):
        tracker.update(env_state_of(world, (tick + 1) * 20_000_000, tick + 1))
    return tracker.result


@pytest.mark.parametrize("task", ["painting", "tablecloth"])
def test_the_scripted_pair_neither_lowers_nor_releases_early(task: str) -> None:
    result = scripted_rollout(task)
    assert result.lifted and result.held_lifted == {"A", "B"}, "both phases occurred"
    assert not result.premature_lowering and not result.premature_release


def test_a_pair_that_lowers_before_the_carry_is_done_lowers_prematurely() -> None:
    result = scripted_rollout("painting", carry_s=0.3)  # 3.6 cm of the 18 cm transport
    assert result.lifted and result.premature_lowering
    assert not result.premature_release, "it lowered first, then let go on the table"


def _board(z: float, holders: tuple[str, ...], stamp: int) -> m.EnvState:
    return m.EnvState(
        header=m.Header(stamp_ns=stamp, seq=stamp, robot=m.ENV_ID),
        task="painting",
        object_pose=[0.0, 0.0, z, 1.0, 0.0, 0.0, 0.0],
        cloth_vertices=[],
        cloth_shape=[],
        grasps=[m.Grasp(gripper=f"{robot}/left", target=f"board/{robot}_left") for robot in holders],
    )


def test_letting_go_of_a_lifted_board_is_a_premature_release_and_on_the_table_is_not() -> None:
    tracker = ExecutionFailureTracker("painting")
    rest = 0.75
    states = [(rest, ()), (rest, ("A", "B")), (rest + 0.08, ("A", "B")), (rest + 0.08, ("B",))]
    states += [(rest + 0.005, ("B",)), (rest + 0.005, ())]  # B sets it down, then lets go
    for stamp, (z, holders) in enumerate(states):
        tracker.update(_board(z, holders, stamp))
    assert tracker.result.held_lifted == {"A", "B"}
    assert tracker.result.premature_release == {"A"}
    assert tracker.result.premature_lowering, "the board came down before any transport"
