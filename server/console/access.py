"""Who may ask the console for what: connected clients, the operator token, the known robots and
whether the console can command one (on the bus, with a state received)."""

from __future__ import annotations

import secrets

import numpy as np

from server.protocol.refusals import ControlError


class Access:
    def __init__(self, robots: tuple[str, ...], token: str | None) -> None:
        self.robots = robots
        self.token = token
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
        self.check_token(token, what)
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

    def check_token(self, token: str, what: str) -> None:
        if self.token is not None and not secrets.compare_digest(token.encode(), self.token.encode()):
            raise ControlError("bad_token", f"this console needs an operator token to {what}")

    def ready_robots(self) -> list[str]:
        return sorted(r for r in self.online if r in self.measured)
