"""Faults injected into a recorded Stage-3 episode (harness/fault_rig.py), each measured against
the bound the docs state: what the robots did, how long that took, what the recording kept. The
fault suite (`python -m benchmarks faults`) runs them all and prints the table; tests run a few.
Each scenario gets a fresh rig and leaves it dead or degraded.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import check_file
from datastore.layout import DatasetLayout
from datastore.recorder import CRASH_LOSS_BOUND_S
from datastore.recover import recover_partial
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus_config import SHORT_LEASE_MS

from .clock_step import unavailable as clock_unavailable
from .fault_rig import CORRECTION_VX, SETTLE_S, TICK_MS, FaultResult, FaultRig, stage3_rig, stop_episode
from .fuzz_fault import fuzz
from .processes import stop_process, wait_until
from .small_disk import fill, tmpfs

ARM_STILL_RAD = 0.01


def _still_from(executed: list[m.ExecutedCommand], since_ns: int) -> tuple[int, bool]:
    """The stamp from which a robot's executed commands stay still (base 0, arm targets within
    ARM_STILL_RAD of where they stopped: the watchdog's hold at the measured joints counts as
    still), and whether they do so to the end of the list."""
    after = [e for e in executed if e.header.stamp_ns > since_ns]
    for i, first in enumerate(after):
        still = all(
            not any(e.action[:3]) and np.allclose(e.action[3:], first.action[3:], atol=ARM_STILL_RAD) for e in after[i:]
        )
        if still:
            return first.header.stamp_ns, True
    return (after[-1].header.stamp_ns if after else since_ns), False


def _log_times(episode: Path, topic: str) -> list[int]:
    """The log times of `topic`'s messages in an episode file, in file order."""
    with open(episode, "rb") as stream:
        return [message.log_time for _, _, message in make_reader(stream).iter_messages([topic], log_time_order=False)]


def _finished_episode(rig: FaultRig) -> Path:
    """The rig's one finished episode, which must read back whole."""
    (episode,) = sorted(Path(rig.console.dataset, "episodes").glob("*.mcap"))
    assert not check_file(episode), check_file(episode)
    return episode


def _recovered_episode(dataset: Path) -> Path:
    """The episode a fault left as a .partial file, recovered."""
    (partial,) = [p for p in DatasetLayout(dataset).partial_files() if p.parent.name == "episodes"]
    return recover_partial(partial).path


def _last_before(times: list[int], before_ns: int) -> int:
    return max((t for t in times if t < before_ns), default=0)


def policy_node_fault(rig: FaultRig, sig: signal.Signals) -> FaultResult:
    """Robot B's policy node killed or frozen while deployed: B holds once its proposals are
    200 ms overdue; the node's liveliness goes (at once when killed, at the lease when frozen) and
    it is undeployed, so B stays still even when a frozen node wakes."""
    time.sleep(SETTLE_S)
    faulted = time.time_ns()
    rig.policies["B"].send_signal(sig)
    time.sleep(SETTLE_S)
    if sig == signal.SIGSTOP:
        rig.policies["B"].send_signal(signal.SIGCONT)  # it wakes: it must not drive B again
        time.sleep(SETTLE_S)
    still_ns, stays = _still_from(list(rig.robots.rx.executed["B"]), faulted)
    events = stop_episode(rig)
    said = {(e["kind"], e["detail"].get("reason", "")) for e in events if e["detail"].get("robot") == "B"}
    # Killed, the node's token goes at once and it is undeployed before its proposals are overdue;
    # frozen, they are overdue first (policy_silent), and the token goes at the lease.
    expected = {("policy_stopped", "policy_gone")} | ({("policy_silent", "")} if sig == signal.SIGSTOP else set())
    reasons = " and ".join(sorted(f"{kind}{f' ({why})' if why else ''}" for kind, why in expected)) + " recorded"
    if not expected <= said:
        reasons = f"MISSING {sorted(expected - said)} among the events recorded"
    name = "SIGKILL" if sig == signal.SIGKILL else "SIGSTOP, then SIGCONT"
    held_ms = (still_ns - faulted) / 1e6
    return FaultResult(
        f"policy node of B: {name}",
        f"B still {held_ms:.0f} ms after; {reasons}",
        held_ms,
        250.0,
        "nothing (the console records on)",
        moved_on_bad_input=not stays,
        records_why=expected <= said,
    )


