"""The scripted Stage-3 corrector's rules, one situation at a time: synthetic states of both
robots and the board, and rollouts of the pair in the simulator where a rule needs the physics."""

from __future__ import annotations

import numpy as np
import pytest

from server.eval.checkpoints import PAINTING_TABLE_HALF_M, checkpoints
from server.protocol import messages as m
from server.protocol.layout import ACTION_DIM, BASE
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
from server.teleop.demonstrator import TABLE_EDGE_STOP_M, TICK_S
from tests.test_corrector import rollout

# Paused 0.6-1.3 s, the uncorrected pair fails and the corrected one succeeds. At 1.5 s both fail:
# B's scripted clock runs on through its pause, so it carries too little of the way afterwards.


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
