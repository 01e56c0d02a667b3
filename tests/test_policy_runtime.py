"""The policy runtime: ensembling against hand-computed values, chunk execution, the live history
matching the training reader, and a slow model that never stalls a 50 Hz loop."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from datastore.reader import DatasetReader, HistoryStart, ReaderConfig
from harness.datasets import record_demo
from harness.processes import wait_until
from policies.async_runner import AsyncPolicyRunner
from policies.executors import ChunkExecutor, TemporalEnsembler
from policies.history import HistoryBuffer
from policies.interface import Observation
from policies.variation import VariationApplier, time_warp
from server.protocol import messages as m

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime


def chunk_of(*values: float) -> np.ndarray:
    return np.repeat(np.array(values, dtype=float)[:, None], 17, axis=1)


def test_temporal_ensembling_weights_the_oldest_prediction_first() -> None:
    ens = TemporalEnsembler(chunk=3, alpha=0.5)
    assert ens.action(0) is None  # nothing predicted: the caller holds
    ens.add(0, chunk_of(1, 2, 3))
    ens.add(1, chunk_of(10, 20, 30))
    ens.add(2, chunk_of(100, 200, 300))
    w0, w1, w2 = 1.0, math.exp(-0.5), math.exp(-1.0)  # i = 0 is the oldest chunk
    action = ens.action(2)
    assert action is not None
    assert action[0] == pytest.approx((3 * w0 + 20 * w1 + 100 * w2) / (w0 + w1 + w2))
    assert np.allclose(action, action[0])  # every dim alike here
    # Tick 3: the chunk from tick 0 has ended; the one from tick 1 is now the oldest.
    action = ens.action(3)
    assert action is not None and action[0] == pytest.approx((30 * w0 + 200 * w1) / (w0 + w1))
    ens.add(1, chunk_of(-1, -1, -1))  # not newer than what it has: ignored
    action = ens.action(3)
    assert action is not None and action[0] == pytest.approx((30 * w0 + 200 * w1) / (w0 + w1))
    ens.reset()  # control came back from a person: nothing from before may run
    assert ens.action(3) is None


def test_plain_chunk_execution_plays_a_chunk_then_switches() -> None:
    ex = ChunkExecutor(chunk=4, steps=2)
    ex.add(0, chunk_of(0, 1, 2, 3))
    ex.add(1, chunk_of(10, 11, 12, 13))
    played = [ex.action(t) for t in range(6)]
    assert [a[0] if a is not None else None for a in played] == [0, 1, 11, 12, 13, None]
    ex.reset()
    assert ex.action(2) is None


@pytest.mark.parametrize("start", ["invalid", "held"])
def test_the_live_history_is_what_the_training_reader_reads(tmp_path: Path, start: HistoryStart) -> None:
    reader = DatasetReader(record_demo(tmp_path, ticks=40), ReaderConfig(chunk=4, history_start=start))
    live = HistoryBuffer(history=30, frames=12, start=start)
    for tick in range(40):
        live.push(
            tick, np.full(17, float(tick)), np.full(17, 10.0 + tick), np.full(17, 0.01 * tick), np.full(12, 20.0 + tick)
        )
        sample = reader.sample(tick)
        obs = live.observation()
        assert obs.tick == tick == int(sample["tick"])
        np.testing.assert_allclose(obs.state, sample["state"], rtol=1e-6)
        np.testing.assert_allclose(obs.torques, sample["torques"], rtol=1e-6)
        np.testing.assert_allclose(obs.prev_actions, sample["prev_actions"], rtol=1e-6, atol=1e-7)
        assert (obs.valid == sample["history_valid"]).all()
    first = HistoryBuffer(start=start)
    position = np.arange(1.0, 18.0)
    first.push(0, position, np.zeros(17), np.full(17, 9.0))
    obs = first.observation()
    np.testing.assert_allclose(obs.state[:, :17], np.tile(position, (12, 1)))
    if start == "held":  # as if the robot had stood still where it starts, holding there
        assert obs.valid.all()
        np.testing.assert_allclose(obs.prev_actions, np.tile(np.r_[0.0, 0.0, 0.0, position[3:]], (12, 1)))
    else:
        assert obs.valid.tolist() == [False] * 11 + [True]
        assert not obs.prev_actions.any()


class SlowModel:
    """Takes 150 ms per chunk (an image model on these CPUs) and answers chunk[j] = tick + j,
    so the right action for tick t is exactly t however late the answer comes."""

    chunk = 20
    history_start: HistoryStart = "invalid"

    def reset(self, seed: int = 0) -> None:
        pass

    def predict(self, observation: Observation) -> np.ndarray:
        time.sleep(0.15)
        return chunk_of(*[observation.tick + j for j in range(self.chunk)])


@pytest.mark.parametrize("executor", [TemporalEnsembler, ChunkExecutor])
def test_a_slow_model_never_stalls_the_50_hz_loop_and_late_chunks_line_up(executor: type) -> None:
    runner = AsyncPolicyRunner(SlowModel())
    ens = executor(chunk=SlowModel.chunk)
    history = HistoryBuffer()
    work_s: list[float] = []
    actions: dict[int, np.ndarray] = {}
    period = 0.02
    next_tick = time.monotonic()
    try:
        for tick in range(100):  # 2 s
            started = time.perf_counter()
            history.push(tick, np.zeros(17), np.zeros(17), np.zeros(17))
            runner.submit(history.observation())
            for prediction in runner.poll():
                ens.add(prediction.tick, prediction.chunk)
            action = ens.action(tick)
            if action is not None:
                actions[tick] = action
            work_s.append(time.perf_counter() - started)
            next_tick += period
            time.sleep(max(0.0, next_tick - time.monotonic()))
    finally:
        runner.close()
    print(f"loop work per tick: max {max(work_s) * 1e3:.2f} ms; {runner.replaced} observations superseded")
    assert max(work_s) < 0.01, "the loop waited for the model"
    assert runner.replaced > 50, "the model is slower than the loop: older observations are skipped"
    first = min(actions)
    assert first >= 7  # nothing before the first answer (150 ms = 7.5 ticks)
    assert all(tick in actions for tick in range(first, 100)), "once answered, every tick has an action"
    for tick, action in actions.items():
        assert action[0] == pytest.approx(tick), f"tick {tick} got the action for {action[0]}"


def test_deployment_variation_warps_time_adds_seeded_noise_and_delays() -> None:
    ramp = chunk_of(*range(10))
    np.testing.assert_allclose(time_warp(ramp, 0.5)[:, 0], np.arange(0, 9.01, 0.5))  # 20% slower: more ticks
    np.testing.assert_allclose(time_warp(ramp, 2.0)[:, 0], [0, 2, 4, 6, 8])
    ens = TemporalEnsembler(chunk=10)
    ens.add(0, time_warp(ramp, 0.5))
    action = ens.action(15)
    assert action is not None and action[0] == pytest.approx(7.5), "warped chunks last as long as they are"
    applier = VariationApplier(m.DeploymentVariation(noise_std=0.02, delay_ticks=2, seed=4))
    assert applier.delay(1, np.zeros(17)) is None and applier.delay(2, np.ones(17)) is None
    stamp, first = applier.delay(3, np.full(17, 2.0))  # type: ignore[misc]
    assert stamp == 1 and (first == 0).all(), "two ticks late, with the stamp it answers"
    noisy = [applier.perturb(np.zeros(17)) for _ in range(200)]
    assert 0.015 < float(np.std(noisy)) < 0.025
    again = VariationApplier(m.DeploymentVariation(noise_std=0.02, seed=4))
    np.testing.assert_array_equal(again.perturb(np.zeros(17)), noisy[0])  # seeded: reproducible
    with pytest.raises(ValueError, match="speed"):
        m.DeploymentVariation(speed=5.0)


class StatefulModel(SlowModel):
    """Remembers the first tick it answered since its last reset, and which thread reset it."""

    def __init__(self) -> None:
        self.first: int | None = None
        self.reset_threads: list[str] = []
        self.busy = False

    def reset(self, seed: int = 0) -> None:
        assert not self.busy, "reset while a prediction runs"
        self.reset_threads.append(threading.current_thread().name)
        self.first = None

    def predict(self, observation: Observation) -> np.ndarray:
        self.busy = True
        if self.first is None:
            self.first = observation.tick
        chunk = super().predict(observation)
        self.busy = False
        return chunk + 1000.0 * self.first


def test_a_restart_resets_the_policy_between_predictions_and_drops_the_answer_in_flight() -> None:
    model = StatefulModel()
    runner = AsyncPolicyRunner(model)
    history = HistoryBuffer()
    try:
        history.push(1, np.zeros(17), np.zeros(17), np.zeros(17))
        runner.submit(history.observation())
        time.sleep(0.05)  # the model is busy with tick 1
        runner.restart()  # a new deployment: the answer for tick 1 belongs to the old one
        history.push(2, np.zeros(17), np.zeros(17), np.zeros(17))
        runner.submit(history.observation())
        time.sleep(0.5)
        answers = runner.poll()
    finally:
        runner.close()
    assert [a.tick for a in answers] == [2], "the answer computed before the restart is dropped"
    assert answers[0].chunk[0, 0] == pytest.approx(2 + 1000.0 * 2), "the model started afresh at tick 2"
    assert model.reset_threads == ["policy-inference"], "reset on the inference thread, between predictions"


def test_a_hand_back_drops_stale_answers_but_keeps_the_policys_own_state() -> None:
    """After a person hands control back the node discards chunks predicted before, but a
    stateful policy (a scripted one) carries on where it was: resetting it restarted the task
    from its first step mid-episode (seen in a Stage-3 run). Only a new deployment resets it."""
    from policies.node import PolicyNode
    from server.protocol.bus import Bus, BusConfig

    def status(held: str) -> m.ConsoleStatus:
        return m.ConsoleStatus(
            header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID),
            console="console",
            holder_client="x" if held else "",
            holder_operator="X" if held else "",
            held_robot=held,
            source="",
            estop=False,
            input_fresh=False,
            robots_online=["A"],
            clamped={},
            token_required=False,
        )

    model = StatefulModel()
    with Bus(BusConfig()) as bus:
        node = PolicyNode(model, "A", bus, name="stateful")
        try:
            history = HistoryBuffer()
            history.push(1, np.zeros(17), np.zeros(17), np.zeros(17))
            node.runner.submit(history.observation())
            assert wait_until(lambda: model.first == 1, 5.0)
            node._on_console(status("A"), "console")  # a person takes A ...
            node._on_console(status(""), "console")  # ... and hands it back
            history.push(2, np.zeros(17), np.zeros(17), np.zeros(17))
            node.runner.submit(history.observation())
            time.sleep(0.3)
            assert model.reset_threads == [] and model.first == 1, "the policy's state carried on"
            configure = m.PolicyConfigure(
                header=m.Header(stamp_ns=0, seq=0, robot=m.ENV_ID), variation=m.DeploymentVariation()
            )
            node._on_configure(configure)
            history.push(3, np.zeros(17), np.zeros(17), np.zeros(17))
            node.runner.submit(history.observation())
            assert wait_until(lambda: model.first == 3, 5.0), "a new deployment starts it afresh"
        finally:
            node.close()
