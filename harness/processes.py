"""Real backends as processes on free loopback ports, and bus clients that record what they
hear, for the tests and the benchmarks. Nothing here is imported by production code."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from policies.history import HistoryBuffer
from policies.interface import Policy
from server.experiment.processes import free_port
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusConfig, TypedPublisher
from server.protocol.layout import ACTION_DIM
from server.protocol.operator_client import START_TIMEOUT_S, OperatorClient
from server.sim.world import SimWorld

# Set by tests/conftest.py for each test: True when it is marked `realtime`; None outside pytest
# (the benchmarks), where nothing is checked.
realtime_lane: bool | None = None


def require_realtime_lane(what: str) -> None:
    if realtime_lane is False:
        raise AssertionError(f"this test starts {what}: mark it @pytest.mark.realtime (./test.sh runs those alone)")


@dataclass
class BackendProcess:
    endpoint: str
    name: str
    process: subprocess.Popen[bytes] | None
    log_path: str

    def log(self) -> str:
        return read_log(self.log_path)


@contextlib.contextmanager
def sim_process(
    *args: str,
    name: str = "sim",
    tmp_path: str = "/tmp",
    endpoint: str | None = None,
    gl: str | None = None,
    extra_env: Mapping[str, str] | None = None,
) -> Iterator[BackendProcess]:
    """`sai-console sim ARGS` listening on `endpoint` (default: a free loopback port);
    terminated (SIGTERM, then SIGKILL) on exit. With endpoint="" it listens nowhere. `gl`: the
    MUJOCO_GL it sees (default egl; "" leaves it unset, as a user's shell does)."""
    if "--lockstep" not in args:
        require_realtime_lane("a real-time simulator")
    env = dict(os.environ, MUJOCO_GL=gl or os.environ.get("MUJOCO_GL", "egl"), **(extra_env or {}))
    if gl == "":
        env.pop("MUJOCO_GL")
    chosen = endpoint

    def start(port: int) -> tuple[subprocess.Popen[bytes], str]:
        nonlocal chosen
        chosen = f"tcp/127.0.0.1:{port}" if endpoint is None else endpoint
        listen = ["--bus.listen", chosen] if chosen else ["--bus.listen"]
        log_path = os.path.join(tmp_path, f"sim-{port}.log")
        return spawn_cli(["sim", "--name", name, *listen, "--no-status-line", *args], log_path, env), log_path

    process, log_path = start_on_free_port(start, "sim: task", retry=endpoint is None)
    backend = BackendProcess(chosen or "", name, process, log_path)
    try:
        yield backend
    finally:
        stop_process(process)


PORT_TRIES = 5


def start_on_free_port(
    start: Callable[[int], tuple[subprocess.Popen[bytes], str]], ready: str, retry: bool = True
) -> tuple[subprocess.Popen[bytes], str]:
    """Start a process on a port free_port() picked. Another process may take that port between
    the pick and the bind (a race every free-port helper has): then pick again."""
    tries = PORT_TRIES if retry else 1
    for attempt in range(tries):
        process, log_path = start(free_port())

        def settled(process: subprocess.Popen[bytes] = process, log_path: str = log_path) -> bool:
            return ready in read_log(log_path) or process.poll() is not None

        wait_until(settled, START_TIMEOUT_S, 0.05)
        lost_the_port = process.poll() is not None and "in use" in read_log(log_path).lower()
        if not lost_the_port or attempt == tries - 1:
            return process, log_path
    raise AssertionError("unreachable")


# Runs `sai-console` with Python's cyclic garbage collector off: whatever must happen in time
# (a query's reply reaching its caller) must not wait for a collection.
GC_DISABLED = "import gc, sys; gc.disable(); from server.cli import main; main(sys.argv[1:])"


def spawn_cli(
    argv: list[str], log_path: str, env: dict[str, str] | None = None, gc_disabled: bool = False
) -> subprocess.Popen[bytes]:
    """`sai-console ARGV` as a child process, stdout and stderr into log_path."""
    entry = ["-c", GC_DISABLED] if gc_disabled else ["-m", "server.cli"]
    with open(log_path, "wb") as log:
        return subprocess.Popen([sys.executable, *entry, *argv], stdout=log, stderr=subprocess.STDOUT, env=env)


def recorded_events(episode: str | os.PathLike[str]) -> list[dict]:
    """The events an episode file holds, as the JSON the recorder wrote, in file order."""
    from mcap.reader import make_reader

    from datastore import channels as ch

    with open(episode, "rb") as stream:
        messages = make_reader(stream).iter_messages(topics=[ch.EVENTS.key()])
        return [json.loads(message.data) for _, _channel, message in messages]


def read_log(log_path: str) -> str:
    with open(log_path, errors="replace") as f:
        return f.read()


def stop_process(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGCONT)
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)


