"""Frozen-tab detection: the tab that holds control must answer an app-level round trip.

A frozen tab keeps its websocket open for tens of seconds (~47 s measured with viser 1.1), so
disconnects alone cannot end its lease. Twice a second the console asks the holding tab for a localStorage item;
that reply needs the tab's JavaScript to run. MISSES_TO_RELEASE unanswered requests in a row
release its control (a miss is retried at once): a frozen tab loses its robot within about
PERIOD_S + MISSES_TO_RELEASE * TIMEOUT_S, about 4 s (measured 3.8 s).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import viser

from server.console.facade import CoreFacade

log = logging.getLogger("sai.console")
PERIOD_S = 0.5
TIMEOUT_S = 1.5  # generous: a software-rendered tab can be busy for a good fraction of a second
MISSES_TO_RELEASE = 2
HEARTBEAT_KEY = "sai-console-heartbeat"


class TabLease:
    def __init__(
        self, server: viser.ViserServer, console: CoreFacade, client_id: Callable[[viser.ClientHandle], str]
    ) -> None:
        self.server = server
        self.console = console
        self.client_id = client_id
        self.released = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tab-lease", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _holding_tab(self) -> viser.ClientHandle | None:
        holder = self.console.view().holder
        if holder is None:
            return None
        for client in self.server.get_clients().values():
            if self.client_id(client) == holder.client:
                return client
        return None

    def _run(self) -> None:
        misses = 0
        watched = None
        while not self._stop.wait(0.0 if misses else PERIOD_S):
            tab = self._holding_tab()
            if tab is None:
                misses, watched = 0, None
                continue
            if tab is not watched:
                misses, watched = 0, tab
            try:
                tab.local_storage.get_item(HEARTBEAT_KEY, timeout=TIMEOUT_S)
                misses = 0
            except TimeoutError:
                misses += 1
                if misses >= MISSES_TO_RELEASE:
                    log.warning(
                        "tab %s stopped answering for %.1f s: releasing its control",
                        self.client_id(tab),
                        misses * TIMEOUT_S,
                    )
                    self.console.act.client_unresponsive(self.client_id(tab))
                    self.released += 1
                    misses, watched = 0, None
            except RuntimeError:
                pass  # disconnected (the disconnect callback releases it) or no localStorage access
