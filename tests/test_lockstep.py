"""The lockstep loop: a --lockstep simulator, console and policy nodes, and `sai-console eval
--lockstep`, all real processes on loopback. Every tick waits for every participant, so a
rollout repeated with the same seed records the same actions, tick for tick."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.eval.config import EvalConfig
from server.eval.runner import EvalRunner
from server.experiment.processes import ConsoleArgs, ProcessRig, SimArgs, policy_argv
from server.protocol.bus import Bus
from server.protocol.bus_config import BusConfig


def test_a_lockstep_rollout_repeated_with_the_same_seed_records_the_same_actions(tmp_path: Path) -> None:
    dataset = tmp_path / "data"
    rig = ProcessRig(tmp_path / "logs")
    bus: Bus | None = None
    try:
        _, port = rig.spawn_on_port("sim", SimArgs("painting", lockstep=True), "sim: task")
        endpoint = f"tcp/127.0.0.1:{port}"
        rig.spawn_on_port("console", ConsoleArgs(endpoint, dataset, lockstep=True), "console: open")
        for robot in ("A", "B"):
            argv = policy_argv(endpoint, robot, f"scripted-{robot}", scripted="painting", lockstep=True)
            rig.spawn(f"policy-{robot}", argv, "policy: ")
        bus = Bus(BusConfig(connect=[endpoint]))
        results = []
        for _ in range(2):
            config = EvalConfig(
                policy_a="scripted-A",
                policy_b="scripted-B",
                rollouts=1,
                first_seed=7,
                pause=["enter_path:B:1.0"],
                speed_spread=0.15,
                max_delay_ticks=10,
                lockstep=True,
                bus=BusConfig(connect=[endpoint]),
            )
            runner = EvalRunner(config, bus)
            try:
                results += runner.run()
            finally:
                runner.close()
    finally:
        if bus is not None:
            bus.close()
        rig.close()

    assert [r.outcome for r in results] == ["success", "success"]
    assert all(r.pauses for r in results), "the partner pause never happened"
    infos = sorted((i for i in list_episodes(dataset)[0] if i.stage == "eval"), key=lambda i: i.index)
    assert len(infos) == 2
    first, second = (load_episode(info.path) for info in infos)
    for robot in ("A", "B"):
        a, b = first.robots[robot], second.robots[robot]
        assert len(a.action) == len(b.action) > 200
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.mask, b.mask)
        # Stamped on the simulated clock: one control tick apart, every tick.
        assert set(np.diff(a.stamp_ns).tolist()) == {20_000_000}
