"""Several machines on one box: the simulator, the console and a policy node for robot B each in
its own network namespace, each reaching a `sai-console router` in the root namespace over a link
with 20 +- 5 ms delay and 1% loss each way (user-space, harness/impaired_link.py), every node in
client mode so that all traffic crosses the router. An operator client (root namespace) deploys
the policy on B, takes robot A and drives it from a bus teleop device inside a Stage-1 episode,
and the recording comes back complete for both robots."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from datastore import channels as ch
from datastore.catalog import check_file, list_episodes
from harness.impaired_link import Impairment
from harness.netns import POLICY_NODE, NamespacedStack, namespaced_stack, unavailable
from harness.processes import first_executed_ns, stop_process
from server.protocol import messages as m
from server.protocol import topics as t

pytestmark = pytest.mark.realtime

WAN = Impairment(delay_ms=20.0, jitter_ms=5.0, loss=0.01)
DRIVE_S = 3.0


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[NamespacedStack]:
    reason = unavailable()
    if reason:
        pytest.skip(f"no network namespaces here: {reason}")
    with namespaced_stack(WAN, tmp_path) as stack:
        yield stack


def test_a_robot_is_driven_across_namespaces_through_the_router_over_a_lossy_link(lab: NamespacedStack) -> None:
    robots = lab.client()
    try:
        operator = lab.operator_on(robots, "far-operator")
        assert operator.call("set_stage", stage="stage1").ok
        assert operator.call("take_control", robot="A", operator="Remy").ok
        assert operator.call("select_source", source="bus:rig").ok
        assert operator.call("run_policy", robot="B", source=POLICY_NODE).ok
        assert operator.call("episode_start", seed=3).ok
        start = np.array(robots.rx.latest_state("A").position)  # type: ignore[union-attr]
        device = robots.bus.publisher(t.TELEOP, device="rig")
        action = start.copy()
        action[:3] = (0.2, 0.0, 0.0)
        begun, first_ns = time.monotonic(), time.time_ns()
        while time.monotonic() - begun < DRIVE_S:  # 50 Hz, as a device sends
            header = m.Header(stamp_ns=time.time_ns(), seq=device.seq.next(), robot="A")
            device.put(m.TeleopCommand(header=header, action=action.tolist()))
            time.sleep(0.02)
        time.sleep(0.5)  # the last commands cross, then the device timeout holds A
        assert operator.call("episode_stop", outcome="success").status.policies == {"B": POLICY_NODE}, "still deployed"
        moved = np.array(robots.rx.latest_state("A").position)[0] - start[0]  # type: ignore[union-attr]
        # Device -> console -> simulator crosses three impaired links (root -> console, console ->
        # root, root -> simulator), each at least delay - jitter: the traffic did go through them.
        executed_ms = (first_executed_ns(robots.rx.executed["A"], first_ns, lambda e: e.action[0] > 0) - first_ns) / 1e6
        assert executed_ms >= 3 * (WAN.delay_ms - WAN.jitter_ms), f"first command executed after {executed_ms:.0f} ms"
        assert moved > 0.7 * 0.2 * DRIVE_S, f"A drove {moved:.2f} m of the {0.2 * DRIVE_S:.1f} m asked"
    finally:
        robots.close()
    stop_process(lab.console)  # it closes its session log
    (episode,), problems = list_episodes(lab.dataset)
    assert not problems and not check_file(episode.path)
    ticks = episode.duration_s * 50.0
    for robot, channel in (("A", ch.COMMAND), ("A", ch.STATE), ("B", ch.COMMAND), ("B", ch.POLICY_ACTION)):
        count = episode.channels.get(channel.key(robot), 0)
        assert count >= 0.95 * ticks, f"{channel.key(robot)}: {count} messages in {episode.duration_s:.2f} s"
