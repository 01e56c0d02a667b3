"""The real simulator process driven headless over Zenoh in lockstep (faster than real time)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from harness.processes import LockstepDriver, RobotClient, sim_process
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.layout import GRASP_ARM, LEFT_ARM, LEFT_GRIPPER, RIGHT_ARM, RIGHT_GRIPPER, max_step

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

TICK_S = 0.02


@pytest.fixture
def lockstep(request: pytest.FixtureRequest, tmp_path) -> Iterator[tuple[RobotClient, LockstepDriver]]:
    args: tuple[str, ...] = getattr(request, "param", ("--task", "painting"))
    robots = ("A",) if "human" in args else ("A", "B")
    with sim_process("--lockstep", "--cameras.no-enabled", *args, tmp_path=str(tmp_path)) as backend:
        client = RobotClient(backend, robots=robots)
        try:
            yield client, LockstepDriver(client)
        finally:
            client.close()


def grasp_pose(client: RobotClient, robot: str, closed: float) -> np.ndarray:
    action = client.hold_pose_action(robot)
    action[list(LEFT_ARM)] = GRASP_ARM
    action[list(RIGHT_ARM)] = GRASP_ARM
    action[LEFT_GRIPPER] = action[RIGHT_GRIPPER] = closed
    return action


def run(driver: LockstepDriver, actions: dict[str, np.ndarray], ticks: int) -> None:
    for _ in range(ticks):
        driver.step(actions)


def test_reset_with_same_seed_gives_same_initial_state(lockstep: tuple[RobotClient, LockstepDriver]) -> None:
    client, driver = lockstep

    def initial(seed: int) -> tuple[np.ndarray, np.ndarray]:
        assert client.reset(seed).ok
        driver.step()
        env = client.rx.env[-1]
        return np.array(env.object_pose), driver.state("A")

    board_1, a_1 = initial(7)
    board_2, a_2 = initial(7)
    board_3, _ = initial(8)
    np.testing.assert_array_equal(board_1, board_2)
    np.testing.assert_array_equal(a_1, a_2)
    assert np.abs(board_1[:2] - board_3[:2]).max() > 1e-4, "a different seed must perturb the board"
    assert np.abs(board_1[:2]).max() <= 0.02 + 1e-6, "perturbation stays within its bound"


def test_a_step_that_follows_an_output_a_reset_has_replaced_is_refused(
    lockstep: tuple[RobotClient, LockstepDriver],
) -> None:
    client, _ = lockstep

    def step(after_output_ns: int) -> m.Reply:
        header = m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID)
        request = m.StepRequest(header=header, after_output_ns=after_output_ns)
        return client.bus.request(t.STEP, request, m.Reply, timeout_s=10.0, backend=client.backend.name)

    first = client.reset(3).header.stamp_ns
    second = client.reset(4).header.stamp_ns
    assert second > first
    stale = step(first)
    assert not stale.ok and stale.error.startswith(m.STALE_STEP), stale.error
    assert stale.tick == 0, "a refused step advances nothing"
    current = step(second)
    assert current.ok and current.tick == 1, current.error
    assert step(0).ok, "0 names no output: not checked"


@pytest.mark.parametrize("lockstep", [("--task", "painting"), ("--task", "tablecloth")], indirect=True)
def test_ten_seconds_without_nan(lockstep: tuple[RobotClient, LockstepDriver]) -> None:
    client, driver = lockstep
    rng = np.random.default_rng(0)
    for tick in range(int(10.0 / TICK_S)):
        actions = {}
        for robot in client.robots:
            action = grasp_pose(client, robot, closed=1.0 if tick > 100 else 0.0)
            action[0:3] = rng.uniform(-0.1, 0.1, 3) if tick % 50 < 25 else 0.0
            actions[robot] = action
        driver.step(actions)
    env = client.rx.env[-1]
    for robot in client.robots:
        state = client.rx.latest_state(robot)
        assert state is not None and np.isfinite(state.position).all() and np.isfinite(state.velocity).all()
    assert np.isfinite(env.object_pose).all() and np.isfinite(env.cloth_vertices).all()
    assert client.status().sim_time_ns >= 10.0e9


def test_two_robots_lift_the_board_together(lockstep: tuple[RobotClient, LockstepDriver]) -> None:
    client, driver = lockstep
    z0 = client.rx.env[-1].object_pose[2]
    run(driver, {r: grasp_pose(client, r, 0.0) for r in "AB"}, 40)  # reach down to the edges
    run(driver, {r: grasp_pose(client, r, 1.0) for r in "AB"}, 25)  # close the grippers
    held = {g.gripper for g in client.rx.env[-1].grasps}
    assert held == {"A/left", "A/right", "B/left", "B/right"}
    lift = {}
    for robot in "AB":
        action = grasp_pose(client, robot, 1.0)
        action[LEFT_ARM[1]] -= 0.35  # shoulders up
        action[RIGHT_ARM[1]] -= 0.35
        lift[robot] = action
    run(driver, lift, 60)
    pose = client.rx.env[-1].object_pose
    assert pose[2] - z0 > 0.08, f"board rose only {pose[2] - z0:.3f} m"
    tilt = 2 * np.arccos(min(1.0, abs(pose[3])))
    assert tilt < 0.1, "carried level by both robots"
    kinds = [e.kind for e in client.rx.events]
    assert kinds.count("grasp") == 4


def test_one_robot_alone_cannot_lift_the_board_level(lockstep: tuple[RobotClient, LockstepDriver]) -> None:
    """The object really couples the robots: A lifting alone tilts the board, B's side stays down."""
    client, driver = lockstep
    run(driver, {"A": grasp_pose(client, "A", 0.0), "B": client.hold_pose_action("B")}, 40)
    run(driver, {"A": grasp_pose(client, "A", 1.0), "B": client.hold_pose_action("B")}, 25)
    lift = grasp_pose(client, "A", 1.0)
    lift[LEFT_ARM[1]] -= 0.35
    lift[RIGHT_ARM[1]] -= 0.35
    run(driver, {"A": lift, "B": client.hold_pose_action("B")}, 60)
    pose = client.rx.env[-1].object_pose
    tilt = 2 * np.arccos(min(1.0, abs(pose[3])))
    assert tilt > 0.1


