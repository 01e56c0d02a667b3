"""Conformance of a robot backend to docs/protocol.md, over the bus only.

Runs against the simulator by default (started here on a free loopback port, real time). To
check another backend, e.g. a real-robot bridge, start it and run:

    SAI_CONFORMANCE_CONNECT=tcp/HOST:PORT SAI_CONFORMANCE_BACKEND=NAME pytest tests/conformance

The tests move the robots a little (0.2 m/s for 0.6 s, one joint by 0.3 rad): clear the area.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Iterator

import msgspec
import numpy as np
import pytest

from harness.processes import BackendProcess, RobotClient, sim_process, wait_until
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.layout import ACTION_DIM, LEFT_ARM, max_step

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

CONTROL_TICK_S = 0.02
WATCHDOG_S = 0.2
SEND_HZ = 50.0
REST_SPEED = 0.01  # rad/s or m/s: every joint slower than this is at rest


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RobotClient]:
    endpoint = os.environ.get("SAI_CONFORMANCE_CONNECT")
    if endpoint:
        backend = BackendProcess(endpoint, os.environ.get("SAI_CONFORMANCE_BACKEND", "sim"), None, "")
        yield _ready(RobotClient(backend))
        return
    with sim_process("--cameras.wrist-hz", "0", tmp_path=str(tmp_path_factory.mktemp("sim"))) as backend:
        robot_client = _ready(RobotClient(backend))
        try:
            yield robot_client
        finally:
            robot_client.close()


def _ready(client: RobotClient) -> RobotClient:
    client.wait_ready()
    return client


def stream_commands(client: RobotClient, robot: str, action: np.ndarray, seconds: float) -> int:
    """Publish `action` at 50 Hz for `seconds`; returns the source stamp of the last one."""
    last = 0
    period = 1.0 / SEND_HZ
    next_send = time.monotonic()
    end = next_send + seconds
    while time.monotonic() < end:
        last = time.time_ns()
        client.command(robot, action, stamp_ns=last)
        next_send += period
        time.sleep(max(0.0, next_send - time.monotonic()))
    return last


def wait_holding(client: RobotClient, robot: str) -> None:
    assert wait_until(lambda: (s := client.rx.latest_state(robot)) is not None and s.holding, 2.0)


def wait_at_rest(client: RobotClient, robot: str, timeout_s: float = 5.0) -> None:
    """Holding and still (every joint under REST_SPEED): a robot braking from an earlier test's
    motion is holding too, and would count as moving."""

    def at_rest() -> bool:
        state = client.rx.latest_state(robot)
        return state is not None and state.holding and float(np.abs(state.velocity).max()) < REST_SPEED

    assert wait_until(at_rest, timeout_s), f"robot {robot} never came to rest: {client.rx.latest_state(robot)}"


def states_since(client: RobotClient, robot: str, t0: float) -> list[m.RobotState]:
    with client.rx.lock:
        return [s for when, s in client.rx.states[robot] if when >= t0]


def test_liveliness_tokens_for_backend_and_robots(client: RobotClient) -> None:
    assert client.bus.alive(t.Role.BACKEND, client.backend.name)
    for robot in client.robots:
        assert client.bus.alive(t.Role.ROBOT, robot)


def test_description_carries_a_compilable_scene_and_the_17_dim_mapping(client: RobotClient) -> None:
    import mujoco

    description = client.description()
    model = mujoco.MjModel.from_xml_string(description.mjcf, description.assets)
    assert {r.robot for r in description.robots} >= set(client.robots)
    for robot in description.robots:
        assert len(robot.actuators) == ACTION_DIM and len(robot.state_joints) == ACTION_DIM
        for name in robot.actuators:
            assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name) >= 0, name
    assert description.control_hz > 0


def test_state_torques_and_executed_stream_at_the_control_rate(client: RobotClient) -> None:
    t0 = time.monotonic()
    time.sleep(1.0)
    for robot in client.robots:
        states = states_since(client, robot, t0)
        assert len(states) >= 40, f"{robot}: {len(states)} states in 1 s"
        seqs = [s.header.seq for s in states]
        stamps = [s.header.stamp_ns for s in states]
        assert all(b > a for a, b in itertools.pairwise(seqs)), "seq strictly increasing"
        assert all(b > a for a, b in itertools.pairwise(stamps)), "source stamps increasing"
        assert abs(stamps[-1] - time.time_ns()) < 1e9, "stamps are wall-clock time in real-time mode"
        assert len(client.rx.torques[robot]) > 0 and len(client.rx.executed[robot]) > 0
    assert client.bus.stats.total() == 0, f"the backend published invalid messages: {client.bus.stats.snapshot()}"


def test_a_command_moves_the_base_in_the_commanded_direction(client: RobotClient) -> None:
    wait_holding(client, "A")
    start = np.array(client.rx.latest_state("A").position)  # type: ignore[union-attr]
    action = client.hold_pose_action("A")
    action[0] = 0.2  # forward in the robot frame
    stream_commands(client, "A", action, 0.6)
    wait_holding(client, "A")
    end = np.array(client.rx.latest_state("A").position)  # type: ignore[union-attr]
    heading = np.array([math.cos(start[2]), math.sin(start[2])])
    moved = end[:2] - start[:2]
    assert moved @ heading > 0.07, f"moved {moved} along heading {heading}"
    sideways = heading[0] * moved[1] - heading[1] * moved[0]
    assert abs(sideways) < 0.02, "no sideways drift"
    executed = client.rx.executed["A"][-40:]
    assert any(abs(e.action[0] - 0.2) < 1e-9 and e.command_seq >= 0 for e in executed)


def test_a_command_moves_an_arm_joint_to_its_target(client: RobotClient) -> None:
    wait_holding(client, "A")
    joint = LEFT_ARM[0]  # waist
    start = client.rx.latest_state("A").position[joint]  # type: ignore[union-attr]
    action = client.hold_pose_action("A")
    action[joint] = start + 0.15
    stream_commands(client, "A", action, 0.8)
    reached = client.rx.latest_state("A").position[joint]  # type: ignore[union-attr]
    assert abs(reached - (start + 0.15)) < 0.03
    action[joint] = start
    stream_commands(client, "A", action, 0.8)


def test_a_far_command_is_followed_at_most_one_step_limit_per_tick(client: RobotClient) -> None:
    """Section 7's step limit: a joint told to jump 0.3 rad gets there one step per tick."""
    wait_holding(client, "A")
    joint = LEFT_ARM[0]
    step = max_step(client.description().control_hz)[joint]
    start = client.rx.latest_state("A").position[joint]  # type: ignore[union-attr]
    action = client.hold_pose_action("A")
    action[joint] = start + 0.3
    since_ns = time.time_ns()
    stream_commands(client, "A", action, 0.5)
    executed = [e.action[joint] for e in list(client.rx.executed["A"]) if e.header.stamp_ns > since_ns]
    assert np.abs(np.diff(executed)).max() <= step + 1e-9, "never more than one step per tick"
    assert abs(executed[-1] - action[joint]) < 1e-9, "but it gets there"
    action[joint] = start
    stream_commands(client, "A", action, 0.5)


