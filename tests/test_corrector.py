"""The scripted Stage-3 corrector: it watches a joint rollout in which robot B is paused
mid-carry and robot A's policy moves on regardless, and intervenes on A's base alone."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from policies.history import HistoryBuffer
from policies.scripted import ScriptedPolicy
from server.eval.checkpoints import CheckpointTracker, checkpoints
from server.eval.execution_failures import ExecutionFailures, ExecutionFailureTracker
from server.protocol import messages as m
from server.protocol.layout import ACTION_DIM, BASE, LEFT_ARM
from server.sim.backend import env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld
from server.teleop.corrector import ARMS, GRIPPERS, Corrector
from server.teleop.demonstrator import TICK_S

# Paused 0.6-1.3 s, the uncorrected pair fails and the corrected one succeeds. At 1.5 s both fail:
# B's scripted clock runs on through its pause, so it carries too little of the way afterwards.
PAUSE_S = 1.0


def observed(world: SimWorld, robot: str, tick: int) -> m.RobotState:
    position, velocity = world.robot_state(robot)
    header = m.Header(stamp_ns=tick, seq=tick, robot=robot)
    return m.RobotState(header=header, position=position.tolist(), velocity=velocity.tolist(), holding=False)


@dataclass
class Rollout:
    reached: list[str]
    corrector: Corrector
    masks: np.ndarray  # per tick, the dims the corrector drove
    failures: ExecutionFailures
    shoulder_a: np.ndarray  # per tick, A's measured left shoulder
    paused: np.ndarray  # per tick, B paused


def rollout(
    task: str,
    correct: bool,
    pause_phase: str | None = "carry",
    pause_s: float = PAUSE_S,
    speed_b: float = 1.0,
    pause_known: bool = True,
) -> Rollout:
    """A ignores its partner (it goes on whatever B does); B is paused for `pause_s` shortly
    after A's phase `pause_phase` begins (None: never). B's script runs at `speed_b`. With
    `pause_known` False the corrector is not told: to it, B has stalled by itself."""
    build = build_scene(task)
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    policies = {"A": ScriptedPolicy(task, "A", ignore_partner=True), "B": ScriptedPolicy(task, "B", speed=speed_b)}
    history = {robot: HistoryBuffer() for robot in "AB"}
    last = {robot: np.zeros(ACTION_DIM) for robot in "AB"}
    corrector, tracker, failures = Corrector(task), CheckpointTracker(task), ExecutionFailureTracker(task)
    reached: list[str] = []
    masks, shoulder, paused_ticks = [], [], []
    pause: tuple[int, int] | None = None
    for tick in range(int(25.0 / TICK_S)):
        env = env_state_of(world, tick, tick)
        reached += [r.name for r in tracker.update(env)]
        failures.update(env)
        for robot in "AB":
            position, velocity = world.robot_state(robot)
            history[robot].push(tick, position, velocity, last[robot], world.arm_torques(robot))
        action = {robot: policies[robot].predict(history[robot].observation())[0] for robot in "AB"}
        if pause is None and policies["A"].phase_at(policies["A"]._clock_s)[0] == pause_phase:
            pause = (tick + 10, tick + 10 + int(pause_s / TICK_S))
        paused = pause is not None and pause[0] <= tick < pause[1]
        if paused:  # the console holds B: base stopped, arms where they were
            action["B"] = last["B"].copy()
            action["B"][list(BASE)] = 0.0
        mask = np.zeros(ACTION_DIM, dtype=bool)
        if correct:
            told = paused and pause_known
            correction = corrector.decide(observed(world, "A", tick), observed(world, "B", tick), env, told)
            if correction is not None:
                dims = list(correction.dims)
                action["A"][dims] = corrector.target()[dims]
                mask[dims] = True
        masks.append(mask)
        shoulder.append(world.robot_state("A")[0][LEFT_ARM[1]])
        paused_ticks.append(paused)
        for robot in "AB":
            last[robot] = action[robot]
            world.apply(robot, action[robot])
        world.step()
    return Rollout(reached, corrector, np.array(masks), failures.result, np.array(shoulder), np.array(paused_ticks))


def test_a_base_correction_during_the_partners_pause_saves_the_carry() -> None:
    uncorrected = rollout("painting", correct=False).reached
    assert uncorrected == ["grasp", "lift", "enter_path"], "A carrying on alone loses the board"
    corrected = rollout("painting", correct=True)
    reached, corrector, masks = corrected.reached, corrected.corrector, corrected.masks
    assert reached == [c.name for c in checkpoints("painting")]
    # B's scripted clock ran on through its pause, so it lowers late: A, on time, would then let go
    # of a board still up on B's side (a premature release, judged so with the gripper rule off).
    assert [(c.reason, c.dims) for c, _ in corrector.corrections] == [
        ("partner_stalled", BASE),
        ("release_early", tuple(sorted((*ARMS, *GRIPPERS)))),
    ]
    assert not corrected.failures.premature_release
    corrected_ticks = masks.any(axis=1)
    assert 0.05 < corrected_ticks.mean() < 0.3, f"sparse: {corrected_ticks.mean():.2f} of the ticks"
    released_at = corrector.corrections[1][1]
    before = masks[: released_at - 1]
    driven = np.isin(np.arange(ACTION_DIM), BASE)
    assert (before[before.any(axis=1)] == driven).all(), "exactly the base dims"


@pytest.mark.parametrize("task", ["painting", "tablecloth"])
def test_the_corrector_hands_back_and_stays_out_of_a_pair_in_phase(task: str) -> None:
    result = rollout(task, correct=True)
    assert result.reached == [c.name for c in checkpoints(task)]
    assert result.corrector.active is None, "handed back by the end"
    assert result.masks.any(axis=1).mean() < 0.3


@pytest.mark.parametrize("task", ["painting", "tablecloth"])
def test_a_premature_release_is_held_on_the_arms_and_grippers_until_the_partner_has_lowered(task: str) -> None:
    """B runs slower, so A (ignoring it) has lowered and lets go while B's side is still up."""
    uncorrected = rollout(task, correct=False, pause_phase=None, speed_b=0.85)
    assert uncorrected.failures.premature_release == {"A"}, "A let go with the object still up"
    result = rollout(task, correct=True, pause_phase=None, speed_b=0.85)
    corrections = [(c.reason, c.dims) for c, _ in result.corrector.corrections]
    assert ("release_early", tuple(sorted((*ARMS, *GRIPPERS)))) in corrections, corrections
    assert not result.failures.premature_release, "held closed until the object was down"
    assert result.reached == [c.name for c in checkpoints(task)]
    corrected = result.masks.any(axis=1)
    allowed = {tuple(np.isin(np.arange(ACTION_DIM), dims)) for _, dims in corrections}
    assert {tuple(row) for row in result.masks[corrected]} <= allowed, "exactly the dims corrected"
    assert not result.masks[:, list(BASE)].any(), "the base was never needed"
    # On the painting A waits ~7 s with its side held down for B, which lags its carry by ~5 s.
    assert result.masks.mean() < 0.3, f"mask density {result.masks.mean():.3f}"
    assert result.corrector.active is None, "handed back once it was put down"


