"""Command-to-state latency over Zenoh on loopback, next to a raw Zenoh ping-pong in the same run."""

from __future__ import annotations

import random
import statistics
import subprocess
import sys
import threading
import time

import zenoh

from harness.processes import LockstepDriver, RobotClient, free_port, sim_process, stop_process, wait_until
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusConfig

SAMPLES = 300


def raw_ping_pong_us(payload_size: int = 200) -> list[float]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pong = subprocess.Popen([sys.executable, "-m", "benchmarks.pong", endpoint, "120"])
    try:
        with Bus(BusConfig(connect=[endpoint])) as bus:
            assert wait_until(
                lambda: any(r.ok for r in bus.session.liveliness().get("bench/alive/pong", timeout=0.2)), 30.0, 0.05
            )
            got = threading.Event()
            subscriber = bus.session.declare_subscriber("bench/pong", lambda _s: got.set())
            ping = bus.session.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK)
            payload = bytes(payload_size)
            rtts = []
            for i in range(SAMPLES + 20):
                got.clear()
                start = time.perf_counter()
                ping.put(payload)
                assert got.wait(2.0), "pong lost"
                if i >= 20:  # warm-up
                    rtts.append((time.perf_counter() - start) * 1e6)
            subscriber.undeclare()
            return rtts
    finally:
        stop_process(pong)


def lockstep_command_to_state_us() -> list[float]:
    """Command out, one physics tick, new state back: the full loop a lockstep operator sees."""
    with sim_process("--lockstep", "--cameras.no-enabled") as backend:
        client = RobotClient(backend)
        try:
            driver = LockstepDriver(client)
            actions = {r: client.hold_pose_action(r) for r in client.robots}
            times = []
            for i in range(SAMPLES + 20):
                start = time.perf_counter()
                driver.step(actions)
                if i >= 20:
                    times.append((time.perf_counter() - start) * 1e6)
            return times
        finally:
            client.close()


def realtime_command_to_executed_ms() -> list[float]:
    """Real-time backend: publish a command, until the backend reports executing it. Includes
    waiting for the next 50 Hz tick (0..20 ms), which a real robot's control loop also has."""
    with sim_process("--cameras.no-enabled") as backend:
        client = RobotClient(backend)
        try:
            client.wait_ready()
            done = threading.Event()
            target = [-1]

            def on_executed(msg: m.ExecutedCommand, _key: str) -> None:
                if msg.command_seq == target[0]:
                    done.set()

            client.bus.subscribe(t.EXECUTED, on_executed, robot="A")
            action = client.hold_pose_action("A")
            lat = []
            for _ in range(150):
                done.clear()
                start = time.perf_counter()
                target[0] = client.commands["A"].seq.peek()
                client.command("A", action)
                assert done.wait(2.0)
                lat.append((time.perf_counter() - start) * 1e3)
                time.sleep(random.uniform(0.0, 0.02))  # land at every phase of the 50 Hz tick
            return lat
        finally:
            client.close()


def pct(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100)[int(q) - 1]


def run() -> dict[str, float]:
    ping = raw_ping_pong_us()
    loop = lockstep_command_to_state_us()
    real = realtime_command_to_executed_ms()
    ping_med, loop_med = statistics.median(ping), statistics.median(loop)
    print(f"\nLatency on loopback ({SAMPLES} samples, medians; p90 in brackets)")
    print(f"  raw zenoh ping-pong, 200 B, two processes     {ping_med:8.0f} us  [p90 {pct(ping, 90):.0f}]")
    print(f"  command -> 1 tick -> state (lockstep sim)     {loop_med:8.0f} us  [p90 {pct(loop, 90):.0f}]")
    print(f"  ratio command-to-state / ping-pong            {loop_med / ping_med:8.1f}x")
    print(
        f"  command -> executed (real-time sim, 50 Hz)    {statistics.median(real):8.1f} ms  "
        f"[p90 {pct(real, 90):.1f}, max {max(real):.1f}] (includes waiting for the next tick)"
    )
    return {"ping_us": ping_med, "loop_us": loop_med, "ratio": loop_med / ping_med}


if __name__ == "__main__":
    run()
