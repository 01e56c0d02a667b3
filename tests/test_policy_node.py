"""A policy node on the bus: deployed by the console on robot A, it drives the simulated robot,
and it is sent nothing of robot B."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import read_info
from datastore.layout import DatasetLayout
from datastore.reader import HistoryStart
from harness.datasets import record_demo
from harness.processes import (
    RobotClient,
    policy_stack,
    read_log,
    sim_process,
    spawn_cli,
    wait_until,
)
from policies.interface import Observation
from policies.node import PolicyNode
from policies.training import TrainConfig, train
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.layout import BASE, LEFT_ARM

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

WAIST = LEFT_ARM[0]
TURN = 0.3  # rad


class TurnLeftWaist:
    """Holds the pose it first sees, with the left waist TURN further and the base still."""

    chunk = 20
    history_start: HistoryStart = "invalid"

    def __init__(self) -> None:
        self.start: np.ndarray | None = None

    def reset(self, seed: int = 0) -> None:
        self.start = None

    def predict(self, observation: Observation) -> np.ndarray:
        if self.start is None:
            self.start = observation.state[-1, :17].copy()
        target = self.start.copy()
        target[list(BASE)] = 0.0
        target[WAIST] += TURN
        return np.repeat(target[None], self.chunk, axis=0)


def test_a_deployed_policy_node_drives_its_robot_and_hears_nothing_of_the_partner(tmp_path: Path) -> None:
    with policy_stack(str(tmp_path), operator="script") as stack:
        robots, operator, console = stack.robots, stack.operator, stack.console
        node = PolicyNode(TurnLeftWaist(), "A", stack.bus, name="turner")
        try:
            node.start()
            assert wait_until(lambda: node.proposed > 10, 20.0), "the node proposes nothing"
            before_a = np.array(robots.rx.latest_state("A").position)  # type: ignore[union-attr]
            before_b = np.array(robots.rx.latest_state("B").position)  # type: ignore[union-attr]
            too_fast = m.DeploymentVariation(speed=3.0)
            refused = operator.call("run_policy", robot="A", source="turner", variation=too_fast)
            assert not refused.ok and refused.error.startswith("out_of_bounds") and "speed 3" in refused.error
            wrong = operator.call("run_policy", robot="B", source="turner")
            assert not wrong.ok and wrong.error.startswith("wrong_robot"), "a node for A never drives B"
            variation = m.DeploymentVariation(speed=0.8, noise_std=0.01, delay_ticks=5, seed=3)
            reply = operator.call("run_policy", robot="A", source="turner", variation=variation)
            assert reply.ok, reply.error
            assert reply.status.policies == {"A": "turner"}
            assert node.variation.variation == variation, "the console configured the node"
            assert wait_until(lambda: operator.call("episode_start", stage="stage2").ok, 20.0, 0.2)

            def waist_turned() -> bool:
                state = robots.rx.latest_state("A")
                return state is not None and state.position[WAIST] - before_a[WAIST] > 0.8 * TURN

            assert wait_until(waist_turned, 10.0), "robot A did not follow its policy"
            time.sleep(1.0)  # a second of the policy holding its target, recorded
            after_b = np.array(robots.rx.latest_state("B").position)  # type: ignore[union-attr]
            assert np.abs(after_b[3:] - before_b[3:]).max() < 0.02, "robot B moved"
            assert operator.call("episode_stop", outcome="success").ok
            # Stage 2 teleoperates B: taking A needs a safety override; the policy stays deployed
            # and drives again after.
            refused = operator.call("take_control", robot="A", operator="Ada")
            assert not refused.ok and refused.error.startswith("not_teleoperated"), refused.error
            reply = operator.call("take_control", robot="A", operator="Ada", override=True)
            assert reply.ok and reply.status.override, reply.error
            assert operator.call("status").status.policies == {"A": "turner"}
            assert operator.call("release").ok
            assert operator.call("stop_policy", robot="A").ok
            assert operator.call("status").status.policies == {}
        finally:
            node.close()
    assert node.received_keys, "the node heard nothing"
    assert not [k for k in node.received_keys if "/robot/B/" in k or "/policy/" in k], node.received_keys
    assert {t.STATE.key(robot="A"), t.EXECUTED.key(robot="A")} <= node.received_keys

    episode = DatasetLayout(Path(console.dataset)).episode_files()[-1]
    info = read_info(episode)
    assert info.policies == {"A": {"policy": "turner", "checkpoint": "", "sha256": "", "backbone": "TurnLeftWaist"}}
    assert json.loads(info.meta["variation"]) == {"A": {"speed": 0.8, "noise_std": 0.01, "delay_ticks": 5, "seed": 3}}
    proposals, masks = [], []
    with open(episode, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            if channel.topic == ch.POLICY.key("A"):
                proposals.append(json.loads(message.data))
            elif channel.topic == ch.MASK.key("A"):
                masks.append(json.loads(message.data)["mask"])
    assert len(proposals) > 20 and len(masks) > 20
    assert not any(any(mask) for mask in masks), "nobody drove A by hand: its mask stays zero"


def test_sai_console_policy_runs_a_trained_checkpoint_on_the_bus(tmp_path: Path) -> None:
    dataset = record_demo(tmp_path / "set", ticks=30)
    checkpoint = train(TrainConfig(dataset=dataset, out=tmp_path / "a.pt", chunk=10, steps=5), progress=False).path
    with sim_process("--cameras.no-enabled", tmp_path=str(tmp_path)) as backend:
        robots = RobotClient(backend)
        proposals: list[m.PolicyProposal] = []
        robots.bus.subscribe(t.PROPOSAL, lambda msg, _key: proposals.append(msg), policy="cli-a")
        log_path = str(tmp_path / "policy.log")
        node = spawn_cli(
            [
                "policy",
                "--robot",
                "A",
                "--checkpoint",
                str(checkpoint),
                "--name",
                "cli-a",
                "--threads",
                "1",
                "--bus.connect",
                backend.endpoint,
            ],
            log_path,
        )
        try:
            robots.wait_ready()
            assert wait_until(lambda: len(proposals) > 20, 60.0), read_log(log_path)
            assert "policy: cli-a drives robot A" in read_log(log_path)
            assert "1 torch thread)" in read_log(log_path)
            assert all(p.header.robot == "A" for p in proposals)
            stamps = [p.header.stamp_ns for p in proposals]
            assert stamps == sorted(stamps), "each answers a newer state"
        finally:
            node.terminate()
            node.wait(timeout=10)
            robots.close()
        # Nobody deployed it: the robot held the whole time.
        assert robots.rx.latest_state("A").holding  # type: ignore[union-attr]
