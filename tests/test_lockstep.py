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
from server.experiment.processes import ConsoleArgs, ProcessRig, SimArgs, connect_argv, policy_argv
from server.protocol.bus import Bus
from server.protocol.bus_config import BusConfig


def start_sim_and_console(rig: ProcessRig, dataset: Path, *console_options: str) -> str:
    """A --lockstep painting simulator and a --lockstep console on it; returns the endpoint."""
    _, port = rig.spawn_on_port("sim", SimArgs("painting", lockstep=True), "sim: task")
    endpoint = f"tcp/127.0.0.1:{port}"
    console = ConsoleArgs(connect_argv(endpoint), dataset, lockstep=True)
    rig.spawn_on_port("console", lambda p: [*console(p), *console_options], "console: open")
    return endpoint


def test_a_lockstep_rollout_repeated_with_the_same_seed_records_the_same_actions(tmp_path: Path) -> None:
    dataset = tmp_path / "data"
    rig = ProcessRig(tmp_path / "logs")
    bus: Bus | None = None
    try:
        endpoint = start_sim_and_console(rig, dataset)
        for robot in ("A", "B"):
            argv = policy_argv(connect_argv(endpoint), robot, f"scripted-{robot}", scripted="painting", lockstep=True)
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


def _same_recordings(dataset: Path, stage: str) -> None:
    infos = sorted((i for i in list_episodes(dataset)[0] if i.stage == stage), key=lambda i: i.index)
    assert len(infos) == 2
    first, second = (load_episode(info.path) for info in infos)
    assert first.robots.keys() == second.robots.keys()
    for robot in first.robots:
        a, b = first.robots[robot], second.robots[robot]
        assert len(a.action) == len(b.action) > 100
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.mask, b.mask)


def test_lockstep_collection_by_the_scripted_operators_repeats_exactly(tmp_path: Path) -> None:
    """Stage 1 (the demonstrator teleoperating A through the operator API, the compliant partner
    for B) and Stage 2 (a policy node deployed on A with a variation, the demonstrator
    teleoperating B and following A's progress) collected twice with the same seed in lockstep
    record the same actions and masks. (Stage 3 is not exact yet: a policy node learns of a
    hand-back from the 10 Hz ConsoleStatus, so its ensembler restarts a tick earlier or later.)"""
    from server.eval.variation import draw_variation
    from server.experiment.collect import Collector

    for stage, human_for in (("stage1", "B"), ("stage2", "")):
        dataset = tmp_path / stage
        rig = ProcessRig(tmp_path / f"logs-{stage}")
        bus: Bus | None = None
        try:
            _, port = rig.spawn_on_port("sim", SimArgs("painting", human_for, lockstep=True), "sim: task")
            endpoint = f"tcp/127.0.0.1:{port}"
            rig.spawn_on_port("console", ConsoleArgs(connect_argv(endpoint), dataset, lockstep=True), "console: open")
            policies: tuple[str, ...] = ()
            if stage == "stage2":
                policies = ("scripted-A",)
                for robot, name in zip(("A",), policies, strict=True):
                    rig.spawn(
                        f"policy-{robot}",
                        policy_argv(connect_argv(endpoint), robot, name, scripted="painting", lockstep=True),
                        "policy: ",
                    )
            bus = Bus(BusConfig(connect=[endpoint]))
            collector = Collector(bus, "painting", 30.0, 1.0, lockstep=True)
            try:
                collector.wait_console(("A",) if stage == "stage1" else ("A", "B"), policies)
                for _ in range(2):
                    if stage == "stage1":
                        episode = collector.stage1("A", seed=5)
                    else:
                        episode = collector.stage2(5, "scripted-A", draw_variation(5, "A", 0.15, 10, 0.0))
                    # The scripted A and the following demonstrator carry the board together (in
                    # Stage 2 they do not always set it down in time: not what this test is about).
                    assert episode.reached[:3] == ["grasp", "lift", "enter_path"], episode
            finally:
                collector.close()
        finally:
            if bus is not None:
                bus.close()
            rig.close()
        _same_recordings(dataset, stage)


