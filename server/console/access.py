"""Who may ask the console for what: connected clients, the operator token, the known robots and
whether the console can command one (on the bus, with a state received).

Wrong tokens are counted, and each client may get the token wrong MAX_TOKEN_FAILURES times in
TOKEN_WINDOW_S: past that its requests that need the token are refused (`rate_limited`)
unchecked until the oldest failure leaves the window, so guessing is slow and shows in the
console's status. The limit is per client so that someone guessing cannot lock the operator out.
"""

from __future__ import annotations

import logging
import secrets
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from server.protocol.refusals import ControlError

log = logging.getLogger("sai.console")

MAX_TOKEN_FAILURES = 5
TOKEN_WINDOW_S = 10.0


class Access:
    def __init__(self, robots: tuple[str, ...], token: str | None, clock: Callable[[], float] = time.monotonic) -> None:
        self.robots = robots
        self.token = token
        self.clock = clock
        self.bad_tokens = 0  # requests refused for a wrong token, since start
        self.rate_limited = 0  # requests refused unchecked, their client past the limit
        self._failures: dict[str, deque[float]] = {}  # client -> times of its recent wrong tokens
        self.clients: dict[str, str] = {}  # client id -> kind ("browser", "api")
        self.online: set[str] = set()  # robots whose liveliness token is on the bus
        self.measured: dict[str, np.ndarray] = {}  # robot -> its latest measured position

    def set_online(self, robot: str, online: bool) -> bool:
        """A robot's liveliness token came or went (a robot gone has no state); True if that changed."""
        changed = (robot in self.online) != online
        if online:
            self.online.add(robot)
        else:
            self.online.discard(robot)
            self.measured.pop(robot, None)
        return changed

    def check_request(self, client: str, robot: str, token: str, what: str) -> None:
        """Who may move a robot: a connected client, with the token when one is required, of a
        robot on the bus whose state the console has."""
        self.check_client(client)
        self.check_robot(robot)
        self.check_token(client, token, what)
        if robot not in self.online:
            raise ControlError("robot_offline", f"robot {robot} is not on the bus")
        if robot not in self.measured:
            raise ControlError("robot_offline", f"no state received from robot {robot} yet")

    def check_client(self, client: str) -> None:
        if client not in self.clients:
            raise ControlError("unknown_client", f"client {client!r} is not connected")

    def check_robot(self, robot: str) -> None:
        if robot not in self.robots:
            raise ControlError("unknown_robot", f"no robot {robot!r}; robots: {', '.join(self.robots)}")

    def check_token(self, client: str, token: str, what: str) -> None:
        if self.token is None:
            return
        now = self.clock()
        recent = self._failures.get(client, deque())
        while recent and now - recent[0] >= TOKEN_WINDOW_S:
            recent.popleft()
        if not recent:
            self._failures.pop(client, None)
        if len(recent) >= MAX_TOKEN_FAILURES:
            self.rate_limited += 1
            wait = TOKEN_WINDOW_S - (now - recent[0])
            raise ControlError("rate_limited", f"{len(recent)} wrong tokens from {client!r}: try again in {wait:.1f} s")
        if secrets.compare_digest(token.encode(), self.token.encode()):
            return
        recent.append(now)
        self._failures[client] = recent
        self.bad_tokens += 1
        if len(recent) == MAX_TOKEN_FAILURES:
            log.warning(
                "client %r gave %d wrong operator tokens in %.0f s: refusing it for a while",
                client,
                len(recent),
                TOKEN_WINDOW_S,
            )
        raise ControlError("bad_token", f"this console needs an operator token to {what}")

    def ready_robots(self) -> list[str]:
        return sorted(r for r in self.online if r in self.measured)
