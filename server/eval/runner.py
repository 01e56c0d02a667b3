"""Evaluation rollouts over the bus, as a headless operator: reset the scene, deploy both
policies, record an `eval` episode, mark phase checkpoints from the environment state, pause a
partner at chosen checkpoints, and end with the outcome (success: every checkpoint reached).

The checkpoints go on the bus as `phase_checkpoint` events, so the console records them in the
episode beside its own pause events; the review issue's metrics read them from there.

With `lockstep` the runner is a lockstep participant: it acks each environment state once it has
marked its checkpoints and made its pause calls, and between rollouts it acks nothing, so the
world stands still while it resets and deploys. It deploys before it resets there (no tick runs
in between), so each policy node's first observation is the reset scene; and it counts time on
the simulated clock. Then a rollout repeats exactly for its seed.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

from rich.console import Console
from rich.progress import Progress

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusError
from server.protocol.lockstep import NEXT_OUTPUT_WAIT_S, LockstepParticipant
from server.protocol.operator_client import OperatorClient

from .checkpoints import CheckpointTracker, Reached, checkpoints
from .config import EvalConfig, PausePlan
from .variation import draw_variation

ROBOTS = ("A", "B")
ENV_WAIT_S = 10.0


class EvalError(RuntimeError):
    pass


@dataclass
class RolloutResult:
    rollout: int
    seed: int
    episode: int
    reached: list[Reached] = field(default_factory=list)
    pauses: list[PausePlan] = field(default_factory=list)
    outcome: str = "failure"
    duration_s: float = 0.0


def reset_scene(bus: Bus, backend: str, seed: int, perturbation: float) -> int:
    """Reset the scene; returns the backend's clock at its reply, so that states from before the
    reset can be told apart on the backend's own clock (it may be another host)."""
    request = m.ResetRequest(
        header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID), seed=seed, perturbation=perturbation
    )
    try:
        reply = bus.request(t.RESET, request, m.Reply, timeout_s=5.0, backend=backend)
    except BusError as error:
        raise EvalError(f"reset: {error}") from None
    if not reply.ok:
        raise EvalError(f"reset: {reply.error}")
    return reply.header.stamp_ns


