"""A headless Stage 3 session over the bus: both robots run scripted policy nodes, the operator
intervenes on A's base only, and the recording and the training reader show exactly that."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.episode_arrays import load_events
from datastore.layout import DatasetLayout
from datastore.reader import DatasetReader, HistoryStart, ReaderConfig
from harness.processes import policy_stack, wait_until
from policies.interface import Observation
from policies.node import PolicyNode
from policies.scripted import ScriptedPolicy
from server.console.limits import CommandLimiter, default_max_step
from server.eval.proposals import pause_windows
from server.protocol.layout import BASE, LEFT_ARM

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

BASE_DIMS = list(BASE)
WAIST = LEFT_ARM[0]


def test_an_intervention_on_the_base_only_is_executed_and_recorded_tick_for_tick(tmp_path: Path) -> None:
    with policy_stack(str(tmp_path)) as stack:
        robots, operator, console = stack.robots, stack.operator, stack.console
        nodes = [PolicyNode(ScriptedPolicy("painting", r), r, stack.bus, name=f"pi-{r}") for r in "AB"]
        try:
            for node in nodes:
                node.start()
            assert wait_until(lambda: all(node.proposed > 0 for node in nodes), 20.0)
            for robot in "AB":
                assert operator.call("run_policy", robot=robot, source=f"pi-{robot}").ok
            assert wait_until(lambda: operator.call("episode_start", stage="stage3").ok, 20.0, 0.2)
            time.sleep(1.0)
            # Taking over with the correction at once: no tick corrects all dims in between.
            assert operator.call("take_control", robot="A", operator="Ada", dims=BASE_DIMS).ok
            assert operator.call("select_source", source="bus:rig").ok
            end = time.monotonic() + 1.5
            while time.monotonic() < end:  # the operator holds A's base still; the arms stay the policy's
                state = robots.rx.latest_state("A")
                assert state is not None
                operator.teleop("rig", "A", np.concatenate([np.zeros(3), np.array(state.position)[3:]]))
                time.sleep(0.02)
            assert operator.call("release").ok
            time.sleep(1.0)
            assert operator.call("episode_stop", outcome="success").ok
        finally:
            for node in nodes:
                node.close()
    episode = DatasetLayout(Path(console.dataset)).episode_files()[-1]
    topics: dict[str, list[tuple[int, dict]]] = {}
    with open(episode, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            if channel.message_encoding == ch.JSON:
                topics.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    commands = topics[ch.COMMAND.key("A")]
    masks = {m["header"]["seq"]: m["mask"] for _, m in topics[ch.MASK.key("A")]}
    used = {p["header"]["seq"]: np.array(p["action"]) for _, p in topics[ch.POLICY_ACTION.key("A")]}
    teleop = {p["header"]["seq"]: np.array(p["action"]) for _, p in topics[ch.TELEOP.key("A")]}
    limiter = CommandLimiter()
    corrected = arms_are_the_policys = 0
    previous = np.zeros(17)
    for _, command in commands:
        seq, action = command["header"]["seq"], np.array(command["action"])
        mask = masks[seq]  # one mask per command, tick for tick
        assert mask in ([False] * 17, [i in BASE for i in range(17)]), mask
        if any(mask):
            corrected += 1
            # Exactly the policy's action on the arms and the operator's on the base, through the limits.
            expected = limiter.apply(np.where(mask, teleop[seq], used[seq]), previous)
            np.testing.assert_allclose(action, expected, atol=1e-9)
            arms_are_the_policys += bool(np.abs(action[3:] - used[seq][3:]).max() < 1e-9)
        previous = action
    # Off the clamp (the policy's arms rarely move more than a step per tick), the arms are the policy's.
    assert arms_are_the_policys >= 0.9 * corrected, (arms_are_the_policys, corrected)
    assert corrected > 50, f"only {corrected} corrected ticks recorded"
    # Takeover and hand-back included, no command moved further than the per-step limit.
    actions = np.array([command["action"] for _, command in commands])
    worst = float((np.abs(np.diff(actions, axis=0)) / default_max_step()).max())
    print(f"largest step between A's commands: {worst:.3f} of the per-step limit")
    assert worst <= 1.0 + 1e-9, worst
    kinds = [e["kind"] for _, e in topics[ch.EVENTS.key()]]
    assert "intervention_started" in kinds and "intervention_ended" in kinds

    reader = DatasetReader(Path(console.dataset), ReaderConfig(chunk=10, robots=("A",), intervention_weight=4.0))
    weights = []
    for i in range(len(reader)):
        sample = reader.sample(i)
        rows = sample["loss_mask"][sample["loss_mask"].any(axis=1)]
        assert all(row.tolist() == [d in BASE for d in range(17)] for row in rows), "only the base is supervised"
        weights.append(float(sample["weight"]))
    assert 4.0 in weights and 1.0 in weights, "corrected ticks are up-weighted, the ones before them are not"


class SweepWaist:
    """Sweeps the left waist around the first pose it sees, 0.5 Hz: every tick's command differs."""

    chunk = 20
    history_start: HistoryStart = "invalid"

    def __init__(self) -> None:
        self.start: np.ndarray | None = None

    def reset(self, seed: int = 0) -> None:
        pass

    def predict(self, observation: Observation) -> np.ndarray:
        if self.start is None:
            self.start = observation.state[-1, :17].copy()
        ticks = observation.tick + np.arange(self.chunk)
        chunk = np.repeat(self.start[None], self.chunk, axis=0)
        chunk[:, BASE_DIMS] = 0.0
        chunk[:, WAIST] += 0.3 * np.sin(2 * np.pi * 0.5 * ticks * 0.02)
        return chunk


