"""Simulator speed per task: the world alone in-process, and the lockstep backend over the bus."""

from __future__ import annotations

import statistics
import time

import numpy as np

from harness.processes import LockstepDriver, RobotClient, sim_process
from server.sim.scenes import build_scene
from server.sim.world import SimWorld

TICKS = 250  # 5 s of simulated time
REPEATS = 3


def world_rtf(task: str) -> float:
    build = build_scene(task)
    world = SimWorld(build.xml, build.spec)
    hold = {r: world.hold_action(r) for r in world.robots}
    rates = []
    for _ in range(REPEATS):
        world.reset(seed=0)
        start = time.perf_counter()
        for _ in range(TICKS):
            for robot, action in hold.items():
                world.apply(robot, action)
            world.step()
        rates.append(TICKS * world.control_dt / (time.perf_counter() - start))
    return statistics.median(rates)


def bus_lockstep_rtf(task: str, cameras: bool) -> float:
    args = ["--lockstep", "--task", task]
    if not cameras:
        args.append("--cameras.no-enabled")
    with sim_process(*args) as backend:
        client = RobotClient(backend)
        try:
            driver = LockstepDriver(client)
            actions = {r: client.hold_pose_action(r) for r in client.robots}
            rates = []
            for _ in range(REPEATS):
                ticks = TICKS // 5 if cameras else TICKS
                start = time.perf_counter()
                for _ in range(ticks):
                    driver.step(actions)
                rates.append(ticks * 0.02 / (time.perf_counter() - start))
            return statistics.median(rates)
        finally:
            client.close()


def run() -> list[tuple[str, str, float]]:
    rows = []
    for task in ("painting", "tablecloth"):
        rows.append((task, "world stepping in-process (physics + grasps)", world_rtf(task)))
        rows.append((task, "lockstep over Zenoh, cameras off", bus_lockstep_rtf(task, cameras=False)))
        rows.append((task, "lockstep over Zenoh, default cameras (every frame)", bus_lockstep_rtf(task, cameras=True)))
    print("\nSimulator speed (real-time factor, median of 3; >1 is faster than real time)")
    for task, what, rtf in rows:
        print(f"  {task:<11} {what:<52} {rtf:7.2f}x")
    return rows


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    run()
