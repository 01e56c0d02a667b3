"""The console core: the control lock, teleop routing, limits and e-stop, as a plain object.

The viser panels and the Zenoh operator API both call these methods, so a browser, a script
and a test do the same thing the same way. No viser, no Zenoh here: the node (node.py) feeds
states and inputs in, calls tick() at the control rate and publishes what it returns.

Rules: at most one holder at a time, of one robot; taking it from someone needs force=True;
once a collection stage is chosen, taking a robot the stage does not teleoperate needs
override=True and is a safety override (recorded, never a training label); a holder's control
ends when its client goes; commands pass CommandLimiter; e-stop stops both robots, ends every
holder's control and policy deployment, and latches until reset_estop(); a reset by itself
restarts nothing (IEC 60204-1): motion needs a fresh take_control or run_policy. A robot nobody
holds gets no commands (it holds).
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from server.protocol.layout import ACTION_DIM, BASE, ROBOT_IDS
from server.protocol.messages import DeploymentVariation, PolicyDescription
from server.protocol.stages import StageRules, stage_rules
from server.teleop.inputs import BrowserInput, BusDeviceInput, ReplayInput, stop_action

from .limits import CONTROL_HZ, CommandLimiter

BROWSER = "browser"


@dataclass(frozen=True)
class Holder:
    client: str
    operator: str
    robot: str
    since_s: float
    override: bool = False  # a robot the stage does not teleoperate: its commands are not labels


@dataclass(frozen=True)
class Pause:
    start_s: float
    until_s: float | None  # None: until resumed
    planned_s: float | None


MAX_PAUSE_S = 60.0


@dataclass(frozen=True)
class CoreEvent:
    kind: str
    detail: dict[str, str]


ALL_HUMAN_DIMS = np.ones(ACTION_DIM, dtype=bool)
NO_HUMAN_DIMS = np.zeros(ACTION_DIM, dtype=bool)


@dataclass(frozen=True)
class TickedCommand:
    """One robot's command of one tick: what is sent, the operator's input it came from (within
    the per-dim bounds, before the per-step clamp; None for a console-made stop), and which dims
    a person drove (the intervention mask)."""

    action: np.ndarray
    operator: np.ndarray | None
    human_dims: np.ndarray
    label: bool = True  # False while a safety override drives it
    policy: np.ndarray | None = None  # the deployed policy's action used (within bounds, before the clamp)


class VariationLimits(Protocol):
    speed_low: float
    speed_high: float
    noise_std_max: float
    delay_ticks_max: int


class ControlError(Exception):
    """A refused operator action; `code` is stable for scripts, the message is for people."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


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
        self.tick_s = 1.0 / control_hz
        self.token = token
        self.limiter = limiter or CommandLimiter()
        self.clock = clock
        self._lock = threading.RLock()
        self.holder: Holder | None = None
        self.estop = False
        self.clients: dict[str, str] = {}  # client id -> kind ("browser", "api")
        self.online: set[str] = set()
        self.measured: dict[str, np.ndarray] = {}
        self.source = BROWSER
        self.devices: dict[str, BusDeviceInput] = {}
        self.browser = BrowserInput()
        self.replays: dict[str, ReplayInput] = {}
        self.last_command: dict[str, np.ndarray] = {}
        self.policies: dict[str, BusDeviceInput] = {}  # robot -> the policy node deployed on it
        self.deployments: dict[str, PolicyDescription] = {}  # robot -> what that node said it is
        self._pending_stop: set[str] = set()
        self.correction = ALL_HUMAN_DIMS.copy()  # dims the holder corrects (a policy keeps the rest)
        self.paused: dict[str, Pause] = {}
        self.stage: StageRules | None = None  # None: no stage chosen yet, any robot may be teleoperated
        self._events: list[CoreEvent] = []
        self._reseed: set[str] = set()  # robots whose next state is the first of a reset scene
        self.reset_ns = 0  # stamp of the backend's latest scene reset

    # ------------------------------------------------------------------ clients
    def client_connected(self, client: str, kind: str) -> None:
        with self._lock:
            self.clients[client] = kind

    def client_gone(self, client: str, reason: str = "client_gone") -> None:
        with self._lock:
            self.clients.pop(client, None)
            if self.holder is not None and self.holder.client == client:
                self._release(reason)

    def client_unresponsive(self, client: str) -> None:
        """The client is connected but stopped answering (a frozen tab): it loses control, and
        may take it again once it answers."""
        with self._lock:
            if self.holder is not None and self.holder.client == client:
                self._release("client_unresponsive")

    # ------------------------------------------------------------------ robots
    def robot_online(self, robot: str, online: bool) -> None:
        """A robot's liveliness token came or went: raised as robot_online / robot_offline (the
        recorder keeps the spans; the reader never lets a sample cross one)."""
        with self._lock:
            if online:
                if robot not in self.online:
                    self.online.add(robot)
                    self._emit("robot_online", robot=robot)
                return
            if robot in self.online:
                self._emit("robot_offline", robot=robot)
            self.online.discard(robot)
            self.measured.pop(robot, None)
            if self.holder is not None and self.holder.robot == robot:
                self._release("robot_offline")
            if robot in self.policies:
                self._end_policy(robot, "robot_offline")

    def ready_robots(self) -> list[str]:
        """Robots that can be taken: on the bus (liveliness) with a state received."""
        with self._lock:
            return sorted(r for r in self.online if r in self.measured)

    def update_state(self, robot: str, position: np.ndarray, stamp_ns: int = 0) -> None:
        with self._lock:
            self.measured[robot] = np.asarray(position, dtype=float)
            if robot in self._reseed and stamp_ns >= self.reset_ns:  # the first state of a reset world
                self._reseed.discard(robot)
                if robot in self.last_command:
                    self._start_from_measured(robot, browser=self.holder is not None and self.holder.robot == robot)

    def scene_reset(self, stamp_ns: int) -> None:
        """The backend reset its scene at `stamp_ns` (its reset event, or the first state that
        reports hold_reason "reset": whichever comes first, as they travel apart). Each robot's
        next command starts from the pose its state of the new world reports, not from the last
        command of the world that is gone (which the step limit would drag the first commands
        towards); proposals answering the old world are dropped, and later ones ignored."""
        with self._lock:
            if stamp_ns <= self.reset_ns:
                return
            self.reset_ns = stamp_ns
            self._reseed = set(self.robots)
            for source in self.policies.values():
                if source.stamp_ns < stamp_ns:
                    source.forget()

    # ------------------------------------------------------------------ control lock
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
        with self._lock:
            if not operator.strip():
                raise ControlError("no_operator", "name yourself to take control")
            if correction is not None:
                self._check_dims(correction)
            self._check_request(client, robot, token, "take control")
            self._check_no_estop("take control")
            is_override = self.stage is not None and not self.stage.is_label(robot)
            if is_override and not override:
                assert self.stage is not None
                raise ControlError(
                    "not_teleoperated",
                    f"{self.stage.title} does not teleoperate robot {robot}; take it only as a safety override"
                    " (recorded, never a training label)",
                )
            current = self.holder
            if current is not None and current.client != client and not force:
                raise ControlError("held", f"robot {current.robot} is held by {current.operator}; force to take over")
            if current is not None:
                if current.robot != robot:
                    self._hand_back(current)
                if current.client != client:
                    self._emit(
                        "control_forced",
                        robot=current.robot,
                        from_operator=current.operator,
                        to_operator=operator.strip(),
                    )
            if current is None or current.client != client:
                self.source = BROWSER  # each holder picks their own device; the browser is the default
            self.holder = Holder(client, operator.strip(), robot, self.clock(), is_override)
            self.correction = ALL_HUMAN_DIMS.copy()  # a new holder corrects everything until they choose
            if correction is not None:
                self.correction = np.zeros(ACTION_DIM, dtype=bool)
                self.correction[correction] = True
                self._emit("correction_selected", robot=robot, dims=",".join(map(str, sorted(set(correction)))))
            if robot in self.policies and robot in self.last_command:
                # An intervention on a policy rollout: start from the command the robot runs now.
                self.browser.reset_to(self.last_command[robot])
                dims = ",".join(str(d) for d in np.flatnonzero(self.correction))
                self._emit("intervention_started", robot=robot, operator=operator.strip(), dims=dims)
            else:
                self._start_from_measured(robot)
            self._pending_stop.discard(robot)
            for replay in self.replays.values():
                replay.started_s = None
            self._emit("control_taken", robot=robot, operator=self.holder.operator, client=client, source=self.source)
            if is_override:
                self._emit("safety_override", robot=robot, operator=self.holder.operator, stage=self.stage_name)
            return self.holder

    # ------------------------------------------------------------------ stages
    @property
    def stage_name(self) -> str:
        return self.stage.name if self.stage is not None else ""

    def set_stage(self, client: str, stage: str, robot: str = "") -> StageRules:
        """Choose the collection stage (server.protocol.stages): it decides which robot is
        teleoperated (its commands are labels; `robot` picks it where the stage allows, e.g. B in
        stage 1) and which must run policies for an episode."""
        with self._lock:
            if client not in self.clients:
                raise ControlError("unknown_client", f"client {client!r} is not connected")
            try:
                rules = stage_rules(stage, robot)
            except ValueError as error:
                raise ControlError("invalid", str(error)) from None
            holder = self.holder
            if holder is not None and not rules.is_label(holder.robot) and not holder.override:
                raise ControlError(
                    "held",
                    f"{holder.operator} holds robot {holder.robot}, which {rules.title} does not teleoperate;"
                    " release it first",
                )
            if holder is not None and rules.is_label(holder.robot) and holder.override:
                self.holder = Holder(holder.client, holder.operator, holder.robot, holder.since_s, False)
            if self.stage != rules:
                self.stage = rules
                self._emit("stage_selected", stage=rules.name, teleoperated=rules.teleoperated, client=client)
            return rules

    def missing_policies(self) -> list[str]:
        """Robots on the bus that the stage needs a policy on and have none deployed. A robot
        whose place the simulator's compliant partner takes is not on the bus and needs none:
        a policy can then be evaluated alone, with the partner (as Stage 1 trained it)."""
        with self._lock:
            if self.stage is None:
                return []
            return [r for r in self.stage.policy_robots if r not in self.policies and r in self.online]

    def _check_request(self, client: str, robot: str, token: str, what: str) -> None:
        """Who may move a robot: a connected client, with the token when one is required, of a
        robot on the bus whose state the console has."""
        if client not in self.clients:
            raise ControlError("unknown_client", f"client {client!r} is not connected")
        self._check_robot(robot)
        self._check_token(token, what)
        if robot not in self.online:
            raise ControlError("robot_offline", f"robot {robot} is not on the bus")
        if robot not in self.measured:
            raise ControlError("robot_offline", f"no state received from robot {robot} yet")

    def _check_robot(self, robot: str) -> None:
        if robot not in self.robots:
            raise ControlError("unknown_robot", f"no robot {robot!r}; robots: {', '.join(self.robots)}")

    def _check_token(self, token: str, what: str) -> None:
        if self.token is not None and not secrets.compare_digest(token.encode(), self.token.encode()):
            raise ControlError("bad_token", f"this console needs an operator token to {what}")

    def _check_no_estop(self, what: str) -> None:
        if self.estop:
            raise ControlError("estopped", f"the emergency stop is engaged; reset it before you {what}")

    def _start_from_measured(self, robot: str, browser: bool = True) -> None:
        """Commands resume from the robot's measured pose with the base still: no jump."""
        start = self.measured[robot].copy()
        start[list(BASE)] = 0.0
        self.last_command[robot] = start
        if browser:
            self.browser.reset_to(start)

    def release(self, client: str) -> None:
        with self._lock:
            self._require_holder(client)
            self._release("released")

    def _release(self, reason: str) -> None:
        holder = self.holder
        if holder is None:
            return
        self.holder = None
        self._hand_back(holder)
        self._emit("control_released", robot=holder.robot, operator=holder.operator, reason=reason)

    def _hand_back(self, holder: Holder) -> None:
        """A robot a person let go of: its deployed policy drives it again (smoothly: its next
        commands pass the per-step clamp from where the person left it), or it stops."""
        if holder.robot in self.policies:
            self._emit("intervention_ended", robot=holder.robot, operator=holder.operator)
        else:
            self._stop_robot(holder.robot)

    def set_correction(self, client: str, dims: list[int]) -> None:
        """The dims the holder corrects; on a robot running a policy the others stay the policy's."""
        with self._lock:
            holder = self._require_holder(client)
            self._check_dims(dims)
            self.correction = np.zeros(ACTION_DIM, dtype=bool)
            self.correction[dims] = True
            self._emit("correction_selected", robot=holder.robot, dims=",".join(map(str, sorted(set(dims)))))

    @staticmethod
    def _check_dims(dims: list[int]) -> None:
        if not dims or any(not 0 <= d < ACTION_DIM for d in dims):
            raise ControlError("invalid", f"correction dims must be a non-empty subset of 0..{ACTION_DIM - 1}")

    # ------------------------------------------------------------------ partner pauses
    def pause(self, client: str, robot: str, duration_s: float | None = None) -> None:
        """Hold `robot` for `duration_s` (None: until resume), whatever drives it."""
        with self._lock:
            if client not in self.clients:
                raise ControlError("unknown_client", f"client {client!r} is not connected")
            self._check_robot(robot)
            if duration_s is not None and not (np.isfinite(duration_s) and 0 < duration_s <= MAX_PAUSE_S):
                raise ControlError("invalid", f"pause duration must be in (0, {MAX_PAUSE_S:g}] s")
            now = self.clock()
            self.paused[robot] = Pause(now, None if duration_s is None else now + duration_s, duration_s)
            self._emit("pause_started", robot=robot, planned_s="" if duration_s is None else f"{duration_s:.3f}")

    def pause_left(self) -> dict[str, float]:
        """robot -> seconds of pause left (-1 until resumed)."""
        with self._lock:
            now = self.clock()
            return {r: -1.0 if p.until_s is None else max(0.0, p.until_s - now) for r, p in self.paused.items()}

    def resume(self, client: str, robot: str) -> None:
        with self._lock:
            self._check_robot(robot)
            if robot not in self.paused:
                raise ControlError("not_paused", f"robot {robot} is not paused")
            self._end_pause(robot, self.clock())

    def _end_pause(self, robot: str, now: float) -> None:
        pause = self.paused.pop(robot)
        planned = "" if pause.planned_s is None else f"{pause.planned_s:.3f}"
        self._emit("pause_ended", robot=robot, planned_s=planned, actual_s=f"{now - pause.start_s:.3f}")

    def _require_holder(self, client: str) -> Holder:
        if self.holder is None or self.holder.client != client:
            who = f"held by {self.holder.operator}" if self.holder else "not held"
            raise ControlError("not_holder", f"you do not hold control ({who})")
        return self.holder

    def _stop_robot(self, robot: str) -> None:
        """Send one command that stops the base where the arms are, then nothing (the robot's
        own watchdog then holds it)."""
        if robot in self.last_command:
            self._pending_stop.add(robot)

    # ------------------------------------------------------------------ policies
    def run_policy(
        self, client: str, robot: str, policy: str, token: str = "", description: PolicyDescription | None = None
    ) -> None:
        """Deploy a policy node on a robot nobody holds: the console then commands the robot
        with the node's proposals, through the same limits; silence for 200 ms stops it.
        `description` is what the node said it is (recorded with episodes)."""
        with self._lock:
            self.check_deploy(client, robot, policy, token)
            if description is not None and description.robot != robot:
                raise ControlError("wrong_robot", f"policy {policy} drives robot {description.robot}, not {robot}")
            self.policies[robot] = BusDeviceInput(policy.strip())
            if description is not None:
                self.deployments[robot] = description
            self._start_from_measured(robot, browser=False)
            self._pending_stop.discard(robot)
            self._emit("policy_started", robot=robot, policy=policy.strip(), client=client)

    def check_deploy(self, client: str, robot: str, policy: str, token: str = "") -> None:
        """Raise unless `client` may deploy `policy` on `robot` now (changes nothing)."""
        with self._lock:
            if not policy.strip():
                raise ControlError("unknown_source", "name the policy node to run")
            self._check_request(client, robot, token, "deploy a policy")
            self._check_no_estop("deploy a policy")
            if self.holder is not None and self.holder.robot == robot:
                raise ControlError("held", f"robot {robot} is held by {self.holder.operator}")

    @staticmethod
    def check_variation(variation: DeploymentVariation, bounds: VariationLimits) -> None:
        problems = []
        if not bounds.speed_low <= variation.speed <= bounds.speed_high:
            problems.append(f"speed {variation.speed:g} outside [{bounds.speed_low:g}, {bounds.speed_high:g}]")
        if variation.noise_std > bounds.noise_std_max:
            problems.append(f"noise_std {variation.noise_std:g} above {bounds.noise_std_max:g}")
        if variation.delay_ticks > bounds.delay_ticks_max:
            problems.append(f"delay_ticks {variation.delay_ticks} above {bounds.delay_ticks_max}")
        if problems:
            raise ControlError("out_of_bounds", "; ".join(problems))

    def stop_policy(self, client: str, robot: str) -> None:
        with self._lock:
            self._check_robot(robot)
            if robot not in self.policies:
                raise ControlError("no_policy", f"no policy runs on robot {robot}")
            self._end_policy(robot, "stopped")

    def _end_policy(self, robot: str, reason: str) -> None:
        policy = self.policies.pop(robot)
        self.deployments.pop(robot, None)
        self._stop_robot(robot)
        self._emit("policy_stopped", robot=robot, policy=policy.device, reason=reason)

    def offer_policy_action(self, policy: str, robot: str, action: np.ndarray, stamp_ns: int = 0) -> bool:
        """A policy node's proposal, answering the state stamped `stamp_ns`; used (True) only
        while that node is deployed on that robot, and never if it answers a world since reset."""
        with self._lock:
            entry = self.policies.get(robot)
            if entry is None or entry.device != policy or stamp_ns < self.reset_ns:
                return False
            entry.offer(action, self.clock(), stamp_ns)
            return True

    # ------------------------------------------------------------------ e-stop
    def estop_all(self, client: str, reason: str = "operator") -> None:
        """Stop both robots now and latch. Whoever held control loses it and every deployed policy
        is stopped, so that nothing is left that could move a robot once the stop is reset."""
        with self._lock:
            already = self.estop
            self.estop = True
            if not already:
                self._emit("estop", client=client, reason=reason)
            holder = self.holder
            if holder is not None:
                self.holder = None
                self._emit("control_released", robot=holder.robot, operator=holder.operator, reason="estop")
            for robot in list(self.policies):
                self._end_policy(robot, "estop")
            for device in self.devices.values():
                device.forget()  # input from before the stop never counts after it
            for robot in self.robots:
                self._stop_robot(robot)

    def reset_estop(self, client: str, token: str = "", operator: str = "") -> None:
        """Unlatch the e-stop. The robots keep holding: nobody holds control and no policy is
        deployed after a stop, so motion resumes only when someone takes control or deploys."""
        with self._lock:
            if client not in self.clients:
                raise ControlError("unknown_client", f"client {client!r} is not connected")
            self._check_token(token, "reset the emergency stop")
            if not self.estop:
                return
            self.estop = False
            self._emit("estop_reset", client=client, operator=operator.strip())

    # ------------------------------------------------------------------ sources
    def select_source(self, client: str, source: str) -> None:
        with self._lock:
            self._require_holder(client)
            if source == BROWSER:
                pass
            elif source.startswith("bus:") and len(source) > 4:
                self.devices.setdefault(source[4:], BusDeviceInput(source[4:]))
            elif source.startswith("replay:") and source[7:] in self.replays:
                self.replays[source[7:]].start(self.clock())
            else:
                known = [BROWSER, *(f"bus:{d}" for d in self.devices), *(f"replay:{r}" for r in self.replays)]
                raise ControlError("unknown_source", f"{source!r}; known: {', '.join(known)}")
            self.source = source
            self._emit("source_selected", source=source, client=client)

    def add_replay(self, replay: ReplayInput) -> None:
        with self._lock:
            self.replays[replay.name] = replay

    def offer_device_command(self, device: str, robot: str, action: np.ndarray) -> None:
        """A teleop device's command; used only if the device is the source of the held robot."""
        with self._lock:
            entry = self.devices.setdefault(device, BusDeviceInput(device))
            if self.holder is not None and robot == self.holder.robot:
                entry.offer(action, self.clock())

    def browser_targets(self, client: str, indices: list[int], values: np.ndarray) -> None:
        with self._lock:
            self._require_holder(client)
            self.browser.set_targets(indices, np.asarray(values, dtype=float))

    def browser_nudge(self, client: str, velocity: np.ndarray, duration_s: float = 0.3) -> None:
        with self._lock:
            self._require_holder(client)
            self.browser.set_nudge(np.asarray(velocity, dtype=float), self.clock(), duration_s)

    def _input(self) -> BrowserInput | BusDeviceInput | ReplayInput:
        if self.source.startswith("bus:"):
            return self.devices[self.source[4:]]
        if self.source.startswith("replay:"):
            return self.replays[self.source[7:]]
        return self.browser

    # ------------------------------------------------------------------ the control tick
    def tick(self) -> dict[str, np.ndarray]:
        """The commands to publish now, per robot. Robots not in the result get nothing."""
        return {robot: ticked.action for robot, ticked in self.tick_detailed().items()}

    def tick_detailed(self) -> dict[str, TickedCommand]:
        """tick() with what each command came from, for the recorder."""
        with self._lock:
            now = self.clock()
            out: dict[str, TickedCommand] = {}
            for robot in sorted(self._pending_stop):
                action = stop_action(self.last_command[robot])
                self.last_command[robot] = action
                out[robot] = TickedCommand(action, None, NO_HUMAN_DIMS)
            self._pending_stop.clear()
            if self.estop:
                return out
            for robot, pause in list(self.paused.items()):
                # Ends on the tick nearest its planned end: a pause lasts its duration within half a
                # control tick when ticks are on time, and within one when a tick is late.
                if pause.until_s is not None and now >= pause.until_s - self.tick_s / 2:
                    self._end_pause(robot, now)
                elif robot not in out and robot in self.last_command:
                    action = self.limiter.apply(stop_action(self.last_command[robot]), self.last_command[robot])
                    self.last_command[robot] = action
                    out[robot] = TickedCommand(action, None, NO_HUMAN_DIMS)
            holder = self.holder
            for robot, policy in self.policies.items():
                if robot not in out and (holder is None or holder.robot != robot):
                    previous = self.last_command[robot]
                    proposed = policy.desired(previous, now)
                    action = self.limiter.apply(proposed, previous)
                    self.last_command[robot] = action
                    out[robot] = TickedCommand(
                        action, None, NO_HUMAN_DIMS, policy=self.limiter.bound(proposed, previous)
                    )
            if holder is None or holder.robot in out:
                return out
            previous = self.last_command[holder.robot]
            operator = self._input().desired(previous, now)
            policy = self.policies.get(holder.robot)
            proposed = None
            if policy is not None:  # an intervention: the person's dims, the policy's elsewhere
                dims = self.correction
                proposed = self.limiter.bound(policy.desired(previous, now), previous)
                desired = np.where(dims, operator, proposed)
            else:
                dims, desired = ALL_HUMAN_DIMS, operator
            command = self.limiter.apply(desired, previous)
            self.last_command[holder.robot] = command
            bounded = self.limiter.bound(operator, previous)
            out[holder.robot] = TickedCommand(command, bounded, dims.copy(), label=not holder.override, policy=proposed)
            return out

    # ------------------------------------------------------------------ views
    def input_fresh(self) -> bool:
        with self._lock:
            if self.holder is None:
                return False
            source = self._input()
            return True if isinstance(source, BrowserInput) else source.fresh(self.clock())

    def drain_events(self) -> list[CoreEvent]:
        with self._lock:
            events, self._events = self._events, []
            return events

    def note_event(self, kind: str, **detail: str) -> None:
        """An event from beside the core (episodes), published and recorded with the core's own."""
        with self._lock:
            self._emit(kind, **detail)

    def _emit(self, kind: str, **detail: str) -> None:
        self._events.append(CoreEvent(kind, detail))
