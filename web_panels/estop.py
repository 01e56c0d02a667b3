"""E-stop panel: one click holds both robots; latched until someone resets it."""

from __future__ import annotations

import viser

from server.console.core import ConsoleCore


def browser_client_id(client: viser.ClientHandle | None) -> str:
    return f"browser:{client.client_id}" if client is not None else "browser:server"


class EStopPanel:
    def __init__(self, server: viser.ViserServer, core: ConsoleCore) -> None:
        self.core = core
        with server.gui.add_folder("Safety", order=1):
            self.estop = server.gui.add_button("E-STOP (both robots)", color="red")
            self.reset = server.gui.add_button("Reset e-stop")
            self.state = server.gui.add_markdown("E-stop: clear")
        self.estop.on_click(lambda event: core.estop_all(browser_client_id(event.client)))
        self.reset.on_click(lambda event: core.reset_estop(browser_client_id(event.client)))

    def refresh(self) -> None:
        text = "**E-STOP LATCHED**: both robots hold." if self.core.estop else "E-stop: clear"
        if self.state.content != text:
            self.state.content = text
