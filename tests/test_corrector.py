"""The scripted Stage-3 corrector: it watches a joint rollout in which robot B is paused
mid-carry and robot A's policy moves on regardless, and intervenes on A's base alone."""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from policies.history import HistoryBuffer
from policies.scripted import Phase, ScriptedPolicy
from server.eval.checkpoints import PAINTING_TABLE_HALF_M, CheckpointTracker, checkpoints
from server.eval.execution_failures import ExecutionFailures, ExecutionFailureTracker
from server.protocol import messages as m
from server.protocol.layout import ACTION_DIM, BASE, LEFT_ARM
from server.sim.backend import env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld
from server.teleop.corrector import (
    ARMS,
    CAUGHT_UP_M,
    GIVE_UP_S,
    GRIPPERS,
    HAND_BACK_S,
    HELD_ALONE,
    PLACED_SHOULDER,
    SHOULDERS,
    STALL_S,
    Correction,
    Corrector,
)
from server.teleop.demonstrator import TABLE_EDGE_STOP_M, TICK_S, Demonstrator, DemoStyle

# Paused 0.6-1.3 s, the uncorrected pair fails and the corrected one succeeds. At 1.5 s both fail:
# B's scripted clock runs on through its pause, so it carries too little of the way afterwards.
PAUSE_S = 1.0
SETTLED_S = 1.0  # a rollout ends this long after the task is done and the corrector is out
WINDOW_TICKS = int(25.0 / TICK_S)  # ... or at 25 s: the window its correction densities are over
OVERRUN_S = 10.0  # how long a console session may run on past its length for the corrector to hand back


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
    board_y: np.ndarray  # per tick, the board's y (painting)

    def corrected_fraction(self) -> float:
        """The fraction of the 25-s window's ticks with any dim corrected (a rollout that ended
        early, done and handed back, corrects nothing after)."""
        return float(self.masks.any(axis=1).sum() / WINDOW_TICKS)

    def mask_density(self) -> float:
        """The fraction of the window's tick-dims corrected."""
        return float(self.masks.sum() / (WINDOW_TICKS * ACTION_DIM))