def test_silence_makes_the_robot_hold_within_watchdog_plus_one_tick(client: RobotClient) -> None:
    wait_holding(client, "A")
    action = client.hold_pose_action("A")
    action[0] = -0.2
    t0 = time.monotonic()
    last_stamp = stream_commands(client, "A", action, 0.5)
    wait_holding(client, "A")
    states = states_since(client, "A", t0)
    active = [s for s in states if not s.holding]
    first_hold = next(s for s in states if s.holding and s.header.stamp_ns > active[-1].header.stamp_ns)
    delay_s = (first_hold.header.stamp_ns - last_stamp) / 1e9
    # The watchdog is judged on the backend's own clock, from the tick that applied the last
    # command (at most one tick after it arrived) to the first holding tick: delivery delays of
    # a loaded test machine are not the backend's. 2 ms covers stamp jitter within a tick.
    last_seq = client.commands["A"].seq.peek() - 1
    applied = [e for e in client.rx.executed["A"] if e.command_seq == last_seq]
    assert applied, "the backend reports applying the last command"
    hold_after_apply_s = (first_hold.header.stamp_ns - applied[0].header.stamp_ns) / 1e9
    print(
        f"hold {delay_s * 1e3:.1f} ms after the last command was sent, "
        f"{hold_after_apply_s * 1e3:.1f} ms after the backend applied it"
    )
    assert hold_after_apply_s <= WATCHDOG_S + CONTROL_TICK_S + 0.002, f"held {hold_after_apply_s * 1e3:.0f} ms late"
    assert delay_s >= WATCHDOG_S - 0.015, "held too early: the watchdog must allow 200 ms"

    # Executed commands come on their own key (another thread): the hold's may trail its state.
    def executed_since_hold() -> list[m.ExecutedCommand]:
        return [e for e in client.rx.executed["A"] if e.header.stamp_ns >= first_hold.header.stamp_ns]

    assert wait_until(lambda: bool(executed_since_hold()), 2.0), "no executed command since the hold"
    executed = executed_since_hold()
    assert executed and all(e.holding and e.action[0:3] == [0.0, 0.0, 0.0] for e in executed)
    time.sleep(0.3)
    assert abs(client.rx.latest_state("A").velocity[0]) < 0.01  # type: ignore[union-attr]