def test_a_one_second_partner_pause_holds_the_robot_for_fifty_ticks_and_is_recorded(tmp_path: Path) -> None:
    with policy_stack(str(tmp_path)) as stack:
        operator, console = stack.operator, stack.console
        nodes = [PolicyNode(SweepWaist(), r, stack.bus, name=f"sweep-{r}") for r in "AB"]
        try:
            for node in nodes:
                node.start()
            assert wait_until(lambda: all(node.proposed > 0 for node in nodes), 20.0)
            refused = operator.call("episode_start", stage="eval")
            assert not refused.ok and refused.error.startswith("needs_policy"), refused.error
            for robot in "AB":
                assert operator.call("run_policy", robot=robot, source=f"sweep-{robot}").ok
            assert wait_until(lambda: operator.call("episode_start", stage="eval").ok, 20.0, 0.2)
            time.sleep(1.0)
            reply = operator.call("pause", robot="B", duration_s=1.0)
            assert reply.ok and 0.9 < reply.status.paused["B"] <= 1.0
            time.sleep(2.0)
            assert operator.call("status").status.paused == {}
            assert operator.call("episode_stop", outcome="success").ok
        finally:
            for node in nodes:
                node.close()
    episode = DatasetLayout(Path(console.dataset)).episode_files()[-1]
    waists, events = [], []
    with open(episode, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            if channel.topic == ch.COMMAND.key("B"):
                waists.append(json.loads(message.data)["action"][WAIST])
            elif channel.topic == ch.EVENTS.key():
                events.append(json.loads(message.data))
    still = np.abs(np.diff(waists)) < 1e-12  # the sweep changes the waist every tick, except while held
    longest = run = 0
    for flag in still:
        run = run + 1 if flag else 0
        longest = max(longest, run)
    # Held commands repeat the last moving one: `longest` of them in a row.
    print(f"the pause held B for {longest} commands")
    assert 49 <= longest <= 51, f"held for {longest} commands (1.0 s is 50 at 50 Hz, +- one tick)"
    (window,) = pause_windows(load_events(episode))  # the same events, decoded as analyses read them
    assert window[0] == "B" and abs((window[2] - window[1]) / 1e9 - 1.0) <= 0.021
    ended = [e for e in events if e["kind"] == "pause_ended"]
    assert len(ended) == 1 and ended[0]["detail"]["planned_s"] == "1.000"
    assert round(abs(float(ended[0]["detail"]["actual_s"]) - 1.0), 3) <= 0.020  # one 20 ms tick, at ms resolution
