"""Several machines on one box: each node in its own Linux network namespace, linked to the root
namespace by an impaired point-to-point link (harness/impaired_link.py: delay, jitter, loss in
user space), with a `sai-console router` in the root namespace that every node reaches over its
link. Needs root, `ip` and /dev/net/tun; `unavailable()` says why not where they are missing.

Addresses: link i joins 10.77.S.(4i+1) (the root side, where the router listens) and
10.77.S.(4i+2) (the namespace), S taken from the process id so that two runs do not collide.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from server.experiment.processes import free_port
from server.protocol import topics as t
from server.protocol.bus_config import BusConfig

from .impaired_link import Impairment
from .processes import BackendProcess, OperatorClient, RobotClient, read_log, spawn_cli, stop_process, wait_until

START_S = 10.0
POLICY_NODE = "pi-B"


@dataclass(frozen=True)
class Namespace:
    name: str  # the netns name
    address: str  # this namespace's end of its link
    gateway: str  # the root namespace's end: where the router listens for it


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")


def unavailable() -> str:
    """Why namespaces cannot be made here ("" when they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if not os.path.exists("/dev/net/tun"):
        return "no /dev/net/tun for the impaired links"
    probe = f"sai-probe-{os.getpid()}"
    try:
        _ip("netns", "add", probe)
        _ip("netns", "del", probe)
    except RuntimeError as error:
        return f"cannot make a network namespace: {error}"
    return ""


@contextlib.contextmanager
def namespaces(names: list[str], impairment: Impairment, log_dir: str) -> Iterator[dict[str, Namespace]]:
    """One namespace per name, each with its impaired link to the root namespace; all removed on exit."""
    _remove_orphans()
    subnet = os.getpid() % 250
    made: list[str] = []
    forwarders: list[subprocess.Popen[bytes]] = []
    try:
        spaces = {}
        for i, name in enumerate(names):
            ns = f"sai{os.getpid()}-{name}"
            root_end, ns_end = f"sr{os.getpid() % 100000}x{i}", f"sn{os.getpid() % 100000}x{i}"
            gateway, address = f"10.77.{subnet}.{4 * i + 1}", f"10.77.{subnet}.{4 * i + 2}"
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            log_path = os.path.join(log_dir, f"link-{name}.log")
            forwarders.append(_start_forwarder(root_end, ns_end, impairment, seed=i, log_path=log_path))
            _ip("link", "set", ns_end, "netns", ns)
            _ip("-n", ns, "addr", "add", address, "peer", gateway, "dev", ns_end)
            _ip("-n", ns, "link", "set", ns_end, "up")
            _ip("addr", "add", gateway, "peer", address, "dev", root_end)
            _ip("link", "set", root_end, "up")
            spaces[name] = Namespace(ns, address, gateway)
        yield spaces
    finally:
        for forwarder in forwarders:
            stop_process(forwarder)
        for ns in made:
            with contextlib.suppress(RuntimeError):
                _ip("netns", "del", ns)


def _remove_orphans() -> None:
    """Namespaces a killed run left behind (named after a process that is gone)."""
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    for name in listed:
        match = re.fullmatch(r"sai(\d+)-\w+", name)
        if match and not os.path.exists(f"/proc/{match.group(1)}"):
            with contextlib.suppress(RuntimeError):
                _ip("netns", "del", name)


def _start_forwarder(
    end_a: str, end_b: str, impairment: Impairment, seed: int, log_path: str
) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "harness.impaired_link", end_a, end_b, "--seed", str(seed)]
    argv += ["--delay-ms", str(impairment.delay_ms), "--jitter-ms", str(impairment.jitter_ms)]
    argv += ["--loss", str(impairment.loss)]
    with open(log_path, "wb") as log:
        process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
    ready = wait_until(lambda: "ready" in read_log(log_path) or process.poll() is not None, START_S, 0.01)
    if not ready or process.poll() is not None:
        stop_process(process)
        raise RuntimeError(f"the impaired link {end_a}<->{end_b} did not start:\n{read_log(log_path)}")
    return process