def client_bus(endpoint: str, mode: str = "peer") -> Bus:
    return Bus(BusConfig(connect=[endpoint], mode=mode))


def wait_until(predicate, timeout_s: float, interval_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


@dataclass
class Received:
    """Everything a client heard, per robot, in arrival order, with receipt times."""

    states: dict[str, list[tuple[float, m.RobotState]]] = field(default_factory=lambda: defaultdict(list))
    executed: dict[str, list[m.ExecutedCommand]] = field(default_factory=lambda: defaultdict(list))
    torques: dict[str, list[m.ArmTorques]] = field(default_factory=lambda: defaultdict(list))
    env: list[m.EnvState] = field(default_factory=list)
    events: list[m.Event] = field(default_factory=list)
    frames: dict[str, list[m.CameraFrame]] = field(default_factory=lambda: defaultdict(list))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def latest_state(self, robot: str) -> m.RobotState | None:
        with self.lock:
            items = self.states.get(robot)
            return items[-1][1] if items else None


class RobotClient:
    """A test's view of a backend: subscriptions to everything, command publishers, queries."""

    def __init__(
        self,
        backend: BackendProcess,
        robots: tuple[str, ...] = ("A", "B"),
        mode: str = "peer",
        config: BusConfig | None = None,
    ) -> None:
        """`config`: how to join (a secured bus's credentials); default: connect to the backend."""
        self.backend = backend
        self.bus = Bus(config) if config is not None else client_bus(backend.endpoint, mode)
        self.robots = robots
        self.rx = Received()
        self.alive: dict[str, bool] = {}
        self.bus.watch_alive(t.liveliness_wildcard(), self._on_alive)
        for robot in robots:
            self.bus.subscribe(t.STATE, self._on_state, robot=robot)
            self.bus.subscribe(t.EXECUTED, self._on_executed, robot=robot)
            self.bus.subscribe(t.TORQUES, self._on_torques, robot=robot)
        self.bus.subscribe(t.ENV_STATE, self._on_env)
        self.bus.subscribe(t.EVENTS, self._on_event, key=t.EVENTS.wildcard())
        self.bus.subscribe(t.CAMERA, self._on_frame, key=t.CAMERA.wildcard())
        self.commands: dict[str, TypedPublisher[m.RobotCommand]] = {
            r: self.bus.publisher(t.COMMAND, robot=r) for r in robots
        }

    def close(self) -> None:
        self.bus.close()

    # ------------------------------------------------------------ callbacks
    def _on_alive(self, key: str, alive: bool) -> None:
        self.alive[key] = alive

    def _on_state(self, msg: m.RobotState, _key: str) -> None:
        with self.rx.lock:
            self.rx.states[msg.header.robot].append((time.monotonic(), msg))

    def _on_executed(self, msg: m.ExecutedCommand, _key: str) -> None:
        with self.rx.lock:
            self.rx.executed[msg.header.robot].append(msg)

    def _on_torques(self, msg: m.ArmTorques, _key: str) -> None:
        with self.rx.lock:
            self.rx.torques[msg.header.robot].append(msg)

    def _on_env(self, msg: m.EnvState, _key: str) -> None:
        with self.rx.lock:
            self.rx.env.append(msg)

    def _on_event(self, msg: m.Event, _key: str) -> None:
        with self.rx.lock:
            self.rx.events.append(msg)

    def _on_frame(self, msg: m.CameraFrame, key: str) -> None:
        with self.rx.lock:
            self.rx.frames[key].append(msg)

    # ------------------------------------------------------------ helpers
    def wait_ready(self, timeout_s: float = START_TIMEOUT_S, need_state: bool = True) -> None:
        """Wait on liveliness (and a first state per robot), never on fixed sleeps."""
        keys = [t.liveliness_key(t.Role.ROBOT, r) for r in self.robots]
        ok = wait_until(
            lambda: (
                all(self.alive.get(k) for k in keys)
                and (not need_state or all(self.rx.latest_state(r) for r in self.robots))
            ),
            timeout_s,
        )
        if not ok:
            log = self.backend.log() if self.backend.process else ""
            raise AssertionError(f"backend not ready within {timeout_s} s; alive={self.alive}\n{log[-3000:]}")

    def command(self, robot: str, action: np.ndarray | list[float], stamp_ns: int | None = None) -> int:
        pub = self.commands[robot]
        seq = pub.seq.next()
        pub.put(
            m.RobotCommand(
                header=m.Header(stamp_ns=stamp_ns if stamp_ns is not None else time.time_ns(), seq=seq, robot=robot),
                action=list(map(float, action)),
            )
        )
        return seq

    def hold_pose_action(self, robot: str) -> np.ndarray:
        """A command that keeps the robot where it is (base still, arms at measured pose)."""
        state = self.rx.latest_state(robot)
        assert state is not None
        action = np.array(state.position, dtype=float)
        action[0:3] = 0.0
        return action

    def status(self) -> m.BackendStatus:
        request = m.StatusRequest(header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID))
        return self.bus.request(t.STATUS_QUERY, request, m.BackendStatus, backend=self.backend.name)

    def reset(self, seed: int, perturbation: float = 1.0) -> m.Reply:
        request = m.ResetRequest(
            header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID), seed=seed, perturbation=perturbation
        )
        return self.bus.request(t.RESET, request, m.Reply, timeout_s=10.0, backend=self.backend.name)

    def description(self) -> m.DescriptionReply:
        request = m.DescriptionRequest(header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID))
        return self.bus.request(t.DESCRIPTION, request, m.DescriptionReply, timeout_s=10.0, backend=self.backend.name)

    def rejected(self, reason: str, robot: str = "A") -> int:
        key = t.COMMAND.key(robot=robot)
        return self.status().rejected.get(key, {}).get(reason, 0)