def _raw(header: dict, action: object, **extra: object) -> bytes:
    return msgspec.msgpack.encode({"header": header, "action": action, **extra})


def bad_commands(robot: str) -> dict[str, list[bytes]]:
    good = [0.0] * ACTION_DIM

    def hdr(**kw: object) -> dict:
        return {"stamp_ns": time.time_ns(), "seq": 10**9, "robot": robot, "version": m.SCHEMA_VERSION, **kw}

    return {
        "malformed": [b"\x93not a command", b""],
        "non_finite": [_raw(hdr(), [0.3, *good[1:3], math.nan, *good[4:]]), _raw(hdr(), [math.inf, *good[1:]])],
        "wrong_size": [_raw(hdr(), [0.3] * 16), _raw(hdr(), [0.3] * 18)],
        "out_of_limits": [_raw(hdr(), [5.0, *good[1:]])],
        "unknown_version": [_raw(hdr(version=99), [0.3, *good[1:]])],
        "unknown_field": [_raw(hdr(), [0.3, *good[1:]], boost=1)],
        "wrong_robot": [_raw(hdr(robot="B" if robot == "A" else "A"), [0.3, *good[1:]])],
        "stale": [_raw(hdr(stamp_ns=time.time_ns() - 5 * 10**9), [0.3, *good[1:]])],
    }


def test_bad_commands_are_rejected_counted_and_never_move_the_robot(client: RobotClient) -> None:
    wait_at_rest(client, "A")
    before_pos = np.array(client.rx.latest_state("A").position)  # type: ignore[union-attr]
    before_counts = {reason: client.rejected(reason) for reason in bad_commands("A")}
    pub = client.commands["A"]
    sent: dict[str, int] = {}
    for _ in range(10):  # 0.5 s of bad commands at 50 Hz per kind
        for reason, payloads in bad_commands("A").items():
            for payload in payloads:
                pub.put_raw(payload)
                sent[reason] = sent.get(reason, 0) + 1
        time.sleep(1.0 / SEND_HZ)

    def counted() -> bool:
        return all(client.rejected(r) - before_counts[r] == n for r, n in sent.items())

    assert wait_until(counted, 3.0, interval_s=0.1), {r: client.rejected(r) - before_counts[r] for r in sent}
    state = client.rx.latest_state("A")
    assert state is not None and state.holding
    after_pos = np.array(state.position)
    assert np.abs(after_pos - before_pos).max() < 2e-3, "the robot moved on rejected commands"
    health = client.status().robots["A"]
    assert health.holding


def test_env_state_when_present_is_valid(client: RobotClient) -> None:
    if not client.rx.env:
        pytest.skip("this backend publishes no environment state (allowed for real robots)")
    env = client.rx.env[-1]
    assert env.header.robot == m.ENV_ID
    assert env.object_pose or env.cloth_vertices


def test_published_status_is_numbered_plus_one_per_message_while_queries_are_answered(client: RobotClient) -> None:
    """seq is per key (section 2): status replies must not take numbers from the 1 Hz stream."""
    published: list[int] = []
    sub = client.bus.subscribe(
        t.STATUS, lambda status, _key: published.append(status.header.seq), backend=client.backend.name
    )
    try:
        deadline = time.monotonic() + 3.5
        while time.monotonic() < deadline:
            assert client.status().header.seq == 0, "a query's reply carries seq 0"
            time.sleep(0.1)
    finally:
        client.bus.undeclare(sub)
    assert len(published) >= 3 and all(b == a + 1 for a, b in itertools.pairwise(published)), published
