"""The operator API on the bus: one queryable per GUI action, calling the same core methods.

Request: OperatorRequest; reply: OperatorReply (ok, "code: reason" on refusal, the console
status after the call). A caller must hold the liveliness token sai/v1/alive/operator/<client>
to take control, so that the console notices when it dies and releases its robot.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusError

from .config import VariationBounds
from .core import ConsoleCore, ControlError
from .episodes import EpisodeControl

OPERATOR_PREFIX = t.liveliness_key(t.Role.OPERATOR, "")


class OperatorApi:
    def __init__(
        self,
        bus: Bus,
        core: ConsoleCore,
        episodes: EpisodeControl,
        console: str,
        status: Callable[[], m.ConsoleStatus],
        bounds: VariationBounds,
    ) -> None:
        self.bus = bus
        self.core = core
        self.episodes = episodes
        self.bounds = bounds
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
            "reset_estop": lambda r: self.core.reset_estop(r.client),
            "select_source": lambda r: self.core.select_source(r.client, r.source),
            "episode_start": lambda r: self.episodes.start(r.stage, r.seed, r.notes),
            "episode_stop": lambda r: self.episodes.stop(r.outcome, r.notes),
            "run_policy": self._run_policy,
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

    def _take_control(self, request: m.OperatorRequest) -> None:
        with self._lock:
            alive = request.client in self._alive
        if not alive:
            raise ControlError(
                "no_liveliness",
                f"declare the liveliness token {OPERATOR_PREFIX}{request.client} before taking control",
            )
        self.core.take_control(request.client, request.robot, request.operator, request.token, request.force)

    def _run_policy(self, request: m.OperatorRequest) -> None:
        """Check, then set the node's deployment variation (it answers with what it is), then
        deploy it: the console records that description with every episode the node drives."""
        variation = request.variation or m.DeploymentVariation()
        self.core.check_deploy(request.client, request.robot, request.source, request.token)
        self.core.check_variation(variation, self.bounds)
        configure = m.PolicyConfigure(
            header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID), variation=variation
        )
        try:
            description = self.bus.request(
                t.POLICY_CONFIGURE, configure, m.PolicyDescription, timeout_s=2.0, policy=request.source
            )
        except BusError as error:
            raise ControlError(
                "policy_unreachable", f"policy node {request.source!r} did not answer: {error}"
            ) from None
        self.core.run_policy(request.client, request.robot, request.source, request.token, description)

    def _wrap(self, handler: Callable[[m.OperatorRequest], object]) -> Callable[[m.OperatorRequest], m.OperatorReply]:
        def serve(request: m.OperatorRequest) -> m.OperatorReply:
            error = ""
            try:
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
