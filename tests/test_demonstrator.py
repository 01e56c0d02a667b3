"""Scripted Stage-1 demonstrators: the stand-in for the person at the console. In the simulator
alone (fast) and through the real console over the bus, recorded as a person's episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datastore.catalog import read_info
from datastore.layout import DatasetLayout
from datastore.reader import DatasetReader, ReaderConfig
from harness.processes import RobotClient, client_bus, console_process, sim_process, wait_until
from policies.history import HistoryBuffer
from policies.scripted import PHASES, Phase, ScriptedPolicy
from server.eval.checkpoints import PAINTING_TABLE_HALF_M, CheckpointTracker, checkpoints
from server.eval.proposals import propose
from server.protocol import messages as m
from server.protocol.layout import BASE, LEFT_ARM
from server.sim.backend import env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld
from server.teleop.demonstrator import TABLE_EDGE_STOP_M, TICK_S, Demonstrator, DemoStyle
from server.teleop.scripted_operator import ScriptedOperator


def demonstrate(task: str, robot: str, seed: int) -> tuple[list[str], np.ndarray, Demonstrator]:
    """One demonstration of `robot` with the compliant partner standing in for the other:
    the checkpoints reached and the actions sent."""
    build = build_scene(task, human_for="B" if robot == "A" else "A")
    world = SimWorld(build.xml, build.spec)
    world.reset(seed)
    demonstrator = Demonstrator(task, robot, DemoStyle.draw(seed))
    tracker = CheckpointTracker(task)
    reached: list[str] = []
    actions = []
    for tick in range(int(25.0 / TICK_S)):
        position, _ = world.robot_state(robot)
        env = env_state_of(world, tick, tick)
        reached += [r.name for r in tracker.update(env)]
        actions.append(demonstrator.act(position, env))
        world.apply(robot, actions[-1])
        world.step()
        if demonstrator.done and tracker.done:
            break
    return reached, np.array(actions), demonstrator


@pytest.mark.parametrize("task", ["painting", "tablecloth"])
@pytest.mark.parametrize("robot", ["A", "B"])
def test_a_demonstration_of_either_robot_completes_the_task(task: str, robot: str) -> None:
    reached, _, demonstrator = demonstrate(task, robot, seed=3)
    assert reached == [c.name for c in checkpoints(task)]
    assert demonstrator.done
    steps = [step for step, _ in demonstrator.timeline]
    assert steps[:4] == ["wait", "reach", "grasp", "share"] and steps[-1] == "done"


def test_no_two_demonstrations_are_alike_and_each_seed_repeats_exactly() -> None:
    first, actions_1, demo_1 = demonstrate("painting", "A", seed=1)
    second, actions_2, demo_2 = demonstrate("painting", "A", seed=2)
    again, actions_1b, _ = demonstrate("painting", "A", seed=1)
    assert first == second == again == [c.name for c in checkpoints("painting")]
    assert demo_1.style != demo_2.style
    assert [t for _, t in demo_1.timeline] != [t for _, t in demo_2.timeline], "different timing"
    assert len(actions_1) != len(actions_2) or np.abs(actions_1 - actions_2).max() > 0.01
    np.testing.assert_array_equal(actions_1, actions_1b)
    tremor = np.diff(actions_1[:, 3], n=2)
    assert tremor.std() > 0, "a person's hand is never perfectly still"


def test_the_grasp_waits_for_the_hands_to_hold() -> None:
    """The demonstrator lifts only once the scene shows both its hands holding and the load
    shared: the grasp step lasts at least its nominal time, and lift starts after it."""
    _, _, demonstrator = demonstrate("painting", "A", seed=4)
    began = dict(demonstrator.timeline)
    assert began["share"] - began["grasp"] >= 0.6 / demonstrator.style.speed - 1e-9
    assert began["lift"] >= began["share"]


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_a_scripted_operator_demonstrates_through_the_console_and_it_is_recorded(tmp_path: Path) -> None:
    dataset = tmp_path / "dataset"
    with sim_process("--cameras.no-enabled", "--partner", "human", tmp_path=str(tmp_path)) as backend:
        robots = RobotClient(backend, robots=("A",))
        bus = client_bus(backend.endpoint)
        try:
            robots.wait_ready()
            with console_process(backend, tmp_path=str(tmp_path), dataset=str(dataset)):
                operator = ScriptedOperator(bus, "demo-1")
                try:
                    operator.client.wait_console(robots=("A",))
                    operator.call("set_stage", stage="stage1")
                    operator.take("A", "Demonstrator 1")
                    assert wait_until(lambda: operator.client.call("episode_start", seed=0).ok, 30.0, 0.1)
                    index = operator.call("status").status.episode
                    assert operator.run("A", Demonstrator("painting", "A", DemoStyle.draw(7)), timeout_s=40.0)
                    operator.call("episode_stop", outcome="success")
                    operator.release()
                finally:
                    operator.close()
        finally:
            bus.close()
            robots.close()
    path = DatasetLayout(dataset).episode_path(index)
    info = read_info(path)
    assert (info.stage, info.teleoperated, info.operator, info.outcome) == ("stage1", "A", "Demonstrator 1", "success")
    labels = propose(path)
    assert [(c.name, c.reached) for c in labels.checkpoints] == [(c.name, True) for c in checkpoints("painting")]
    reader = DatasetReader(dataset, ReaderConfig(chunk=10, history=5, history_frames=3))
    assert len(reader) > 300 and reader.sample(len(reader) // 2)["loss_mask"].all()


def rollout_against_scripted_a(
    task: str,
    speed: float,
    delay_s: float,
    lead: str,
    b_path: list[float] | None = None,
    shoulders: list[tuple[float, float]] | None = None,
    a_carry_s: float | None = None,
    carried: list[tuple[float, np.ndarray]] | None = None,
) -> list[str]:
    """Scripted A (the stand-in for a deployed pi_A(1), varied in speed and start, carrying for
    `a_carry_s` if given) with a demonstrator driving B: the checkpoints the pair reaches (and
    per tick B's base x, A's and B's left shoulder lift, the board's y with B's base command)."""
    build = build_scene(task)
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    policy_a = ScriptedPolicy(task, "A", speed=speed, delay_s=delay_s)
    if a_carry_s is not None:
        policy_a.phases = tuple(Phase("carry", a_carry_s) if p.name == "carry" else p for p in policy_a.phases)
    history, last = HistoryBuffer(), np.zeros(17)
    demonstrator = Demonstrator(task, "B", DemoStyle.draw(5), lead=lead)
    tracker = CheckpointTracker(task)
    reached: list[str] = []
    for tick in range(int(30.0 / TICK_S)):
        position, velocity = world.robot_state("A")
        history.push(tick, position, velocity, last, world.arm_torques("A"))
        last = policy_a.predict(history.observation())[0]
        world.apply("A", last)
        env = env_state_of(world, tick, tick)
        reached += [r.name for r in tracker.update(env)]
        header = m.Header(stamp_ns=tick, seq=tick, robot="A")
        seen = m.RobotState(header=header, position=position.tolist(), velocity=velocity.tolist(), holding=False)
        action_b = demonstrator.act(world.robot_state("B")[0], env, seen)
        world.apply("B", action_b)
        if carried is not None:
            carried.append((env.object_pose[1], action_b[list(BASE)]))
        if b_path is not None:
            b_path.append(float(world.robot_state("B")[0][0]))
        if shoulders is not None:
            shoulders.append((float(position[LEFT_ARM[1]]), float(world.robot_state("B")[0][LEFT_ARM[1]])))
        world.step()
        if tracker.done and demonstrator.done:
            break
    return reached


@pytest.mark.parametrize(("speed", "delay_s"), [(1.0, 0.0), (0.7, 0.5)])
def test_the_stage2_operator_follows_a_lagging_or_on_time_partner(speed: float, delay_s: float) -> None:
    """Following A's actual progress (lift when A lifts, carry at A's measured speed, lower when
    it lowers) completes the painting with A on time or slow and late; on its own clock the same
    demonstrator, against the same A, loses the board during the carry."""
    assert rollout_against_scripted_a("painting", speed, delay_s, lead="A") == [c.name for c in checkpoints("painting")]
    assert rollout_against_scripted_a("painting", speed, delay_s, lead="") == ["grasp", "lift", "enter_path"]


def test_the_stage2_operator_stops_carrying_at_the_tables_edge() -> None:
    """A partner that carries the painting 0.6 m (pi_A(1) has carried it 0.56 m; the table's
    half length is 0.36 m) is followed only until the board's centre is 6 cm from the edge: from
    there B commands its base to stand still, as a person would, rather than follow A off the
    table. Against A's usual 0.26 m carry the edge is never reached and the pair places it."""
    carried: list[tuple[float, np.ndarray]] = []
    rollout_against_scripted_a("painting", 1.0, 0.0, lead="A", a_carry_s=5.0, carried=carried)
    edge = PAINTING_TABLE_HALF_M[1] - TABLE_EDGE_STOP_M
    followed = [np.abs(base).max() for y, base in carried if abs(y) < edge - 0.02]
    past = [np.abs(base).max() for y, base in carried if abs(y) > edge + 0.01]
    assert max(followed) > 0.05, "B followed A while the board was well inside the table"
    assert past and max(past) == 0.0, f"B's base moved with the board past the stop: {max(past)}"
    usual: list[tuple[float, np.ndarray]] = []
    assert rollout_against_scripted_a("painting", 1.0, 0.0, lead="A", carried=usual) == [
        c.name for c in checkpoints("painting")
    ]
    assert max(abs(y) for y, _ in usual) < edge


def test_the_stage2_operator_backs_away_with_a_on_the_tablecloth() -> None:
    """Spreading, the pair moves apart: while A backs away (world -x), B following it backs
    away too (world +x), as far as A does; it never walks into the cloth towards A."""
    path: list[float] = []
    assert rollout_against_scripted_a("tablecloth", 1.0, 0.0, lead="A", b_path=path) == [
        c.name for c in checkpoints("tablecloth")
    ]
    assert min(path) > path[0] - 0.005, "B moved towards A"
    assert max(path) - path[0] > 0.025, "B backed away with A (A backs away 3.6 cm)"


PHASE_NAMES = [p.name for p in PHASES["tablecloth"]]


def test_the_stage2_operator_lowers_the_cloth_when_a_lowers_its_side() -> None:
    """The cloth's highest point is B's own corners, so it does not drop while only A lowers: B
    follows A's arms down instead of holding its side up until the 8 s gate gives out (A's
    shoulders take about 0.3 s to come down 0.03 rad from their lower phase's start, and B's
    as long again at its own pace: B begins within 2 s; 8.7 s before)."""
    shoulders: list[tuple[float, float]] = []
    reached = rollout_against_scripted_a("tablecloth", 1.0, 0.0, lead="A", shoulders=shoulders)
    assert reached == [c.name for c in checkpoints("tablecloth")]
    _, b = (np.array(series) for series in zip(*shoulders, strict=True))
    a_lowers = int(sum(p.seconds for p in PHASES["tablecloth"][: PHASE_NAMES.index("lower")]) / TICK_S)
    down = np.flatnonzero(b[a_lowers:] > b[a_lowers] + 0.03)
    assert len(down) and down[0] * TICK_S < 2.0, f"B began to lower {down[:1] * TICK_S} s after A"