class EvalRunner:
    """One eval run on `bus` (its own session for the CLI, the console's for the Eval panel).
    `results` grows as rollouts end; `cancel()` ends the current rollout as aborted."""

    def __init__(
        self, config: EvalConfig, bus: Bus, out: Console | None = None, cancel: threading.Event | None = None
    ) -> None:
        self.config = config
        self.seeds = config.seed_list()
        self.bus = bus
        self.out = out or Console(stderr=True)
        self.operator = OperatorClient(bus, config.client, config.console)
        self._env: queue.Queue[m.EnvState] = queue.Queue(maxsize=1000)
        self._events = bus.publisher(t.EVENTS, source=config.client)
        self._env_sub = bus.subscribe(t.ENV_STATE, self._on_env)
        self._cancelled = cancel or threading.Event()  # cancel(), or an event shared with other runners
        self.task = ""
        self.pauses: list[PausePlan] = []
        self.results: list[RolloutResult] = []
        self.current: RolloutResult | None = None  # the rollout under way
        self._participant: LockstepParticipant | None = None

    def cancel(self) -> None:
        self._cancelled.set()

    def close(self) -> None:
        """Undeclare what this runner put on the bus (a long-lived session outlives it)."""
        if self._participant is not None:
            self._participant.close()
        self.bus.undeclare(self._env_sub)
        self.bus.undeclare(self._events)
        self.operator.close()

    def _on_env(self, env: m.EnvState, _key: str) -> None:
        try:
            self._env.put_nowait(env)
        except queue.Full:  # nobody is reading (between rollouts): keep the newest
            self._drain()
            self._env.put_nowait(env)

    def _drain(self) -> None:
        while True:
            try:
                self._env.get_nowait()
            except queue.Empty:
                return

    def _call(self, action: str, **fields: object) -> m.OperatorReply:
        reply = self.operator.call(action, **fields)  # type: ignore[arg-type]
        if not reply.ok:
            raise EvalError(f"{action}: {reply.error}")
        return reply

    def _next_env(self, timeout_s: float) -> m.EnvState:
        try:
            return self._env.get(timeout=timeout_s)
        except queue.Empty:
            raise EvalError(f"no environment state from backend {self.config.backend!r} for {timeout_s:g} s") from None

    def prepare(self) -> None:
        """Wait for the console and the scene, learn the task, check the pause plan, choose eval."""
        config = self.config
        robots = tuple(r for r, p in zip(ROBOTS, (config.policy_a, config.policy_b), strict=True) if p)
        self.operator.wait_console(robots=robots)
        if config.lockstep:  # the policy nodes first: once this runner joins, ticks wait for it
            try:
                self.operator.wait_lockstep(tuple(p for p in (config.policy_a, config.policy_b) if p))
            except TimeoutError as error:
                raise EvalError(str(error)) from None
        env = self._next_env(ENV_WAIT_S)
        self.task = env.task
        self.pauses = [PausePlan.parse(text, self.task) for text in config.pause]
        for plan in self.pauses:
            if plan.robot not in robots:
                raise EvalError(f"pause of {plan.robot}: no policy runs on it (the compliant partner cannot be paused)")
        self._call("set_stage", stage="eval")
        if config.lockstep:
            try:
                self._participant = self.operator.join_lockstep(env.header.stamp_ns)
            except TimeoutError as error:
                raise EvalError(str(error)) from None

    def run(self) -> list[RolloutResult]:
        self.prepare()
        with Progress(console=self.out, transient=True) as progress:
            bar = progress.add_task(f"eval {self.task}", total=len(self.seeds))
            for i in range(len(self.seeds)):
                if self._cancelled.is_set():
                    break
                self.results.append(self.rollout(i))
                progress.advance(bar)
        return self.results

    def _stop_policies(self) -> None:
        status = self._call("status").status
        for robot in status.policies:
            self._call("stop_policy", robot=robot)

    def rollout(self, i: int) -> RolloutResult:
        config = self.config
        seed = self.seeds[i]
        self._stop_policies()
        if config.lockstep:
            self._deploy(seed)
        reset_ns = reset_scene(self.bus, config.backend, seed, config.perturbation)
        if not config.lockstep:
            self._drain()  # lockstep: the reset's own state may be in the queue, and must be acked
            self._deploy(seed)
        notes = f"eval rollout {i + 1}/{len(self.seeds)}"
        episode = self._call("episode_start", stage="eval", seed=seed, notes=notes).status.episode
        result = self.current = RolloutResult(i, seed, episode)
        tracker = CheckpointTracker(self.task)
        wall_started = time.monotonic()
        done_at: float | None = None
        interrupted = True  # until the rollout loop ends by itself
        try:
            while not self._cancelled.is_set():
                env = self._next_env(NEXT_OUTPUT_WAIT_S if config.lockstep else ENV_WAIT_S)
                if env.header.stamp_ns < reset_ns:
                    continue  # from before the reset
                now = (env.header.stamp_ns - reset_ns) / 1e9 if config.lockstep else time.monotonic() - wall_started
                if now >= config.timeout_s:
                    break
                for reached in tracker.update(env):
                    self._checkpoint(result, reached)
                if tracker.done and done_at is None:
                    done_at = now
                if done_at is not None and now - done_at >= config.settle_s:
                    break
                if self._participant is not None:
                    self._participant.ack(env.header.stamp_ns)
            interrupted = self._cancelled.is_set()
        finally:
            result.duration_s = time.monotonic() - wall_started
            # An eval stopped by an error or Ctrl-C is no rollout of the policies: aborted.
            result.outcome = "aborted" if interrupted else "success" if tracker.done else "failure"
            total = len(checkpoints(self.task))
            self._call(
                "episode_stop", outcome=result.outcome, notes=f"{notes}: {len(result.reached)}/{total} checkpoints"
            )
            self._stop_policies()
            self.current = None
        self.out.print(
            f"rollout {i + 1}: seed {seed}, episode {episode}, "
            f"{len(result.reached)}/{total} checkpoints, {result.outcome}"
        )
        return result

    def _deploy(self, seed: int) -> None:
        config = self.config
        for robot, policy in zip(ROBOTS, (config.policy_a, config.policy_b), strict=True):
            if not policy:
                continue  # the compliant partner stands in for this robot
            variation = draw_variation(seed, robot, config.speed_spread, config.max_delay_ticks, config.noise_std)
            self._call("run_policy", robot=robot, source=policy, token=config.token, variation=variation)

    def _checkpoint(self, result: RolloutResult, reached: Reached) -> None:
        result.reached.append(reached)
        self._events.put(
            m.Event(
                header=m.Header(stamp_ns=reached.stamp_ns, seq=self._events.seq.next(), robot=m.ENV_ID),
                source=self.config.client,
                kind="phase_checkpoint",
                detail={
                    "rollout": str(result.rollout),
                    "episode": str(result.episode),
                    "index": str(reached.index),
                    "name": reached.name,
                },
            )
        )
        for plan in self.pauses:
            if plan.checkpoint == reached.name:
                self._call("pause", robot=plan.robot, duration_s=plan.seconds)
                result.pauses.append(plan)


def run_eval(config: EvalConfig) -> None:
    bus = Bus(config.bus)
    try:
        runner = EvalRunner(config, bus)
        try:
            results = runner.run()
        finally:
            runner.close()
    except EvalError as error:
        raise SystemExit(f"sai-console eval: {error}") from None
    finally:
        bus.close()
    successes = sum(r.outcome == "success" for r in results)
    reached = sum(len(r.reached) for r in results)
    total = len(results) * len(checkpoints(runner.task))
    print(f"eval: {successes}/{len(results)} rollouts succeeded; {reached}/{total} checkpoints reached", flush=True)
