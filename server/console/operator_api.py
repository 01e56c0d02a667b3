"""The operator API on the bus: one queryable per GUI action, calling the same core methods.

Request: OperatorRequest; reply: OperatorReply (ok, "code: reason" on refusal, the console
status after the call). A caller must hold the liveliness token sai/v1/alive/operator/<client>
to take control, so that the console notices when it dies and releases its robot.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from server.console.deploy import PolicyDeployer
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus

from .core import ConsoleCore, ControlError
from .episodes import EpisodeControl

OPERATOR_PREFIX = t.liveliness_key(t.Role.OPERATOR, "")
LIVELINESS_QUERY_S = 0.5


class OperatorApi:
    def __init__(
        self,
        bus: Bus,
        core: ConsoleCore,
        episodes: EpisodeControl,
        console: str,
        status: Callable[[], m.ConsoleStatus],
        deployer: PolicyDeployer,
    ) -> None:
        self.bus = bus
        self.core = core
        self.episodes = episodes
        self.deployer = deployer
        self.console = console
        self.status = status
        self._alive: set[str] = set()
        self._lock = threading.Lock()

    def start(self) -> None:
        self.bus.watch_alive(t.liveliness_wildcard(t.Role.OPERATOR), self._on_alive)
        handlers: dict[str, Callable[[m.OperatorRequest], object]] = {
            "take_control": self._take_control,
            "release": lambda r: self.core.release(r.client),
            "estop": lambda r: self.core.estop_all(r.client),
            "reset_estop": lambda r: self.core.reset_estop(r.client, r.token, r.operator),
            "select_source": lambda r: self.core.select_source(r.client, r.source),
            "set_stage": lambda r: self.episodes.set_stage(r.client, r.stage, r.robot),
            "episode_start": lambda r: self.episodes.start(r.stage, r.seed, r.notes, r.client),
            "episode_stop": lambda r: self.episodes.stop(r.outcome, r.notes),
            "run_policy": lambda r: self.deployer.deploy(r.client, r.robot, r.source, r.token, r.variation),
            "stop_policy": lambda r: self.core.stop_policy(r.client, r.robot),
            "set_correction": lambda r: self.core.set_correction(r.client, r.dims),
            "pause": lambda r: self.core.pause(r.client, r.robot, r.duration_s or None),
            "resume": lambda r: self.core.resume(r.client, r.robot),
            "status": lambda r: None,
        }
        for action, handler in handlers.items():
            self.bus.serve(t.OPERATOR_API[action], self._wrap(handler), console=self.console)

    def _on_alive(self, key: str, alive: bool) -> None:
        client = key.removeprefix(OPERATOR_PREFIX)
        with self._lock:
            if alive:
                self._alive.add(client)
            else:
                self._alive.discard(client)
        if alive:
            self.core.client_connected(client, "api")
        else:
            self.core.client_gone(client)

    def _known(self, client: str) -> bool:
        """Whether the client's liveliness token is up. The watch can lag a client that calls
        right after declaring its token, so a client not seen yet is asked for directly."""
        with self._lock:
            if client in self._alive:
                return True
        if not client or not self.bus.alive(t.Role.OPERATOR, client, timeout_s=LIVELINESS_QUERY_S):
            return False
        self._on_alive(OPERATOR_PREFIX + client, True)
        return True

    def _take_control(self, request: m.OperatorRequest) -> None:
        if not self._known(request.client):
            raise ControlError(
                "no_liveliness",
                f"declare the liveliness token {OPERATOR_PREFIX}{request.client} before taking control",
            )
        self.core.take_control(
            request.client,
            request.robot,
            request.operator,
            request.token,
            request.force,
            request.override,
            correction=request.dims or None,
        )

    def _wrap(self, handler: Callable[[m.OperatorRequest], object]) -> Callable[[m.OperatorRequest], m.OperatorReply]:
        def serve(request: m.OperatorRequest) -> m.OperatorReply:
            error = ""
            try:
                self._known(request.client)  # registers a client whose token the watch has not shown yet
                handler(request)
            except ControlError as refused:
                error = str(refused)
            return m.OperatorReply(
                header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID),
                ok=not error,
                error=error,
                status=self.status(),
            )

        return serve
