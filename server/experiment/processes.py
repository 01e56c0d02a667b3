"""The experiment's child processes: the simulator, the console and policy nodes, each a real
`sai-console` process on loopback with its output in a log file, so that an experiment runs
through exactly the code a person's session runs. Stopped (SIGTERM, then SIGKILL) on close."""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

START_TIMEOUT_S = 60.0
PORT_TRIES = 5
PR_SET_PDEATHSIG = 1  # linux/prctl.h


class ProcessError(RuntimeError):
    """A child process did not start; the message ends with its log's tail."""


def _parent_death_signal() -> Callable[[], None] | None:
    """A function for the child to run before exec: the kernel sends it SIGTERM when the
    experiment dies, even by SIGKILL, so no simulator or console is left running on its own.
    libc is loaded here, in the parent: the child only makes the call (Linux only)."""
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    return lambda: prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Child:
    name: str
    process: subprocess.Popen[bytes]
    log_path: Path

    def log(self, since: int = 0) -> str:
        """The log from byte `since` on (a log is appended to by every start of its name)."""
        if not self.log_path.exists():
            return ""
        with open(self.log_path, "rb") as stream:
            stream.seek(since)
            return stream.read().decode(errors="replace")

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10)


class ProcessRig:
    """Starts children with logs under `logs`; `close()` stops them, newest first."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.children: list[Child] = []
        logs.mkdir(parents=True, exist_ok=True)

    def spawn(self, name: str, argv: list[str], ready: str) -> Child:
        """`sai-console ARGV`; waits until its log shows `ready` (raises if it exits first)."""
        return self.spawn_all([(name, argv, ready)])[0]

    def spawn_all(self, specs: list[tuple[str, list[str], str]]) -> list[Child]:
        """Each (name, ARGV, ready) started at once, then waited for: the children import and
        connect in parallel (a policy node's torch import alone takes about a second). If one
        does not start, all of them are stopped and the error names it."""
        started = [self._start(name, argv) for name, argv, _ in specs]
        deadline = time.monotonic() + START_TIMEOUT_S
        try:
            for (child, offset), (name, _, ready) in zip(started, specs, strict=True):
                while ready not in child.log(offset):
                    if child.process.poll() is not None or time.monotonic() > deadline:
                        tail = child.log(offset)[-2000:]
                        raise ProcessError(f"{name} did not start (see {child.log_path}):\n{tail}")
                    time.sleep(0.05)
        except ProcessError:
            for child, _ in started:
                self.stop(child)
            raise
        return [child for child, _ in started]

    def _start(self, name: str, argv: list[str]) -> tuple[Child, int]:
        """The child and the offset its log starts at."""
        log_path = self.logs / f"{name}.log"
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        with open(log_path, "ab") as log:
            log.write(f"\n$ sai-console {' '.join(argv)}\n".encode())
            log.flush()
            offset = log.tell()
            process = subprocess.Popen(
                [sys.executable, "-m", "server.cli", *argv],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                preexec_fn=_parent_death_signal(),
            )
        child = Child(name, process, log_path)
        self.children.append(child)
        return child, offset

    def spawn_on_port(self, name: str, argv_for: Callable[[int], list[str]], ready: str) -> tuple[Child, int]:
        """Spawn with a free port; another process may take the port between the pick and the
        bind, so a child that lost it is started again on another."""
        for attempt in range(PORT_TRIES):
            port = free_port()
            try:
                return self.spawn(name, argv_for(port), ready), port
            except ProcessError as error:
                if "in use" not in str(error).lower() or attempt == PORT_TRIES - 1:
                    raise
        raise AssertionError("unreachable")

    def stop(self, child: Child) -> None:
        child.stop()
        if child in self.children:
            self.children.remove(child)

    def close(self) -> None:
        for child in reversed(list(self.children)):
            self.stop(child)


def connect_argv(endpoint: str) -> list[str]:
    """The `--bus.*` options of a node joining a stack here through its simulator's endpoint."""
    return ["--bus.connect", endpoint]


@dataclass
class SimArgs:
    task: str
    human_for: str = ""  # "": both robots; "A"/"B": the compliant partner replaces that robot
    cameras: bool = False
    lockstep: bool = False

    def __call__(self, port: int) -> list[str]:
        """On this machine: listening on a loopback port, the stack's endpoint."""
        return self.argv(["--bus.listen", f"tcp/127.0.0.1:{port}"])

    def argv(self, bus: list[str]) -> list[str]:
        argv = ["sim", "--task", self.task, *bus, "--no-status-line"]
        if self.human_for:
            argv += ["--partner", "human", "--human-for", self.human_for]
        if not self.cameras:
            argv.append("--cameras.no-enabled")
        return argv + (["--lockstep"] if self.lockstep else [])


@dataclass
class ConsoleArgs:
    bus: list[str]  # `--bus.*` options: how the console joins its stack
    dataset: Path
    lockstep: bool = False

    def __call__(self, port: int) -> list[str]:
        argv = ["serve", *self.bus, "--port", str(port), "--dataset", str(self.dataset)]
        return argv + (["--lockstep"] if self.lockstep else [])


def policy_argv(
    bus: list[str],
    robot: str,
    name: str,
    checkpoint: Path | None = None,
    scripted: str = "",
    lockstep: bool = False,
) -> list[str]:
    source = ["--checkpoint", str(checkpoint)] if checkpoint is not None else ["--scripted", scripted]
    # One torch thread: a stack's two nodes, its simulator and its console share the cores, and on
    # 2 cores torch's default (one thread per core in each node) made a tiny eval 20% slower.
    argv = ["policy", "--robot", robot, "--name", name, *source, "--threads", "1", *bus]
    return argv + (["--lockstep"] if lockstep else [])
