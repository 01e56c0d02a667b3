"""E-stop panel: one click holds both robots; latched until someone resets it. A reset restarts
nothing: whoever held control lost it at the stop and takes it again to move."""

from __future__ import annotations

from collections.abc import Callable

import viser

from server.console.core import ConsoleCore, ControlError

from .clients import browser_client_id


class EStopPanel:
    def __init__(
        self,
        server: viser.ViserServer,
        core: ConsoleCore,
        credentials: Callable[[str], tuple[str, str]] = lambda _client: ("", ""),
    ) -> None:
        """`credentials(client id)`: the operator token and name typed in that tab (a console that
        needs a token needs it to reset the stop; the event names who reset it)."""
        self.core = core
        self.credentials = credentials
        with server.gui.add_folder("Safety", order=1):
            self.estop = server.gui.add_button("E-STOP (both robots)", color="red")
            self.reset = server.gui.add_button("Reset e-stop")
            self.state = server.gui.add_markdown("E-stop: clear")
            self.message = server.gui.add_markdown("")
        self.estop.on_click(lambda event: core.estop_all(browser_client_id(event.client)))
        self.reset.on_click(lambda event: self._reset(browser_client_id(event.client)))

    def _reset(self, client: str) -> None:
        token, operator = self.credentials(client)
        try:
            self.core.reset_estop(client, token, operator)
            self.message.content = ""
        except ControlError as refused:
            self.message.content = f"**Reset refused:** {refused}"

    def refresh(self) -> None:
        text = "**E-STOP LATCHED**: both robots hold." if self.core.estop else "E-stop: clear"
        if self.state.content != text:
            self.state.content = text
