"""What the web front end may see and do: read-only views of the console, and its actions.

The front end (web_panels/) is handed a ConsoleFacade and nothing else: never the bus, the node
or the core's parts. Its actions are the calls the Zenoh operator API makes too (the core's,
episode control, policy deployment, background evaluation); what it shows comes from views
taken under the core's lock, so that one refresh never mixes two moments.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from server.eval.background import BackgroundEval
from server.intervention.correction import CorrectionMask
from server.protocol import messages as m
from server.protocol.stages import StageRules

from .control_lock import Holder
from .core import ConsoleCore
from .deploy import PolicyDeployer
from .episodes import EpisodeControl
from .health import StreamHealth


@dataclass(frozen=True)
class ConsoleView:
    """The console core at one moment."""

    robots: tuple[str, ...]
    holder: Holder | None
    estop: bool
    stage: StageRules | None
    source: str  # the holder's input source
    sources: tuple[str, ...]  # those a holder may select
    correction: CorrectionMask  # the dims the holder corrects
    policies: dict[str, str]  # robot -> the policy node deployed on it
    deployments: dict[str, m.PolicyDescription]  # robot -> what that node said it is
    missing_policies: tuple[str, ...]  # robots the stage needs a policy on that have none
    pause_left: dict[str, float]  # robot -> seconds of pause left (-1 until resumed)


@dataclass(frozen=True)
class WorldView:
    """The robots' and the scene's latest messages, as the console received them."""

    states: dict[str, m.RobotState]
    env: m.EnvState | None
    frames: dict[str, m.CameraFrame]  # topic -> latest frame
    backend: m.BackendStatus | None


@dataclass(frozen=True)
class StreamsView:
    streams: list[StreamHealth]
    rejected: dict[str, dict[str, int]]  # key -> reason -> messages this console rejected


class ConsoleActions(Protocol):
    """The console core's actions a person in a browser may take (ConsoleCore has the rules)."""

    def client_connected(self, client: str, kind: str) -> None: ...
    def client_gone(self, client: str, reason: str = ...) -> None: ...
    def client_unresponsive(self, client: str) -> None: ...
    def take_control(
        self,
        client: str,
        robot: str,
        operator: str,
        token: str = ...,
        force: bool = ...,
        override: bool = ...,
        correction: list[int] | None = ...,
    ) -> Holder: ...
    def release(self, client: str) -> None: ...
    def set_correction(self, client: str, dims: list[int]) -> None: ...
    def pause(self, client: str, robot: str, duration_s: float | None = ...) -> None: ...
    def resume(self, client: str, robot: str) -> None: ...
    def estop_all(self, client: str, reason: str = ...) -> None: ...
    def reset_estop(self, client: str, token: str = ..., operator: str = ...) -> None: ...
    def select_source(self, client: str, source: str) -> None: ...
    def browser_targets(self, client: str, indices: list[int], values: np.ndarray) -> None: ...
    def browser_nudge(self, client: str, velocity: np.ndarray, duration_s: float = ...) -> None: ...
    def stop_policy(self, client: str, robot: str) -> None: ...


class CoreFacade:
    """The console core as the front end sees it: `view()` and `act`."""

    def __init__(self, core: ConsoleCore) -> None:
        self._core = core
        self.act: ConsoleActions = core
        self.robots = core.robots
        self.token_required = core.access.token is not None

    def view(self) -> ConsoleView:
        core = self._core
        with core.guard:
            return ConsoleView(
                robots=core.robots,
                holder=core.holder,
                estop=core.estop,
                stage=core.stage,
                source=core.source,
                sources=tuple(core.inputs.known()),
                correction=core.correction,
                policies={robot: source.device for robot, source in core.policies.items()},
                deployments=dict(core.deployments),
                missing_policies=tuple(core.missing_policies()),
                pause_left=core.pause_left(),
            )


@dataclass(frozen=True)
class ConsoleFacade:
    """Everything the web front end is handed."""

    core: CoreFacade
    episodes: EpisodeControl
    deployer: PolicyDeployer
    evaluation: BackgroundEval
    names: tuple[str, str]  # (console, backend): where the front end's evaluations run
    world: Callable[[], WorldView]
    streams: Callable[[], StreamsView]
    description: Callable[[float], m.DescriptionReply | None]  # the backend's scene, waiting up to a timeout
