"""The console under load: teleop device -> executed command latency through the console (next
to a raw Zenoh ping-pong in the same run), CPU of each process with both robots at 50 Hz and one
headless browser connected, and how often that browser receives and draws scene updates."""

from __future__ import annotations

import os
import statistics
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.latency import pct, raw_ping_pong_us
from harness.processes import OperatorClient, RobotClient, console_process, sim_process, wait_until
from server.protocol import messages as m
from server.protocol import topics as t
from web_panels.app import SCENE_HZ

SECONDS = 10.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def descendants(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except OSError:
            continue
        if ppid == pid:
            out += [int(entry), *descendants(int(entry))]
    return out


SMALL_VIEWPORT = {"width": 800, "height": 500}


def run() -> dict[str, float]:
    from playwright.sync_api import sync_playwright

    from harness.browser import CHROMIUM, DRAW_COUNTERS, FLAGS, VIEWPORT

    ping = raw_ping_pong_us()
    results: dict[str, dict[str, float]] = {}
    with sim_process() as backend, console_process(backend) as console:
        robots = RobotClient(backend)
        try:
            robots.wait_ready()
            operator = OperatorClient(robots.bus, "bench")
            operator.wait_console()
            assert operator.call("take_control", robot="A", operator="Bench").ok
            assert operator.call("select_source", source="bus:bench").ok
            # An operator collecting: every stream is recorded into an episode meanwhile.
            assert wait_until(lambda: operator.call("episode_start", stage="stage1").ok, 20.0, 0.2)
            assert backend.process is not None
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
                for viewport in (VIEWPORT, SMALL_VIEWPORT):
                    page = browser.new_page(viewport=viewport)  # type: ignore[arg-type]
                    page.add_init_script(DRAW_COUNTERS)
                    page.goto(console.url)
                    page.get_by_role("button", name="Release control").wait_for(timeout=60_000)
                    time.sleep(8.0)  # past SwiftShader's slow start (~6 fps for 3-10 s after load)
                    size = f"{viewport['width']}x{viewport['height']}"
                    results[size] = _measure(robots, operator, page, backend.process.pid, console.process.pid)
                    page.close()
                browser.close()
            assert operator.call("episode_stop", outcome="success").ok
        finally:
            robots.close()
    result = results[f"{VIEWPORT['width']}x{VIEWPORT['height']}"]
    ratio = result["latency_ms"] * 1e3 / statistics.median(ping)
    print(
        "\nConsole (one browser connected, robot A driven by a bus device at 50 Hz, both robots at 50 Hz,"
        " an episode recording every stream)"
    )
    print(f"  raw zenoh ping-pong, 200 B, two processes       {statistics.median(ping):8.0f} us")
    print(
        f"  device -> console -> robot executed, median     {result['latency_ms']:8.1f} ms  "
        f"[p90 {result['latency_p90_ms']:.1f}]  (two 50 Hz loops: 0-40 ms of tick phase)"
    )
    print(f"  ratio device-to-executed / ping-pong            {ratio:8.0f}x")
    print(
        f"  CPU console {result['cpu_console']:5.0%}  simulator {result['cpu_sim']:5.0%}  "
        f"chromium {result['cpu_browser']:5.0%}  (of one core)"
    )
    print(f"  headless chromium, software WebGL, console sending scene updates at {SCENE_HZ:.0f} Hz:")
    for size, r in results.items():
        print(
            f"    {size:>9}: {r['drawn_fps']:5.1f} frames drawn with new content/s "
            f"({r['animation_fps']:.1f} animation frames/s, {r['draw_calls_per_frame']:.1f} draw calls per frame)"
        )
    return {
        **result,
        "ratio": ratio,
        "drawn_fps_small": results[f"{SMALL_VIEWPORT['width']}x{SMALL_VIEWPORT['height']}"]["drawn_fps"],
    }


def _measure(robots: RobotClient, operator: OperatorClient, page, sim_pid: int, console_pid: int) -> dict[str, float]:
    from harness.browser import READ_COUNTERS

    start_action = robots.hold_pose_action("A")
    waist = start_action[3]
    latencies: list[float] = []
    sent: dict[float, float] = {}
    lock = threading.Lock()

    def on_executed(msg: m.ExecutedCommand, _key: str) -> None:
        with lock:
            value = round(msg.action[3], 6)
            if value in sent:
                latencies.append((time.perf_counter() - sent.pop(value)) * 1e3)

    robots.bus.subscribe(t.EXECUTED, on_executed, robot="A")
    browser_pids = [p for p in descendants(os.getpid()) if "chrom" in Path(f"/proc/{p}/comm").read_text()]
    before = {
        "sim": cpu_seconds(sim_pid),
        "console": cpu_seconds(console_pid),
        "browser": sum(cpu_seconds(p) for p in browser_pids),
    }
    raf0, drawn0, calls0 = page.evaluate(READ_COUNTERS)
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < SECONDS:
        i += 1
        action = start_action.copy()
        action[3] = round(waist + 0.04 * (i % 2), 6)  # within the per-tick clamp: executed as sent
        with lock:
            sent.clear()
            sent[action[3]] = time.perf_counter()
        operator.teleop("bench", "A", action)
        time.sleep(0.02 + 0.02 * np.random.default_rng(i).random())  # every phase of both loops
    elapsed = time.monotonic() - t0
    raf1, drawn1, calls1 = page.evaluate(READ_COUNTERS)
    after = {
        "sim": cpu_seconds(sim_pid),
        "console": cpu_seconds(console_pid),
        "browser": sum(cpu_seconds(p) for p in browser_pids if os.path.exists(f"/proc/{p}")),
    }
    assert wait_until(lambda: len(latencies) > 50, 2.0)
    return {
        "latency_ms": statistics.median(latencies),
        "latency_p90_ms": pct(latencies, 90),
        "cpu_sim": (after["sim"] - before["sim"]) / elapsed,
        "cpu_console": (after["console"] - before["console"]) / elapsed,
        "cpu_browser": (after["browser"] - before["browser"]) / elapsed,
        "animation_fps": (raf1 - raf0) / elapsed,
        "drawn_fps": (drawn1 - drawn0) / elapsed,
        "draw_calls_per_frame": (calls1 - calls0) / max(drawn1 - drawn0, 1),
    }


if __name__ == "__main__":
    run()
