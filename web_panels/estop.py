"""E-stop panel: one click holds both robots; latched until someone resets it. A reset restarts
nothing: whoever held control lost it at the stop and takes it again to move."""

from __future__ import annotations

import viser

from server.console.facade import CoreFacade
from server.protocol.refusals import ControlError

from .clients import TabCredentials, browser_client_id


class EStopPanel:
    def __init__(
        self,
        server: viser.ViserServer,
        console: CoreFacade,
        credentials: TabCredentials,
    ) -> None:
        """`credentials`: the operator token and name each tab typed (a console that needs a token
        needs it to reset the stop; the event names who reset it)."""
        self.console = console
        self.credentials = credentials
        with server.gui.add_folder("Safety", order=1):
            self.estop = server.gui.add_button("E-STOP (both robots)", color="red")
            self.reset = server.gui.add_button("Reset e-stop")
            self.state = server.gui.add_markdown("E-stop: clear")
            self.message = server.gui.add_markdown("")
        self.estop.on_click(lambda event: console.act.estop_all(browser_client_id(event.client)))
        self.reset.on_click(lambda event: self._reset(browser_client_id(event.client)))

    def _reset(self, client: str) -> None:
        token, operator = self.credentials.of(client)
        try:
            self.console.act.reset_estop(client, token, operator)
            self.message.content = ""
        except ControlError as refused:
            self.message.content = f"**Reset refused:** {refused}"

    def refresh(self) -> None:
        text = "**E-STOP LATCHED**: both robots hold." if self.console.view().estop else "E-stop: clear"
        if self.state.content != text:
            self.state.content = text