def backend_fault(rig: FaultRig, sig: signal.Signals) -> FaultResult:
    """The simulator killed, or frozen for 2 s: the console sees its robots go at once (killed) or
    at the lease (frozen), releases control and undeploys; the recording keeps everything up to
    the fault; a frozen simulator that wakes finds its queued commands stale and holds."""
    time.sleep(SETTLE_S)
    faulted, started = time.time_ns(), time.monotonic()
    assert rig.backend.process is not None
    rig.backend.process.send_signal(sig)
    offline = wait_until(lambda: "A" not in rig.operator.call("status").status.robots_online, 5.0, 0.01)
    offline_ms = (time.monotonic() - started) * 1e3
    assert offline, "the console never saw robot A go"
    moved, woke = False, ""
    if sig == signal.SIGSTOP:
        time.sleep(max(0.0, 2.0 - (time.monotonic() - started)))
        resumed = time.time_ns()
        rig.backend.process.send_signal(signal.SIGCONT)
        assert wait_until(lambda: "A" in rig.operator.call("status").status.robots_online, 10.0, 0.05)
        time.sleep(SETTLE_S)
        # The commands queued while it slept are over 500 ms old: refused as stale, never run.
        late = [e for e in list(rig.robots.rx.executed["A"]) if e.header.stamp_ns > resumed]
        moved = any(any(e.action[:3]) for e in late)
        stale = rig.robots.status().rejected.get(t.COMMAND.key(robot="A"), {}).get("stale", 0)
        woke = f"; awake, it refused {stale} stale commands of A and ran {len(late)} still ones"
    stop_episode(rig)
    last_state = _last_before(_log_times(_finished_episode(rig), ch.STATE.key("A")), faulted)
    gap_ms = (faulted - last_state) / 1e6
    name = "SIGKILL" if sig == signal.SIGKILL else "SIGSTOP for 2 s, then SIGCONT"
    bound = 50.0 if sig == signal.SIGKILL else SHORT_LEASE_MS + 100.0
    return FaultResult(
        f"simulator: {name}",
        f"console saw the robots go after {offline_ms:.0f} ms and released them{woke}",
        offline_ms,
        bound,
        f"nothing: the last state recorded {gap_ms:.0f} ms before the fault",
        moved_on_bad_input=moved,
    )


def console_kill(rig: FaultRig) -> FaultResult:
    """The console SIGKILLed: the robots' watchdogs hold them 200 ms after their last command; the
    episode, rebuilt from its .partial file, keeps all but the last flush period."""
    time.sleep(SETTLE_S)
    killed = time.time_ns()
    rig.console.process.send_signal(signal.SIGKILL)
    rig.console.process.wait(timeout=10)

    def held_at(robot: str) -> int | None:
        states = [s for _, s in list(rig.robots.rx.states[robot]) if s.header.stamp_ns > killed and s.holding]
        return states[0].header.stamp_ns if states else None

    assert wait_until(lambda: held_at("A") is not None and held_at("B") is not None, 5.0, 0.01)
    held_ms = max((held_at(r) or killed) - killed for r in ("A", "B")) / 1e6
    last = max(_log_times(_recovered_episode(Path(rig.console.dataset)), ch.TELEOP.key("A")), default=0)
    return FaultResult(
        "console: SIGKILL",
        f"both robots holding (their watchdog) {held_ms:.0f} ms after",
        held_ms,
        200.0 + 2 * TICK_MS,
        f"the last {(killed - last) / 1e6:.0f} ms of operator input (one kill; `benchmarks crash`: 20)",
        moved_on_bad_input=False,
    )


def device_silent(rig: FaultRig) -> FaultResult:
    """The operator's teleop device goes silent: the console's 200 ms device timeout ramps the
    dims it corrects (A's base) to a stop; the policy keeps the rest."""
    time.sleep(SETTLE_S)
    last = rig.device.stop()

    def slower() -> list[int]:
        executed = list(rig.robots.rx.executed["A"])
        return [e.header.stamp_ns for e in executed if e.header.stamp_ns > last and e.action[0] < CORRECTION_VX - 1e-9]

    assert wait_until(lambda: bool(slower()), 5.0, 0.01)
    time.sleep(SETTLE_S)
    slowing_ms = (min(slower()) - last) / 1e6
    stopped = [e for e in rig.robots.rx.executed["A"] if e.header.stamp_ns > last + 400e6]
    stop_episode(rig)
    return FaultResult(
        "teleop device silent",
        f"A's corrected base starts to stop {slowing_ms:.0f} ms after the last input",
        slowing_ms,
        200.0 + 2 * TICK_MS + 10.0,
        "nothing",
        moved_on_bad_input=any(e.action[0] != 0.0 for e in stopped),
    )


