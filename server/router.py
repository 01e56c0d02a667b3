"""`sai-console router`: a Zenoh router session in Python, for multi-machine setups
(zenohd is on neither PyPI nor Debian)."""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field

from server.protocol.bus_config import DEFAULT_ENDPOINT, BusConfig
from server.stop_signal import stop_on_sigterm


@dataclass
class RouterConfig:
    bus: BusConfig = field(default_factory=lambda: BusConfig(listen=[DEFAULT_ENDPOINT], mode="router"))
    duration_s: float = 0.0
    """Stop after this long; 0 runs until interrupted."""


def run_router(config: RouterConfig) -> None:
    from server.protocol.bus import Bus

    config.bus.mode = "router"
    stop = threading.Event()
    stop_on_sigterm(stop.set)
    with Bus(config.bus) as bus:
        print(
            f"zenoh router {bus.session.zid()} listening on {', '.join(config.bus.listen) or '(config file)'}",
            flush=True,
        )
        with contextlib.suppress(KeyboardInterrupt):
            stop.wait(config.duration_s if config.duration_s > 0 else None)
