"""What a SIGKILL of the console mid-episode loses: a distribution over many kills at random
moments, next to the recorder's flush period (the bound it is built to keep).

Each kill: a fresh console on its own dataset, an operator driving robot A from a bus teleop
device at 50 Hz inside a stage-1 episode, SIGKILL after a random 1..3 s; the .partial file is
rebuilt with `recover_partial` and the loss is the kill time minus the log time of the last
recorded per-tick teleop input (the operator's stream a training run learns from), and of the
last message of any stream. Both clocks are this machine's.
"""

from __future__ import annotations

import os
import random
import signal
import statistics
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from datastore import channels as ch
from datastore.layout import DatasetLayout
from datastore.recorder import CRASH_LOSS_BOUND_S, FLUSH_S
from datastore.recover import recover_partial
from harness.processes import OperatorClient, RobotClient, console_process, sim_process

KILLS = 20


def last_log_ns(path: Path) -> tuple[int, int]:
    """(last teleop input, last message of any stream) log times of an episode file."""
    teleop, anything = 0, 0
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            anything = max(anything, message.log_time)
            if channel.topic == ch.TELEOP.key("A"):
                teleop = max(teleop, message.log_time)
    return teleop, anything


def one_kill(backend, robots: RobotClient, tmp: Path, k: int, rng: random.Random) -> tuple[float, float]:
    dataset = tmp / f"set-{k}"
    with console_process(backend, tmp_path=str(tmp), dataset=str(dataset)) as console:
        operator = OperatorClient(robots.bus, f"crash-{k}")
        try:
            operator.wait_console()
            assert operator.call("take_control", robot="A", operator="Ada").ok
            assert operator.call("select_source", source="bus:rig").ok
            assert operator.call("set_stage", stage="stage1").ok
            deadline = time.monotonic() + 20.0
            while not operator.call("episode_start").ok:
                assert time.monotonic() < deadline, "the console never got the scene"
                time.sleep(0.1)
            action = robots.hold_pose_action("A")
            end = time.monotonic() + rng.uniform(1.0, 3.0)
            while time.monotonic() < end:
                operator.teleop("rig", "A", action)
                time.sleep(0.02)
            killed_ns = time.time_ns()
            os.kill(console.process.pid, signal.SIGKILL)
            console.process.wait(timeout=10)
        finally:
            operator.close()
    (partial,) = [p for p in DatasetLayout(dataset).partial_files() if p.parent.name == "episodes"]
    report = recover_partial(partial)
    teleop_ns, any_ns = last_log_ns(report.path)
    return (killed_ns - teleop_ns) / 1e9, (killed_ns - any_ns) / 1e9


def run() -> dict[str, float]:
    rng = random.Random(20261215)
    teleop_lost: list[float] = []
    any_lost: list[float] = []
    with tempfile.TemporaryDirectory() as tmp, sim_process("--cameras.top-hz", "5", "--cameras.wrist-hz", "0") as sim:
        robots = RobotClient(sim)
        try:
            robots.wait_ready()
            for k in range(KILLS):
                teleop, anything = one_kill(sim, robots, Path(tmp), k, rng)
                teleop_lost.append(teleop)
                any_lost.append(anything)
                print(f"crash: kill {k + 1}/{KILLS}: teleop input lost {teleop * 1e3:.0f} ms", flush=True)
        finally:
            robots.close()
    out = {
        "teleop_lost_median_ms": statistics.median(teleop_lost) * 1e3,
        "teleop_lost_max_ms": max(teleop_lost) * 1e3,
        "any_lost_median_ms": statistics.median(any_lost) * 1e3,
        "any_lost_max_ms": max(any_lost) * 1e3,
    }
    print(
        f"crash: {KILLS} SIGKILLs of the console mid-episode; flush period {FLUSH_S * 1e3:.0f} ms, "
        f"documented bound {CRASH_LOSS_BOUND_S * 1e3:.0f} ms\n"
        f"  teleop input lost: median {out['teleop_lost_median_ms']:.0f} ms, max {out['teleop_lost_max_ms']:.0f} ms"
        f" (max / flush period {max(teleop_lost) / FLUSH_S:.2f},"
        f" max / bound {max(teleop_lost) / CRASH_LOSS_BOUND_S:.2f})\n"
        f"  any stream lost:   median {out['any_lost_median_ms']:.0f} ms, max {out['any_lost_max_ms']:.0f} ms"
    )
    return out