def test_lowering_the_cloth_while_the_partner_holds_it_up_is_held_on_the_arms() -> None:
    """B is paused holding the cloth up while A (ignoring it) lowers its side and lets go."""
    uncorrected = rollout("tablecloth", correct=False, pause_phase="settle", pause_s=2.0)
    assert np.ptp(uncorrected.shoulder_a[uncorrected.paused]) > 0.2, "A lowers its side during the pause"
    assert uncorrected.failures.premature_release == {"A"}
    result = rollout("tablecloth", correct=True, pause_phase="settle", pause_s=2.0)
    began = {c.reason: tick for c, tick in result.corrector.corrections}
    assert ("lower_alone", ARMS) in {(c.reason, c.dims) for c, _ in result.corrector.corrections}
    assert result.paused[began["lower_alone"] - 1], "it began while B was paused"
    held = result.paused.copy()
    held[: began["lower_alone"]] = False
    assert np.ptp(result.shoulder_a[held]) < 0.05, "A's side held up for the rest of the pause"
    assert not result.failures.premature_release
    assert result.reached == [c.name for c in checkpoints("tablecloth")]
    assert result.masks.mean() < 0.3, f"mask density {result.masks.mean():.3f}"
    assert result.corrector.active is None, "handed back by the end"


def test_a_partner_that_will_not_lower_is_given_up_on_once_not_again_and_again() -> None:
    """B stalls holding the cloth up for 6 s (the corrector is not told of a pause): it holds A's
    side up with B's for a second, hands back, and stays out until B moves again, instead of
    recording the same stall as one intervention after another."""
    result = rollout("tablecloth", correct=True, pause_phase="settle", pause_s=6.0, pause_known=False)
    stalled = np.flatnonzero(result.paused)
    during = [(c.reason, tick) for c, tick in result.corrector.corrections if stalled[0] <= tick <= stalled[-1]]
    assert [reason for reason, _ in during] == ["lower_alone"], during
    corrected = result.masks[stalled].any(axis=1)
    assert 0.1 < corrected.mean() < 0.5, f"{corrected.mean():.2f} of the stall corrected: about 1 s of 6"


