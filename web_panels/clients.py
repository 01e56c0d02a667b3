"""The console core's name for a browser tab: one client id per viser client."""

from __future__ import annotations

import viser


def browser_client_id(client: viser.ClientHandle | None) -> str:
    return f"browser:{client.client_id}" if client is not None else "browser:server"


class TabCredentials:
    """The operator name and token each tab typed into its Control panel: every panel's actions
    for that tab use them (a console off loopback needs the token to move, deploy or reset)."""

    def __init__(self) -> None:
        self._fields: dict[str, tuple[viser.GuiTextHandle, viser.GuiTextHandle]] = {}

    def add(self, client_id: str, token: viser.GuiTextHandle, operator: viser.GuiTextHandle) -> None:
        self._fields[client_id] = (token, operator)

    def forget(self, client_id: str) -> None:
        self._fields.pop(client_id, None)

    def token(self, client_id: str) -> str:
        """The tab's operator token ("" when none is needed or the tab is gone)."""
        return self.of(client_id)[0]

    def of(self, client_id: str) -> tuple[str, str]:
        """(token, operator name) the tab typed."""
        fields = self._fields.get(client_id)
        return (fields[0].value, fields[1].value) if fields is not None else ("", "")