def spawn_cli_in(ns: Namespace, argv: list[str], log_path: str) -> subprocess.Popen[bytes]:
    """`sai-console ARGV` inside a namespace, stdout and stderr into log_path."""
    command = ["ip", "netns", "exec", ns.name, sys.executable, "-m", "server.cli", *argv]
    with open(log_path, "wb") as log:
        return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)


@dataclass
class NamespacedStack:
    spaces: dict[str, Namespace]
    router: str  # the router's loopback endpoint, for clients in the root namespace
    dataset: Path  # the console's
    sim: subprocess.Popen[bytes]  # `ip netns exec` of the simulator: it runs as this process
    console: subprocess.Popen[bytes]

    def client(self) -> RobotClient:
        """A robot client in the root namespace, on the router in client mode."""
        backend = BackendProcess(self.router, "sim", None, "")
        return RobotClient(backend, config=BusConfig(connect=[self.router], mode="client"))

    def operator_on(self, robots: RobotClient, name: str) -> OperatorClient:
        """An operator client on `robots`' session once both robots are ready in the console and
        the policy node is on the bus."""
        robots.wait_ready()
        operator = OperatorClient(robots.bus, name)
        operator.wait_console(robots=("A", "B"))
        assert wait_until(lambda: robots.bus.alive(t.Role.POLICY, POLICY_NODE), 30.0, 0.1), "the policy node joined"
        return operator


def client_of(endpoint: str) -> list[str]:
    """A node in client mode: it talks only through the router at `endpoint`."""
    return ["--bus.mode", "client", "--bus.connect", endpoint, "--bus.listen"]


@contextlib.contextmanager
def namespaced_stack(impairment: Impairment, tmp_path: Path) -> Iterator[NamespacedStack]:
    """The simulator, a recording console and a scripted policy node for robot B (POLICY_NODE,
    to deploy), each in its own namespace, all in client mode on a router in the root namespace."""
    with namespaces(["sim", "console", "policy"], impairment, str(tmp_path)) as spaces:
        port = free_port()
        listen = [f"tcp/127.0.0.1:{port}", *(f"tcp/{ns.gateway}:{port}" for ns in spaces.values())]
        router_log = str(tmp_path / "router.log")
        router = spawn_cli(["router", "--bus.listen", *listen], router_log)
        sim_log, console_log = str(tmp_path / "sim.log"), str(tmp_path / "console.log")
        sim = console = policy = None
        try:
            assert wait_until(lambda: "listening on" in read_log(router_log), 30.0, 0.05), read_log(router_log)
            via = {name: f"tcp/{ns.gateway}:{port}" for name, ns in spaces.items()}
            sim_argv = ["sim", "--name", "sim", "--cameras.no-enabled", "--no-status-line"]
            sim = spawn_cli_in(spaces["sim"], [*sim_argv, *client_of(via["sim"])], sim_log)
            policy_argv = ["policy", "--robot", "B", "--scripted", "painting", "--name", POLICY_NODE]
            policy = spawn_cli_in(
                spaces["policy"], [*policy_argv, *client_of(via["policy"])], str(tmp_path / "policy.log")
            )
            dataset = tmp_path / "dataset"
            console_argv = ["serve", "--backend", "sim", "--dataset", str(dataset), "--port", str(free_port())]
            console = spawn_cli_in(spaces["console"], [*console_argv, *client_of(via["console"])], console_log)
            assert wait_until(lambda: "console: open" in read_log(console_log), 60.0, 0.1), read_log(console_log)
            yield NamespacedStack(spaces, f"tcp/127.0.0.1:{port}", dataset, sim, console)
        finally:
            for process in (policy, console, sim, router):
                if process is not None:
                    stop_process(process)
