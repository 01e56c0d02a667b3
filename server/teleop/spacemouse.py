"""A 3Dconnexion space mouse as a teleop device: the puck's translation jogs the hands.

Its two buttons are the deadmen: hold the left one and the puck moves the left hand, the right one
the right hand, both and the hands move together (a carried board stays level). Push the puck
away to move the hand forward, to the right to move it right, lift it to raise the hand; the
puck's tilt and twist are not used (the hand keeps its orientation) and the base stays still. Let
go of both buttons and the device sends one command with everything held, then nothing.

Linux reports the puck through evdev as six axes: relative ones (REL_X..REL_RZ) on the older
SpaceNavigator, though each value is the puck's deflection and not a movement; absolute ones
(ABS_X..ABS_RZ, with their range in absinfo) on newer models. Both are read as deflections, in
the kernel's frame: x to the right, y toward the user, z down. A relative axis has no range: full
deflection is taken as 350 counts, what these pucks report.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from evdev import ecodes

from .gamepad import AxisRange, InputEvent
from .hand_jog import DeviceIntent

PUCK_RANGE: AxisRange = (-350, 350)
TRANSLATION = ("x", "y", "z")


@dataclass(frozen=True)
class SpaceMouseMapping:
    left_hand: int = ecodes.BTN_0  # the deadman for the left hand
    right_hand: int = ecodes.BTN_1
    # The robot-frame direction (forward, left, up) each puck axis moves the hand: right is -left,
    # toward the user is -forward, down is -up.
    axes: dict[str, tuple[int, int, float]] = field(
        default_factory=lambda: {
            "x": (ecodes.ABS_X, ecodes.REL_X, -1.0),  # (absolute code, relative code, sign) -> robot y
            "y": (ecodes.ABS_Y, ecodes.REL_Y, -1.0),  # -> robot x
            "z": (ecodes.ABS_Z, ecodes.REL_Z, -1.0),  # -> robot z
        }
    )
    max_jog: float = 0.1  # m/s of a hand at full deflection
    deadzone: float = 0.1  # of full deflection
    ranges: dict[int, AxisRange] = field(default_factory=dict)  # absolute axes' absinfo


class SpaceMouseState:
    """The puck as its events have left it, and what that asks for."""

    def __init__(self, mapping: SpaceMouseMapping | None = None) -> None:
        self.mapping = mapping or SpaceMouseMapping()
        self.deflection = {name: 0.0 for name in TRANSLATION}  # -1..1
        self.held: set[int] = set()
        codes = self.mapping.axes
        self._absolute = {code: name for name, (code, _, _) in codes.items()}
        self._relative = {code: name for name, (_, code, _) in codes.items()}

    def apply(self, event: InputEvent) -> None:
        if event.type == ecodes.EV_KEY:
            (self.held.add if event.value else self.held.discard)(event.code)
        elif event.type == ecodes.EV_ABS and event.code in self._absolute:
            low, high = self.mapping.ranges.get(event.code, PUCK_RANGE)
            self.deflection[self._absolute[event.code]] = 2.0 * (event.value - low) / (high - low) - 1.0
        elif event.type == ecodes.EV_REL and event.code in self._relative:
            low, high = PUCK_RANGE
            self.deflection[self._relative[event.code]] = 2.0 * (event.value - low) / (high - low) - 1.0

    @property
    def armed(self) -> bool:
        return bool(self.held & {self.mapping.left_hand, self.mapping.right_hand})

    def _axis(self, name: str) -> float:
        x = float(np.clip(self.deflection[name], -1.0, 1.0)) * self.mapping.axes[name][2]
        dead = self.mapping.deadzone
        return 0.0 if abs(x) <= dead else float(np.sign(x)) * (abs(x) - dead) / (1.0 - dead)

    def intent(self) -> DeviceIntent:
        if not self.armed:
            return DeviceIntent()
        jog = self.mapping.max_jog * np.array([self._axis("y"), self._axis("x"), self._axis("z")])
        sides = {"left": self.mapping.left_hand, "right": self.mapping.right_hand}
        held = {side: jog.copy() for side, button in sides.items() if button in self.held}
        return DeviceIntent(armed=True, hands=held)
