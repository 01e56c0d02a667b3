"""A headless Stage 2 session over the bus: robot A runs a policy node with deployment variation
(speed, noise, delay), the operator teleoperates robot B, and the recording shows both."""

from __future__ import annotations

import json
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import read_info
from datastore.episode_arrays import load_episode
from datastore.layout import DatasetLayout
from datastore.reader import DatasetReader, HistoryStart, ReaderConfig
from harness.processes import PolicyStack, policy_stack, wait_until
from policies.interface import Observation
from policies.node import PolicyNode
from server.protocol import messages as m
from server.protocol.layout import BASE, LEFT_ARM, RIGHT_ARM

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

WAIST = LEFT_ARM[0]
HELD = RIGHT_ARM[1]  # a dim the policy keeps where it found it
WAIST_SPEED = 0.2  # rad/s
TICK_S = 0.02


class TurnWaist:
    """Reactive: turns the left waist on from where it is measured, 0.2 rad/s over the chunk;
    the other dims stay where the policy first found them. Slower chunks (speed < 1) make the
    robot turn slower."""

    chunk = 20
    history_start: HistoryStart = "invalid"

    def __init__(self) -> None:
        self.start: np.ndarray | None = None

    def reset(self, seed: int = 0) -> None:
        pass

    def predict(self, observation: Observation) -> np.ndarray:
        now = observation.state[-1, :17]
        if self.start is None:
            self.start = now.copy()
        chunk = np.repeat(self.start[None], self.chunk, axis=0)
        chunk[:, list(BASE)] = 0.0
        chunk[:, WAIST] = now[WAIST] + WAIST_SPEED * TICK_S * np.arange(1, self.chunk + 1)
        return chunk


def waist_rate(stack: PolicyStack, robot: str, seconds: float) -> float:
    """The robot's measured left-waist speed over `seconds` (rad/s)."""
    state = stack.robots.rx.latest_state(robot)
    assert state is not None
    before, start = state.position[WAIST], time.monotonic()
    time.sleep(seconds)
    state = stack.robots.rx.latest_state(robot)
    assert state is not None
    return (state.position[WAIST] - before) / (time.monotonic() - start)


def deploy(stack: PolicyStack, variation: m.DeploymentVariation) -> None:
    reply = stack.operator.call("run_policy", robot="A", source="turner-A", variation=variation)
    assert reply.ok, reply.error


