"""Control across machines: the simulator, the console and a policy node for robot B in their
own network namespaces, in client mode on a router (harness/netns.py), once on unimpaired links
and once on links with 20 +- 5 ms delay and 1% loss each way, in the same run. For each: device
-> executed latency (an operator client in the root namespace sends teleop for A at 50 Hz inside
a recorded Stage-1 episode, B driven by the deployed policy), robot A's watchdog holds and the
commands it refused while driving, how long after the device goes silent A starts to stop, how
long after the simulator freezes (SIGSTOP) the console reports A offline, and whether the
recording has every tick.
"""

from __future__ import annotations

import os
import signal
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from datastore import channels as ch
from datastore.catalog import list_episodes
from harness.impaired_link import Impairment
from harness.netns import POLICY_NODE, NamespacedStack, namespaced_stack, unavailable
from harness.processes import RobotClient, wait_until
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.operator_client import OperatorClient

CONDITIONS = {"no impairment": Impairment(), "20 +- 5 ms, 1% loss": Impairment(20.0, 5.0, 0.01)}
DRIVE_S = 15.0
VX = 0.1  # the base drives while the waist's small steps identify each command


def pct(values: list[float], q: int) -> float:
    return statistics.quantiles(values, n=100)[q - 1]


def measure(stack: NamespacedStack) -> dict[str, float]:
    robots = stack.client()
    try:
        operator = stack.operator_on(robots, "wan-operator")
        for action, request in (
            ("set_stage", {"stage": "stage1"}),
            ("take_control", {"robot": "A", "operator": "Wan"}),
            ("select_source", {"source": "bus:bench"}),
            ("run_policy", {"robot": "B", "source": POLICY_NODE}),
            ("episode_start", {"seed": 1}),
        ):
            reply = operator.call(action, **request)  # type: ignore[arg-type]
            assert reply.ok, f"{action}: {reply.error}"
        before = robots.status().robots["A"]
        rejected_before = sum(robots.status().rejected.get(t.COMMAND.key(robot="A"), {}).values())
        latencies, last_sent = _drive(robots, operator)
        silent_ms = _until_slowing(robots, last_sent)
        stopped = operator.call("episode_stop", outcome="success")
        assert stopped.ok and stopped.status.policies == {"B": POLICY_NODE}, "B's policy stayed deployed"
        after = robots.status().robots["A"]
        rejected = sum(robots.status().rejected.get(t.COMMAND.key(robot="A"), {}).values()) - rejected_before
        offline_ms = _until_offline(robots, stack)
    finally:
        robots.close()
    return {
        "median": statistics.median(latencies),
        "p90": pct(latencies, 90),
        "p99": pct(latencies, 99),
        "max": max(latencies),
        "samples": len(latencies),
        "watchdog_holds": after.watchdog_holds - before.watchdog_holds,
        "rejected": rejected,
        "silent_ms": silent_ms,
        "offline_ms": offline_ms,
    }


def _drive(robots: RobotClient, operator: OperatorClient) -> tuple[list[float], int]:
    """DRIVE_S of teleop at 50 Hz; each command's waist value names it, so its execution is timed."""
    start = robots.hold_pose_action("A")
    sent: dict[float, float] = {}
    latencies: list[float] = []
    lock = threading.Lock()

    def on_executed(msg: m.ExecutedCommand, _key: str) -> None:
        with lock:
            sent_at = sent.pop(round(msg.action[3], 6), None)
            if sent_at is not None:
                latencies.append((time.perf_counter() - sent_at) * 1e3)

    subscriber = robots.bus.subscribe(t.EXECUTED, on_executed, robot="A")
    rng = np.random.default_rng(0)
    begun, i, last_ns = time.monotonic(), 0, 0
    while time.monotonic() - begun < DRIVE_S:
        i += 1
        action = start.copy()
        action[0] = VX
        action[3] = round(start[3] + 0.001 * (i % 40), 6)  # within the step limit; repeats every 0.8 s
        with lock:
            sent[action[3]] = time.perf_counter()
        last_ns = time.time_ns()
        operator.teleop("bench", "A", action, stamp_ns=last_ns)
        time.sleep(0.02 * (0.5 + rng.random()))  # every phase of the console's and robot's ticks
    robots.bus.undeclare(subscriber)
    return latencies, last_ns


