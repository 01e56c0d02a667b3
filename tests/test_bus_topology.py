"""Liveliness of a frozen or killed backend, and a multi-machine layout through a router."""

from __future__ import annotations

import os
import signal
import time

import pytest

from harness.processes import BackendProcess, RobotClient, free_port, sim_process, spawn_cli, stop_process, wait_until
from server.protocol import topics as t
from server.protocol.bus import Bus, BusConfig

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime


def test_a_frozen_backend_is_noticed_in_under_one_second(tmp_path) -> None:
    with sim_process("--cameras.no-enabled", tmp_path=str(tmp_path)) as backend:
        client = RobotClient(backend)
        try:
            client.wait_ready()
            key = t.liveliness_key(t.Role.ROBOT, "A")
            assert backend.process is not None
            os.kill(backend.process.pid, signal.SIGSTOP)
            frozen_at = time.monotonic()
            assert wait_until(lambda: client.alive.get(key) is False, 3.0, interval_s=0.002)
            noticed_s = time.monotonic() - frozen_at
            print(f"frozen backend noticed after {noticed_s * 1e3:.0f} ms")
            backend.process.kill()  # before closing the client: a frozen peer stalls close
            assert noticed_s < 1.0
        finally:
            client.close()


def test_a_killed_backend_is_noticed_at_once(tmp_path) -> None:
    with sim_process("--cameras.no-enabled", tmp_path=str(tmp_path)) as backend:
        client = RobotClient(backend)
        try:
            client.wait_ready()
            assert backend.process is not None
            backend.process.kill()
            killed_at = time.monotonic()
            key = t.liveliness_key(t.Role.BACKEND, backend.name)
            assert wait_until(lambda: client.alive.get(key) is False, 2.0, interval_s=0.002)
            assert time.monotonic() - killed_at < 0.5
        finally:
            client.close()


def test_nodes_meet_through_a_router(tmp_path) -> None:
    port = free_port()
    router_endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn_cli(["router", "--bus.listen", router_endpoint], str(tmp_path / "router.log"))
    try:
        assert wait_until(lambda: b"listening" in (tmp_path / "router.log").read_bytes(), 30.0, 0.05)
        # Neither node listens: both connect to the router as clients, as on separate machines.
        args = ("--cameras.no-enabled", "--bus.mode", "client", "--bus.connect", router_endpoint)
        with sim_process(*args, endpoint="", tmp_path=str(tmp_path)) as sim:
            via_router = BackendProcess(router_endpoint, sim.name, None, sim.log_path)
            client = RobotClient(via_router, mode="client")
            try:
                client.wait_ready(timeout_s=30.0)
                assert client.status().pacing == "realtime"
                action = client.hold_pose_action("A")
                client.command("A", action)
                assert wait_until(lambda: client.status().robots["A"].commands_accepted >= 1, 5.0, 0.05)
            finally:
                client.close()
    finally:
        stop_process(router)


def test_bus_config_defaults_are_loopback_peer_without_scouting() -> None:
    config = BusConfig(listen=["tcp/127.0.0.1:0"])
    zconfig = config.to_zenoh()
    assert '"peer"' in zconfig.get_json("mode")
    assert zconfig.get_json("scouting/multicast/enabled") == "false"
    with Bus(config) as bus:
        assert not bus.session.is_closed()


def test_a_user_zenoh_config_file_is_accepted(tmp_path) -> None:
    port = free_port()
    path = tmp_path / "zenoh.json5"
    endpoint = f"tcp/127.0.0.1:{port}"
    path.write_text(
        f'{{ mode: "peer", listen: {{ endpoints: ["{endpoint}"] }}, scouting: {{ multicast: {{ enabled: false }} }} }}'
    )
    config = BusConfig(config_file=path)
    assert f"127.0.0.1:{port}" in config.to_zenoh().get_json("listen/endpoints")
    with Bus(config) as listener, Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"])) as talker:
        token = talker.declare_alive(t.Role.TELEOP, "probe")
        assert wait_until(lambda: listener.alive(t.Role.TELEOP, "probe", timeout_s=0.2), 5.0)
        del token
