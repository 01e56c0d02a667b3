"""A secured bus: the simulator listening on mutual TLS with user/password authentication, as a
user starts it (`sai-console sim --bus.tls-* --bus.user --bus.password-file --bus.users-file`).
A node with the deployment's certificate and a password reads state and camera frames and moves
a robot; a node without TLS, with a certificate from another CA, without a password or with a
wrong one reads nothing and moves nothing, and says why it has no link."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import tyro

from harness.certs import NodeIdentity, make_ca, make_node, write_users
from harness.processes import RobotClient, sim_process, wait_until
from server.experiment.processes import free_port
from server.protocol.bus import JOIN_CHECK_S, Bus, BusConfig
from server.protocol.bus_security import BusJoinError, BusSecurity, why_no_link


@dataclass(frozen=True)
class Deployment:
    root_ca: Path
    sim: NodeIdentity
    script: NodeIdentity
    foreign: NodeIdentity  # signed by a CA the deployment does not trust
    foreign_ca: Path
    users: Path
    passwords: dict[str, Path]
    wrong_password: Path

    def config(
        self,
        endpoint: str,
        identity: NodeIdentity | None,
        user: str = "",
        password: Path | None = None,
        root: Path | None = None,
    ) -> BusConfig:
        config = BusConfig(connect=[endpoint], user=user, password_file=password, users_file=self.users)
        if identity is not None:
            config.tls_root_ca = root or self.root_ca
            config.tls_certificate, config.tls_private_key = identity.certificate, identity.private_key
        return config


@pytest.fixture
def deployment(tmp_path: Path) -> Deployment:
    ca = make_ca(tmp_path, "lab-ca")
    foreign_ca = make_ca(tmp_path, "other-ca")
    users, passwords = write_users(tmp_path, {"sim": "sim-secret", "script": "script-secret"})
    wrong = tmp_path / "wrong.password"
    wrong.write_text("guessed\n")
    return Deployment(
        root_ca=ca[0],
        sim=make_node(tmp_path, ca, "sim"),
        script=make_node(tmp_path, ca, "script"),
        foreign=make_node(tmp_path, foreign_ca, "intruder"),
        foreign_ca=foreign_ca[0],
        users=users,
        passwords=passwords,
        wrong_password=wrong,
    )


def test_a_half_given_security_setup_is_refused_before_zenoh_sees_it(deployment: Deployment) -> None:
    with pytest.raises(ValueError, match="TLS needs all three"):
        BusSecurity(tls_root_ca=deployment.root_ca).check()
    with pytest.raises(ValueError, match=r"needs both --bus\.user and --bus\.password-file"):
        BusSecurity(user="script").check()
    with pytest.raises(ValueError, match="no such file"):
        BusSecurity(user="script", password_file=Path("/nonexistent/pw")).check()
    assert why_no_link(f"tcp/127.0.0.1:{free_port()}", BusSecurity()).startswith("nothing answers")
    with pytest.raises(BusJoinError, match=r"cannot join the bus .*: nothing answers at 127\.0\.0\.1"):
        Bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{free_port()}"]))  # a client with no router


@pytest.mark.realtime
def test_only_nodes_with_the_deployments_certificate_and_password_reach_the_robots(
    deployment: Deployment, tmp_path: Path
) -> None:
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    sim_args = [
        *deployment.sim.bus_options(deployment.root_ca),
        "--bus.user", "sim", "--bus.password-file", str(deployment.passwords["sim"]),
        "--bus.users-file", str(deployment.users),
    ]  # fmt: skip
    with sim_process(*sim_args, endpoint=endpoint, tmp_path=str(tmp_path)) as backend:
        trusted = RobotClient(
            backend, config=deployment.config(endpoint, deployment.script, "script", deployment.passwords["script"])
        )
        intruders = {
            "plain TCP": RobotClient(backend, config=BusConfig(connect=[f"tcp/127.0.0.1:{port}"])),
            "another CA's certificate": RobotClient(
                backend,
                config=deployment.config(endpoint, deployment.foreign, "script", deployment.passwords["script"]),
            ),
            "no password": RobotClient(backend, config=deployment.config(endpoint, deployment.script)),
            "a wrong password": RobotClient(
                backend, config=deployment.config(endpoint, deployment.script, "script", deployment.wrong_password)
            ),
            "trusting another CA": RobotClient(
                backend,
                config=deployment.config(
                    endpoint, deployment.script, "script", deployment.passwords["script"], root=deployment.foreign_ca
                ),
            ),
        }
        try:
            trusted.wait_ready()
            start = np.array(trusted.rx.latest_state("A").position)  # type: ignore[union-attr]
            drive = np.zeros(17)
            drive[0] = 0.3
            deadline = time.monotonic() + max(JOIN_CHECK_S + 0.5, 1.5)
            while time.monotonic() < deadline:  # every intruder drives A forward at 50 Hz
                for intruder in intruders.values():
                    intruder.command("A", drive)
                time.sleep(0.02)
            held = np.array(trusted.rx.latest_state("A").position)  # type: ignore[union-attr]
            assert np.abs(held[:3] - start[:3]).max() < 1e-3, "no intruder's command moved robot A"
            assert not any(e.action[0] for e in trusted.rx.executed["A"]), "none was executed"
            assert trusted.rx.frames, "the trusted node sees the cameras"
            for name, intruder in intruders.items():
                assert not intruder.rx.states and not intruder.rx.frames, f"{name}: read no state and no camera"
            problems = {name: " ".join(intruder.bus.join_problems) for name, intruder in intruders.items()}
            assert "refused this node's certificate" in problems["another CA's certificate"], problems
            assert "user and password" in problems["no password"], problems
            assert "user and password" in problems["a wrong password"], problems
            assert "not one this node trusts" in problems["trusting another CA"], problems
            assert "gave no Zenoh session" in problems["plain TCP"], problems
            # The trusted node does move it: the refusals above are the security's, not a dead link.
            for _ in range(25):
                trusted.command("A", drive)
                time.sleep(0.02)
            assert wait_until(
                lambda: trusted.rx.latest_state("A").position[0] - held[0] > 0.05,  # type: ignore[union-attr]
                2.0,
            ), "the trusted node drove A forward"
        finally:
            for client in (trusted, *intruders.values()):
                client.close()


@dataclass
class _Command:
    bus: BusConfig


def test_a_child_process_gets_every_bus_setting_of_its_parent(deployment: Deployment) -> None:
    """An experiment starts its stacks with `cli_options()`: a setting it forgot (the TLS files,
    the user) would start a child that cannot join the parent's secured bus."""
    parent = deployment.config("tls/localhost:7447", deployment.script, "script", deployment.passwords["script"])
    parent.listen, parent.namespace, parent.lease_ms, parent.shared_memory, parent.gossip = (
        ["tls/localhost:7448"], "rig-2", 900, False, False
    )  # fmt: skip
    child = tyro.cli(_Command, args=parent.cli_options()).bus
    assert child == parent
