"""Where a node joins the bus: the BusConfig every subcommand's config holds. No Zenoh import at
module level, so that importing a config (and so `server.cli`) loads neither Zenoh nor MuJoCo."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .bus_security import TLS_EPHEMERAL_LISTEN, BusSecurity

if TYPE_CHECKING:
    import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
EPHEMERAL_LISTEN = "tcp/127.0.0.1:0"  # a free loopback port, advertised to peers by gossip


# A node that goes silent without closing its links (frozen, SIGSTOP, cable cut) is noticed by
# its peers when its link lease runs out: measured 588-622 ms for 600 ms here, against Zenoh's
# default of 10 s. The lease that counts is the one of the side that goes silent, so every node
# of the project sets it: a frozen backend's robots, a frozen operator client's control and a
# frozen policy node's deployment are all let go within about this long.
SHORT_LEASE_MS = 600


@dataclass
class BusConfig(BusSecurity):
    """Where a node joins the bus. With no config file: peer mode, scouting off, explicit
    endpoints only, loopback by default. A Zenoh JSON5 config file replaces all of that
    (for real networks, TLS, routers); `listen`/`connect` given here are then added to it."""

    listen: list[str] = field(default_factory=list)
    """Endpoints this node listens on (default: a free loopback port, for gossip)."""
    connect: list[str] = field(default_factory=list)
    """Endpoints this node connects to."""
    config_file: Path | None = None
    """A Zenoh JSON5 config file used instead of the built-in peer config (TLS, routers)."""
    mode: str = "peer"
    """Zenoh mode: peer, client or router."""
    lease_ms: int = SHORT_LEASE_MS
    """Lease of this node's links in ms (keep-alive every lease/4): when this node freezes its
    peers notice after about this long (600 ms -> 0.59-0.62 s measured). 0: Zenoh's default (10 s)."""
    shared_memory: bool = True
    """Zenoh shared memory between processes of one host (large payloads such as camera frames)."""
    namespace: str = ""
    """A Zenoh namespace for this node: its session prefixes every key it sends with it and
    strips it from every key it receives, so nodes hear only nodes of the same namespace (an
    experiment's stacks sharing one router, docs/protocol.md section 11). Empty: none."""
    gossip: bool = True
    """Gossip scouting over existing links (multicast stays off): peers that met through a
    common peer (a script and the console, both connected to the simulator) learn to reach each
    other directly. It needs every peer to listen: a free loopback port when none is given."""

    def to_zenoh(self) -> zenoh.Config:
        import zenoh  # here, not at import: config modules (and `sai-console --help`) need no Zenoh

        if self.config_file is not None:
            config = zenoh.Config.from_file(str(self.config_file))
            if self.listen:
                config.insert_json5("listen/endpoints", json.dumps(self.listen))
            if self.connect:
                config.insert_json5("connect/endpoints", json.dumps(self.connect))
            if self.namespace:
                config.insert_json5("namespace", json.dumps(self.namespace))
            for section, value in self.zenoh_sections().items():
                config.insert_json5(f"transport/{section}", json.dumps(value))
            return config
        listen = self.listen
        if not listen and self.mode == "peer" and self.gossip:
            listen = [TLS_EPHEMERAL_LISTEN if self.tls else EPHEMERAL_LISTEN]
        doc: dict[str, Any] = {
            "mode": self.mode,
            "listen": {"endpoints": listen},
            "connect": {"endpoints": self.connect},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": self.gossip}, "delay": 0},
            "transport": {"shared_memory": {"enabled": self.shared_memory}},
        }
        doc["transport"] |= self.zenoh_sections()
        if self.lease_ms > 0:
            doc["transport"].setdefault("link", {})["tx"] = {"lease": self.lease_ms, "keep_alive": 4}
        if self.namespace:
            doc["namespace"] = self.namespace
        return zenoh.Config.from_json5(json.dumps(doc))

    def cli_options(self) -> list[str]:
        """This config as the `--bus.*` options that make it (for a child process)."""
        options = ["--bus.mode", self.mode, "--bus.lease-ms", str(self.lease_ms)]
        # Both lists always, empty ones too: a command's own default (the simulator listens on
        # tcp/127.0.0.1:7447) must not creep back in.
        options += ["--bus.listen", *self.listen, "--bus.connect", *self.connect]
        if self.config_file is not None:
            options += ["--bus.config-file", str(self.config_file)]
        if self.namespace:
            options += ["--bus.namespace", self.namespace]
        for flag, path in (
            ("tls-root-ca", self.tls_root_ca),
            ("tls-certificate", self.tls_certificate),
            ("tls-private-key", self.tls_private_key),
            ("password-file", self.password_file),
            ("users-file", self.users_file),
        ):
            options += [f"--bus.{flag}", str(path)] if path is not None else []
        options += ["--bus.user", self.user] if self.user else []
        options += [] if self.shared_memory else ["--bus.no-shared-memory"]
        return options + ([] if self.gossip else ["--bus.no-gossip"])