def test_a_reset_during_a_step_under_way_leaves_the_first_tick_to_the_console(tmp_path: Path) -> None:
    """A reset that lands while the console's step for the previous output is on its way (an
    operator joining and resetting at once) must not let that step run on the new scene: the
    tick after a reset's output executes the command the console sent for that output, never
    the hold a stale step leaves (the reset clears the backend's commands). A scripted policy
    node drives A, and the console steps as fast as it and the simulator answer."""
    import random
    import time

    from harness.processes import wait_until
    from server.protocol import messages as m
    from server.protocol import topics as t
    from server.protocol.operator_client import OperatorClient

    rig = ProcessRig(tmp_path / "logs")
    bus: Bus | None = None
    try:
        endpoint = start_sim_and_console(rig, tmp_path / "data")
        argv = policy_argv(connect_argv(endpoint), "A", "scripted-A", scripted="painting", lockstep=True)
        rig.spawn("policy-A", argv, "policy: ")
        bus = Bus(BusConfig(connect=[endpoint]))
        executed: dict[int, m.ExecutedCommand] = {}
        bus.subscribe(t.EXECUTED, lambda msg, _key: executed.__setitem__(msg.header.stamp_ns, msg), robot="A")
        operator = OperatorClient(bus, "resetter")
        operator.wait_console(robots=("A",))
        operator.wait_lockstep(("scripted-A",))
        reply = operator.call("run_policy", robot="A", source="scripted-A")
        assert reply.ok, reply.error
        assert wait_until(lambda: sum(e.command_seq >= 0 for e in executed.values()) > 10, 30.0), "A is not driven"
        after_reset: list[int] = []
        tick_ns = 20_000_000
        for seed in range(30):
            time.sleep(random.Random(seed).uniform(0.0, 0.02))
            request = m.ResetRequest(header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID), seed=seed)
            reply = bus.request(t.RESET, request, m.Reply, timeout_s=10.0, backend="sim")
            assert reply.ok, reply.error
            reset_ns = reply.header.stamp_ns
            next_ns = reset_ns + tick_ns
            assert wait_until(lambda n=next_ns: n in executed, 10.0), f"no tick after the reset of seed {seed}"
            assert executed[reset_ns].command_seq == -1, "the reset's own output holds"
            after_reset.append(executed[next_ns].command_seq)
    finally:
        if bus is not None:
            bus.close()
        rig.close()
    stale = sum(seq < 0 for seq in after_reset)
    assert stale == 0, f"{stale} of {len(after_reset)} resets were followed by a step sent before them: {after_reset}"


def test_a_participant_that_stops_acking_is_stepped_past_after_the_lockstep_wait(tmp_path: Path) -> None:
    """A participant whose ack (or whose tick output) is lost holds the world for the console's
    --lockstep-wait-s, not for ever: the console then steps without it, tick by tick, and a
    participant that waits longer than that (the eval runner, the scripted operators) goes on
    once the next output comes."""
    import time

    from harness.processes import wait_until
    from server.protocol import topics as t
    from server.protocol.lockstep import NEXT_OUTPUT_WAIT_S, LockstepParticipant

    wait_s = 1.0
    assert NEXT_OUTPUT_WAIT_S > 10.0, "participants must outwait the console's default --lockstep-wait-s"
    rig = ProcessRig(tmp_path / "logs")
    bus: Bus | None = None
    try:
        endpoint = start_sim_and_console(rig, tmp_path / "data", "--lockstep-wait-s", str(wait_s))
        bus = Bus(BusConfig(connect=[endpoint]))
        outputs: list[tuple[float, int]] = []
        bus.subscribe(t.ENV_STATE, lambda env, _key: outputs.append((time.monotonic(), env.header.stamp_ns)))
        assert wait_until(lambda: len(outputs) > 5, 30.0), "the console never stepped the simulator"
        silent = LockstepParticipant(bus, "silent")
        silent.ack(outputs[-1][1])  # joins, then never acks again (its token stays)
        assert wait_until(lambda: outputs[-1][0] - outputs[-2][0] > 0.5 * wait_s, 10.0), "it never waited"
        joined_at = time.monotonic()
        assert wait_until(lambda: sum(when > joined_at for when, _ in outputs) >= 3, 10 * wait_s), (
            "the console did not step past the silent participant"
        )
        gaps = [b - a for (a, _), (b, _) in zip(outputs[-3:], outputs[-2:], strict=False)]
        assert all(gap > 0.5 * wait_s for gap in gaps), f"each tick waits for it first: {gaps}"
        silent.close()
    finally:
        if bus is not None:
            bus.close()
        rig.close()


