"""Teleop devices: a gamepad's mapping on recorded Linux input-event streams, and a recorded stream
driving the simulated robot through the console, with the deadman's release stopping it; leader
arms' calibration, and recorded leader readings moving the simulated arm joint for joint."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from evdev import ecodes

from harness.input_events import write_event_recording
from harness.processes import first_executed_ns, teleop_rig
from server.protocol.layout import ACTION_DIM, LEFT_GRIPPER, RIGHT_GRIPPER
from server.teleop.device_node import HandDeviceNode, LeaderArmNode
from server.teleop.gamepad import GamepadState, InputEvent, load_recording, mapping_with_ranges
from server.teleop.hand_jog import DeviceCommander
from server.teleop.leader_arm import ARM_DIMS, LeaderArmCalibration, load_readings

HELD = np.linspace(-0.5, 0.5, ACTION_DIM)  # a measured position: the arms must stay at it


def write_recording(path: Path, events: list[tuple[float, str, str, int]]) -> Path:
    return write_event_recording(path, "Microsoft X-Box 360 pad", {"ABS_Y": [-32768, 32767]}, events)


def commands_after(events: list[InputEvent], pad: GamepadState) -> list[np.ndarray]:
    commander = DeviceCommander()
    out = []
    for event in events:
        pad.apply(event)
        out.append(commander.command(pad.intent(), HELD, 0.02))
    return out


def test_the_sticks_drive_the_base_only_while_the_deadman_is_held(tmp_path: Path) -> None:
    path = write_recording(
        tmp_path / "pad.jsonl",
        [
            (0.00, "EV_ABS", "ABS_Y", -32768),  # full forward, deadman not held: nothing moves
            (0.10, "EV_KEY", "BTN_TL", 1),
            (0.20, "EV_ABS", "ABS_X", -16384),  # half left: past the 10% deadzone
            (0.30, "EV_ABS", "ABS_RX", 32767),  # turn right, full
            (0.40, "EV_ABS", "ABS_Z", 1023),  # left trigger: close the left gripper
            (0.50, "EV_ABS", "ABS_Y", -2000),  # inside the deadzone
            (0.60, "EV_KEY", "BTN_TL", 0),
        ],
    )
    ranges, events = load_recording(path)
    assert ranges == {ecodes.ABS_Y: (-32768, 32767)}
    pad = GamepadState(mapping_with_ranges(ranges))
    unarmed, armed, half_left, turning, gripping, dead, released = commands_after(events, pad)
    assert not unarmed[:3].any(), "no deadman, no motion"
    assert armed[0] == pytest.approx(0.3) and armed[1] == 0.0
    assert half_left[1] == pytest.approx(0.3 * (0.5 - 0.1) / 0.9, abs=1e-3)
    assert turning[2] == pytest.approx(-0.8)
    assert gripping[LEFT_GRIPPER] == pytest.approx(1.0) and gripping[RIGHT_GRIPPER] == 0.0
    assert dead[0] == 0.0
    assert not released[:3].any() and released[LEFT_GRIPPER] == pytest.approx(1.0)
    for command in (unarmed, armed, turning, released):
        np.testing.assert_array_equal(command[3:LEFT_GRIPPER], HELD[3:LEFT_GRIPPER])  # the arms hold
        np.testing.assert_array_equal(command[LEFT_GRIPPER + 1 : RIGHT_GRIPPER], HELD[LEFT_GRIPPER + 1 : RIGHT_GRIPPER])


def test_a_broken_recording_names_its_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text('{"t": 0.0, "type": "EV_KEY", "code": "BTN_TL", "value": 1}\n{"t": 0.1, "type": "EV_NOPE"}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2: not an input event"):
        load_recording(path)


@pytest.mark.realtime
def test_a_recorded_gamepad_stream_drives_the_robot_through_the_console_until_the_deadman_is_let_go(
    tmp_path: Path,
) -> None:
    with teleop_rig(str(tmp_path), "Pat", "bus:gamepad") as robots:
        start = np.array(robots.rx.latest_state("A").position)  # type: ignore[union-attr]
        path = write_recording(
            tmp_path / "drive.jsonl",
            [(0.0, "EV_KEY", "BTN_TL", 1), (0.0, "EV_ABS", "ABS_Y", -32768), (1.5, "EV_KEY", "BTN_TL", 0)],
        )
        ranges, events = load_recording(path)
        node = HandDeviceNode(robots.bus, "A", "gamepad", GamepadState(mapping_with_ranges(ranges)))
        node.run(events, paced=True)
        (released_ns,) = node.released_ns
        moved = np.array(robots.rx.latest_state("A").position) - start  # type: ignore[union-attr]
        assert moved[0] > 0.2, f"A drove forward on the pad's stick: {moved[0]:.3f} m"
        executed = robots.rx.executed["A"]
        full = max(e.action[0] for e in executed if e.header.stamp_ns < released_ns)
        assert full == pytest.approx(0.3, abs=1e-6), "full stick is the mapping's 0.3 m/s"
        # The stop is the operator's input from the console's next tick: the base then slows at the
        # protocol's step limit (0.05 m/s a tick at 50 Hz) to a standstill.
        slowing = first_executed_ns(executed, released_ns, lambda e: e.action[0] < full - 1e-9)
        stopped = first_executed_ns(executed, released_ns, lambda e: e.action[0] == 0.0)
        assert (slowing - released_ns) / 1e6 <= 20.0 + 20.0, (
            "the release reached the robot within a tick (+ a tick's transport)"
        )
        # 0.3 m/s down by 0.05 a tick: five ticks from the first slower command to zero (two more
        # for late ticks: a late console tick makes the robot run a command twice).
        assert (stopped - slowing) / 1e6 <= 5 * 20.0 + 40.0, "then the step limit's five ticks to a stop"


def write_calibration(path: Path, drop: str = "") -> Path:
    """A leader with its readings in the robot's order (left arm 0-5, right 7-12, grippers 6 and
    13), the right arm mounted mirrored (sign -1), each joint's zero at 0.1 rad."""
    joints = {
        name: {"reading": i if i < 6 else i + 1, "sign": 1 if name.startswith("left") else -1, "offset": 0.1}
        for i, name in enumerate(ARM_DIMS)
        if name != drop
    }
    grippers = {
        "left_gripper": {"reading": 6, "open": 0.2, "closed": 1.0},
        "right_gripper": {"reading": 13, "open": 1.0, "closed": 0.2},
    }
    path.write_text(json.dumps({"robot": "A", "joints": joints, "grippers": grippers}))
    return path


