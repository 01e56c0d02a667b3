"""The policy nodes deployed on robots: who may deploy one where, whose proposals may drive which
robot, and what each node said it is (recorded with every episode it drives). The core calls
these under its lock; PolicyDeployer (deploy.py) does the bus side (configure, then run)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from server.protocol.messages import PolicyDescription
from server.protocol.refusals import ControlError
from server.teleop.inputs import BusDeviceInput

from .access import Access
from .commands import Commands
from .control_lock import ControlLock
from .estop import EStopLatch


class DeployedPolicies:
    def __init__(
        self, access: Access, lock: ControlLock, latch: EStopLatch, commands: Commands, emit: Callable[..., None]
    ) -> None:
        self._access = access
        self._lock = lock
        self._latch = latch
        self._commands = commands
        self._emit = emit
        self.sources: dict[str, BusDeviceInput] = {}  # robot -> the policy node deployed on it
        self.descriptions: dict[str, PolicyDescription] = {}  # robot -> what that node said it is
        self._silent: set[str] = set()  # robots whose deployed node has gone quiet (the robot holds)

    def check(self, client: str, robot: str, policy: str, token: str) -> None:
        """Raise unless `client` may deploy `policy` on `robot` now: a named node, a robot the
        console can command, no e-stop latched, nobody holding that robot."""
        if not policy.strip():
            raise ControlError("unknown_source", "name the policy node to run")
        self._access.check_request(client, robot, token, "deploy a policy")
        self._latch.refuse_while_engaged("deploy a policy")
        holder = self._lock.holder
        if holder is not None and holder.robot == robot:
            raise ControlError("held", f"robot {robot} is held by {holder.operator}")

    def run(self, client: str, robot: str, policy: str, token: str, description: PolicyDescription | None) -> None:
        self.check(client, robot, policy, token)
        if description is not None and description.robot != robot:
            raise ControlError("wrong_robot", f"policy {policy} drives robot {description.robot}, not {robot}")
        self.sources[robot] = BusDeviceInput(policy.strip())
        if description is not None:
            self.descriptions[robot] = description
        self._commands.start_from(robot, self._access.measured[robot])
        self._commands.cancel_stop(robot)
        self._emit("policy_started", robot=robot, policy=policy.strip(), client=client)

    def end(self, robot: str, reason: str) -> None:
        """Undeploy: the robot gets one stop, then holds."""
        self.descriptions.pop(robot, None)
        self._silent.discard(robot)
        policy = self.sources.pop(robot).device
        self._commands.stop(robot)
        self._emit("policy_stopped", robot=robot, policy=policy, reason=reason)

    def stop(self, robot: str) -> None:
        self._access.check_robot(robot)
        if robot not in self.sources:
            raise ControlError("no_policy", f"no policy runs on robot {robot}")
        self.end(robot, "stopped")

    def gone(self, policy: str) -> None:
        """A policy node's liveliness token went (killed, or frozen past its lease): every robot
        it drives is undeployed, so that a node that comes back does not drive again unasked."""
        for robot in [r for r, source in self.sources.items() if source.device == policy]:
            self.end(robot, "policy_gone")

    def note_silence(self, now: float) -> None:
        """Say when a deployed node's proposals stop (its robot then holds) and when they resume."""
        for robot, source in self.sources.items():
            fresh = source.fresh(now)
            if not fresh and robot not in self._silent and source.action is not None:
                self._silent.add(robot)
                self._emit("policy_silent", robot=robot, policy=source.device)
            elif fresh and robot in self._silent:
                self._silent.discard(robot)
                self._emit("policy_resumed", robot=robot, policy=source.device)

    def offer(self, policy: str, robot: str, action: np.ndarray, now: float, stamp_ns: int) -> bool:
        """A proposal answering the state stamped `stamp_ns`: used (True) only from the node
        deployed on that robot, and never if it answers a world since the latest reset."""
        entry = self.sources.get(robot)
        if entry is None or entry.device != policy or stamp_ns < self._commands.reset_ns:
            return False
        entry.offer(action, now, stamp_ns)
        return True

    def forget_before(self, stamp_ns: int) -> None:
        """Drop proposals that answer a world reset at `stamp_ns`."""
        for source in self.sources.values():
            if source.stamp_ns < stamp_ns:
                source.forget()