def corrected_session(
    tmp_path: Path, task: str, pause_at: float, pause_s: float, seconds: float
) -> tuple[Path, Path, Corrector]:
    """A Stage-3 session through the console: both robots run scripted policy nodes (A ignoring
    its partner), B is paused by the operator API at `pause_at` s for `pause_s`, and the corrector
    drives the console like a person. Returns the dataset, the episode and the corrector."""
    from datastore.layout import DatasetLayout
    from policies.node import PolicyNode
    from server.teleop.scripted_operator import ScriptedOperator
    from tests.support import client_bus, console_process, sim_process, wait_until

    dataset = Path(tmp_path) / "dataset"
    with (
        sim_process("--cameras.no-enabled", "--task", task, tmp_path=str(tmp_path)) as backend,
        console_process(backend, tmp_path=str(tmp_path), dataset=str(dataset)),
    ):
        bus = client_bus(backend.endpoint)
        nodes = [
            PolicyNode(ScriptedPolicy(task, "A", ignore_partner=True), "A", bus, name="pi-A"),
            PolicyNode(ScriptedPolicy(task, "B"), "B", bus, name="pi-B"),
        ]
        operator = ScriptedOperator(bus, "corrector")
        try:
            for node in nodes:
                node.start()
            operator.client.wait_console()
            assert wait_until(lambda: all(node.proposed > 0 for node in nodes), 20.0)
            operator.call("set_stage", stage="stage3")
            assert wait_until(lambda: operator.client.call("run_policy", robot="A", source="pi-A").ok, 10.0, 0.1)
            operator.call("run_policy", robot="B", source="pi-B")
            index = operator.call("episode_start").status.episode
            corrector = Corrector(task)
            start = time.monotonic()
            pause_sent = False
            while time.monotonic() - start < seconds:
                now = time.monotonic() - start
                if now >= pause_at and not pause_sent:
                    operator.call("pause", robot="B", duration_s=pause_s)
                    pause_sent = True
                operator.correct_tick(corrector, "Corrector", paused=pause_at <= now < pause_at + pause_s)
                time.sleep(TICK_S)
            operator.call("episode_stop", outcome="success")
        finally:
            operator.close()
            for node in nodes:
                node.close()
            bus.close()
    return dataset, DatasetLayout(dataset).episode_path(index), corrector