def operator_frozen(rig: FaultRig) -> FaultResult:
    """An operator client in its own process holds A, then freezes (SIGSTOP): its liveliness
    token goes at its 600 ms lease and the console releases its control."""
    time.sleep(SETTLE_S)
    rig.device.stop()
    assert rig.operator.call("release").ok
    action = rig.robots.hold_pose_action("A")
    argv = [sys.executable, "-m", "harness.driving_operator", rig.backend.endpoint, ",".join(map(str, action)), "0,1,2"]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(os.environ))
    try:
        assert process.stdout is not None and process.stdout.readline().strip() == b"driving"
        time.sleep(0.5)
        started = time.monotonic()
        process.send_signal(signal.SIGSTOP)
        released = wait_until(lambda: rig.operator.call("status").status.holder_client == "", 5.0, 0.01)
        released_ms = (time.monotonic() - started) * 1e3
        assert released, "the console kept a frozen client's control"
    finally:
        process.send_signal(signal.SIGCONT)
        stop_process(process)
    stop_episode(rig)
    return FaultResult(
        "operator client frozen",
        f"its control released {released_ms:.0f} ms after the freeze",
        released_ms,
        SHORT_LEASE_MS + 100.0,
        "nothing",
        moved_on_bad_input=False,
    )


def _stale_refused(rig: FaultRig) -> int:
    rejected = rig.robots.status().rejected
    return sum(rejected.get(t.COMMAND.key(robot=r), {}).get("stale", 0) for r in ("A", "B"))


def _log_time_jumps_s(rig: FaultRig, robot: str) -> tuple[float, float]:
    """The largest steps forward and back between consecutive log times of the console's commands
    to `robot` in file order [s]: what a clock step does to the recorded timeline."""
    times = _log_times(_finished_episode(rig), ch.COMMAND.key(robot))
    steps = [(b - a) / 1e9 for a, b in itertools.pairwise(times)] or [0.0]
    return max(steps), min(steps)


def clock_step(rig: FaultRig, node: str, seconds: float) -> FaultResult:
    """One node's wall clock stepped by `seconds` mid-episode (harness/clock_step.py), then put back.
    The console or the simulator stepped: every command's stamp is then `seconds` off the robot's
    clock, past its 500 ms staleness limit, so the robots refuse them and their watchdogs hold them;
    put back, they run again. A policy node stepped: its proposals carry the stamp of the state
    they answer, so nothing changes."""
    time.sleep(SETTLE_S)
    stale_before = _stale_refused(rig)
    stepped = time.monotonic()
    rig.clock.step(seconds)

    def held_since() -> float | None:
        """When both robots had been reported holding (receipt times), after the step."""
        firsts = []
        for robot in ("A", "B"):
            holding = [at for at, s in list(rig.robots.rx.states[robot]) if at > stepped and s.holding]
            firsts.append(min(holding) if holding else None)
        return None if None in firsts else max(firsts)  # type: ignore[type-var]

    wait_until(lambda: held_since() is not None, SETTLE_S, 0.01)
    time.sleep(SETTLE_S)
    held = held_since()
    stale = _stale_refused(rig) - stale_before
    rig.clock.step(0.0)
    back = time.monotonic()
    resumed = wait_until(
        lambda: all(any(at > back + 0.1 and not s.holding for at, s in list(rig.robots.rx.states[r])) for r in "AB"),
        3.0,
        0.02,
    )
    stop_episode(rig)
    forward, back = _log_time_jumps_s(rig, "A")
    timeline = f"recorded log times step {forward:+.1f} s and {back:+.1f} s"
    sign = f"{seconds:+.0f} s"
    if node in ("console", "simulator"):
        held_ms = (held - stepped) * 1e3 if held is not None else float("inf")
        return FaultResult(
            f"{node}'s wall clock stepped {sign}",
            f"the robots refused {stale} commands as stale and held after {held_ms:.0f} ms; put back, "
            f"they {'ran again' if resumed else 'did NOT run again'}; {timeline}",
            held_ms,
            200.0 + 3 * TICK_MS,  # the watchdog, a tick for the first refused command, the shim's 20 ms
            "nothing (the file reads back whole)",
            moved_on_bad_input=held is None,
            records_why=resumed,
        )
    return FaultResult(
        f"policy node {node}'s wall clock stepped {sign}",
        f"{'no robot held' if held is None else 'a robot HELD'}; {stale} commands refused as stale",
        0.0 if held is None else (held - stepped) * 1e3,
        0.0,
        "nothing",
        moved_on_bad_input=False,
        records_why=stale == 0,
    )