def test_a_leader_frame_becomes_the_robots_joint_targets_through_its_calibration(tmp_path: Path) -> None:
    calibration = LeaderArmCalibration.load(write_calibration(tmp_path / "cal.json"))
    readings = np.full(14, 0.1)
    readings[0], readings[7] = 0.6, 0.6  # both waists 0.5 rad from their zero
    readings[6], readings[13] = 0.6, 0.6  # both handles half closed
    readings[1] = 9.0  # a shoulder far past the robot's limit
    command = calibration.command(readings)
    assert not command[:3].any(), "leader arms never drive the base"
    assert command[3] == pytest.approx(0.5) and command[10] == pytest.approx(-0.5), "the mirrored arm's sign"
    assert command[4] == pytest.approx(1.9), "clipped to the robot's limit"
    assert command[LEFT_GRIPPER] == pytest.approx(0.5) and command[RIGHT_GRIPPER] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="12 readings, the calibration uses 14"):
        calibration.command(np.zeros(12))
    with pytest.raises(ValueError, match=r"missing \['right_elbow'\]"):
        LeaderArmCalibration.load(write_calibration(tmp_path / "short.json", drop="right_elbow"))


@pytest.mark.realtime
def test_recorded_leader_readings_move_the_robots_arm_through_the_console(tmp_path: Path) -> None:
    with teleop_rig(str(tmp_path), "Lee", "bus:leader") as robots:
        start = np.array(robots.rx.latest_state("A").position)  # type: ignore[union-attr]
        rest = np.full(14, 0.1)  # the robot's zero pose, as the calibration reads it
        rest[[0, 1, 2, 3, 4, 5]] = start[3:9] + 0.1
        rest[[7, 8, 9, 10, 11, 12]] = -start[10:16] + 0.1
        lines = []
        for k in range(100):  # 2 s: the left waist swings 0.4 rad out, as a person moves the leader
            frame = rest.copy()
            frame[0] += 0.4 * min(1.0, k / 50)
            frame[6], frame[13] = 0.2, 1.0  # both handles open
            lines.append(json.dumps({"t": k * 0.02, "positions": frame.tolist()}))
        (tmp_path / "leader.jsonl").write_text("\n".join(lines) + "\n")
        calibration = LeaderArmCalibration.load(write_calibration(tmp_path / "cal.json"))
        LeaderArmNode(robots.bus, "A", "leader", calibration).run(load_readings(tmp_path / "leader.jsonl"), paced=True)
        time.sleep(0.5)
        now = np.array(robots.rx.latest_state("A").position)  # type: ignore[union-attr]
        assert now[3] - start[3] == pytest.approx(0.4, abs=0.03), "the robot's left waist followed the leader's"
        assert np.abs(now[10:16] - start[10:16]).max() < 0.02, "the right arm stayed where its leader was"
