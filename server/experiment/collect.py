"""Collection through the console by scripted operators, as a person's session records it:

- Stage 1: a Demonstrator teleoperates one robot; the simulator's compliant partner holds the
  other side (the backend runs with --partner human).
- Stage 2: the Demonstrator teleoperates B, following A's actual progress, while the console
  runs pi_A(1) on A with a deployment variation drawn from the episode's seed.
- Stage 3: pi_A(1) on A and pi_B(2) on B, each varied; B is paused once after a given
  checkpoint (optionally only once A's base is under way after it), for a duration drawn from the seed,
  and the Corrector takes A on only the dims it corrects when coordination starts to fail.

Each episode: reset with its seed, wait for the world after the reset, hand the robots out,
record, end with the outcome (success: every phase checkpoint reached), hand everything back.
With `lockstep` the operator is a lockstep participant: it acts once per tick output and acks
it, hands the robots out before the reset (no tick runs in between), and counts simulated time.
Each episode's notes keep what varied (the demonstrator's style, the pause) as JSON; the
console records the deployed policies with their variation itself.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from server.eval.checkpoints import CheckpointTracker, checkpoints
from server.eval.runner import reset_scene
from server.protocol import messages as m
from server.protocol.bus import Bus
from server.protocol.lockstep import LockstepParticipant
from server.teleop.corrector import CARRYING_S, MOVING, Corrector
from server.teleop.demonstrator import TICK_S, Demonstrator, DemoStyle
from server.teleop.scripted_operator import OperatorError, ScriptedOperator

SETTLE_S = 0.5  # kept recording after the episode's end condition
OPERATOR = "scripted-operator"


@dataclass(frozen=True)
class Stage3Pause:
    """How a Stage-3 episode pauses B, and what the corrector knows of it."""

    at: str  # the checkpoint after which B is paused
    seconds: tuple[float, float]  # the pause's length is drawn from this range
    known: bool = True  # the corrector is told (else it sees only what B does: a stall once B's
    # base and arms have been still for 0.3 s)
    reaction_s: float = 0.0  # told, it steps in on the pause this long after the pause began
    while_moving: bool = False  # B is paused only once A's base is under way after the
    # checkpoint (UnderWay): a person testing whether A yields presses Pause while A carries on,
    # not while it stands or still lifts (then nothing shows whether it would go on)


class UnderWay:
    """Whether a robot's base is under way, fed its states as they come: moving (over the
    corrector's MOVING) on each of its last CARRYING_S of ticks, as the corrector counts it (not
    a jolt)."""

    def __init__(self) -> None:
        self._stamp_ns: int | None = None
        self._moving_ticks = 0

    def update(self, state: m.RobotState | None) -> bool:
        if state is not None and state.header.stamp_ns != self._stamp_ns:
            self._stamp_ns = state.header.stamp_ns
            moving = float(np.hypot(state.velocity[0], state.velocity[1])) > MOVING
            self._moving_ticks = self._moving_ticks + 1 if moving else 0
        return self._moving_ticks * TICK_S >= CARRYING_S - TICK_S / 2


@dataclass
class CollectedEpisode:
    index: int
    seed: int
    outcome: str
    reached: list[str]
    notes: dict[str, object] = field(default_factory=dict)
    interventions: int = 0  # Stage 3: the corrector's takeovers
    corrections: list[str] = field(default_factory=list)  # Stage 3: "reason@tick" of each, in order


class Collector:
    """One scripted operator at the console, collecting episodes of one task."""

    def __init__(
        self,
        bus: Bus,
        task: str,
        timeout_s: float,
        perturbation: float,
        backend: str = "sim",
        lockstep: bool = False,
    ) -> None:
        self.bus = bus
        self.task = task
        self.timeout_s = timeout_s
        self.perturbation = perturbation
        self.backend = backend
        self.operator = ScriptedOperator(bus, OPERATOR)
        self.lockstep = lockstep
        self._participant: LockstepParticipant | None = None

    def close(self) -> None:
        if self._participant is not None:
            self._participant.close()
        self.operator.close()

    def wait_console(self, robots: tuple[str, ...], policies: tuple[str, ...] = ()) -> None:
        """Wait until the console hands out `robots`; in lockstep, until the `policies` this
        collection deploys have joined, and then join as a participant."""
        client = self.operator.client
        client.wait_console(robots=robots)
        if self.lockstep:
            try:
                client.wait_lockstep(policies)
                scene = self.operator.next_scene(robots, -1)
                self._participant = client.join_lockstep(scene.header.stamp_ns)
            except TimeoutError as error:
                raise OperatorError(str(error)) from None

    # ------------------------------------------------------------------ stages
    def stage1(self, robot: str, seed: int) -> CollectedEpisode:
        style = DemoStyle.draw(seed)
        demonstrator = Demonstrator(self.task, robot, style)
        self.operator.call("set_stage", stage="stage1", robot=robot)

        def begin() -> None:
            self.operator.take(robot, f"demonstrator-{robot}")

        def step(_env: m.EnvState | None, _tracker: CheckpointTracker, _now_s: float) -> bool:
            self.operator.tick(robot, demonstrator)
            return demonstrator.done

        notes = {"demonstrator": robot, "style": asdict(style)}
        return self._episode("stage1", seed, (robot,), notes, begin, step)

    def stage2(self, seed: int, policy_a: str, variation_a: m.DeploymentVariation) -> CollectedEpisode:
        style = DemoStyle.draw(seed)
        demonstrator = Demonstrator(self.task, "B", style, lead="A")
        self.operator.call("set_stage", stage="stage2")

        def begin() -> None:
            self.operator.call("run_policy", robot="A", source=policy_a, variation=variation_a)
            self.operator.take("B", "demonstrator-B")

        def step(_env: m.EnvState | None, _tracker: CheckpointTracker, _now_s: float) -> bool:
            self.operator.tick("B", demonstrator)
            return demonstrator.done

        notes = {"demonstrator": "B", "style": asdict(style), "lead": "A"}
        return self._episode("stage2", seed, ("A", "B"), notes, begin, step)

    def stage3(
        self,
        seed: int,
        policies: tuple[str, str],
        variations: tuple[m.DeploymentVariation, m.DeploymentVariation],
        pause: Stage3Pause,
    ) -> CollectedEpisode:
        """One joint rollout with B paused once after `pause.at` (and, `while_moving`, once A's
        base is under way after it), watched by the corrector."""
        pause_at = pause.at
        if pause_at not in [c.name for c in checkpoints(self.task)]:
            raise ValueError(f"no checkpoint {pause_at!r} to pause after in {self.task}")
        pause_len = round(float(np.random.default_rng([seed, 3]).uniform(*pause.seconds)), 2)
        corrector = Corrector(self.task, reaction_s=pause.reaction_s)
        self.operator.call("set_stage", stage="stage3")
        paused_until: list[float | None] = [None]
        under_way = UnderWay()

        def begin() -> None:
            for robot, policy, variation in zip(("A", "B"), policies, variations, strict=True):
                self.operator.call("run_policy", robot=robot, source=policy, variation=variation)

        def step(_env: m.EnvState | None, tracker: CheckpointTracker, now_s: float) -> bool:
            reached = [r.name for r in tracker.reached]
            moving = under_way.update(self.operator.latest("A"))
            if pause_at in reached and paused_until[0] is None and (moving or not pause.while_moving):
                self.operator.call("pause", robot="B", duration_s=pause_len)
                paused_until[0] = now_s + pause_len
            until = paused_until[0]
            told = pause.known and until is not None and now_s < until
            self.operator.correct_tick(corrector, "corrector", paused=told)
            return tracker.done

        def summary() -> str:
            return "corrections: " + (", ".join(_corrections(corrector)) or "none")

        corrector_knows = {"known": pause.known, "reaction_s": pause.reaction_s}
        when = {"at": pause_at, "while_moving": pause.while_moving, "seconds": pause_len}
        notes = {"corrector": "A", "pause": {"robot": "B", **when, **corrector_knows}}
        episode = self._episode("stage3", seed, ("A", "B"), notes, begin, step, summary)
        episode.interventions = len(corrector.corrections)
        episode.corrections = _corrections(corrector)
        return episode

    # ------------------------------------------------------------------ one episode
    def _episode(
        self,
        stage: str,
        seed: int,
        robots: tuple[str, ...],
        notes: dict[str, object],
        begin: Callable[[], None],
        step: Callable[[m.EnvState | None, CheckpointTracker, float], bool],
        summary: Callable[[], str] | None = None,
    ) -> CollectedEpisode:
        """One episode recorded through the console; its stop notes say how far it got (and
        `summary()`, e.g. the Stage-3 corrections)."""
        self._hand_back()
        if self.lockstep:
            begin()  # before the reset: the world stands still until this operator acks
        reset_ns = reset_scene(self.bus, self.backend, seed, self.perturbation)
        self.operator.wait_fresh(robots, reset_ns)
        if not self.lockstep:
            begin()
        notes_text = json.dumps(notes, sort_keys=True)
        index = self.operator.call("episode_start", stage=stage, seed=seed, notes=notes_text).status.episode
        tracker = CheckpointTracker(self.task)
        last_env_ns = -1
        started = next_tick = time.monotonic()
        ended_at: float | None = None
        outcome = "aborted"  # until the loop ends by itself
        try:
            while True:
                if self._participant is not None:  # lockstep: one tick output at a time, on its clock
                    env: m.EnvState | None = self.operator.next_scene(robots, max(last_env_ns, reset_ns - 1))
                    assert env is not None
                    now_s = (env.header.stamp_ns - reset_ns) / 1e9
                else:
                    env, now_s = self.operator.scene(), time.monotonic() - started
                if now_s >= self.timeout_s:
                    break
                if env is not None and env.header.stamp_ns != last_env_ns and env.header.stamp_ns >= reset_ns:
                    last_env_ns = env.header.stamp_ns
                    tracker.update(env)
                if step(env, tracker, now_s) and ended_at is None:
                    ended_at = now_s
                if ended_at is not None and now_s - ended_at >= SETTLE_S:
                    break
                if self._participant is not None:
                    assert env is not None
                    self._participant.ack(env.header.stamp_ns, self.operator.sent())
                    continue
                next_tick += TICK_S
                time.sleep(max(0.0, next_tick - time.monotonic()))
            outcome = "success" if tracker.done else "failure"
        finally:
            reached = [r.name for r in tracker.reached]
            total = len(checkpoints(self.task))
            closing = f"{len(reached)}/{total} checkpoints" + (f"; {summary()}" if summary else "")
            self.operator.call("episode_stop", outcome=outcome, notes=closing)
            self._hand_back()
        return CollectedEpisode(index, seed, outcome, reached, notes)

    def _hand_back(self) -> None:
        """Nobody holds a robot and no policy runs: the state every episode starts from."""
        status = self.operator.call("status").status
        if status.holder_client == OPERATOR:
            self.operator.release()
        for robot in status.policies:
            self.operator.call("stop_policy", robot=robot)


def _corrections(corrector: Corrector) -> list[str]:
    """Each correction as reason@tick (the corrector's ticks from the episode's start)."""
    return [f"{correction.reason}@{tick}" for correction, tick in corrector.corrections]
