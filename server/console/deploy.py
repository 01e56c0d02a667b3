"""Deploying a policy node on a robot, for the GUI and the operator API alike: check, set the
node's deployment variation (it answers with what it is), then hand it the robot. The console
records that description with every episode the node drives."""

from __future__ import annotations

import threading
import time
from typing import Protocol

from server.console.core import ConsoleCore
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus, BusError
from server.protocol.refusals import ControlError

POLICY_PREFIX = t.liveliness_key(t.Role.POLICY, "")
CONFIGURE_TIMEOUT_S = 2.0


class VariationLimits(Protocol):
    speed_low: float
    speed_high: float
    noise_std_max: float
    delay_ticks_max: int


def check_variation(variation: m.DeploymentVariation, bounds: VariationLimits) -> None:
    """Refuse a deployment variation outside the console's bounds (out_of_bounds)."""
    problems = []
    if not bounds.speed_low <= variation.speed <= bounds.speed_high:
        problems.append(f"speed {variation.speed:g} outside [{bounds.speed_low:g}, {bounds.speed_high:g}]")
    if variation.noise_std > bounds.noise_std_max:
        problems.append(f"noise_std {variation.noise_std:g} above {bounds.noise_std_max:g}")
    if variation.delay_ticks > bounds.delay_ticks_max:
        problems.append(f"delay_ticks {variation.delay_ticks} above {bounds.delay_ticks_max}")
    if problems:
        raise ControlError("out_of_bounds", "; ".join(problems))


class PolicyDeployer:
    def __init__(self, bus: Bus, core: ConsoleCore, bounds: VariationLimits) -> None:
        self.bus = bus
        self.core = core
        self.bounds = bounds
        self._nodes: set[str] = set()
        self._lock = threading.Lock()

    def start(self) -> None:
        self.bus.watch_alive(t.liveliness_wildcard(t.Role.POLICY), self._on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:
        name = key.removeprefix(POLICY_PREFIX)
        with self._lock:
            if alive:
                self._nodes.add(name)
            else:
                self._nodes.discard(name)
        if not alive:
            self.core.policy_gone(name)

    def nodes(self) -> list[str]:
        """Policy nodes on the bus now (their liveliness tokens)."""
        with self._lock:
            return sorted(self._nodes)

    def deploy(
        self, client: str, robot: str, policy: str, token: str = "", variation: m.DeploymentVariation | None = None
    ) -> m.PolicyDescription:
        variation = variation or m.DeploymentVariation()
        self.core.check_deploy(client, robot, policy, token)
        check_variation(variation, self.bounds)
        configure = m.PolicyConfigure(
            header=m.Header(stamp_ns=time.time_ns(), seq=0, robot=m.ENV_ID), variation=variation
        )
        try:
            description = self.bus.request(
                t.POLICY_CONFIGURE, configure, m.PolicyDescription, timeout_s=CONFIGURE_TIMEOUT_S, policy=policy
            )
        except BusError as error:
            raise ControlError("policy_unreachable", f"policy node {policy!r} did not answer: {error}") from None
        self.core.run_policy(client, robot, policy, token, description)
        return description
