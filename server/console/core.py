"""The console core: who holds which robot and what each robot is commanded each tick, as a plain object.

The web front end (through server.console.facade) and the Zenoh operator API both call these
methods, so a browser, a script and a test do the same thing the same way. No viser, no Zenoh: the
node (node.py) feeds states and inputs in, calls tick() at the control rate and publishes what it
returns. Each rule has its own home, called here under one lock: the control lock (control_lock.py),
who may ask (access.py), the e-stop latch (estop.py), the commands and their limits (commands.py,
limits.py), deployed policies (deployed.py), input sources (server.teleop.sources), corrections and
takeover (server.intervention.takeover), partner pauses (server.intervention.pauses).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from server.intervention.correction import CorrectionMask
from server.intervention.pauses import PartnerPauses
from server.intervention.takeover import Interventions
from server.protocol.layout import ROBOT_IDS
from server.protocol.messages import PolicyDescription
from server.protocol.refusals import ControlError
from server.protocol.stages import StageRules
from server.teleop.inputs import ReplayInput
from server.teleop.sources import BROWSER, InputSources

from .access import Access
from .commands import Commands, HeldRobot, TickedCommand
from .control_lock import ControlLock, Holder
from .deployed import DeployedPolicies
from .estop import EStopLatch
from .events import CoreEvent, EventLog
from .limits import CONTROL_HZ, CommandLimiter


class ConsoleCore:
    def __init__(
        self,
        robots: tuple[str, ...] = ROBOT_IDS,
        token: str | None = None,
        limiter: CommandLimiter | None = None,
        clock: Callable[[], float] = time.monotonic,
        control_hz: float = CONTROL_HZ,
    ) -> None:
        self.robots = robots
        self.access = Access(robots, token, clock)
        self.limiter = limiter or CommandLimiter()
        self.clock = clock
        self.guard = threading.RLock()  # every method holds it; the facade too, for a consistent view
        self.events = EventLog()
        self._emit = self.events.emit
        self.control = ControlLock()
        self.latch = EStopLatch()
        self.inputs = InputSources()
        self.interventions = Interventions(self._emit)
        self.pauses = PartnerPauses(1.0 / control_hz, self._emit)
        self.commands = Commands(self.limiter)
        self.deployed = DeployedPolicies(self.access, self.control, self.latch, self.commands, self._emit)
        self.policies = self.deployed.sources  # robot -> the policy node deployed on it
        self.deployments = self.deployed.descriptions  # robot -> what that node said it is

    @property
    def holder(self) -> Holder | None:
        return self.control.holder

    @property
    def stage(self) -> StageRules | None:
        return self.control.stage

    @property
    def estop(self) -> bool:
        return self.latch.engaged

    @property
    def source(self) -> str:
        return self.inputs.source

    @property
    def correction(self) -> CorrectionMask:
        return self.interventions.correction

    def client_connected(self, client: str, kind: str) -> None:
        with self.guard:
            self.access.clients[client] = kind

    def client_gone(self, client: str, reason: str = "client_gone") -> None:
        with self.guard:
            self.access.clients.pop(client, None)
            if self.holder is not None and self.holder.client == client:
                self._release(reason)

    def client_unresponsive(self, client: str) -> None:
        """A connected client stopped answering (a frozen tab): it loses control until it answers."""
        with self.guard:
            if self.holder is not None and self.holder.client == client:
                self._release("client_unresponsive")

    def robot_online(self, robot: str, online: bool) -> None:
        """A robot's liveliness token came or went (the recorder keeps the offline spans)."""
        with self.guard:
            if self.access.set_online(robot, online):
                self._emit("robot_online" if online else "robot_offline", robot=robot)
            if online:
                return
            if self.holder is not None and self.holder.robot == robot:
                self._release("robot_offline")
            if robot in self.policies:
                self.deployed.end(robot, "robot_offline")

    def policy_gone(self, policy: str) -> None:  # its node left the bus: undeploy it (reason policy_gone)
        with self.guard:
            self.deployed.gone(policy)

    def ready_robots(self) -> list[str]:
        """Robots that can be taken: on the bus (liveliness) with a state received."""
        with self.guard:
            return self.access.ready_robots()

    def update_state(self, robot: str, position: np.ndarray, stamp_ns: int = 0) -> None:
        with self.guard:
            self.access.measured[robot] = np.asarray(position, dtype=float)
            if self.commands.restarts_at(robot, stamp_ns):
                self._start_from_measured(robot, browser=self.holder is not None and self.holder.robot == robot)

    def scene_reset(self, stamp_ns: int) -> None:
        """The backend reset its scene at `stamp_ns` (its reset event, or the first state that reports
        hold_reason "reset", whichever comes first): commands restart from the new world's states
        (Commands.scene_reset), and proposals answering the old world are dropped."""
        with self.guard:
            if self.commands.scene_reset(stamp_ns, self.robots):
                self.deployed.forget_before(stamp_ns)

    def take_control(
        self,
        client: str,
        robot: str,
        operator: str,
        token: str = "",
        force: bool = False,
        override: bool = False,
        correction: list[int] | None = None,
    ) -> Holder:
        """`correction`: the dims to correct from the first tick (default all), so that taking over
        a policy rollout on the base only never drives the arms for a tick in between."""
        with self.guard:
            name = operator.strip()
            if not name:
                raise ControlError("no_operator", "name yourself to take control")
            if correction is not None:
                CorrectionMask.of_dims(correction)  # refused before anything changes
            self.access.check_request(client, robot, token, "take control")
            self.latch.refuse_while_engaged("take control")
            is_override = self.control.check_take(client, robot, force, override)
            current = self.holder
            if current is not None:
                if current.robot != robot:
                    self._hand_back(current)
                if current.client != client:
                    self._emit("control_forced", robot=current.robot, from_operator=current.operator, to_operator=name)
            if current is None or current.client != client:
                self.inputs.source = BROWSER  # each holder picks their own device
            self.control.holder = Holder(client, name, robot, self.clock(), is_override)
            self.interventions.new_holder(robot, correction)
            if robot in self.policies and robot in self.commands.last:
                # An intervention on a policy rollout: start from the command the robot runs now.
                self.inputs.browser.reset_to(self.commands.last[robot])
                self.interventions.taken_over(robot, name)
            else:
                self._start_from_measured(robot)
            self.commands.cancel_stop(robot)
            self.inputs.rewind_replays()
            self._emit("control_taken", robot=robot, operator=name, client=client, source=self.source)
            if is_override:
                self._emit("safety_override", robot=robot, operator=name, stage=self.stage_name)
            return self.control.holder

    def release(self, client: str) -> None:
        with self.guard:
            self.control.require(client)
            self._release("released")

    def _release(self, reason: str) -> None:
        holder = self.holder
        if holder is None:
            return
        self.control.holder = None
        self._hand_back(holder)
        self._emit("control_released", robot=holder.robot, operator=holder.operator, reason=reason)

    def _hand_back(self, holder: Holder) -> None:
        """A robot a person let go of: its deployed policy drives it again, or it stops."""
        if holder.robot in self.policies:
            self.interventions.handed_back(holder.robot, holder.operator)
        else:
            self.commands.stop(holder.robot)

    def set_correction(self, client: str, dims: list[int]) -> None:
        """The dims the holder corrects; on a robot running a policy the others stay the policy's."""
        with self.guard:
            holder = self.control.require(client)
            self.interventions.choose(holder.robot, dims)

    def _start_from_measured(self, robot: str, browser: bool = True) -> None:
        start = self.commands.start_from(robot, self.access.measured[robot])
        if browser:
            self.inputs.browser.reset_to(start)

    @property
    def stage_name(self) -> str:
        return self.stage.name if self.stage is not None else ""

    def set_stage(self, client: str, stage: str, robot: str = "") -> StageRules:
        """Choose the collection stage (server.protocol.stages): it decides which robot is
        teleoperated (its commands are labels; `robot` picks it where the stage allows, e.g. B in
        stage 1) and which must run policies for an episode."""
        with self.guard:
            self.access.check_client(client)
            rules, changed = self.control.choose_stage(stage, robot)
            if changed:
                self._emit("stage_selected", stage=rules.name, teleoperated=rules.teleoperated, client=client)
            return rules

    def missing_policies(self) -> list[str]:
        """Robots on the bus that the stage needs a policy on and have none deployed. A robot
        whose place the simulator's compliant partner takes is not on the bus and needs none:
        a policy can then be evaluated alone, with the partner (as Stage 1 trained it)."""
        with self.guard:
            needed = self.stage.policy_robots if self.stage is not None else ()
            return [r for r in needed if r not in self.policies and r in self.access.online]

    def pause(self, client: str, robot: str, duration_s: float | None = None) -> None:
        """Hold `robot` for `duration_s` (None: until resume), whatever drives it."""
        with self.guard:
            self.access.check_client(client)
            self.access.check_robot(robot)
            self.pauses.start(robot, duration_s, self.clock())

    def pause_left(self) -> dict[str, float]:
        """robot -> seconds of pause left (-1 until resumed)."""
        with self.guard:
            return self.pauses.left(self.clock())

    def resume(self, client: str, robot: str) -> None:
        with self.guard:
            self.access.check_robot(robot)
            self.pauses.resume(robot, self.clock())

    def run_policy(
        self, client: str, robot: str, policy: str, token: str = "", description: PolicyDescription | None = None
    ) -> None:
        """Deploy a policy node on a robot nobody holds: the console then commands the robot
        with the node's proposals, through the same limits; silence for 200 ms stops it.
        `description` is what the node said it is (recorded with episodes)."""
        with self.guard:
            self.deployed.run(client, robot, policy, token, description)

    def check_deploy(self, client: str, robot: str, policy: str, token: str = "") -> None:
        """Raise unless `client` may deploy `policy` on `robot` now (changes nothing)."""
        with self.guard:
            self.deployed.check(client, robot, policy, token)

    def stop_policy(self, client: str, robot: str) -> None:
        with self.guard:
            self.deployed.stop(robot)

    def offer_policy_action(self, policy: str, robot: str, action: np.ndarray, stamp_ns: int = 0) -> bool:
        """A policy node's proposal answering the state stamped `stamp_ns`; True if used."""
        with self.guard:
            return self.deployed.offer(policy, robot, action, self.clock(), stamp_ns)

    def estop_all(self, client: str, reason: str = "operator") -> None:
        """Stop both robots now and latch. Whoever held control loses it and every deployed policy
        is stopped, so that nothing is left that could move a robot once the stop is reset."""
        with self.guard:
            if self.latch.engage():
                self._emit("estop", client=client, reason=reason)
            holder = self.holder
            if holder is not None:
                self.control.holder = None
                self._emit("control_released", robot=holder.robot, operator=holder.operator, reason="estop")
            for robot in list(self.policies):
                self.deployed.end(robot, "estop")
            self.inputs.forget_devices()
            for robot in self.robots:
                self.commands.stop(robot)

    def reset_estop(self, client: str, token: str = "", operator: str = "") -> None:
        """Unlatch the e-stop. The robots keep holding: nobody holds control and no policy is
        deployed after a stop, so motion resumes only when someone takes control or deploys."""
        with self.guard:
            self.access.check_client(client)
            self.access.check_token(client, token, "reset the emergency stop")
            if self.latch.reset():
                self._emit("estop_reset", client=client, operator=operator.strip())

    def select_source(self, client: str, source: str) -> None:
        with self.guard:
            self.control.require(client)
            self.inputs.select(source, self.clock())
            self._emit("source_selected", source=source, client=client)

    def add_replay(self, replay: ReplayInput) -> None:
        with self.guard:
            self.inputs.replays[replay.name] = replay

    def offer_device_command(self, device: str, robot: str, action: np.ndarray) -> None:
        """A teleop device's command; used only if the device is the source of the held robot."""
        with self.guard:
            held = self.holder is not None and robot == self.holder.robot
            self.inputs.offer_device(device, action, self.clock(), held)

    def browser_targets(self, client: str, indices: list[int], values: np.ndarray) -> None:
        with self.guard:
            self.control.require(client)
            self.inputs.browser.set_targets(indices, np.asarray(values, dtype=float))

    def browser_nudge(self, client: str, velocity: np.ndarray, duration_s: float = 0.3) -> None:
        with self.guard:
            self.control.require(client)
            self.inputs.browser.set_nudge(np.asarray(velocity, dtype=float), self.clock(), duration_s)

    def tick(self) -> dict[str, np.ndarray]:
        """The commands to publish now, per robot. Robots not in the result get nothing."""
        return {robot: ticked.action for robot, ticked in self.tick_detailed().items()}

    def tick_detailed(self) -> dict[str, TickedCommand]:
        """tick() with what each command came from, for the recorder."""
        with self.guard:
            holder = self.holder
            held = None if holder is None else HeldRobot(holder.robot, self.inputs.current(), not holder.override)
            now = self.clock()
            self.deployed.note_silence(now)
            return self.commands.tick(now, self.latch.engaged, self.pauses, self.policies, held, self.interventions)

    def input_fresh(self) -> bool:
        with self.guard:
            return self.holder is not None and self.inputs.fresh(self.clock())

    def drain_events(self) -> list[CoreEvent]:
        with self.guard:
            return self.events.drain()

    def note_event(self, kind: str, **detail: str) -> None:
        """An event from beside the core (episodes), published and recorded with the core's own."""
        with self.guard:
            self._emit(kind, **detail)