class LockstepDriver:
    """Drives a --lockstep backend tick by tick: command each robot, then step."""

    def __init__(self, client: RobotClient) -> None:
        self.client = client
        self._seq = 0
        client.wait_ready(need_state=False)
        self.step()  # a lockstep backend publishes state only when it steps

    def step(
        self,
        actions: dict[str, np.ndarray] | None = None,
        ticks: int = 1,
        bunched: dict[str, list[np.ndarray]] | None = None,
    ) -> m.Reply:
        """One command per robot in `actions` (or several, in order, in `bunched`: commands that
        arrived within one tick), then `ticks` ticks once the last of them has arrived."""
        after: dict[str, int] = {}
        commands = {robot: [action] for robot, action in (actions or {}).items()} | (bunched or {})
        for robot, sequence in commands.items():
            sim_ns = self.sim_time_ns()
            for action in sequence:
                after[robot] = self.client.command(robot, action, stamp_ns=sim_ns)
        request = m.StepRequest(
            header=m.Header(stamp_ns=time.time_ns(), seq=self._seq, robot=m.ENV_ID), ticks=ticks, after_seq=after
        )
        self._seq += 1
        reply = self.client.bus.request(t.STEP, request, m.Reply, timeout_s=30.0, backend=self.client.backend.name)
        assert reply.ok, reply.error

        # States and env state are published before the reply, on other keys: wait until they are in.
        def arrived() -> bool:
            states = all(
                (s := self.client.rx.latest_state(r)) is not None and s.header.stamp_ns >= reply.header.stamp_ns
                for r in self.client.robots
            )
            with self.client.rx.lock:
                env = bool(self.client.rx.env) and self.client.rx.env[-1].header.stamp_ns >= reply.header.stamp_ns
            return states and env

        ok = wait_until(arrived, 5.0, interval_s=0.0002)
        assert ok, "state for the stepped tick never arrived"
        return reply

    def sim_time_ns(self) -> int:
        state = self.client.rx.latest_state(self.client.robots[0])
        return state.header.stamp_ns if state else 0

    def state(self, robot: str) -> np.ndarray:
        state = self.client.rx.latest_state(robot)
        assert state is not None
        return np.array(state.position)


def first_executed_ns(
    executed: list[m.ExecutedCommand],
    since_ns: int,
    predicate: Callable[[m.ExecutedCommand], bool],
    timeout_s: float = 3.0,
) -> int:
    """Source stamp of the first executed command after since_ns that matches (waits for one)."""

    def matching() -> list[int]:
        return [e.header.stamp_ns for e in list(executed) if e.header.stamp_ns > since_ns and predicate(e)]

    assert wait_until(lambda: bool(matching()), timeout_s), "no executed command matched"
    return min(matching())


def zeros_action() -> np.ndarray:
    return np.zeros(ACTION_DIM)