def test_a_stage3_pause_that_waits_for_a_under_way_begins_once_a_sets_off(tmp_path: Path) -> None:
    """Stage 3 pauses B after the grasp: at the checkpoint's tick, where A stands closing its
    grippers, or (`while_moving`) once A's base is under way after it, as A sets off with the
    lifted board (over 0.03 m/s for 0.1 s). Collected in lockstep by the scripted operator with
    scripted policy nodes on both robots."""
    import json

    from datastore.episode_arrays import load_events
    from server.eval.proposals import pause_windows, propose
    from server.eval.variation import draw_variation
    from server.experiment.collect import Collector, Stage3Pause

    dataset = tmp_path / "data"
    rig = ProcessRig(tmp_path / "logs")
    bus: Bus | None = None
    try:
        endpoint = start_sim_and_console(rig, dataset)
        policies = ("scripted-A", "scripted-B")
        for robot, name in zip("AB", policies, strict=True):
            argv = policy_argv(connect_argv(endpoint), robot, name, scripted="painting", lockstep=True)
            rig.spawn(f"policy-{robot}", argv, "policy: ")
        bus = Bus(BusConfig(connect=[endpoint]))
        collector = Collector(bus, "painting", 8.0, 1.0, lockstep=True)
        try:
            collector.wait_console(("A", "B"), policies)
            variations = (draw_variation(3, "A", 0.0, 0, 0.0), draw_variation(3, "B", 0.0, 0, 0.0))
            for while_moving in (False, True):
                pause = Stage3Pause("grasp", (1.0, 1.0), while_moving=while_moving)
                collector.stage3(3, policies, variations, pause)
        finally:
            collector.close()
    finally:
        if bus is not None:
            bus.close()
        rig.close()
    infos = sorted((i for i in list_episodes(dataset)[0] if i.stage == "stage3"), key=lambda i: i.index)
    starts = {}
    for info in infos:
        notes = json.loads(info.meta["notes"])["pause"]
        (window,) = pause_windows(load_events(info.path))
        a = load_episode(info.path, robots=("A",)).robots["A"]
        tick = int(np.searchsorted(a.stamp_ns, window[1]))  # A's state the operator paused B on
        reached = {c.name: round(c.time_s / 0.02) for c in propose(info.path, info).checkpoints if c.reached}
        base = np.hypot(a.velocity[tick - 4 : tick + 1, 0], a.velocity[tick - 4 : tick + 1, 1])  # its last 5 ticks
        starts[notes["while_moving"]] = (tick, reached, base)
    (at_once, reached, base), (once_moving, reached_too, base_too) = starts[False], starts[True]
    assert abs(at_once - reached["grasp"]) <= 1 and base.max() < 0.03, "paused at the grasp's tick, A standing"
    assert once_moving > reached_too["lift"], "paused after the lift, as A set off"
    assert base_too.min() > 0.03, "A's base was moving on each of its last 5 ticks"
