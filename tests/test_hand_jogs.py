"""Hand jogs from a gamepad (right bumper held with the deadman) and a space mouse, through the
hands' IK: each hand moves at the device's rate in the robot's frame, orientation held, the other
hand and the base still; the arms stay latched while the deadman is held (never re-read from a
sagging measurement); an unreachable target does not wind up. And a recorded space-mouse stream,
played by `sai-console teleop --device spacemouse` as a user runs it, raising the simulated
robot's hands through the console."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from evdev import ecodes

from harness.input_events import write_event_recording
from harness.processes import read_log, spawn_cli, stop_process, teleop_rig
from server.protocol.layout import BASE, LEFT_ARM, RIGHT_ARM
from server.sim.backend import describe_world
from server.sim.scenes import build_scene
from server.sim.world import SimWorld
from server.teleop.gamepad import GamepadState, InputEvent, load_recording
from server.teleop.hand_jog import DeviceCommander, HandIK
from server.teleop.spacemouse import SpaceMouseMapping, SpaceMouseState

DT = 0.02  # the control period the device node ticks at
YAW = 0.6  # the robot's heading: jogs are in its frame, not the world's


@pytest.fixture(scope="module")
def scene() -> tuple[HandIK, np.ndarray]:
    build = build_scene("painting")
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    measured = world.robot_state("A")[0]
    measured[BASE[2]] = YAW
    return HandIK(describe_world(world, "sim", {}, 0), "A"), measured


def key(code: int, value: int) -> InputEvent:
    return InputEvent(0.0, ecodes.EV_KEY, code, value)


def axis(code: int, value: int, kind: int = ecodes.EV_ABS) -> InputEvent:
    return InputEvent(0.0, kind, code, value)


def hands_of(ik: HandIK, measured: np.ndarray, command: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each hand's pose in the robot's frame were the arms at the command's joints."""
    posed = measured.copy()
    posed[list(LEFT_ARM) + list(RIGHT_ARM)] = command[list(LEFT_ARM) + list(RIGHT_ARM)]
    ik.pose(posed)
    return {side: ik.hand(side) for side in ("left", "right")}


def run_ticks(device: GamepadState | SpaceMouseState, commander: DeviceCommander, measured: np.ndarray, seconds: float):
    command = measured
    for _ in range(round(seconds / DT)):
        command = commander.command(device.intent(), measured, DT)
    return command


def turned(angle: float) -> float:
    return float(np.degrees(2 * np.arccos(min(1.0, abs(angle)))))


def test_the_gamepad_jogs_each_hand_in_the_robots_frame_while_the_right_bumper_is_held(
    scene: tuple[HandIK, np.ndarray],
) -> None:
    ik, measured = scene
    pad, commander = GamepadState(), DeviceCommander(ik)
    start = hands_of(ik, measured, measured)
    for event in (key(ecodes.BTN_TL, 1), key(ecodes.BTN_TR, 1), axis(ecodes.ABS_Y, -32768)):
        pad.apply(event)  # deadman, hands mode, left stick full forward
    command = run_ticks(pad, commander, measured, 1.0)
    now = hands_of(ik, measured, command)
    assert not command[list(BASE)].any(), "the base stays still while the sticks move the hands"
    moved = now["left"][0] - start["left"][0]
    np.testing.assert_allclose(moved, [0.1, 0.0, 0.0], atol=2e-3, err_msg="1 s at full stick: 0.1 m forward")
    assert turned(float(np.dot(now["left"][1], start["left"][1]))) < 1.0, "the hand keeps its orientation"
    np.testing.assert_allclose(now["right"][0], start["right"][0], atol=1e-4, err_msg="the right hand stays")
    # The d-pad raises both hands together; the left stick, centred, leaves them level.
    for event in (axis(ecodes.ABS_Y, 0), axis(ecodes.ABS_HAT0Y, -1)):
        pad.apply(event)
    command = run_ticks(pad, commander, measured, 0.5)
    up = hands_of(ik, measured, command)
    for side, lifted in (("left", now["left"][0]), ("right", start["right"][0])):
        np.testing.assert_allclose(up[side][0] - lifted, [0.0, 0.0, 0.05], atol=2e-3, err_msg=side)
    # Let go of the right bumper: the sticks drive the base again and the arms stay where the jog left them.
    for event in (axis(ecodes.ABS_HAT0Y, 0), key(ecodes.BTN_TR, 0), axis(ecodes.ABS_Y, -32768)):
        pad.apply(event)
    driving = commander.command(pad.intent(), measured, DT)
    assert driving[BASE[0]] == pytest.approx(0.3)
    np.testing.assert_array_equal(driving[list(LEFT_ARM)], command[list(LEFT_ARM)])


def test_the_arms_stay_latched_while_the_measured_joints_sag(scene: tuple[HandIK, np.ndarray]) -> None:
    _ik, measured = scene
    pad, commander = GamepadState(), DeviceCommander()
    pad.apply(key(ecodes.BTN_TL, 1))
    first = commander.command(pad.intent(), measured, DT)
    sagging, command = measured.copy(), first
    for _ in range(50):  # an arm under a load sits below its command: re-reading it would ratchet down
        sagging[list(LEFT_ARM)] -= 0.01
        command = commander.command(pad.intent(), sagging, DT)
    np.testing.assert_array_equal(command[list(LEFT_ARM)], first[list(LEFT_ARM)])
    commander.release()
    np.testing.assert_array_equal(commander.command(pad.intent(), sagging, DT)[list(LEFT_ARM)], sagging[list(LEFT_ARM)])


