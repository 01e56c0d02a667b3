"""The console core's name for a browser tab: one client id per viser client."""

from __future__ import annotations

import viser


def browser_client_id(client: viser.ClientHandle | None) -> str:
    return f"browser:{client.client_id}" if client is not None else "browser:server"