def rollout(
    task: str,
    correct: bool,
    pause_phase: str | None = "carry",
    pause_s: float = PAUSE_S,
    pause_after_s: float = 0.2,
    speed_b: float = 1.0,
    pause_known: bool = True,
    a_lowers: bool = True,
    b_follows: bool = False,
    stall_twitch_rad: float = 0.0,
    a_carry_s: float | None = None,
) -> Rollout:
    """A ignores its partner (it goes on whatever B does); B is paused for `pause_s`,
    `pause_after_s` after A's phase `pause_phase` begins (None: never). B's script runs at `speed_b`. With
    `pause_known` False the corrector is not told: to it, B has stalled by itself. With
    `a_lowers` False A's arms stay up through its lower and release phases (it lets go of the
    object up); with `b_follows` B is the Stage-2 demonstrator following A's progress (it lowers
    once the object starts down), as pi_B(2) learned to. `stall_twitch_rad`: while paused, B's
    shoulders twitch by this much every 1.5 s, up and back in turn (a learned policy that has
    stopped is rarely perfectly still). `a_carry_s`: A's carry lasts this long (it goes on past
    the table's edge after about 4 s)."""
    build = build_scene(task)
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    policies = {"A": ScriptedPolicy(task, "A", ignore_partner=True), "B": ScriptedPolicy(task, "B", speed=speed_b)}
    if a_carry_s is not None:
        phases = policies["A"].phases
        policies["A"].phases = tuple(Phase("carry", a_carry_s) if p.name == "carry" else p for p in phases)
    follower = Demonstrator(task, "B", DemoStyle(), lead="A") if b_follows else None
    arms_up = np.zeros(ACTION_DIM)
    history = {robot: HistoryBuffer() for robot in "AB"}
    last = {robot: np.zeros(ACTION_DIM) for robot in "AB"}
    corrector, tracker, failures = Corrector(task), CheckpointTracker(task), ExecutionFailureTracker(task)
    reached: list[str] = []
    masks, shoulder, paused_ticks, board_y = [], [], [], []
    pause: tuple[int, int] | None = None
    settled_ticks = 0
    for tick in range(WINDOW_TICKS):
        env = env_state_of(world, tick, tick)
        reached += [r.name for r in tracker.update(env)]
        failures.update(env)
        for robot in "AB":
            position, velocity = world.robot_state(robot)
            history[robot].push(tick, position, velocity, last[robot], world.arm_torques(robot))
        action = {robot: policies[robot].predict(history[robot].observation())[0] for robot in "AB"}
        phase_a = policies["A"].phase_at(policies["A"]._clock_s)[0]
        if phase_a == "settle":
            arms_up = action["A"].copy()
        elif phase_a in ("lower", "release") and not a_lowers:
            action["A"][list(ARMS)] = arms_up[list(ARMS)]
        if follower is not None:
            action["B"] = follower.act(world.robot_state("B")[0], env, observed(world, "A", tick))
        if pause is None and policies["A"].phase_at(policies["A"]._clock_s)[0] == pause_phase:
            begin = tick + round(pause_after_s / TICK_S)
            pause = (begin, begin + int(pause_s / TICK_S))
        paused = pause is not None and pause[0] <= tick < pause[1]
        if paused:  # the console holds B: base stopped, arms where they were
            action["B"] = last["B"].copy()
            action["B"][list(BASE)] = 0.0
            since = tick - pause[0] if pause is not None else 0
            if stall_twitch_rad and since % int(1.5 / TICK_S) == int(1.5 / TICK_S) - 1:
                action["B"][list(SHOULDERS)] += stall_twitch_rad * (-1) ** (since // int(1.5 / TICK_S))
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
        board_y.append(env.object_pose[1] if env.object_pose else 0.0)
        for robot in "AB":
            last[robot] = action[robot]
            world.apply(robot, action[robot])
        world.step()
        # The task done, the corrector out and no pause to come: what is left of the 25 s is a
        # still scene (the cloth costs most of the suite's physics).
        pause_over = pause_phase is None or (pause is not None and tick >= pause[1])
        over = tracker.done and corrector.active is None and pause_over
        settled_ticks = settled_ticks + 1 if over else 0
        if settled_ticks >= SETTLED_S / TICK_S:
            break
    return Rollout(
        reached,
        corrector,
        np.array(masks),
        failures.result,
        np.array(shoulder),
        np.array(paused_ticks),
        np.array(board_y),
    )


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
    fraction = corrected.corrected_fraction()
    assert 0.05 < fraction < 0.3, f"sparse: {fraction:.2f} of the ticks"
    released_at = corrector.corrections[1][1]
    before = masks[: released_at - 1]
    driven = np.isin(np.arange(ACTION_DIM), BASE)
    assert (before[before.any(axis=1)] == driven).all(), "exactly the base dims"


@pytest.mark.parametrize("task", ["painting", "tablecloth"])
def test_the_corrector_hands_back_and_stays_out_of_a_pair_in_phase(task: str) -> None:
    result = rollout(task, correct=True)
    assert result.reached == [c.name for c in checkpoints(task)]
    assert result.corrector.active is None, "handed back by the end"
    assert result.corrected_fraction() < 0.3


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
    # A had lowered its side before it let go: lowering it further with B's would press its hands
    # 0.2-0.3 rad past the placing pose into the table.
    assert result.shoulder_a[corrected].max() < PLACED_SHOULDER + 0.03, "held at the table, not pressed into it"
    # On the painting A waits ~7 s with its side held down for B, which lags its carry by ~5 s.
    assert result.mask_density() < 0.3, f"mask density {result.mask_density():.3f}"
    assert result.corrector.active is None, "handed back once it was put down"


def test_a_release_with_the_board_up_is_led_down_with_a_partner_that_waits_for_it() -> None:
    """A lets go with the board still up; B, like pi_B(2), lowers only once the board starts
    down. Holding A's arms still would leave each robot waiting on the other until the corrector
    gave up and A dropped the board; the corrector leads A's side down instead, B follows, and A
    lets go with the board on the table."""
    uncorrected = rollout("painting", correct=False, pause_phase=None, a_lowers=False, b_follows=True)
    assert uncorrected.failures.premature_release == {"A"}, "A let go with the board up"
    result = rollout("painting", correct=True, pause_phase=None, a_lowers=False, b_follows=True)
    reasons = [c.reason for c, _ in result.corrector.corrections]
    assert reasons == ["release_early"], reasons
    assert not result.failures.premature_release, "the board was down before A let go"
    assert result.reached == [c.name for c in checkpoints("painting")]
    began = result.corrector.corrections[0][1]
    assert result.shoulder_a[began:].max() - result.shoulder_a[began] > 0.25, "A's side was led down"
    assert result.corrector.active is None, "handed back once it was put down"


def test_on_the_tablecloth_a_held_release_is_not_led_down() -> None:
    """The cloth's weight hardly reaches the partner's arms, so a learned partner cannot follow a
    lead down (the tablecloth's Stage 3: A led down, pi_B(2) held its side up for 20 s): there
    the corrector holds A's side up with B's instead."""
    result = rollout("tablecloth", correct=True, pause_phase=None, a_lowers=False, b_follows=True)
    assert [c.reason for c, _ in result.corrector.corrections] == ["release_early"]
    corrected = result.masks.any(axis=1)
    assert np.ptp(result.shoulder_a[corrected]) < 0.02, "A's side held where it was"


def test_once_the_partner_lets_go_a_held_side_is_put_down_alone_before_letting_go() -> None:
    """A opens its grippers with its side of the cloth up; B lowers its own side and lets go. The
    corrector handed A back there, with its side up, and A dropped it: it now puts A's side down
    itself, lets go on the table and only then hands back."""
    result = rollout("tablecloth", correct=True, pause_phase=None, a_lowers=False)
    assert "release_early" in [c.reason for c, _ in result.corrector.corrections]
    assert result.failures.premature_release == {"B"}, "B let go of a cloth still up on A's side; A did not"
    assert result.reached == [c.name for c in checkpoints("tablecloth")]
    began = next(tick for c, tick in result.corrector.corrections if c.reason == "release_early")
    assert result.shoulder_a[began:].max() - result.shoulder_a[began] > 0.2, "A's side was put down"
    assert result.corrector.active is None, "handed back once it had let go"


def test_a_lift_while_the_partner_holding_its_side_is_paused_is_held_until_it_resumes() -> None:
    """B holds its side and is paused just as A starts to lift (the tablecloth eval pauses B at
    `grasp`): A's arms are held down until B goes on, not left to lift A's side alone (which a
    rule for a partner not holding yet did not see)."""
    pause = {"pause_phase": "lift", "pause_s": 1.0, "pause_after_s": 0.0, "speed_b": 1.15}
    uncorrected = rollout("tablecloth", correct=False, **pause)
    paused = np.flatnonzero(uncorrected.paused)
    assert uncorrected.shoulder_a[paused[-1]] - uncorrected.shoulder_a[paused[0]] < -0.2, "A lifts alone"
    result = rollout("tablecloth", correct=True, **pause)
    assert result.corrector.corrections[0][0].reason == "lift_alone"
    assert abs(result.shoulder_a[paused[-1]] - result.shoulder_a[paused[0]]) < 0.02, "held down through the pause"
    assert result.reached == [c.name for c in checkpoints("tablecloth")]


def _robot(robot: str, position: np.ndarray, velocity: np.ndarray) -> m.RobotState:
    header = m.Header(stamp_ns=1, seq=1, robot=robot)
    return m.RobotState(header=header, position=position.tolist(), velocity=velocity.tolist(), holding=True)


def _arms(robot: str, shoulder: float, shoulder_velocity: float = 0.0, gripper_velocity: float = 0.0) -> m.RobotState:
    """A robot state with only the shoulders and grippers set (grippers closed)."""
    position, velocity = np.zeros(ACTION_DIM), np.zeros(ACTION_DIM)
    position[list(SHOULDERS)], velocity[list(SHOULDERS)] = shoulder, shoulder_velocity
    position[list(GRIPPERS)], velocity[list(GRIPPERS)] = 1.0, gripper_velocity
    return _robot(robot, position, velocity)


def _board(z: float, holders: str = "AB", y: float = 0.0) -> m.EnvState:
    """The painting's board at height z (and y), held with both hands by each of `holders`."""
    grasps = [m.Grasp(gripper=f"{r}/{hand}", target=f"board/{r}_{hand}") for r in holders for hand in ("left", "right")]
    header = m.Header(stamp_ns=1, seq=1, robot="env")
    return m.EnvState(
        header=header,
        task="painting",
        object_pose=[0, y, z, 1, 0, 0, 0],
        cloth_vertices=[],
        cloth_shape=[],
        grasps=grasps,
    )


def test_a_release_escalated_from_a_held_lift_holds_the_arms_with_the_partner_from_there() -> None:
    """A lifts before B holds its side (held down), then opens its grippers once B holds: the
    correction grows to a release, and A's arms move with B's shoulders from where B's were,
    not from where B's were before it held (a shift by all of B's shoulder angle)."""
    corrector = Corrector("painting")
    corrector.decide(_arms("A", -0.15), _arms("B", -0.15), _board(0.62, ""))  # at rest
    lift = corrector.decide(_arms("A", -0.16, shoulder_velocity=-0.2), _arms("B", -0.15), _board(0.62, "A"))
    assert lift is not None and lift.reason == "lift_alone"
    grown = corrector.decide(_arms("A", -0.16, gripper_velocity=-1.0), _arms("B", -0.15), _board(0.66, "AB"))
    assert grown is not None and grown.reason == "release_early"
    np.testing.assert_allclose(corrector.target()[list(SHOULDERS)], -0.16, atol=1e-9)


def test_a_release_escalated_from_a_base_correction_holds_the_arms_where_they_are_then() -> None:
    """A's base is corrected while B is paused; A then lowers and opens its grippers: the arms
    are held where they are then, not pulled back up to where they were when the base was taken."""
    corrector = Corrector("painting")
    lifted = np.zeros(ACTION_DIM)
    lifted[list(SHOULDERS)] = -0.5
    still, carrying = np.zeros(ACTION_DIM), np.zeros(ACTION_DIM)
    carrying[1] = 0.1
    corrector.decide(_robot("A", lifted, still), _robot("B", lifted, still), _board(0.62), paused=True)  # at rest
    found = None
    for _ in range(10):
        found = corrector.decide(_robot("A", lifted, carrying), _robot("B", lifted, still), _board(0.72), paused=True)
    assert found is not None and found.reason == "partner_stalled"
    lowered = lifted.copy()
    lowered[list(SHOULDERS)] = -0.3
    opening = still.copy()
    opening[list(GRIPPERS)] = -1.0
    found = corrector.decide(_robot("A", lowered, opening), _robot("B", lifted, still), _board(0.70), paused=True)
    assert found is not None and found.reason == "release_early"
    target = corrector.target()
    assert np.allclose(target[list(SHOULDERS)], -0.3), target[list(SHOULDERS)]
    assert np.allclose(target[list(GRIPPERS)], 1.0)


def test_a_base_correction_waits_for_a_following_partner_to_catch_up_then_hands_back() -> None:
    """B stalls mid-carry while A carries on; A's base is stopped. B then moves again, following A
    (pi_B(2) learned to): A's base stays stopped until B has made up the distance A went on
    without it, then moves with B and hands back while B still moves. Moving with B from its
    first step, each followed the other and the pair carried the board off the table."""
    corrector = Corrector("painting")
    lifted = np.zeros(ACTION_DIM)
    lifted[list(SHOULDERS)] = -0.5
    carrying = np.zeros(ACTION_DIM)
    carrying[1] = 0.1  # m/s in y, yaw 0: world y
    a, b = lifted.copy(), lifted.copy()
    b[1] = -1.0
    step = carrying[1] * TICK_S

    def tick(a_moves: bool, b_moves: bool) -> Correction | None:
        a[1] += step if a_moves else 0.0
        b[1] += step if b_moves else 0.0
        own = _robot("A", a, carrying if a_moves else np.zeros(ACTION_DIM))
        return corrector.decide(own, _robot("B", b, carrying if b_moves else np.zeros(ACTION_DIM)), _board(0.72))

    corrector.decide(_robot("A", a, np.zeros(ACTION_DIM)), _robot("B", b, np.zeros(ACTION_DIM)), _board(0.62))
    for _ in range(10):  # carrying together
        assert tick(a_moves=True, b_moves=True) is None
    found = None
    while found is None:  # B stalls, A carries on
        found = tick(a_moves=True, b_moves=False)
        assert a[1] < 0.2, "the stall was never corrected"
    assert found.reason == "partner_stalled"
    went_on = a[1] - 0.1 * TICK_S * 10
    assert went_on > 0.03
    waited = 0
    while corrector.target()[1] == 0.0:  # B follows; A's base waits
        assert tick(a_moves=False, b_moves=True) is not None
        waited += 1
        assert waited < 100, "A never moved with B again"
    made_up = b[1] - (-1.0 + 10 * step)
    assert made_up >= went_on - CAUGHT_UP_M - 1e-9, f"A moved with B {made_up:.3f} m into {went_on:.3f} m"
    followed = [corrector.target()[1]]
    while corrector.active is not None:  # caught up: A moves with B, and hands back
        tick(a_moves=True, b_moves=True)
        followed.append(corrector.target()[1] if corrector.active is not None else carrying[1])
        assert len(followed) < round(HAND_BACK_S / TICK_S) + 3, "still correcting while B moves on"
    assert np.allclose(followed, carrying[1])
    assert [c.reason for c, _ in corrector.corrections] == ["partner_stalled"]


def test_a_corrector_with_a_reaction_time_steps_in_on_a_told_pause_that_late() -> None:
    """B is paused mid-carry (told) and A carries on, dragging B's arms (so B never looks still).
    A corrector with a 0.3-s reaction time stops A's base 15 ticks after the pause began, not
    before, and then waits for B to make up all the distance A went on from the pause's start,
    the reaction's ticks included. Without one it stops A at the pause's first tick."""
    lifted = np.zeros(ACTION_DIM)
    lifted[list(SHOULDERS)] = -0.5
    carrying = np.zeros(ACTION_DIM)
    carrying[1] = 0.1  # m/s in y, yaw 0: world y
    dragged = np.zeros(ACTION_DIM)
    dragged[list(ARMS)] = 0.1  # rad/s: B's arms pulled along by the board A carries
    step = carrying[1] * TICK_S

    def began_after(reaction_s: float) -> tuple[int, float, Corrector]:
        corrector = Corrector("painting", reaction_s=reaction_s)
        a, b = lifted.copy(), lifted.copy()
        b[1] = -1.0
        corrector.decide(_robot("A", a, np.zeros(ACTION_DIM)), _robot("B", b, np.zeros(ACTION_DIM)), _board(0.62))
        for _ in range(10):  # carrying together
            a[1] += step
            b[1] += step
            assert corrector.decide(_robot("A", a, carrying), _robot("B", b, carrying), _board(0.72)) is None
        paused_ticks = 0
        found = None
        while found is None:
            a[1] += step
            paused_ticks += 1
            found = corrector.decide(_robot("A", a, carrying), _robot("B", b, dragged), _board(0.72), paused=True)
            assert paused_ticks < 50, "the told pause was never corrected"
        assert found.reason == "partner_stalled"
        # B resumes and follows A, which waits until B has made up what it went on alone.
        b_then = b[1]
        while corrector.target()[1] == 0.0:
            b[1] += step
            assert corrector.decide(_robot("A", a, np.zeros(ACTION_DIM)), _robot("B", b, carrying), _board(0.72))
            assert b[1] - b_then < 1.0, "A never moved with B again"
        return paused_ticks, b[1] - b_then, corrector

    at_once, made_up_at_once, _ = began_after(0.0)
    assert at_once == 1
    late, made_up_late, _ = began_after(0.3)
    assert late == 1 + round(0.3 / TICK_S)
    went_on = late * step
    assert made_up_late >= went_on - CAUGHT_UP_M - 1e-9, f"B made up {made_up_late:.3f} m of {went_on:.3f} m"
    assert made_up_late > made_up_at_once + 0.02
    with pytest.raises(ValueError, match="reaction_s"):
        Corrector("painting", reaction_s=-0.1)


def test_a_carry_on_past_the_tables_edge_is_stopped_on_the_base() -> None:
    """A carries the painting 5 s, past the table's edge (0.36 m from the start), with B's
    Stage-2 demonstrator following: uncorrected, the board is let go past the edge and falls.
    The corrector stops A's base (its dims alone) once the board's centre comes within 6 cm of the
    edge and holds it until the board is down: the pair places it on the table."""
    uncorrected = rollout("painting", correct=False, pause_phase=None, b_follows=True, a_carry_s=5.0)
    assert "place" not in uncorrected.reached and uncorrected.board_y.max() > PAINTING_TABLE_HALF_M[1]
    corrected = rollout("painting", correct=True, pause_phase=None, b_follows=True, a_carry_s=5.0)
    assert corrected.reached == [c.name for c in checkpoints("painting")]
    assert [c.reason for c, _ in corrected.corrector.corrections] == ["at_table_edge"]
    driven = corrected.masks[corrected.masks.any(axis=1)]
    assert (driven == np.isin(np.arange(ACTION_DIM), BASE)).all(), "the base dims alone"
    began = corrected.corrector.corrections[0][1]
    assert abs(corrected.board_y[began]) > PAINTING_TABLE_HALF_M[1] - 0.06 - 0.01
    assert corrected.board_y.max() < PAINTING_TABLE_HALF_M[1] - 0.03
    assert corrected.corrector.active is None, "handed back once the board was down"


def test_the_edge_rule_waits_for_the_board_to_near_the_edge_going_towards_it() -> None:
    """Direct: A's base carries the lifted board towards the edge; the correction begins only
    within 6 cm of it, holds the base still while the board stays up, and ends once it is down.
    Carried back inwards from near the edge, nothing is corrected."""
    lifted, carrying = np.zeros(ACTION_DIM), np.zeros(ACTION_DIM)
    lifted[list(SHOULDERS)] = -0.5
    carrying[1] = 0.1
    corrector = Corrector("painting")
    assert corrector.decide(_robot("A", lifted, carrying), _robot("B", lifted, carrying), _board(0.62)) is None
    found, y = None, 0.20
    for y in np.arange(0.20, 0.34, 0.002):
        found = corrector.decide(_robot("A", lifted, carrying), _robot("B", lifted, carrying), _board(0.72, y=y))
        if found is not None:
            break
    assert found is not None and found.reason == "at_table_edge" and found.dims == BASE
    assert PAINTING_TABLE_HALF_M[1] - y < TABLE_EDGE_STOP_M <= PAINTING_TABLE_HALF_M[1] - y + 0.003
    for _ in range(20):
        assert corrector.decide(_robot("A", lifted, carrying), _robot("B", lifted, carrying), _board(0.72, y=y))
        assert np.allclose(corrector.target()[list(BASE)], 0.0)
    still = np.zeros(ACTION_DIM)
    for _ in range(round(HAND_BACK_S / TICK_S) + 1):
        corrector.decide(_robot("A", lifted, still), _robot("B", lifted, still), _board(0.62, y=y))
    assert corrector.active is None
    inwards = Corrector("painting")
    inwards.decide(_robot("A", lifted, carrying), _robot("B", lifted, carrying), _board(0.62, y=0.33))
    for y in np.arange(0.33, 0.25, -0.002):
        assert inwards.decide(_robot("A", lifted, carrying), _robot("B", lifted, carrying), _board(0.72, y=y)) is None


def test_a_held_release_that_carries_on_towards_the_edge_takes_the_base_on() -> None:
    """A opened its grippers with the board up (a held release), and its base carries on towards
    the table's edge: the correction grows to stop the base too, keeping its own rule (the
    release is still held and led down), and the record says it grew for the edge."""
    corrector = Corrector("painting")
    lifted, still = np.zeros(ACTION_DIM), np.zeros(ACTION_DIM)
    lifted[list(SHOULDERS)], lifted[list(GRIPPERS)] = -0.5, 1.0
    opening, carrying = still.copy(), still.copy()
    opening[list(GRIPPERS)] = -1.0
    carrying[1] = 0.1
    corrector.decide(_robot("A", lifted, still), _robot("B", lifted, still), _board(0.62))  # at rest
    found = corrector.decide(_robot("A", lifted, opening), _robot("B", lifted, still), _board(0.72, y=0.2))
    assert found is not None and found.reason == "release_early" and not set(BASE) & set(found.dims)
    for y in np.arange(0.20, 0.34, 0.002):
        found = corrector.decide(_robot("A", lifted, carrying), _robot("B", lifted, carrying), _board(0.72, y=y))
    assert found is not None and found.reason == "release_early" and set(found.dims) == set(range(ACTION_DIM))
    assert [c.reason for c, _ in corrector.corrections] == ["release_early", "at_table_edge"]
    target = corrector.target()
    assert np.allclose(target[list(BASE)], 0.0) and np.allclose(target[list(GRIPPERS)], 1.0)


def test_a_partner_that_has_let_go_is_not_stalled() -> None:
    """B has let go of its side and stands still while A's base moves the board on: that is no
    stall to wait out (B will not carry again), so A's base is not held for it. With B holding,
    the same states are a stall."""
    lifted, still, carrying = np.zeros(ACTION_DIM), np.zeros(ACTION_DIM), np.zeros(ACTION_DIM)
    lifted[list(SHOULDERS)] = -0.5
    carrying[1] = 0.1
    for holders, stalled in (("A", False), ("AB", True)):
        corrector = Corrector("painting")
        corrector.decide(_robot("A", lifted, still), _robot("B", lifted, still), _board(0.62))  # at rest
        found = [
            corrector.decide(_robot("A", lifted, carrying), _robot("B", lifted, still), _board(0.72, holders))
            for _ in range(30)
        ]
        assert any(f is not None and f.reason == "partner_stalled" for f in found) == stalled, holders


def test_a_side_held_up_alone_after_the_partner_let_go_is_put_down_and_let_go() -> None:
    """The pair lifted the board together; B let go of its side and A holds the board up alone:
    after GIVE_UP_S the corrector takes A's arms and grippers, leads its shoulders down to the
    placing pose with the grippers closed, then lets go once the board is down and A's side has
    come to rest, and hands back.
    A board held alone only briefly (A letting go itself) is left alone."""
    corrector = Corrector("painting")
    corrector.decide(_arms("A", -0.15), _arms("B", -0.15), _board(0.62))  # at rest
    corrector.decide(_arms("A", -0.3, shoulder_velocity=-0.2), _arms("B", -0.3, -0.2), _board(0.66))  # lift together
    found = [corrector.decide(_arms("A", -0.5), _arms("B", -0.5), _board(0.70, "A")) for _ in range(60)]
    began = next(i for i, f in enumerate(found) if f is not None)
    assert found[began] == HELD_ALONE and began * TICK_S >= GIVE_UP_S - 2 * TICK_S
    shoulders = []
    for _ in range(150):
        corrector.decide(_arms("A", -0.5), _arms("B", -0.5), _board(0.70, "A"))
        target = corrector.target()
        shoulders.append(target[SHOULDERS[0]])
        assert np.allclose(target[list(GRIPPERS)], 1.0), "held closed while the board is up"
    assert np.all(np.diff(shoulders) >= 0) and shoulders[-1] == pytest.approx(PLACED_SHOULDER)
    # The board's centre is down (B's side on the table) while A's side still comes down: no
    # let-go mid-lowering (in Stage 3 it let go at a shoulder of -0.20, still lowering at 0.35 rad/s).
    for _ in range(50):
        corrector.decide(_arms("A", -0.2, shoulder_velocity=0.3), _arms("B", -0.5), _board(0.62, "A"))
        assert np.allclose(corrector.target()[list(GRIPPERS)], 1.0), "held closed until A's side is at rest"
    for _ in range(round(STALL_S / TICK_S) - 1):  # at the placing pose, not yet at rest for STALL_S
        corrector.decide(_arms("A", PLACED_SHOULDER), _arms("B", -0.5), _board(0.62, "A"))
        assert np.allclose(corrector.target()[list(GRIPPERS)], 1.0)
    for _ in range(round(HAND_BACK_S / TICK_S) + 2):  # down and at rest: A lets go...
        corrector.decide(_arms("A", PLACED_SHOULDER), _arms("B", -0.5), _board(0.62, "A"))
    assert corrector.active is not None and np.allclose(corrector.target()[list(GRIPPERS)], 0.0)
    # ... and hands back HAND_BACK_S after it has let go: the opening is part of the correction.
    released = [
        corrector.decide(_arms("A", PLACED_SHOULDER), _arms("B", -0.5), _board(0.62, ""))
        for _ in range(round(HAND_BACK_S / TICK_S) + 1)
    ]
    assert all(r is not None for r in released[:-2]) and released[-1] is None, released
    brief = Corrector("painting")
    brief.decide(_arms("A", -0.15), _arms("B", -0.15), _board(0.62))
    brief.decide(_arms("A", -0.3, shoulder_velocity=-0.2), _arms("B", -0.3, -0.2), _board(0.66))
    assert all(brief.decide(_arms("A", -0.5), _arms("B", -0.5), _board(0.70, "A")) is None for _ in range(40))
    assert brief.decide(_arms("A", -0.5), _arms("B", -0.5), _board(0.62, "")) is None


def test_a_base_correction_takes_the_arms_on_when_a_lowers_alone_during_the_pause() -> None:
    """Tablecloth: B is paused as A backs away (its base is corrected), and A goes on to lower its
    side while B still holds the cloth up: the correction grows to hold A's arms up with B's for
    the rest of the pause, then takes the grippers on when A lets go, without handing back."""
    result = rollout("tablecloth", correct=True, pause_phase="carry", pause_s=2.0)
    corrections = result.corrector.corrections
    assert [c.reason for c, _ in corrections] == ["partner_stalled", "lower_alone", "release_early"], corrections
    dims = [set(c.dims) for c, _ in corrections]
    assert dims[0] == set(BASE) and dims[1] == {*BASE, *ARMS} and dims[2] == set(range(ACTION_DIM)), dims
    held = result.paused.copy()
    held[: corrections[1][1]] = False
    assert held.any() and np.ptp(result.shoulder_a[held]) < 0.05, "A's side held up for the rest of the pause"
    corrected = np.flatnonzero(result.masks.any(axis=1))
    assert np.all(np.diff(corrected) == 1), "one intervention: no hand-back between"
    assert not result.failures.premature_release
    assert result.reached == [c.name for c in checkpoints("tablecloth")]
    assert result.corrector.active is None, "handed back by the end"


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
    assert result.mask_density() < 0.3, f"mask density {result.mask_density():.3f}"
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


def test_a_partner_that_twitches_in_place_has_not_moved_on() -> None:
    """The same stall with B's shoulders twitching 0.01 rad in place: any motion used to count as
    moving again, so the corrector stepped in on the same stall again and again."""
    result = rollout(
        "tablecloth", correct=True, pause_phase="settle", pause_s=6.0, pause_known=False, stall_twitch_rad=0.01
    )
    stalled = np.flatnonzero(result.paused)
    during = [(c.reason, tick) for c, tick in result.corrector.corrections if stalled[0] <= tick <= stalled[-1]]
    assert [reason for reason, _ in during] == ["lower_alone"], during


def corrected_session(
    tmp_path: Path, task: str, pause_at: float, pause_s: float, seconds: float, until_handed_back: bool = False
) -> tuple[Path, Path, Corrector]:
    """A Stage-3 session through the console: both robots run scripted policy nodes (A ignoring
    its partner), B is paused by the operator API at `pause_at` s for `pause_s`, and the corrector
    drives the console like a person for `seconds`; with `until_handed_back`, on while it is still
    in, up to OVERRUN_S more (a slow machine stretches the scripted run). Returns the dataset, the
    episode and the corrector."""
    from datastore.layout import DatasetLayout
    from harness.processes import client_bus, console_process, sim_process, wait_until
    from policies.node import PolicyNode
    from server.teleop.scripted_operator import ScriptedOperator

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
            intervening = False
            overrun = OVERRUN_S if until_handed_back else 0.0
            while (now := time.monotonic() - start) < seconds or (intervening and now < seconds + overrun):
                if now >= pause_at and not pause_sent:
                    operator.call("pause", robot="B", duration_s=pause_s)
                    pause_sent = True
                paused = pause_at <= now < pause_at + pause_s
                intervening = operator.correct_tick(corrector, "Corrector", paused=paused)
                time.sleep(TICK_S)
            assert not (until_handed_back and intervening), (
                f"the corrector was still in {OVERRUN_S} s after the session's {seconds} s"
            )
            operator.call("episode_stop", outcome="success")
        finally:
            operator.close()
            for node in nodes:
                node.close()
            bus.close()
    return dataset, DatasetLayout(dataset).episode_path(index), corrector


@pytest.mark.realtime  # a real-time stack
def test_a_stage3_session_through_the_console_records_exactly_the_corrected_dims(tmp_path) -> None:
    """Both robots run policy nodes; B is paused mid-carry by the operator API; the corrector,
    driving the console like a person, takes A on its base alone and hands back. The recorded
    masks are sparse, cover only the base and only on A, and the reader up-weights those ticks."""
    from datastore.episode_arrays import load_episode
    from datastore.reader import DatasetReader, ReaderConfig
    from harness.processes import recorded_events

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


@pytest.mark.realtime  # a real-time stack
def test_a_correction_that_takes_the_grippers_on_grows_the_recorded_mask(tmp_path) -> None:
    """Tablecloth: B paused holding the cloth up; A lowers (its arms are held up with B's) and
    then opens its grippers: the same intervention takes them on (set_correction), and the
    recording shows the mask growing to the grippers without a hand-back between. (On a loaded
    machine A may still be backing away when the pause begins: the intervention then starts on
    the base and grows to the arms first.)"""
    from datastore.episode_arrays import load_episode
    from harness.processes import recorded_events

    # A's settle begins at 4.6 s (reach 2.0, grasp 0.6, lift 1.4, back away 0.6).
    _, path, corrector = corrected_session(
        tmp_path, "tablecloth", pause_at=4.8, pause_s=2.0, seconds=10.0, until_handed_back=True
    )
    reasons = [c.reason for c, _ in corrector.corrections]
    assert "lower_alone" in reasons and reasons[reasons.index("lower_alone") + 1] == "release_early", reasons
    events = [e for e in recorded_events(path) if e["kind"].startswith(("intervention", "correction"))]
    kinds = [(e["kind"], e["detail"].get("dims")) for e in events]
    started = next(i for i, (kind, _) in enumerate(kinds) if kind == "intervention_started")
    ended = next(i for i, (kind, _) in enumerate(kinds) if kind == "intervention_ended")
    chosen = [set(map(int, kinds[started][1].split(",")))]
    chosen += [
        set(map(int, dims.split(","))) for kind, dims in kinds[started + 1 : ended] if kind == "correction_selected"
    ]
    assert all(a < b for a, b in itertools.pairwise(chosen)), f"each choice takes more dims on: {kinds}"
    assert set(ARMS) <= chosen[-2] and {*ARMS, *GRIPPERS} <= chosen[-1] and not set(GRIPPERS) & chosen[-2], kinds
    masks = load_episode(path, ("A", "B")).robots["A"].mask
    rows = [set(np.flatnonzero(row)) for row in masks if row.any()]
    assert all(a <= b for a, b in itertools.pairwise(rows)), "the recorded mask only grows"
    arms_rows = [i for i, row in enumerate(rows) if set(ARMS) <= row and not set(GRIPPERS) & row]
    grown_rows = [i for i, row in enumerate(rows) if {*ARMS, *GRIPPERS} <= row]
    assert arms_rows and grown_rows and min(grown_rows) > min(arms_rows), "the arms first, then the grippers too"
    assert not load_episode(path, ("A", "B")).robots["B"].mask.any()
