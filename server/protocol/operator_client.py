"""A headless operator on the bus (scripts, test rigs, the eval runner): the liveliness token
the console needs to know the client, operator API calls, an optional teleop device."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, TypedPublisher
from server.protocol.lockstep import LockstepParticipant

START_TIMEOUT_S = 60.0


class OperatorClient:
    def __init__(self, bus: Bus, client: str, console: str = "console", declare_alive: bool = True) -> None:
        """`declare_alive=False`: no liveliness token, for a client that only reads status (the
        console refuses it control: no_liveliness)."""
        self.bus = bus
        self.client = client
        self.console = console
        self.token = bus.declare_alive(t.Role.OPERATOR, client) if declare_alive else None
        self._teleop: dict[str, TypedPublisher[m.TeleopCommand]] = {}

    def call(
        self,
        action: str,
        robot: str = "",
        operator: str = "",
        force: bool = False,
        token: str = "",
        source: str = "",
        **episode: Any,
    ) -> m.OperatorReply:
        """One operator API call; `episode` takes the other request fields (stage, seed, override, ...)."""
        request = m.OperatorRequest(
            header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID),
            client=self.client,
            robot=robot,
            operator=operator,
            force=force,
            token=token,
            source=source,
            **episode,
        )
        return self.bus.request(t.OPERATOR_API[action], request, m.OperatorReply, timeout_s=5.0, console=self.console)

    def wait_console(
        self, timeout_s: float = START_TIMEOUT_S, robots: tuple[str, ...] = ("A", "B"), scene: bool = True
    ) -> m.OperatorReply:
        """Wait until the console answers, can hand out control of `robots` and (unless `scene` is
        False) has the backend's scene description, without which an episode cannot start
        (`no_scene`): the console asks for it once it sees the backend, so under load it may come
        after the robots' states."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                reply = self.call("status")
                if set(robots) <= set(reply.status.robots_online) and (reply.status.task or not scene):
                    return reply
            except Exception:
                if time.monotonic() > deadline:
                    raise
            if time.monotonic() > deadline:
                raise TimeoutError(f"console {self.console!r} never had robots {', '.join(robots)} and the scene ready")
            time.sleep(0.1)

    def wait_lockstep(self, names: tuple[str, ...], timeout_s: float = 30.0) -> None:
        """Wait until the console waits each tick for all of `names` (lockstep policy nodes join
        with their first tick): a rollout that starts before would run its first ticks without
        them, and not repeat."""
        deadline = time.monotonic() + timeout_s
        while not set(names) <= set(self.call("status").status.lockstep):
            if time.monotonic() > deadline:
                raise TimeoutError(f"{', '.join(names)} never joined the lockstep of console {self.console!r}")
            time.sleep(0.05)

    def join_lockstep(self, seen_ns: int, timeout_s: float = 10.0) -> LockstepParticipant:
        """Become a lockstep participant named after this client, acking the newest tick output
        it has seen (stamped `seen_ns`), and return once the console says it waits for it: from
        then on no tick passes that this client has not acked (at most the one already under way
        completes)."""
        participant = LockstepParticipant(self.bus, self.client)
        participant.ack(seen_ns)
        deadline = time.monotonic() + timeout_s
        while self.client not in self.call("status").status.lockstep:
            if time.monotonic() > deadline:
                participant.close()
                raise TimeoutError(f"console {self.console!r} never waited for {self.client!r}: is it --lockstep?")
            participant.ack(seen_ns)  # again: the first may have gone before the console saw the token
            time.sleep(0.02)
        return participant

    def close(self) -> None:
        """Withdraw the liveliness token (the console releases whatever this client held) and
        the teleop publishers; the bus itself stays open."""
        for pub in self._teleop.values():
            self.bus.undeclare(pub)
        self._teleop.clear()
        if self.token is not None:
            self.bus.undeclare(self.token)

    def teleop(self, device: str, robot: str, action: np.ndarray, stamp_ns: int = 0) -> tuple[str, int]:
        """Send one command on `device` (stamped `stamp_ns`, default now); returns (key, seq)."""
        pub = self._teleop.get(device)
        if pub is None:
            pub = self._teleop[device] = self.bus.publisher(t.TELEOP, device=device)
        header = m.Header(stamp_ns=stamp_ns or time.time_ns(), seq=pub.seq.next(), robot=robot)
        pub.put(m.TeleopCommand(header=header, action=list(map(float, action))))
        return t.TELEOP.key(device=device), header.seq
