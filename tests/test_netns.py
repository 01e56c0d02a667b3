"""Several machines on one box: the simulator and the console each in its own network namespace,
each reaching a `sai-console router` in the root namespace over a link with 20 +- 5 ms delay and
1% loss each way (user-space, harness/impaired_link.py), every node in client mode so that all
traffic crosses the router. An operator client (root namespace) takes robot A, drives it from a
bus teleop device inside a Stage-1 episode, and the recording comes back complete."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from datastore import channels as ch
from datastore.catalog import check_file, list_episodes
from harness.impaired_link import Impairment
from harness.netns import Namespace, namespaces, spawn_cli_in, unavailable
from harness.processes import (
    BackendProcess,
    RobotClient,
    first_executed_ns,
    read_log,
    spawn_cli,
    stop_process,
    wait_until,
)
from server.experiment.processes import free_port
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import BusConfig
from server.protocol.operator_client import OperatorClient

pytestmark = pytest.mark.realtime

WAN = Impairment(delay_ms=20.0, jitter_ms=5.0, loss=0.01)
DRIVE_S = 3.0


def client_of(endpoint: str) -> list[str]:
    return ["--bus.mode", "client", "--bus.connect", endpoint, "--bus.listen"]


@dataclass
class Lab:
    spaces: dict[str, Namespace]
    router: str  # the router's loopback endpoint, for clients in the root namespace
    dataset: Path  # the console's
    console: subprocess.Popen[bytes]


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    reason = unavailable()
    if reason:
        pytest.skip(f"no network namespaces here: {reason}")
    with namespaces(["sim", "console"], WAN, str(tmp_path)) as spaces:
        port = free_port()
        listen = [f"tcp/127.0.0.1:{port}", *(f"tcp/{ns.gateway}:{port}" for ns in spaces.values())]
        router_log = str(tmp_path / "router.log")
        router = spawn_cli(["router", "--bus.listen", *listen], router_log)
        sim_log, console_log = str(tmp_path / "sim.log"), str(tmp_path / "console.log")
        sim = console = None
        try:
            assert wait_until(lambda: "listening on" in read_log(router_log), 30.0, 0.05), read_log(router_log)
            via = {name: f"tcp/{ns.gateway}:{port}" for name, ns in spaces.items()}
            sim_argv = ["sim", "--name", "sim", "--partner", "human", "--cameras.no-enabled", "--no-status-line"]
            sim = spawn_cli_in(spaces["sim"], [*sim_argv, *client_of(via["sim"])], sim_log)
            dataset = tmp_path / "dataset"
            console_argv = ["serve", "--backend", "sim", "--dataset", str(dataset), "--port", str(free_port())]
            console = spawn_cli_in(spaces["console"], [*console_argv, *client_of(via["console"])], console_log)
            assert wait_until(lambda: "console: open" in read_log(console_log), 60.0, 0.1), read_log(console_log)
            yield Lab(spaces, f"tcp/127.0.0.1:{port}", dataset, console)
        finally:
            for process in (console, sim, router):
                if process is not None:
                    stop_process(process)


def test_a_robot_is_driven_across_namespaces_through_the_router_over_a_lossy_link(lab: Lab) -> None:
    backend = BackendProcess(lab.router, "sim", None, "")
    robots = RobotClient(backend, robots=("A",), config=BusConfig(connect=[lab.router], mode="client"))
    try:
        robots.wait_ready()
        operator = OperatorClient(robots.bus, "far-operator")
        operator.wait_console(robots=("A",))
        assert operator.call("set_stage", stage="stage1").ok
        assert operator.call("take_control", robot="A", operator="Remy").ok
        assert operator.call("select_source", source="bus:rig").ok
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
        assert operator.call("episode_stop", outcome="success").ok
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
    for channel in (ch.COMMAND, ch.STATE):
        count = episode.channels.get(channel.key("A"), 0)
        assert count >= 0.95 * ticks, f"{channel.key('A')}: {count} messages in {episode.duration_s:.2f} s"
