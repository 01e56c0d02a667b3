"""Teleop panel: pick the source for the held robot, nudge the base, set the grippers.

Base buttons send nudges that expire (0.3 s, renewed while clicked again); a tab that freezes
cannot keep a robot moving. Gripper sliders set position targets.
"""

from __future__ import annotations

import numpy as np
import viser

from server.console.facade import CoreFacade
from server.protocol.layout import LEFT_GRIPPER, RIGHT_GRIPPER
from server.protocol.refusals import ControlError
from server.teleop.sources import BROWSER

from .clients import browser_client_id

NUDGE_SPEED = 0.15  # m/s
NUDGE_TURN = 0.4  # rad/s
NUDGES = {
    "Forward": (NUDGE_SPEED, 0.0, 0.0),
    "Back": (-NUDGE_SPEED, 0.0, 0.0),
    "Left": (0.0, NUDGE_SPEED, 0.0),
    "Right": (0.0, -NUDGE_SPEED, 0.0),
    "Turn left": (0.0, 0.0, NUDGE_TURN),
    "Turn right": (0.0, 0.0, -NUDGE_TURN),
}


class TeleopPanel:
    def __init__(self, server: viser.ViserServer, console: CoreFacade) -> None:
        self.console = console
        gui = server.gui
        with gui.add_folder("Teleop", order=2):
            initial: list[str] = [BROWSER]
            self.source = gui.add_dropdown("Source", options=initial, initial_value=initial[0])
            self.message = gui.add_markdown("")
            with gui.add_folder("Base (nudges)"):
                for label, velocity in NUDGES.items():
                    button = gui.add_button(label)
                    button.on_click(lambda event, v=velocity: self._nudge(event.client, v))
            self.left_gripper = gui.add_slider(
                "Left gripper (1 = closed)", min=0.0, max=1.0, step=0.05, initial_value=0.0
            )
            self.right_gripper = gui.add_slider(
                "Right gripper (1 = closed)", min=0.0, max=1.0, step=0.05, initial_value=0.0
            )
        self.source.on_update(lambda event: self._select(event.client, self.source.value))
        self.left_gripper.on_update(lambda event: self._grip(event.client, LEFT_GRIPPER, self.left_gripper.value))
        self.right_gripper.on_update(lambda event: self._grip(event.client, RIGHT_GRIPPER, self.right_gripper.value))

    def _call(self, fn, *args: object) -> None:
        try:
            fn(*args)
            self.message.content = ""
        except (ControlError, ValueError) as refused:
            self.message.content = f"**Refused:** {refused}"

    def _nudge(self, client: viser.ClientHandle | None, velocity: tuple[float, float, float]) -> None:
        self._call(self.console.act.browser_nudge, browser_client_id(client), np.array(velocity))

    def _grip(self, client: viser.ClientHandle | None, index: int, value: float) -> None:
        if client is None:
            return  # set from the server side (refresh), not by an operator
        self._call(self.console.act.browser_targets, browser_client_id(client), [index], np.array([value]))

    def _select(self, client: viser.ClientHandle | None, source: str) -> None:
        if client is None or source == self.console.view().source:
            return
        self._call(self.console.act.select_source, browser_client_id(client), source)

    def refresh(self) -> None:
        view = self.console.view()
        options = list(view.sources)
        if tuple(options) != tuple(self.source.options):
            self.source.options = options
        if self.source.value != view.source and view.source in options:
            self.source.value = view.source