def test_stage2_runs_a_varied_policy_on_a_while_the_operator_drives_b(tmp_path: Path) -> None:
    with policy_stack(str(tmp_path)) as stack:
        operator, robots, console = stack.operator, stack.robots, stack.console
        node = PolicyNode(TurnWaist(), "A", stack.bus, name="turner-A")
        try:
            node.start()
            assert wait_until(lambda: node.proposed > 0, 20.0)
            assert operator.call("set_stage", stage="stage2").ok
            refused = operator.call("episode_start")
            assert not refused.ok and refused.error.startswith("needs_policy"), "stage 2 needs A's policy"
            # The speed scale, alone: the same policy at half speed turns A about half as fast.
            deploy(stack, m.DeploymentVariation())
            time.sleep(0.5)
            nominal = waist_rate(stack, "A", 1.0)
            assert operator.call("stop_policy", robot="A").ok
            deploy(stack, m.DeploymentVariation(speed=0.5))
            time.sleep(0.5)
            slow = waist_rate(stack, "A", 1.0)
            print(f"A's waist: {nominal:.3f} rad/s at speed 1, {slow:.3f} rad/s at speed 0.5")
            assert nominal > 0.1 and 0.3 < slow / nominal < 0.7, (nominal, slow)
            assert operator.call("stop_policy", robot="A").ok

            # The Stage 2 episode: A varied in speed, noise and timing; the operator drives B.
            variation = m.DeploymentVariation(speed=0.8, noise_std=0.02, delay_ticks=10, seed=5)
            deploy(stack, variation)
            refused = operator.call("take_control", robot="A", operator="Ada")
            assert not refused.ok and refused.error.startswith("not_teleoperated"), "stage 2 teleoperates B"
            assert operator.call("take_control", robot="B", operator="Ada").ok
            assert operator.call("select_source", source="bus:rig").ok
            assert operator.call("episode_start", seed=11).ok
            state_b = robots.rx.latest_state("B")
            assert state_b is not None
            target = np.array(state_b.position)
            target[list(BASE)] = 0.0
            end = time.monotonic() + 2.0
            while time.monotonic() < end:  # the operator turns B's waist the other way, 0.15 rad/s
                target[WAIST] -= 0.15 * TICK_S
                operator.teleop("rig", "B", target)
                time.sleep(TICK_S)
            assert operator.call("episode_stop", outcome="success").ok
            turned_b = robots.rx.latest_state("B").position[WAIST] - state_b.position[WAIST]  # type: ignore[union-attr]
            assert turned_b < -0.2, f"B turned {turned_b:.3f} rad on the operator's commands"
        finally:
            node.close()

    episode = DatasetLayout(Path(console.dataset)).episode_files()[-1]
    info = read_info(episode)
    assert (info.stage, info.teleoperated, info.operator, info.meta["seed"]) == ("stage2", "B", "Ada", "11")
    assert json.loads(info.meta["variation"]) == {"A": msgspec.structs.asdict(variation)}
    assert info.policies["A"]["policy"] == "turner-A"
    topics: dict[str, list[tuple[int, dict]]] = {}
    with open(episode, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            if channel.message_encoding == ch.JSON:
                topics.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    # B: every command is the operator's (within the per-step clamp), every mask all-true labels.
    teleop_b = {t["header"]["seq"]: t["action"] for _, t in topics[ch.TELEOP.key("B")]}
    commands_b = topics[ch.COMMAND.key("B")]
    assert len(commands_b) > 80
    for _, command in commands_b:
        assert np.abs(np.array(command["action"]) - teleop_b[command["header"]["seq"]]).max() < 0.051
    masks_b = [mask for _, mask in topics[ch.MASK.key("B")]]
    assert all(all(mask["mask"]) and mask["label"] for mask in masks_b)
    # A: the policy's, nobody's hand on it; its proposals carry the variation.
    assert not any(any(mask["mask"]) for _, mask in topics[ch.MASK.key("A")])
    proposals = topics[ch.POLICY.key("A")]
    lag_s = np.median([(log_ns - p["header"]["stamp_ns"]) * 1e-9 for log_ns, p in proposals])
    noise = np.std([p["action"][HELD] for _, p in proposals])
    print(f"A's proposals: {lag_s * 1e3:.0f} ms behind the state they answer, noise std {noise:.4f}")
    assert lag_s >= 10 * TICK_S * 0.9, "proposals lag 10 ticks"
    assert 0.6 * variation.noise_std < noise < 1.5 * variation.noise_std

    reader = DatasetReader(Path(console.dataset), ReaderConfig(chunk=10, stages=("stage2",)))
    robots_sampled = {str(reader.sample(i)["robot"]) for i in range(len(reader))}
    assert robots_sampled == {"B"}, "stage 2 trains B only"
    # The loss mask is the recorded one: all dims wherever the operator's command drove B. Only
    # B's first tick or two lack one: they executed a command sent just before the episode began.
    arrays = load_episode(episode, ("B",)).robots["B"]
    unlabelled = np.flatnonzero(~arrays.mask.any(axis=1))
    assert unlabelled.tolist() == list(range(len(unlabelled))) and len(unlabelled) <= 3, unlabelled
    assert arrays.mask[len(unlabelled) :].all()
    first_labelled = next(i for i in range(len(reader)) if int(reader.sample(i)["tick"]) == len(unlabelled))
    assert reader.sample(first_labelled)["loss_mask"].all()


def test_a_stage1_episode_a_policy_drove_yields_no_training_sample(tmp_path: Path) -> None:
    """Nobody drove robot A, although the episode says stage1 with A teleoperated: its recorded
    mask is all false, and the reader (and so training) supervises nothing of it."""
    with policy_stack(str(tmp_path)) as stack:
        node = PolicyNode(TurnWaist(), "A", stack.bus, name="turner-A")
        try:
            node.start()
            assert wait_until(lambda: node.proposed > 0, 20.0)
            assert stack.operator.call("set_stage", stage="stage1").ok
            deploy(stack, m.DeploymentVariation())
            index = stack.operator.call("episode_start").status.episode
            assert index > 0
            time.sleep(1.5)
            assert stack.operator.call("episode_stop", outcome="success").ok
        finally:
            stack.operator.call("stop_policy", robot="A")
            node.close()
    path = DatasetLayout(Path(stack.console.dataset)).episode_path(index)
    info = read_info(path)
    assert (info.stage, info.teleoperated, info.operator) == ("stage1", "A", "")
    assert info.channels[ch.COMMAND.key("A")] > 50, "the policy drove A throughout"
    reader = DatasetReader(path.parents[1], ReaderConfig(chunk=10, history=5, history_frames=3))
    assert len(reader) == 0, f"{len(reader)} samples supervised from a policy's own rollout"
