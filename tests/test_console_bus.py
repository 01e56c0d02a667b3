"""The real console against the real simulator, driven headless over Zenoh (no browser)."""

from __future__ import annotations

import contextlib
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from harness.processes import (
    BackendProcess,
    ConsoleProcess,
    OperatorClient,
    RobotClient,
    console_process,
    first_executed_ns,
    sim_process,
    stop_process,
    wait_until,
)
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import SHORT_LEASE_MS

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime


@dataclass
class Rig:
    backend: BackendProcess
    console: ConsoleProcess
    robots: RobotClient  # watches the robots' own topics
    alice: OperatorClient
    bob: OperatorClient


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    tmp = str(tmp_path_factory.mktemp("console"))
    with (
        sim_process("--cameras.no-enabled", tmp_path=tmp) as backend,
        console_process(backend, tmp_path=tmp) as console,
    ):
        robots = RobotClient(backend)
        try:
            robots.wait_ready()
            alice = OperatorClient(robots.bus, "alice")
            bob = OperatorClient(robots.bus, "bob")
            alice.wait_console()
            yield Rig(backend, console, robots, alice, bob)
        finally:
            robots.close()


@pytest.fixture(autouse=True)
def nobody_holds(rig: Rig) -> Iterator[None]:
    yield
    for client in (rig.alice, rig.bob):
        client.call("reset_estop")
        client.call("release")
    wait_until(lambda: all(rig.robots.rx.latest_state(r).holding for r in "AB"), 2.0)  # type: ignore[union-attr]


def drive(client: OperatorClient, robot: str, action: np.ndarray, seconds: float, device: str = "rig") -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        client.teleop(device, robot, action)
        time.sleep(0.02)


def measured(rig: Rig, robot: str) -> np.ndarray:
    state = rig.robots.rx.latest_state(robot)
    assert state is not None
    return np.array(state.position)


