"""The console process without its web UI: the core, the recorder, the bus node and background
evaluation, put together from a ConsoleConfig, and the facade a front end is handed."""

from __future__ import annotations

import ipaddress
import secrets
import time

from datastore.recorder import Recorder
from server.eval.background import BackgroundEval
from server.protocol import messages as m
from server.teleop.inputs import ReplayInput

from .config import ConsoleConfig
from .core import ConsoleCore
from .facade import ConsoleFacade, CoreFacade, StreamsView, WorldView
from .lockstep import LockstepClock
from .node import ConsoleNode


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def operator_token(config: ConsoleConfig) -> str | None:
    """Off loopback, taking control needs a token: the user's, or one made and printed now."""
    if config.token:
        return config.token
    if is_loopback(config.host):
        return None
    return secrets.token_urlsafe(9)


class ConsoleService:
    def __init__(self, config: ConsoleConfig) -> None:
        self.config = config
        self.token = operator_token(config)
        self.clock = LockstepClock() if config.lockstep else None
        clock = self.clock.seconds if self.clock is not None else time.monotonic
        self.core = ConsoleCore(token=self.token, control_hz=config.control_hz, clock=clock)
        for path in config.replay:
            self.core.add_replay(ReplayInput.load(path))
        self.recorder = (
            Recorder(config.dataset, {"console": config.name, "backend": config.backend}) if config.record else None
        )
        self.node = ConsoleNode(config, self.core, self.recorder, self.clock)
        self.evaluation = BackgroundEval(self.node.bus)
        self.facade = ConsoleFacade(
            core=CoreFacade(self.core),
            episodes=self.node.episodes,
            deployer=self.node.deployer,
            evaluation=self.evaluation,
            names=(config.name, config.backend),
            world=self.world,
            streams=self.streams,
            description=self.description,
        )
        self._described: m.DescriptionReply | None = None

    def start(self) -> None:
        self.node.start()

    def world(self) -> WorldView:
        node = self.node
        return WorldView(dict(node.states), node.env, dict(node.frames), node.backend_status)

    def streams(self) -> StreamsView:
        return StreamsView(self.node.monitor.snapshot(), self.node.bus.stats.snapshot())

    def description(self, timeout_s: float) -> m.DescriptionReply | None:
        """The backend's scene description (asked until it answers, then kept): the recorder
        stores its model with every episode, and episodes take its task."""
        if self._described is None:
            described = self.node.description(timeout_s=timeout_s)
            if described is None:
                return None
            if self.recorder is not None:
                self.recorder.model = described
            self.node.episodes.task = described.task
            self._described = described
        return self._described

    def close(self) -> None:
        self.evaluation.stop()
        self.node.close()
