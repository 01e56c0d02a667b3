"""Scripted pairs complete both tasks in the simulator from several seeds, and one pair does it
over the bus as two policy nodes the console deploys."""

from __future__ import annotations

import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from harness.processes import policy_stack, read_log, run_in_world, spawn_cli, stop_process, wait_until
from policies.history import HistoryBuffer
from policies.node import PolicyNode
from policies.scripted import ScriptedPolicy
from server.sim.scenes import build_scene
from server.sim.world import SimWorld

SECONDS = 13.0


def tilt(pose: np.ndarray) -> float:
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(pose[3:7], dtype=float))
    return float(np.arccos(min(1.0, rot[8])))


def run_pair(task: str, seed: int, policies: dict[str, ScriptedPolicy]) -> dict[str, float]:
    build = build_scene(task)
    world = SimWorld(build.xml, build.spec)
    world.reset(seed)
    start_pose = world.object_pose().copy() if task == "painting" else None
    rest = world.cloth_vertices().reshape(-1, 3).copy() if task == "tablecloth" else None
    peak, worst_tilt = 0.0, 0.0
    for _ in run_in_world(world, policies, SECONDS):
        if start_pose is not None:
            pose = world.object_pose()
            peak = max(peak, pose[2] - start_pose[2])
            if pose[2] - start_pose[2] > 0.02:
                worst_tilt = max(worst_tilt, tilt(pose))
        elif rest is not None:
            peak = max(peak, float(world.cloth_vertices().reshape(-1, 3)[:, 2].max() - rest[:, 2].max()))
    out = {"peak": peak, "tilt": worst_tilt, "grasps": float(len(world.grasps.held))}
    if start_pose is not None:
        pose = world.object_pose()
        out |= {"moved": float(np.linalg.norm(pose[:2] - start_pose[:2])), "height": pose[2] - start_pose[2]}
        out["final_tilt"] = tilt(pose)
    elif rest is not None:
        cloth = world.cloth_vertices().reshape(-1, 3)
        out |= {"height": float(cloth[:, 2].max() - rest[:, 2].max())}
        extent = np.ptp(cloth[:, :2], axis=0) / np.ptp(rest[:, :2], axis=0)
        out["spread"] = float(extent.min())
    return out


def pair(task: str, **knobs: object) -> dict[str, ScriptedPolicy]:
    return {robot: ScriptedPolicy(task, robot, **knobs) for robot in "AB"}  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_scripted_pair_carries_the_painting_and_sets_it_down_level(seed: int) -> None:
    result = run_pair("painting", seed, pair("painting"))
    assert result["peak"] > 0.07, "lifted off the table"
    assert result["tilt"] < 0.1, "carried level"
    assert result["moved"] > 0.2, "transported"
    assert abs(result["height"]) < 0.01 and result["final_tilt"] < 0.05, "set down flat on the table"
    assert result["grasps"] == 0, "released"


@pytest.mark.parametrize("seed", [0, 1])
def test_a_scripted_pair_lifts_the_tablecloth_and_lays_it_out_spread(seed: int) -> None:
    result = run_pair("tablecloth", seed, pair("tablecloth"))
    assert result["peak"] > 0.1, "lifted off the table"
    assert abs(result["height"]) < 0.01, "lying on the table again"
    assert result["spread"] > 0.95, "laid out to its full size"
    assert result["grasps"] == 0, "released"


def test_a_cooperative_robot_waits_for_a_late_partner_and_an_ignoring_one_does_not() -> None:
    late = {"delay_s": 1.5, "ignore_partner": True}  # B starts 1.5 s late and never waits
    cooperative = {"A": ScriptedPolicy("painting", "A"), "B": ScriptedPolicy("painting", "B", **late)}
    result = run_pair("painting", 0, cooperative)  # type: ignore[arg-type]
    assert cooperative["A"].waited_s > 0.5, "A holds still while its late partner catches up"
    assert result["moved"] > 0.2 and result["grasps"] == 0, "and they still complete the task"
    ignoring = {"A": ScriptedPolicy("painting", "A", ignore_partner=True), "B": ScriptedPolicy("painting", "B", **late)}
    run_pair("painting", 0, ignoring)  # type: ignore[arg-type]
    assert ignoring["A"].waited_s == 0.0
    normal, slow = ScriptedPolicy("painting", "B"), ScriptedPolicy("painting", "B", speed=0.5)
    history = HistoryBuffer()
    for tick in range(101):  # 2 s
        history.push(tick, np.zeros(17), np.zeros(17), np.zeros(17))
        normal.predict(history.observation())
        slow.predict(history.observation())
    assert normal.phase_at(normal._clock_s)[0] == "grasp" and slow.phase_at(slow._clock_s)[0] == "reach"
    with pytest.raises(ValueError):
        ScriptedPolicy("laundry", "A")


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_a_scripted_pair_over_the_bus_as_two_deployed_policy_nodes(tmp_path: Path) -> None:
    with policy_stack(str(tmp_path), operator="script") as stack:
        robots, operator = stack.robots, stack.operator
        node_a = PolicyNode(ScriptedPolicy("painting", "A"), "A", stack.bus, name="script-A")  # in this process
        log_path = str(tmp_path / "node_b.log")
        args = [
            "policy",
            "--robot",
            "B",
            "--scripted",
            "painting",
            "--name",
            "script-B",
            "--bus.connect",
            stack.backend.endpoint,
        ]
        node_b = spawn_cli(args, log_path)  # and as a user starts one
        try:
            start = np.array(robots.rx.env[-1].object_pose)
            node_a.start()
            assert wait_until(lambda: "policy: script-B drives robot B" in read_log(log_path), 30.0), read_log(log_path)
            assert wait_until(lambda: node_a.proposed > 0, 20.0)
            for robot in "AB":
                reply = operator.call("run_policy", robot=robot, source=f"script-{robot}")
                assert reply.ok, reply.error
            # Both nodes started their scripts at their first observation, before deployment:
            # the console starts every deployment from the measured pose, so they meet the board.
            deadline = time.monotonic() + SECONDS + 5
            moved = 0.0
            while time.monotonic() < deadline:
                pose = np.array(robots.rx.env[-1].object_pose)
                moved = float(np.linalg.norm(pose[:2] - start[:2]))
                if moved > 0.2 and abs(pose[2] - start[2]) < 0.01 and not robots.rx.env[-1].grasps:
                    break
                time.sleep(0.2)
            assert moved > 0.2, f"the board moved only {moved:.3f} m"
            assert tilt(np.array(robots.rx.env[-1].object_pose)) < 0.05
        finally:
            node_a.close()
            stop_process(node_b)
