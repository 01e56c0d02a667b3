"""Where a fanned-out step's stacks run. A stack is a simulator, a console recording into the
run's dataset and the step's policy nodes:
- on this machine, a Zenoh mesh of its own on loopback (`local_stack`);
- on a `sai-console host` reached through a Zenoh router (`hosted_stack`): the simulator and the
  policy nodes there, the console here, all in a Zenoh namespace of the stack's own.
A step's work sees only `Stack`: a bus session in the stack and a way to start policy nodes."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol, TypeVar

import msgspec

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusError
from server.protocol.bus_config import BusConfig
from server.protocol.checks import as_name

from .processes import START_TIMEOUT_S, ConsoleArgs, ProcessRig, SimArgs, connect_argv, policy_argv

# A start waits for the node's ready line on the host (START_TIMEOUT_S there), then replies.
HOST_START_TIMEOUT_S = START_TIMEOUT_S + 10.0
HOST_UPLOAD_TIMEOUT_S = 120.0
HOSTS_SEEN_TIMEOUT_S = 10.0
R = TypeVar("R", bound=msgspec.Struct)


class Stack(Protocol):
    name: str
    bus: Bus  # a session in the stack: operators, collectors and the eval runner use it

    def start_policies(self, nodes: list[PolicySpec]) -> None:
        """The policy nodes, started and on the bus when this returns."""
        ...


@dataclass(frozen=True)
class PolicySpec:
    """A policy node of a stack: it drives `robot` from the checkpoint, or from the scripted
    policy of a task when there is none."""

    robot: str
    name: str
    checkpoint: Path | None
    scripted: str


@dataclass
class LocalStack:
    name: str
    bus: Bus
    rig: ProcessRig
    endpoint: str
    lockstep: bool

    def start_policies(self, nodes: list[PolicySpec]) -> None:
        bus = connect_argv(self.endpoint)
        self.rig.spawn_all(
            [
                (
                    f"policy-{n.name}",
                    policy_argv(bus, n.robot, n.name, n.checkpoint, n.scripted, lockstep=self.lockstep),
                    "policy: ",
                )
                for n in nodes
            ]
        )


@contextmanager
def local_stack(name: str, sim: SimArgs, dataset: Path, logs: Path, say: Callable[[str], None]) -> Iterator[Stack]:
    rig = ProcessRig(logs)
    bus: Bus | None = None
    try:
        _, port = rig.spawn_on_port(f"{name}-sim", sim, "sim: task")
        endpoint = f"tcp/127.0.0.1:{port}"
        console = ConsoleArgs(connect_argv(endpoint), dataset, lockstep=sim.lockstep)
        _, console_port = rig.spawn_on_port(f"{name}-console", console, "console: open")
        say(f"{name}: console at http://127.0.0.1:{console_port} (logs in {rig.logs})")
        bus = Bus(BusConfig(connect=[endpoint]))
        yield LocalStack(name, bus, rig, endpoint, sim.lockstep)
    finally:
        if bus is not None:
            bus.close()
        rig.close()


class HostError(RuntimeError):
    """A host refused or did not answer; the message names the host and its reason."""


def _header() -> m.Header:
    return m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID)


class HostLink:
    """This experiment on the router: the session its requests go out on, and its liveliness
    token (a host stops the stacks of an experiment whose token is gone). Remembers which
    checkpoints each host has been sent."""

    def __init__(self, bus: BusConfig, owner: str) -> None:
        self.config = replace(bus, listen=[])
        self.owner = owner
        try:
            self.bus = Bus(self.config)
        except Exception as error:  # BusJoinError: a client finds no router at its endpoints
            raise HostError(f"cannot join the hosts' router via {self._where()}: {error}") from None
        self.bus.declare_alive(t.Role.EXPERIMENT, owner)
        self._sent: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    def wait_hosts(self, hosts: list[str], timeout_s: float = HOSTS_SEEN_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        missing = sorted(set(hosts))
        while missing and time.monotonic() < deadline:
            missing = [host for host in missing if not self.bus.alive(t.Role.HOST, host, timeout_s=1.0)]
            if missing:
                time.sleep(0.2)
        if missing:
            raise HostError(
                f"no `sai-console host` named {', '.join(missing)} on the bus via {self._where()} "
                f"within {timeout_s:.0f} s"
            )

    def _where(self) -> str:
        return ", ".join(self.config.connect) or "the Zenoh config file's endpoints"

    def ask(self, query: t.Query[R], request: R, host: str, timeout_s: float) -> None:
        try:
            reply = self.bus.request(query, request, m.Reply, timeout_s=timeout_s, host=host)
        except BusError as error:
            raise HostError(f"host {host}: {error}") from None
        if not reply.ok:
            raise HostError(f"host {host}: {reply.error}")

    def send_checkpoint(self, host: str, path: Path) -> str:
        """Uploads the checkpoint unless this host has it from this run; returns its sha256."""
        from policies.training import file_sha256  # the hash a policy node reports for its checkpoint

        sha = file_sha256(path)
        with self._lock:
            if (host, sha) in self._sent:
                return sha
        upload = m.CheckpointUpload(header=_header(), sha256=sha, filename=path.name, data=path.read_bytes())
        self.ask(t.HOST_UPLOAD, upload, host, HOST_UPLOAD_TIMEOUT_S)
        with self._lock:
            self._sent.add((host, sha))
        return sha

    def close(self) -> None:
        self.bus.close()


@dataclass
class HostedStack:
    name: str
    bus: Bus
    link: HostLink
    host: str
    namespace: str
    lockstep: bool

    def start_policies(self, nodes: list[PolicySpec]) -> None:
        for node in nodes:  # the host starts each and answers when it is on the bus
            checkpoint = node.checkpoint
            sha = self.link.send_checkpoint(self.host, checkpoint) if checkpoint is not None else ""
            request = m.HostStartPolicy(
                header=_header(),
                stack=self.namespace,
                owner=self.link.owner,
                robot=node.robot,
                name=node.name,
                checkpoint_sha256=sha,
                checkpoint_name=checkpoint.name if checkpoint is not None else "",
                scripted=node.scripted,
                lockstep=self.lockstep,
            )
            self.link.ask(t.HOST_START_POLICY, request, self.host, HOST_START_TIMEOUT_S)


def stack_namespace(owner: str, name: str) -> str:
    """The Zenoh namespace of one hosted stack: the experiment's, then the stack's name."""
    return f"{owner}/{as_name(name)}"


@contextmanager
def hosted_stack(
    name: str, host: str, link: HostLink, sim: SimArgs, dataset: Path, logs: Path, say: Callable[[str], None]
) -> Iterator[Stack]:
    namespace = stack_namespace(link.owner, name)
    rig = ProcessRig(logs)  # the stack's console, here
    bus: Bus | None = None
    start = m.HostStartSim(
        header=_header(),
        stack=namespace,
        owner=link.owner,
        task=sim.task,
        human_for=sim.human_for,
        cameras=sim.cameras,
        lockstep=sim.lockstep,
    )
    try:
        link.ask(t.HOST_START_SIM, start, host, HOST_START_TIMEOUT_S)
        in_stack = replace(link.config, namespace=namespace)
        console = ConsoleArgs(in_stack.cli_options(), dataset, lockstep=sim.lockstep)
        _, console_port = rig.spawn_on_port(f"{name}-console", console, "console: open")
        say(f"{name}: simulator on host {host}, console at http://127.0.0.1:{console_port} (logs in {rig.logs})")
        bus = Bus(in_stack)
        yield HostedStack(name, bus, link, host, namespace, sim.lockstep)
    finally:
        if bus is not None:
            bus.close()
        rig.close()
        with contextlib.suppress(HostError):  # the host also stops it once this experiment's token is gone
            link.ask(t.HOST_STOP, m.HostStop(header=_header(), stack=namespace), host, timeout_s=15.0)