def _until_slowing(robots: RobotClient, last_sent_ns: int) -> float:
    """From the device's last command to the first the robot executes slower (the console's
    device timeout, then its stop crossing to the robot)."""

    def slower() -> list[int]:
        executed = list(robots.rx.executed["A"])
        return [e.header.stamp_ns for e in executed if e.header.stamp_ns > last_sent_ns and e.action[0] < VX - 1e-9]

    assert wait_until(lambda: bool(slower()), 5.0)
    first = min(
        e.header.stamp_ns
        for e in robots.rx.executed["A"]
        if e.header.stamp_ns > last_sent_ns and e.action[0] < VX - 1e-9
    )
    return (first - last_sent_ns) / 1e6


def _until_offline(robots: RobotClient, stack: NamespacedStack) -> float:
    """SIGSTOP the simulator: until the console's status no longer lists robot A; then SIGCONT."""
    seen: list[tuple[float, list[str]]] = []
    subscriber = robots.bus.subscribe(
        t.CONSOLE_STATUS, lambda s, _k: seen.append((time.monotonic(), s.robots_online)), console="console"
    )
    frozen_at = time.monotonic()
    os.kill(stack.sim.pid, signal.SIGSTOP)
    try:
        assert wait_until(lambda: any(at > frozen_at and "A" not in online for at, online in seen), 10.0, 0.01)
        offline_at = min(at for at, online in seen if at > frozen_at and "A" not in online)
    finally:
        os.kill(stack.sim.pid, signal.SIGCONT)
    assert wait_until(lambda: "A" in seen[-1][1], 15.0, 0.05), "robot A came back after SIGCONT"
    robots.bus.undeclare(subscriber)
    return (offline_at - frozen_at) * 1e3


def recorded(dataset: Path) -> dict[str, float]:
    (episode,), problems = list_episodes(dataset)
    ticks = episode.duration_s * 50.0
    return {
        "commands_per_tick": episode.channels.get(ch.COMMAND.key("A"), 0) / ticks,
        "states_per_tick": episode.channels.get(ch.STATE.key("A"), 0) / ticks,
        "policy_per_tick": episode.channels.get(ch.POLICY_ACTION.key("B"), 0) / ticks,
        "offline_spans": len(episode.offline),
        "problems": len(problems),
    }


def run() -> dict[str, dict[str, float]]:
    reason = unavailable()
    if reason:
        print(f"\nwan: skipped: {reason}")
        return {}
    results = {}
    for name, impairment in CONDITIONS.items():
        with tempfile.TemporaryDirectory() as tmp:
            with namespaced_stack(impairment, Path(tmp)) as stack:
                result = measure(stack)
            results[name] = result | recorded(stack.dataset)  # the console has closed its files
    base, wan = results.values()
    print(f"\nControl across network namespaces through a router ({DRIVE_S:.0f} s of 50 Hz teleop per condition)")
    print(f"  {'':44s}{'no impairment':>16s}{'20 +- 5 ms, 1% loss':>22s}")
    rows = [
        ("device -> executed, median [ms]", "median", "{:.1f}"),
        ("  p90 [ms]", "p90", "{:.1f}"),
        ("  p99 [ms]", "p99", "{:.1f}"),
        ("  max [ms]", "max", "{:.1f}"),
        ("  samples", "samples", "{:.0f}"),
        ("robot watchdog holds while driving", "watchdog_holds", "{:.0f}"),
        ("commands refused by the robot (stale, ...)", "rejected", "{:.0f}"),
        ("device silent -> robot slowing [ms]", "silent_ms", "{:.0f}"),
        ("simulator frozen -> console: A offline [ms]", "offline_ms", "{:.0f}"),
        ("recorded commands per tick", "commands_per_tick", "{:.3f}"),
        ("recorded states per tick", "states_per_tick", "{:.3f}"),
        ("recorded policy actions of B per tick", "policy_per_tick", "{:.3f}"),
        ("offline spans in the episode", "offline_spans", "{:.0f}"),
    ]
    for label, key, fmt in rows:
        print(f"  {label:44s}{fmt.format(base[key]):>16s}{fmt.format(wan[key]):>22s}")
    print(f"  ratio of medians (impaired / unimpaired)    {wan['median'] / base['median']:>16.2f}x")
    return results


if __name__ == "__main__":
    run()
