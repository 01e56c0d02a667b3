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
from server.eval.checkpoints import CheckpointTracker, checkpoints
from server.eval.execution_failures import ExecutionFailures, ExecutionFailureTracker
from server.protocol import messages as m
from server.protocol.layout import ACTION_DIM, BASE, LEFT_ARM
from server.sim.backend import env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld
from server.teleop.corrector import (
    ARMS,
    GRIPPERS,
    PLACED_SHOULDER,
    SHOULDERS,
    Corrector,
)
from server.teleop.demonstrator import TICK_S, Demonstrator, DemoStyle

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
