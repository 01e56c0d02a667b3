"""Raw Zenoh echo node for the ping-pong baseline: every sample on bench/ping goes back on bench/pong."""

from __future__ import annotations

import sys
import threading

import zenoh

from server.protocol.bus import Bus, BusConfig


def main(endpoint: str) -> None:
    with Bus(BusConfig(listen=[endpoint])) as bus:
        pong = bus.session.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK)
        subscriber = bus.session.declare_subscriber("bench/ping", lambda sample: pong.put(sample.payload))
        token = bus.session.liveliness().declare_token("bench/alive/pong")
        threading.Event().wait(float(sys.argv[2]) if len(sys.argv) > 2 else 120.0)
        token.undeclare()
        subscriber.undeclare()


if __name__ == "__main__":
    main(sys.argv[1])