def test_commands_bunched_into_one_tick_are_executed_one_step_limit_at_a_time(
    lockstep: tuple[RobotClient, LockstepDriver],
) -> None:
    """Two commands, each one step further, arriving within one backend tick (the console's and
    the backend's loops drift in phase): the robot still moves one step per tick, not two."""
    client, driver = lockstep
    waist = LEFT_ARM[0]
    step = max_step()[waist]
    start = client.hold_pose_action("A")
    driver.step({"A": start})
    ramp = [start.copy() for _ in range(4)]
    for k, action in enumerate(ramp, start=1):
        action[waist] += k * step
    before = client.status().robots["A"].step_limited
    driver.step(actions={"A": ramp[0]})
    driver.step(bunched={"A": [ramp[1], ramp[2]]})  # one tick gets two commands
    driver.step(actions={"A": ramp[3]})
    driver.step(actions={"A": ramp[3]})
    executed = [e.action[waist] for e in client.rx.executed["A"][-5:]]
    np.testing.assert_allclose(np.diff(executed), [step, step, step, step], atol=1e-12)
    assert abs(executed[-1] - ramp[3][waist]) < 1e-12, "and it catches up"
    assert client.status().robots["A"].step_limited == before + 2  # the bunched tick and the next


@pytest.mark.parametrize("lockstep", [("--task", "tablecloth")], indirect=True)
def test_closed_gripper_holds_a_cloth_corner_and_open_one_releases(
    lockstep: tuple[RobotClient, LockstepDriver],
) -> None:
    client, driver = lockstep
    corner = 7  # flexcomp index of the A_left corner (x-, y+)

    def corner_z() -> float:
        return client.rx.env[-1].cloth_vertices[3 * corner + 2]

    z0 = corner_z()
    hold_b = client.hold_pose_action("B")
    run(driver, {"A": grasp_pose(client, "A", 0.0), "B": hold_b}, 40)
    run(driver, {"A": grasp_pose(client, "A", 1.0), "B": hold_b}, 25)
    assert {"gripper": "A/left", "target": "cloth/A_left"} in [
        {"gripper": g.gripper, "target": g.target} for g in client.rx.env[-1].grasps
    ]
    lift = grasp_pose(client, "A", 1.0)
    lift[LEFT_ARM[1]] -= 0.4
    run(driver, {"A": lift, "B": hold_b}, 50)
    assert corner_z() - z0 > 0.1, "the held corner rises with the gripper"
    lift[LEFT_GRIPPER] = 0.0
    run(driver, {"A": lift, "B": hold_b}, 75)
    assert all(g.gripper != "A/left" for g in client.rx.env[-1].grasps)
    assert corner_z() - z0 < 0.03, "the released corner falls back onto the table"
    assert "release" in [e.kind for e in client.rx.events]


