"""Every refusal the operator API documents (docs/protocol.md section 9) comes back as its code,
in time, from a console whose Python never runs its cyclic garbage collector: a reply must not
wait for a collection (a Zenoh query is finished only when the query object is dropped)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import pytest

from harness.processes import (
    OperatorClient,
    client_bus,
    console_process,
    sim_process,
    spawn_cli,
    stop_process,
    wait_until,
)
from server.protocol import messages as m
from server.protocol import topics as t

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

REPLY_WITHIN_S = 0.1
TOKEN = "sesame"


def refused(client: OperatorClient, action: str, code: str, **request: object) -> m.OperatorReply:
    start = time.monotonic()
    reply = client.call(action, **request)  # type: ignore[arg-type]
    elapsed = time.monotonic() - start
    assert not reply.ok and reply.error.split(":", 1)[0] == code, f"{action}: {reply.error!r}, expected {code}"
    assert elapsed < REPLY_WITHIN_S, f"{action} -> {code} took {elapsed * 1000:.0f} ms"
    return reply


@contextlib.contextmanager
def policy_node_process(endpoint: str, robot: str, name: str, tmp: str) -> Iterator[None]:
    log = f"{tmp}/policy-{name}.log"
    argv = ["policy", "--robot", robot, "--scripted", "painting", "--name", name, "--bus.connect", endpoint]
    process = spawn_cli(argv, log)
    try:
        yield
    finally:
        stop_process(process)


@pytest.mark.slow
def test_every_documented_refusal_arrives_at_once_with_the_garbage_collector_off(tmp_path) -> None:
    tmp = str(tmp_path)
    # Stage-1 simulator: robot B is the compliant partner, so B is offline for the console.
    with (
        sim_process("--cameras.no-enabled", "--partner", "human", tmp_path=tmp) as backend,
        console_process(backend, "--token", TOKEN, tmp_path=tmp, gc_disabled=True) as console,
        console_process(backend, "--name", "ghost", "--backend", "ghost", tmp_path=tmp, gc_disabled=True),
        console_process(backend, "--name", "plain", "--no-record", tmp_path=tmp, gc_disabled=True),
        policy_node_process(backend.endpoint, "B", "pi-B", tmp),
    ):
        bus = client_bus(backend.endpoint)
        try:
            alice = OperatorClient(bus, "alice")
            bob = OperatorClient(bus, "bob")
            guesser = OperatorClient(bus, "guesser")
            alice.wait_console(robots=("A",))
            assert wait_until(lambda: bus.alive(t.Role.POLICY, "pi-B"), 30.0, 0.1), "policy node pi-B never came"
            stranger = OperatorClient(bus, "stranger", declare_alive=False)
            ghost = OperatorClient(bus, "alice-ghost", console="ghost")
            plain = OperatorClient(bus, "alice-plain", console="plain")

            refused(stranger, "take_control", "no_liveliness", robot="A", operator="S", token=TOKEN)
            refused(stranger, "set_stage", "unknown_client", stage="stage1")
            refused(alice, "take_control", "no_operator", robot="A", token=TOKEN)
            refused(alice, "take_control", "unknown_robot", robot="C", operator="Alice", token=TOKEN)
            refused(alice, "take_control", "robot_offline", robot="B", operator="Alice", token=TOKEN)
            refused(alice, "take_control", "bad_token", robot="A", operator="Alice", token="guess")
            refused(alice, "episode_start", "no_stage")
            refused(alice, "set_stage", "invalid", stage="stage9")
            refused(alice, "release", "not_holder")
            refused(alice, "resume", "not_paused", robot="A")
            refused(alice, "stop_policy", "no_policy", robot="A")
            refused(alice, "run_policy", "policy_unreachable", robot="A", source="nobody", token=TOKEN)
            refused(alice, "run_policy", "wrong_robot", robot="A", source="pi-B", token=TOKEN)
            fast = m.DeploymentVariation(speed=3.0)
            refused(alice, "run_policy", "out_of_bounds", robot="A", source="pi-B", token=TOKEN, variation=fast)
            assert alice.call("set_stage", stage="stage2").ok
            refused(alice, "episode_start", "needs_policy")
            refused(alice, "take_control", "not_teleoperated", robot="A", operator="Alice", token=TOKEN)
            assert alice.call("set_stage", stage="stage1").ok
            assert alice.call("take_control", robot="A", operator="Alice", token=TOKEN).ok
            refused(bob, "take_control", "held", robot="A", operator="Bob", token=TOKEN)
            refused(alice, "select_source", "unknown_source", source="nowhere")
            refused(alice, "episode_stop", "recording_failed", outcome="success")
            refused(alice, "episode_stop", "invalid", outcome="interrupted")
            assert alice.wait_console(robots=("A",)).status.task == "painting"  # the scene has arrived
            assert alice.call("episode_start").ok
            refused(alice, "episode_start", "recording_failed")
            refused(alice, "set_stage", "recording", stage="stage3")
            assert alice.call("episode_stop", outcome="aborted").ok
            assert alice.call("estop").ok
            refused(alice, "take_control", "estopped", robot="A", operator="Alice", token=TOKEN)
            refused(alice, "reset_estop", "bad_token", operator="Alice")
            for guess in range(5):  # a client guessing the token is slowed down, the others are not
                refused(guesser, "reset_estop", "bad_token", token=f"guess-{guess}", operator="G")
            limited = refused(guesser, "reset_estop", "rate_limited", token=TOKEN, operator="G")
            assert (limited.status.bad_tokens, limited.status.rate_limited) == (7, 1), "counted in the status"
            assert alice.call("reset_estop", token=TOKEN, operator="Alice").ok
            assert ghost.wait_console(robots=("A",), scene=False).status.task == ""  # its backend has no scene
            assert ghost.call("set_stage", stage="stage1").ok
            refused(ghost, "episode_start", "no_scene")
            plain.wait_console(robots=("A",))
            assert plain.call("set_stage", stage="stage1").ok
            refused(plain, "episode_start", "recording_off")
        finally:
            bus.close()
    assert "Traceback" not in console.log()
