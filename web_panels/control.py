"""Control panel (one per browser tab): name yourself, take or release a robot, see who holds it."""

from __future__ import annotations

import viser

from server.console.facade import CoreFacade
from server.protocol.refusals import ControlError

from .clients import TabCredentials


class ControlPanel:
    def __init__(
        self, client: viser.ClientHandle, console: CoreFacade, client_id: str, credentials: TabCredentials
    ) -> None:
        self.console = console
        self.client_id = client_id
        gui = client.gui
        with gui.add_folder("Control", order=0):
            self.holder_text = gui.add_markdown("**Nobody holds control.**")
            self.operator = gui.add_text("Operator", initial_value="")
            self.token = gui.add_text("Operator token", initial_value="", visible=console.token_required)
            self.robot = gui.add_dropdown("Robot", options=list(console.robots), initial_value=console.robots[0])
            self.take = gui.add_button("Take control", color="green")
            self.force = gui.add_checkbox("Confirm take-over from another operator", initial_value=False)
            self.override = gui.add_checkbox(
                "Safety override",
                initial_value=False,
                hint="Take a robot the stage does not teleoperate: recorded, never used as a training label",
            )
            self.release = gui.add_button("Release control")
            self.message = gui.add_markdown("")
        credentials.add(client_id, self.token, self.operator)
        self.take.on_click(lambda _event: self._take())
        self.release.on_click(lambda _event: self._release())

    def _take(self) -> None:
        try:
            self.console.act.take_control(
                self.client_id,
                self.robot.value,
                self.operator.value,
                self.token.value,
                force=self.force.value,
                override=self.override.value,
            )
            self.message.content = ""
        except ControlError as refused:
            self.message.content = f"**Refused:** {refused}"
        self.force.value = False
        self.override.value = False

    def _release(self) -> None:
        try:
            self.console.act.release(self.client_id)
            self.message.content = ""
        except ControlError as refused:
            self.message.content = f"**Refused:** {refused}"

    def refresh(self) -> None:
        view = self.console.view()
        holder = view.holder
        if holder is None:
            text = "**Nobody holds control.** Robots hold still."
        elif holder.client == self.client_id:
            text = f"**You ({holder.operator}) hold robot {holder.robot}.**"
            if holder.override:
                text += "  \n**Safety override**: not recorded as a training label."
        else:
            text = f"**Robot {holder.robot} is held by {holder.operator}.**"
        if view.estop:
            text += "  \n**E-STOP latched**: reset it to move."
        if self.holder_text.content != text:
            self.holder_text.content = text