@pytest.mark.parametrize("lockstep", [("--task", "painting", "--partner", "human")], indirect=True)
def test_stage1_partner_follows_the_board_compliantly(lockstep: tuple[RobotClient, LockstepDriver]) -> None:
    client, driver = lockstep
    assert "B" not in client.rx.states, "in Stage 1 robot B is not on the bus"
    assert not client.bus.alive(t.Role.ROBOT, "B")
    run(driver, {"A": grasp_pose(client, "A", 0.0)}, 40)
    run(driver, {"A": grasp_pose(client, "A", 1.0)}, 25)
    lift = grasp_pose(client, "A", 1.0)
    lift[LEFT_ARM[1]] -= 0.3
    lift[RIGHT_ARM[1]] -= 0.3
    z0 = client.rx.env[-1].object_pose[2]
    run(driver, {"A": lift}, 60)
    env = client.rx.env[-1]
    tilt = 2 * np.arccos(min(1.0, abs(env.object_pose[3])))
    assert env.object_pose[2] - z0 > 0.06 and tilt < 0.15, "the partner lifts its side with A"
    x0 = env.object_pose[0]
    back = lift.copy()
    back[0] = -0.2  # A backs away: the partner must follow
    run(driver, {"A": back}, 100)
    env = client.rx.env[-1]
    assert env.object_pose[0] - x0 < -0.25, "the board travelled with A"
    assert {g.gripper for g in env.grasps} >= {"partner/left", "partner/right", "A/left", "A/right"}


def test_cameras_publish_decodable_jpeg_and_partner_masks(tmp_path) -> None:
    with sim_process("--lockstep", "--partner", "human", "--cameras.wrist-hz", "10", tmp_path=str(tmp_path)) as backend:
        client = RobotClient(backend, robots=("A",))
        try:
            driver = LockstepDriver(client)
            run(driver, {"A": client.hold_pose_action("A")}, 10)
            frames = client.rx.frames
            top = frames[t.CAMERA.key(robot="env", camera="top")]
            wrist = frames[t.CAMERA.key(robot="A", camera="left_wrist")]
            mask = frames[t.CAMERA.key(robot="env", camera="top_partner_mask")]
            assert len(top) >= 2 and len(wrist) >= 2 and len(mask) >= 2
            image = cv2.imdecode(np.frombuffer(top[-1].data, np.uint8), cv2.IMREAD_COLOR)
            assert image is not None and image.shape == (240, 320, 3) and image.std() > 5
            wrist_image = cv2.imdecode(np.frombuffer(wrist[-1].data, np.uint8), cv2.IMREAD_COLOR)
            assert wrist_image is not None and wrist_image.shape == (120, 160, 3)
            partner = cv2.imdecode(np.frombuffer(mask[-1].data, np.uint8), cv2.IMREAD_GRAYSCALE)
            assert partner is not None
            fraction = (partner > 0).mean()
            assert 0.01 < fraction < 0.5, f"partner covers {fraction:.3f} of the top view"
            assert top[-1].header.stamp_ns == mask[-1].header.stamp_ns
            assert client.status().rejected == {}
        finally:
            client.close()