@dataclass
class ConsoleProcess:
    name: str
    url: str
    process: subprocess.Popen[bytes]
    log_path: str
    dataset: str

    def log(self) -> str:
        return read_log(self.log_path)


@contextlib.contextmanager
def console_process(
    backend: BackendProcess,
    *args: str,
    tmp_path: str = "/tmp",
    host: str = "127.0.0.1",
    dataset: str | None = None,
    gc_disabled: bool = False,
    extra_env: Mapping[str, str] | None = None,
) -> Iterator[ConsoleProcess]:
    """`sai-console serve` connected to `backend`, web UI on a free port, recording to `dataset`
    (a fresh directory under tmp_path by default); waits for its URL line."""
    chosen = {"port": 0, "dataset": dataset or ""}

    def start(port: int) -> tuple[subprocess.Popen[bytes], str]:
        chosen["port"] = port
        chosen["dataset"] = dataset or os.path.join(tmp_path, f"dataset-{port}")
        log_path = os.path.join(tmp_path, f"console-{port}.log")
        argv = ["serve", "--bus.connect", backend.endpoint, "--port", str(port), "--host", host]
        argv += ["--backend", backend.name, "--dataset", str(chosen["dataset"]), *args]
        env = dict(os.environ, **extra_env) if extra_env else None
        return spawn_cli(argv, log_path, env, gc_disabled=gc_disabled), log_path

    process, log_path = start_on_free_port(start, "console: open")
    port = chosen["port"]
    console = ConsoleProcess("console", f"http://127.0.0.1:{port}", process, log_path, str(chosen["dataset"]))
    try:
        if not wait_until(
            lambda: "console: open" in console.log() or process.poll() is not None, START_TIMEOUT_S, 0.05
        ):
            raise AssertionError(f"console did not start:\n{console.log()[-3000:]}")
        if process.poll() is not None:
            raise AssertionError(f"console exited:\n{console.log()[-3000:]}")
        yield console
    finally:
        stop_process(process)


@contextlib.contextmanager
def teleop_rig(tmp_path: str, operator: str, source: str) -> Iterator[RobotClient]:
    """A real-time simulator without cameras and a console on it, robot A taken by `operator`
    with `source` (a bus device: "bus:NAME") driving it: the rig a teleop device is tried on."""
    with (
        sim_process("--cameras.no-enabled", tmp_path=tmp_path) as backend,
        console_process(backend, tmp_path=tmp_path),
    ):
        robots = RobotClient(backend)
        try:
            robots.wait_ready()
            client = OperatorClient(robots.bus, f"{operator}-client")
            client.wait_console()
            assert client.call("take_control", robot="A", operator=operator).ok
            assert client.call("select_source", source=source).ok
            yield robots
        finally:
            robots.close()


@dataclass
class PolicyStack:
    """The real simulator (no cameras) and console, a test's view of the robots (states and an
    environment state received), an operator client with the console ready, and a bus session
    for in-process policy nodes."""

    backend: BackendProcess
    console: ConsoleProcess
    robots: RobotClient
    operator: OperatorClient
    bus: Bus


@contextlib.contextmanager
def policy_stack(tmp_path: str, operator: str = "op") -> Iterator[PolicyStack]:
    with (
        sim_process("--cameras.no-enabled", tmp_path=tmp_path) as backend,
        console_process(backend, tmp_path=tmp_path) as console,
    ):
        robots = RobotClient(backend)
        bus = client_bus(backend.endpoint)
        try:
            robots.wait_ready()
            assert wait_until(lambda: bool(robots.rx.env), START_TIMEOUT_S), "no environment state from the sim"
            client = OperatorClient(robots.bus, operator)
            client.wait_console()
            yield PolicyStack(backend, console, robots, client, bus)
        finally:
            bus.close()
            robots.close()


def run_in_world(world: SimWorld, policies: Mapping[str, Policy], seconds: float) -> Iterator[int]:
    """Step an in-process SimWorld with each robot's policy at 50 Hz (each acts on its own
    history, first action of each chunk); yields each tick after the world stepped."""
    history = {robot: HistoryBuffer(start=policy.history_start) for robot, policy in policies.items()}
    last = {robot: np.zeros(ACTION_DIM) for robot in policies}
    for tick in range(int(seconds / 0.02)):
        for robot, policy in policies.items():
            position, velocity = world.robot_state(robot)
            history[robot].push(tick, position, velocity, last[robot], world.arm_torques(robot))
            last[robot] = policy.predict(history[robot].observation())[0]
            world.apply(robot, last[robot])
        world.step()
        yield tick