def state_delta(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b with the yaw difference wrapped (B faces +-pi, where the wrap flips sign)."""
    delta = a - b
    delta[2] = (delta[2] + np.pi) % (2 * np.pi) - np.pi
    return delta


def forward_action(rig: Rig, robot: str, vx: float) -> np.ndarray:
    action = rig.robots.hold_pose_action(robot)
    action[0] = vx
    return action


def test_take_a_drive_it_from_the_bus_device_and_b_holds(rig: Rig) -> None:
    reply = rig.alice.call("take_control", robot="A", operator="Alice")
    assert reply.ok, reply.error
    assert reply.status.held_robot == "A" and reply.status.holder_operator == "Alice"
    assert rig.alice.call("select_source", source="bus:rig").ok
    a0, b0 = measured(rig, "A"), measured(rig, "B")
    drive(rig.alice, "A", forward_action(rig, "A", 0.2), 1.0)
    a1, b1 = measured(rig, "A"), measured(rig, "B")
    assert a1[0] - a0[0] > 0.1, "A drove forward (+x) on the device's commands"
    assert np.abs(state_delta(b1, b0)).max() < 1e-3 and rig.robots.rx.latest_state("B").holding  # type: ignore[union-attr]


def test_a_client_may_take_control_right_after_declaring_its_token_and_not_without_one(rig: Rig) -> None:
    for attempt in range(5):  # the console's liveliness watch may not have seen a new token yet
        eager = OperatorClient(rig.robots.bus, f"eager-{attempt}")
        reply = eager.call("take_control", robot="A", operator="Eve")
        assert reply.ok, reply.error
        assert eager.call("release").ok
        eager.close()
    request = m.OperatorRequest(
        header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID), client="tokenless", robot="A", operator="X"
    )
    refused = rig.robots.bus.request(t.OPERATOR_API["take_control"], request, m.OperatorReply, console="console")
    assert not refused.ok and refused.error.startswith("no_liveliness"), refused.error


def test_a_second_client_needs_force_to_take_over(rig: Rig) -> None:
    assert rig.alice.call("take_control", robot="A", operator="Alice").ok
    refused = rig.bob.call("take_control", robot="A", operator="Bob")
    assert not refused.ok and refused.error.startswith("held:") and "Alice" in refused.error
    assert not rig.bob.call("take_control", robot="B", operator="Bob").ok, "one robot at a time"
    forced = rig.bob.call("take_control", robot="A", operator="Bob", force=True)
    assert forced.ok and forced.status.holder_operator == "Bob"
    assert not rig.alice.call("release").ok  # alice no longer holds anything


def time_until_base_stops_and_holds(rig: Rig, since_ns: int) -> tuple[float, float]:
    """(s until the executed base command is zero, s until the robot reports holding)."""

    executed = rig.robots.rx.executed["A"]
    stopped = first_executed_ns(executed, since_ns, lambda e: e.action[0] == 0.0)
    holding = first_executed_ns(executed, since_ns, lambda e: e.holding)
    return (stopped - since_ns) / 1e9, (holding - since_ns) / 1e9


def test_release_stops_at_once_and_the_robot_holds_within_300_ms(rig: Rig) -> None:
    assert rig.alice.call("take_control", robot="A", operator="Alice").ok
    assert rig.alice.call("select_source", source="bus:rig").ok
    drive(rig.alice, "A", forward_action(rig, "A", 0.2), 0.5)
    released_ns = time.time_ns()
    assert rig.alice.call("release").ok
    stopped, holding = time_until_base_stops_and_holds(rig, released_ns)
    print(f"release: base stopped after {stopped * 1e3:.0f} ms, holding after {holding * 1e3:.0f} ms")
    assert stopped < 0.06 and holding < 0.3


def test_a_silent_teleop_device_stops_the_robot(rig: Rig) -> None:
    assert rig.alice.call("take_control", robot="A", operator="Alice").ok
    assert rig.alice.call("select_source", source="bus:rig").ok
    drive(rig.alice, "A", forward_action(rig, "A", 0.2), 0.5)
    last_ns = time.time_ns()  # the device falls silent now
    stop_ns = first_executed_ns(rig.robots.rx.executed["A"], last_ns, lambda e: e.action[0] == 0.0, 2.0)
    delay = (stop_ns - last_ns) / 1e9
    print(f"silent device: base at zero after {delay * 1e3:.0f} ms")
    # 200 ms device timeout, then the base ramps down at the step limit (0.2 m/s -> 0 in 4 ticks).
    assert 0.18 < delay < 0.2 + 5 * 0.02 + 0.03
    assert not rig.alice.call("status").status.input_fresh


def test_estop_holds_both_and_stays_latched(rig: Rig) -> None:
    assert rig.alice.call("take_control", robot="A", operator="Alice").ok
    assert rig.alice.call("select_source", source="bus:rig").ok
    drive(rig.alice, "A", forward_action(rig, "A", 0.1), 0.3)
    assert rig.bob.call("estop").ok  # anyone may press e-stop
    assert wait_until(lambda: all(rig.robots.rx.latest_state(r).holding for r in "AB"), 0.5)  # type: ignore[union-attr]
    a0 = measured(rig, "A")
    drive(rig.alice, "A", forward_action(rig, "A", 0.2), 1.0)  # the device keeps pushing
    assert rig.robots.rx.latest_state("A").holding, "latched"  # type: ignore[union-attr]
    assert np.abs(measured(rig, "A")[:2] - a0[:2]).max() < 2e-3
    assert rig.alice.call("status").status.estop
    refused = rig.alice.call("take_control", robot="A", operator="Alice")
    assert not refused.ok and refused.error.startswith("estopped:")
    reset = rig.alice.call("reset_estop", operator="Alice")
    assert reset.ok and reset.status.held_robot == "", "the stop ended Alice's control"
    drive(rig.alice, "A", forward_action(rig, "A", 0.2), 1.0)  # still pushing after the reset
    assert rig.robots.rx.latest_state("A").holding, "a reset alone restarts nothing"  # type: ignore[union-attr]
    assert np.abs(measured(rig, "A")[:2] - a0[:2]).max() < 2e-3
    assert rig.alice.call("take_control", robot="A", operator="Alice").ok  # a fresh, deliberate take
    assert rig.alice.call("select_source", source="bus:rig").ok
    drive(rig.alice, "A", forward_action(rig, "A", 0.2), 0.5)
    assert not rig.robots.rx.latest_state("A").holding  # type: ignore[union-attr]


def test_commands_beyond_limits_are_clamped(rig: Rig) -> None:
    assert rig.alice.call("take_control", robot="A", operator="Alice").ok
    assert rig.alice.call("select_source", source="bus:rig").ok
    action = rig.robots.hold_pose_action("A")
    start = action[3]
    action[3] = start + 1.5  # waist: far away in one jump
    since = time.time_ns()
    drive(rig.alice, "A", action, 0.6)
    executed = [e.action[3] for e in list(rig.robots.rx.executed["A"]) if e.header.stamp_ns > since]
    steps = np.abs(np.diff(executed))
    assert steps.max() <= 0.05 + 1e-9, "at most 0.05 rad per tick"
    assert executed[-1] > start + 0.5, "but it gets there"
    assert rig.alice.call("status").status.clamped.get("left_waist", 0) > 0


@contextlib.contextmanager
def driving_client(rig: Rig) -> Iterator[subprocess.Popen[bytes]]:
    """harness.driving_operator in its own process, holding robot A and driving it backwards."""
    action = forward_action(rig, "A", -0.15)
    proc = subprocess.Popen(
        [sys.executable, "-m", "harness.driving_operator", rig.backend.endpoint, ",".join(map(str, action))],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == b"driving"
        yield proc
    finally:
        stop_process(proc)


def test_killing_the_client_that_holds_control_stops_the_robot(rig: Rig, tmp_path) -> None:
    with driving_client(rig) as proc:
        assert wait_until(lambda: not rig.robots.rx.latest_state("A").holding, 5.0)  # type: ignore[union-attr]
        time.sleep(0.3)
        killed_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        stopped, holding = time_until_base_stops_and_holds(rig, killed_ns)
        print(f"killed client: base stopped after {stopped * 1e3:.0f} ms, holding after {holding * 1e3:.0f} ms")
        assert stopped < 0.1 and holding < 0.35
        assert rig.alice.call("status").status.holder_client == ""


def test_a_frozen_client_that_holds_control_loses_it_within_its_short_lease(rig: Rig) -> None:
    """The client (the project's own OperatorClient on a default BusConfig) freezes: its socket
    stays open, so only its link lease tells. 600 ms, not Zenoh's default 10 s."""
    with driving_client(rig) as proc:
        assert rig.alice.call("status").status.holder_operator == "Doomed"
        frozen = time.monotonic()
        proc.send_signal(signal.SIGSTOP)
        assert wait_until(lambda: rig.alice.call("status").status.holder_client == "", 5.0, 0.01)
        released_s = time.monotonic() - frozen
        print(f"frozen client: control released {released_s * 1e3:.0f} ms after the freeze")
        assert released_s < SHORT_LEASE_MS / 1000 + 0.4


def test_off_loopback_taking_control_needs_the_printed_token(rig: Rig, tmp_path) -> None:
    with console_process(rig.backend, "--name", "public", tmp_path=str(tmp_path), host="0.0.0.0") as public:
        # The token line comes after the URL line console_process waits for: wait for it too.
        assert wait_until(lambda: re.search(r"operator token (\S+)", public.log()) is not None, 5.0), public.log()
        token = re.search(r"operator token (\S+)", public.log())
        assert token
        intruder = OperatorClient(rig.robots.bus, "intruder", console="public")
        intruder.wait_console()
        refused = intruder.call("take_control", robot="B", operator="Mallory")
        assert not refused.ok and refused.error.startswith("bad_token")
        assert refused.status.token_required
        granted = intruder.call("take_control", robot="B", operator="Trusted", token=token.group(1))
        assert granted.ok, granted.error
        assert intruder.call("release").ok


def test_scripted_replay_of_a_command_file_drives_the_held_robot(rig: Rig, tmp_path) -> None:
    start = rig.robots.hold_pose_action("B")
    ramp = np.linspace(0.0, 0.4, 50)  # 1 s of waist motion at 50 Hz, then hold
    actions = np.repeat(start[None, :], 75, axis=0)
    actions[:50, 3] = start[3] + ramp
    actions[50:, 3] = start[3] + 0.4
    path = tmp_path / "wave.npy"
    np.save(path, actions)
    with console_process(rig.backend, "--name", "replayer", "--replay", str(path), tmp_path=str(tmp_path)):
        operator = OperatorClient(rig.robots.bus, "replay-operator", console="replayer")
        operator.wait_console()
        assert operator.call("take_control", robot="B", operator="Replay").ok
        assert operator.call("select_source", source="replay:wave.npy").ok
        assert wait_until(lambda: abs(measured(rig, "B")[3] - (start[3] + 0.4)) < 0.02, 5.0, 0.05)
        assert not operator.call("select_source", source="replay:missing.npy").ok
        assert operator.call("release").ok


def test_a_bad_command_file_is_refused_at_start(rig: Rig, tmp_path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("1,2,3\n")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "serve",
            "--bus.connect",
            rig.backend.endpoint,
            "--replay",
            str(path),
            "--port",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0 and "expected an (N, 17) array" in result.stderr