def test_an_unreachable_target_does_not_wind_up(scene: tuple[HandIK, np.ndarray]) -> None:
    ik, measured = scene
    pad, commander = GamepadState(), DeviceCommander(ik)
    for event in (key(ecodes.BTN_TL, 1), key(ecodes.BTN_TR, 1), axis(ecodes.ABS_Y, -32768)):
        pad.apply(event)
    far = hands_of(ik, measured, run_ticks(pad, commander, measured, 6.0))["left"][0]  # 0.6 m asked: past reach
    pad.apply(axis(ecodes.ABS_Y, 32767))
    back = hands_of(ik, measured, run_ticks(pad, commander, measured, 0.2))["left"][0]
    assert far[0] - back[0] == pytest.approx(0.02, abs=3e-3), "pulled back at once, not after 0.6 m of windup"


def test_the_space_mouse_moves_the_hands_whose_buttons_are_held(scene: tuple[HandIK, np.ndarray]) -> None:
    ik, measured = scene
    puck, commander = SpaceMouseState(), DeviceCommander(ik)
    start = hands_of(ik, measured, measured)
    puck.apply(axis(ecodes.REL_Y, -350, ecodes.EV_REL))  # pushed away, no button: nothing
    assert not puck.armed and not puck.intent().hands
    puck.apply(key(ecodes.BTN_0, 1))
    command = run_ticks(puck, commander, measured, 0.5)
    now = hands_of(ik, measured, command)
    np.testing.assert_allclose(now["left"][0] - start["left"][0], [0.05, 0.0, 0.0], atol=2e-3)
    np.testing.assert_allclose(now["right"][0], start["right"][0], atol=1e-4)
    for event in (axis(ecodes.REL_Y, 0, ecodes.EV_REL), axis(ecodes.REL_Z, -350, ecodes.EV_REL), key(ecodes.BTN_1, 1)):
        puck.apply(event)  # lifted, both buttons: both hands up
    command = run_ticks(puck, commander, measured, 0.5)
    up = hands_of(ik, measured, command)
    np.testing.assert_allclose(up["left"][0] - now["left"][0], [0.0, 0.0, 0.05], atol=2e-3)
    np.testing.assert_allclose(up["right"][0] - start["right"][0], [0.0, 0.0, 0.05], atol=2e-3)
    assert not command[list(BASE)].any()
    # A newer puck's absolute axes, scaled by their absinfo: half right is a quarter-speed jog after the deadzone.
    newer = SpaceMouseState(SpaceMouseMapping(ranges={ecodes.ABS_X: (-500, 500)}))
    for event in (key(ecodes.BTN_1, 1), axis(ecodes.ABS_X, 250)):
        newer.apply(event)
    np.testing.assert_allclose(newer.intent().hands["right"], [0.0, -0.1 * (0.5 - 0.1) / 0.9, 0.0])
    newer.apply(key(ecodes.BTN_1, 0))
    assert not newer.armed and not newer.intent().hands


@pytest.mark.realtime
def test_a_recorded_space_mouse_stream_raises_the_robots_hands_through_the_console(tmp_path: Path) -> None:
    with teleop_rig(str(tmp_path), "Sam", "bus:spacemouse") as robots:
        ik = HandIK(robots.description(), "A")
        before = np.array(robots.rx.latest_state("A").position)  # type: ignore[union-attr]
        start = hands_of(ik, before, before)
        path = write_event_recording(
            tmp_path / "puck.jsonl",
            "3Dconnexion SpaceNavigator",
            {},
            [
                (0.0, "EV_KEY", "BTN_0", 1),
                (0.0, "EV_KEY", "BTN_1", 1),
                (0.0, "EV_REL", "REL_Z", -350),  # lifted all the way: both hands up at 0.1 m/s
                (1.0, "EV_REL", "REL_Z", 0),
                (1.1, "EV_KEY", "BTN_0", 0),
                (1.1, "EV_KEY", "BTN_1", 0),
            ],
        )
        assert load_recording(path)[1], "the recording parses"
        log_path = str(tmp_path / "teleop.log")
        argv = ["teleop", "--device", "spacemouse", "--replay", str(path), "--bus.connect", robots.backend.endpoint]
        process = spawn_cli(argv, log_path)
        try:
            assert process.wait(timeout=30) == 0, read_log(log_path)
        finally:
            stop_process(process)
        time.sleep(0.5)  # the arms settle on their last command
        after = np.array(robots.rx.latest_state("A").position)  # type: ignore[union-attr]
        now = hands_of(ik, after, after)
        for side in ("left", "right"):
            rise = now[side][0] - start[side][0]
            assert rise[2] == pytest.approx(0.1, abs=0.02), f"the {side} hand rose with the puck: {rise}"
            assert np.abs(rise[:2]).max() < 0.02, f"the {side} hand rose straight up: {rise}"
        assert np.abs(after[list(BASE)] - before[list(BASE)]).max() < 0.01, "the base stayed where it was"
