"""A gamepad as a teleop device: Linux input events in, what the operator asks for out.

With the deadman (the left bumper) held, the left stick drives the base (forward/back,
left/right) and the right stick's x turns it. Holding the right bumper as well switches the
sticks to the hands: the left stick jogs the left hand and the right stick the right hand
(forward/back, left/right, in the robot's frame) and the d-pad raises or lowers both hands
together (lifting a carried board level), the base still. The triggers close the grippers (left,
right). Let go of the deadman and the device sends one command with the base still, then nothing
(the console's 200 ms device timeout holds the robot after); `hand_jog.DeviceCommander` makes the
commands. Axis ranges come from the device (its absinfo) or a recording's header; the mapping's
defaults are an Xbox-style pad as Linux's xpad driver reports it. Events are `InputEvent`s: read
from /dev/input by evdev (a well-kept binding of the kernel's interface) or from a recorded
JSON-lines stream.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from evdev import ecodes

from .hand_jog import DeviceIntent

AxisRange = tuple[int, int]
XPAD_STICK: AxisRange = (-32768, 32767)
XPAD_TRIGGER: AxisRange = (0, 1023)
XPAD_HAT: AxisRange = (-1, 1)


@dataclass(frozen=True)
class InputEvent:
    time_s: float
    type: int  # ecodes.EV_KEY, EV_ABS, ...
    code: int
    value: int


@dataclass(frozen=True)
class GamepadMapping:
    deadman: int = ecodes.BTN_TL  # held: the pad drives; released: the robot stops
    forward: int = ecodes.ABS_Y  # stick up is negative: forward
    sideways: int = ecodes.ABS_X  # stick left is negative: left (+y)
    turn: int = ecodes.ABS_RX  # stick left is negative: turn left (+omega)
    left_gripper: int = ecodes.ABS_Z
    right_gripper: int = ecodes.ABS_RZ
    hands: int = ecodes.BTN_TR  # held with the deadman: the sticks jog the hands, the base stays
    left_hand_forward: int = ecodes.ABS_Y
    left_hand_sideways: int = ecodes.ABS_X
    right_hand_forward: int = ecodes.ABS_RY
    right_hand_sideways: int = ecodes.ABS_RX
    hands_up: int = ecodes.ABS_HAT0Y  # the d-pad: up is -1: both hands up
    max_vx: float = 0.3  # m/s at full stick
    max_vy: float = 0.3
    max_omega: float = 0.8  # rad/s
    max_jog: float = 0.1  # m/s of a hand at full stick
    deadzone: float = 0.1  # of full stick travel, around the centre
    ranges: dict[int, AxisRange] = field(
        default_factory=lambda: {
            ecodes.ABS_X: XPAD_STICK,
            ecodes.ABS_Y: XPAD_STICK,
            ecodes.ABS_RX: XPAD_STICK,
            ecodes.ABS_RY: XPAD_STICK,
            ecodes.ABS_Z: XPAD_TRIGGER,
            ecodes.ABS_RZ: XPAD_TRIGGER,
            ecodes.ABS_HAT0X: XPAD_HAT,
            ecodes.ABS_HAT0Y: XPAD_HAT,
        }
    )


def mapping_with_ranges(ranges: dict[int, AxisRange]) -> GamepadMapping:
    """The default mapping with the axis ranges a device (or a recording's header) reports."""
    return GamepadMapping(ranges={**GamepadMapping().ranges, **ranges})


class GamepadState:
    """The pad as its events have left it, and what that asks for."""

    def __init__(self, mapping: GamepadMapping | None = None) -> None:
        self.mapping = mapping or GamepadMapping()
        self.axes: dict[int, int] = {}
        self.held: set[int] = set()

    def apply(self, event: InputEvent) -> None:
        if event.type == ecodes.EV_ABS:
            self.axes[event.code] = event.value
        elif event.type == ecodes.EV_KEY:
            (self.held.add if event.value else self.held.discard)(event.code)

    @property
    def armed(self) -> bool:
        return self.mapping.deadman in self.held

    def _stick(self, code: int) -> float:
        """-1..1 from the axis's range, 0 within the deadzone (rescaled so full travel stays 1)."""
        low, high = self.mapping.ranges.get(code, XPAD_STICK)
        value = self.axes.get(code, (low + high) // 2)
        x = float(np.clip(2.0 * (value - low) / (high - low) - 1.0, -1.0, 1.0))
        dead = self.mapping.deadzone
        return 0.0 if abs(x) <= dead else float(np.sign(x)) * (abs(x) - dead) / (1.0 - dead)

    def _trigger(self, code: int) -> float:
        """0..1 from the axis's range."""
        low, high = self.mapping.ranges.get(code, XPAD_TRIGGER)
        return float(np.clip((self.axes.get(code, low) - low) / (high - low), 0.0, 1.0))

    def intent(self) -> DeviceIntent:
        """Base velocities (or hand jogs) from the sticks while armed; grippers from the triggers always."""
        m = self.mapping
        grippers = {"left": self._trigger(m.left_gripper), "right": self._trigger(m.right_gripper)}
        if not self.armed:
            return DeviceIntent(grippers=grippers)
        if m.hands in self.held:
            up = -self._stick(m.hands_up) * m.max_jog
            hands = {
                "left": np.array([-self._stick(m.left_hand_forward), -self._stick(m.left_hand_sideways), 0.0]),
                "right": np.array([-self._stick(m.right_hand_forward), -self._stick(m.right_hand_sideways), 0.0]),
            }
            for jog in hands.values():
                jog[:2] *= m.max_jog
                jog[2] = up
            return DeviceIntent(armed=True, hands=hands, grippers=grippers)
        base = (
            -self._stick(m.forward) * m.max_vx,
            -self._stick(m.sideways) * m.max_vy,
            -self._stick(m.turn) * m.max_omega,
        )
        return DeviceIntent(armed=True, base=base, grippers=grippers)


def load_recording(path: Path) -> tuple[dict[int, AxisRange], list[InputEvent]]:
    """A recorded event stream: a header line {"absinfo": {"ABS_X": [min, max], ...}}, then one
    {"t": seconds, "type": "EV_ABS", "code": "ABS_Y", "value": -32768} per event."""
    ranges: dict[int, AxisRange] = {}
    events: list[InputEvent] = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            if "absinfo" in record:
                ranges |= {int(ecodes.ecodes[name]): (int(lo), int(hi)) for name, (lo, hi) in record["absinfo"].items()}
                continue
            events.append(
                InputEvent(
                    float(record["t"]),
                    int(ecodes.ecodes[record["type"]]),
                    int(ecodes.ecodes[record["code"]]),
                    int(record["value"]),
                )
            )
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{path}:{number}: not an input event ({error})") from None
    return ranges, events


def device_events(path: str) -> tuple[dict[int, AxisRange], Iterator[InputEvent]]:
    """A live device's axis ranges and its events as they come (blocking)."""
    from evdev import InputDevice

    device = InputDevice(path)
    axes = device.capabilities(absinfo=True).get(ecodes.EV_ABS, [])
    ranges = {int(code): (info.min, info.max) for code, info in axes}  # type: ignore[misc]  # (code, AbsInfo) pairs

    def events() -> Iterator[InputEvent]:
        for event in device.read_loop():
            yield InputEvent(event.timestamp(), event.type, event.code, event.value)

    return ranges, events()