def test_a_stage3_session_through_the_console_records_exactly_the_corrected_dims(tmp_path) -> None:
    """Both robots run policy nodes; B is paused mid-carry by the operator API; the corrector,
    driving the console like a person, takes A on its base alone and hands back. The recorded
    masks are sparse, cover only the base and only on A, and the reader up-weights those ticks."""
    from datastore.episode_arrays import load_episode
    from datastore.reader import DatasetReader, ReaderConfig
    from tests.support import recorded_events

    # B's scripted carry starts at 4.0 s.
    dataset, path, corrector = corrected_session(tmp_path, "painting", pause_at=4.3, pause_s=PAUSE_S, seconds=13.0)
    first, *_ = corrector.corrections
    assert (first[0].reason, first[0].dims) == ("partner_stalled", BASE), corrector.corrections
    episode = load_episode(path, ("A", "B"))
    masks_a = episode.robots["A"].mask
    corrected = masks_a.any(axis=1)
    # After the pause B lags, and A, on its own clock, would let go early: the grippers' rule.
    assert {c.reason for c, _ in corrector.corrections} <= {"partner_stalled", "release_early"}
    # Sparse: the base alone (3 of 17 dims), while B stands and then until its carry is over.
    base_alone = (masks_a == np.isin(np.arange(ACTION_DIM), BASE)).all(axis=1)
    assert 0.02 < base_alone.mean() < 0.3, f"{base_alone.mean():.2f} of A's ticks corrected on the base"
    assert masks_a.mean() < 0.3, f"mask density {masks_a.mean():.3f}"
    recorded = {tuple(np.flatnonzero(row)) for row in masks_a[corrected]}
    assert recorded == {c.dims for c, _ in corrector.corrections}, "the masks are exactly the dims corrected"
    assert not episode.robots["B"].mask.any(), "nobody drove B"
    started = [e["detail"]["dims"] for e in recorded_events(path) if e["kind"] == "intervention_started"]
    assert started == [",".join(map(str, c.dims)) for c, _ in corrector.corrections]
    reader = DatasetReader(dataset, ReaderConfig(chunk=10, history=5, history_frames=3, stages=("stage3",)))
    samples = [reader.sample(i) for i in range(len(reader))]
    assert samples and {str(s["robot"]) for s in samples} == {"A"}
    assert max(float(s["weight"]) for s in samples) > 1.0, "interventions are up-weighted"
    base_only = [s for s in samples if s["loss_mask"][:, list(BASE)].any() and int(s["tick"]) < 300]
    assert base_only and all(not s["loss_mask"][:, 3:].any() for s in base_only), "the pause: base dims alone"


def test_a_correction_that_takes_the_grippers_on_grows_the_recorded_mask(tmp_path) -> None:
    """Tablecloth: B paused holding the cloth up; A lowers (its arms are held up with B's) and
    then opens its grippers: the same intervention takes them on (set_correction), and the
    recording shows the arms' mask growing to the grippers without a hand-back between."""
    from datastore.episode_arrays import load_episode
    from tests.support import recorded_events

    # A's settle begins at 4.6 s (reach 2.0, grasp 0.6, lift 1.4, back away 0.6).
    _, path, corrector = corrected_session(tmp_path, "tablecloth", pause_at=4.8, pause_s=2.0, seconds=10.0)
    reasons = [c.reason for c, _ in corrector.corrections]
    assert "lower_alone" in reasons and reasons[reasons.index("lower_alone") + 1] == "release_early", reasons
    events = [e for e in recorded_events(path) if e["kind"].startswith(("intervention", "correction"))]
    grown = ",".join(map(str, range(3, 17)))
    kinds = [(e["kind"], e["detail"].get("dims")) for e in events]
    arms = ",".join(map(str, ARMS))
    assert ("intervention_started", arms) in kinds, kinds
    at = kinds.index(("intervention_started", arms))
    assert kinds[at + 1] == ("correction_selected", grown), kinds
    masks = load_episode(path, ("A", "B")).robots["A"].mask
    rows = [tuple(np.flatnonzero(row)) for row in masks if row.any()]
    arms_rows = [i for i, row in enumerate(rows) if row == ARMS]
    grown_rows = [i for i, row in enumerate(rows) if row == tuple(range(3, 17))]
    assert arms_rows and grown_rows and min(grown_rows) > min(arms_rows), "the arms first, then the grippers too"
    assert not load_episode(path, ("A", "B")).robots["B"].mask.any()