def disk_full(rig: FaultRig) -> FaultResult:
    """The dataset's disk fills up mid-episode: the recorder's next write fails, the episode stops
    with the reason in the console's status, control goes on; the .partial file, recovered once
    there is room, keeps everything up to its last complete chunk."""
    time.sleep(SETTLE_S)
    dataset = Path(rig.console.dataset)
    started, filled_ns = time.monotonic(), time.time_ns()
    filler = fill(dataset)
    said = wait_until(lambda: rig.operator.call("status").status.recording_error != "", 5.0, 0.01)
    stopped_ms = (time.monotonic() - started) * 1e3
    error = rig.operator.call("status").status.recording_error
    time.sleep(SETTLE_S)
    driven = [e for e in list(rig.robots.rx.executed["A"]) if e.header.stamp_ns > filled_ns + 0.5e9]
    filler.unlink()
    last = _last_before(_log_times(_recovered_episode(dataset), ch.STATE.key("A")), filled_ns)
    lost_ms = (filled_ns - last) / 1e6
    return FaultResult(
        "the dataset's disk full",
        f"the episode stopped {stopped_ms:.0f} ms after: {error!r}; control went on "
        f"({len(driven)} commands executed after)",
        lost_ms,
        CRASH_LOSS_BOUND_S * 1e3,
        f"the last {lost_ms:.0f} ms before the disk filled (the .partial file recovered)",
        moved_on_bad_input=False,
        records_why=said and "disk full" in error and bool(driven),
    )


@dataclass(frozen=True)
class Fault:
    inject: Callable[[FaultRig], FaultResult]
    stepped: str = ""  # the node whose wall clock the rig must make steppable (stage3_rig)
    disk: str = ""  # a tmpfs of this size for the console's dataset ("": the temp directory)


SCENARIOS: dict[str, Fault] = {
    "policy_kill": Fault(lambda rig: policy_node_fault(rig, signal.SIGKILL)),
    "policy_freeze": Fault(lambda rig: policy_node_fault(rig, signal.SIGSTOP)),
    "backend_kill": Fault(lambda rig: backend_fault(rig, signal.SIGKILL)),
    "backend_freeze": Fault(lambda rig: backend_fault(rig, signal.SIGSTOP)),
    "console_kill": Fault(console_kill),
    "device_silent": Fault(device_silent),
    "operator_frozen": Fault(operator_frozen),
    "fuzz": Fault(fuzz),
    "disk_full": Fault(disk_full, disk="16m"),
    "clock_console_ahead": Fault(lambda rig: clock_step(rig, "console", +2.0), stepped="console"),
    "clock_console_behind": Fault(lambda rig: clock_step(rig, "console", -2.0), stepped="console"),
    "clock_simulator_ahead": Fault(lambda rig: clock_step(rig, "simulator", +2.0), stepped="simulator"),
    "clock_policy_ahead": Fault(lambda rig: clock_step(rig, "B", +2.0), stepped="B"),
}


def run_fault(name: str, tmp_path: Path) -> FaultResult | str:
    """Scenario `name` on a fresh rig built as it needs; the reason instead, where it cannot run here."""
    fault = SCENARIOS[name]
    if fault.stepped and clock_unavailable():
        return clock_unavailable()
    with contextlib.ExitStack() as stack:
        dataset = None
        if fault.disk:
            why = stack.enter_context(tmpfs(tmp_path / "disk", fault.disk))
            if why:
                return why
            dataset = tmp_path / "disk" / "dataset"
        rig = stack.enter_context(stage3_rig(tmp_path, stepped=fault.stepped, dataset=dataset))
        return fault.inject(rig)
