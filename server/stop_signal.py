"""SIGTERM as a request to stop, safe against a second SIGTERM arriving while the first is handled."""

from __future__ import annotations

import signal
from collections.abc import Callable


def stop_on_sigterm(stop: Callable[[], None]) -> Callable[[int, object], None]:
    """Install (and return) a SIGTERM handler that calls `stop` once. Python runs a handler between
    two bytecodes of the main thread, so a second SIGTERM (a parent's stop, then the kernel's
    parent-death signal) can run it again inside the first's `stop`; `stop` taking a lock (an
    Event.set) would then wait on itself forever, and the process never exits."""
    asked = False

    def handle(_signum: int, _frame: object) -> None:
        nonlocal asked
        if asked:
            return
        asked = True  # before `stop`: a handler run inside it returns at once
        stop()

    signal.signal(signal.SIGTERM, handle)
    return handle
