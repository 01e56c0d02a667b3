"""A scripted stand-in for the Stage-3 operator: watches a joint rollout of two policies and
intervenes on one robot only near a coordination failure, on only the dims that need it.

- The partner, holding its side, is stalled (base and arms still for STALL_S) or paused while the
  watched robot's base moves the shared object on, off the table (LIFTED_M above where it
  rested): correct the base (dims 0-2) to a stop until the partner, moving again, has made up
  the distance the watched robot went on without it (CAUGHT_UP_M; mirrored on the tablecloth,
  where they move apart), then move with it while handing back; or until the partner's own move
  is over (it stops again), or it stands, unpaused, for GIVE_UP_S. The pair is in phase again
  and the policy takes the base back. Moving with the partner from its first step instead ran
  away with a partner that follows (pi_B(2) learned to): each followed the other, and a Stage-3
  episode carried the board 0.87 m, off the table.
- The watched robot's base carries the painting on with the board's centre within
  TABLE_EDGE_STOP_M of the table's edge (where the Stage-2 demonstrator stops: a board let go
  past the edge falls; pi_A(1) against a partner that follows carried it 0.4 m and more, past the
  edge at 0.36 m): stop the base (dims 0-2) until the board is down or the robot let go.
- The object tilts past TILT_RAD while both robots hold it off the table (painting, LIFTED_M
  above its rest height): hold the watched robot's arms where they were until the partner has
  caught up (tilt back under half of it).
- The watched robot opens its grippers while the object is still off the table and the partner
  holds its side (premature release, the paper's failure at place; typically the partner is
  late and its side still up): hold the grippers closed and the arms where they were, lowering
  them as the partner lowers (no further than the placing pose); on the painting, while the
  partner is not paused and its base stands, also lead the lowering at the demonstrators' rate
  down to the placing pose (a learned partner lowers with the load it feels, and waits while it
  does not: held still, the pair would wait on each other; LEADS_LOWERING). Until the object is
  down and the partner has stopped lowering, or the partner stands still, unpaused, for
  GIVE_UP_S after the lead is done (it will not lower: hand back, and step in on it again only
  once the partner has moved on, its base MOVED_M or an arm joint MOVED_RAD from where it
  stood: a jitter in place is no move). Once it is down and the watched robot's shoulders have
  been at rest for STALL_S (not while its side still comes down), it lets go itself, arms still,
  and hands back HAND_BACK_S after it has let go. Once the partner has let go, it puts its own
  side down alone (led to the placing pose) and lets go there, at rest.
- The watched robot lowers its side while the object is lifted and the partner, still holding,
  is stalled or paused (a phase mismatch at place; on the tablecloth, one side lowering while the
  other holds the cloth up): hold its arms up with the partner's and lower them as it lowers,
  until the same.
- The partner has let go while the watched robot, after they lifted it together, still holds
  the object up on its own for GIVE_UP_S: hold the grippers closed, lead its side down alone to
  the placing pose and let go there.
- Before the pair has first lifted together, the watched robot lifts while the partner does
  not hold its side yet, or holds it but is paused: hold its arms down until the partner holds
  it, unpaused (or the robot lets go).

A correction under way grows when a failure of dims it does not hold yet begins: a release takes
the grippers on (and the arms), a lowering alone during a base correction takes the arms on, a
carry on towards the table's edge takes the base on (stopped; the correction keeps its rule),
and the object held up alone after the partner let go turns a correction that does not put it
down into one that does.
Dims it held keep their targets; the dims it takes on are held from where they are then.

A corrector made with a `reaction_s` steps in on a pause it is told of only once the pause has
lasted that long: a person who pressed Pause still takes a moment to take the robot over, and
meanwhile the watched robot carries on and feels its stopped partner in its own arm torques
(what a policy can learn to react to; stepped in at the pause's first tick, the corrections all
begin at states that show nothing of it). Its bookkeeping (where the bases stood when the
partner last moved) starts at the pause itself, as a person knows when they pressed it.

It hands back once the pair is in phase again and has stayed so for HAND_BACK_S. Like a person
watching, it reads the robots' published states and the simulator's privileged EnvState; the
console records only the dims corrected (the intervention mask). Pure logic: ScriptedOperator
sends its targets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from policies.scripted import LIFT_RAD, PHASES
from server.eval.checkpoints import DOWN_M, OBJECT_PREFIX, board_tilt, holding_sides, table_edge_margin
from server.protocol import messages as m
from server.protocol.layout import (
    ACTION_HIGH,
    ACTION_LOW,
    BASE,
    GRASP_ARM,
    LEFT_ARM,
    LEFT_GRIPPER,
    RIGHT_ARM,
    RIGHT_GRIPPER,
)

from .demonstrator import MIRROR_X, TABLE_EDGE_STOP_M, TICK_S, object_height, partner_base_command

ARMS = (*LEFT_ARM, *RIGHT_ARM)
GRIPPERS = (LEFT_GRIPPER, RIGHT_GRIPPER)
SHOULDERS = (LEFT_ARM[1], RIGHT_ARM[1])  # the shoulder lift: negative velocity raises the hands
MOVING = 0.03  # m/s of base speed
STILL_JOINTS = 0.02  # rad/s of the fastest arm joint: the arms are still
TILT_RAD = 0.12
HAND_BACK_S = 0.3
STALL_S = 0.3  # the partner still this long while the watched robot carries: stalled
GIVE_UP_S = 1.0  # unpaused and still this long: the partner will not move on, hand back
CAUGHT_UP_M = 0.01  # the partner within this of making up the distance the watched robot went on
MOVED_M, MOVED_RAD = 0.02, 0.05  # the partner's base or any arm joint this far from where it stood: it moved
CARRYING_S = 0.1  # the watched robot's base moving this long: it is carrying on (not a jolt)
LIFTING = 0.05  # rad/s of shoulder lift
LIFTED_M = 0.02  # the board this far above where it rested: off the table
OPENING = 0.5  # /s of gripper closure falling: opening (it lets go below 0.4, ~0.25 s later)
LOWERING_S = 0.1  # the watched robot's shoulders lowering this long: it is lowering (not a jolt)
PLACED_SHOULDER = GRASP_ARM[1]  # the shoulder lift with the hands at the table: the object put down
# Whether a held release leads the lowering: the board's weight reaches the partner's arm
# torques, so a learned partner can follow it down; the cloth's hardly does, and leading only
# lowers one side alone (the tablecloth's Stage 3 showed A led down while pi_B(2) held its side
# up for 20 s).
LEADS_LOWERING = {"painting": True, "tablecloth": False}


@dataclass(frozen=True)
class Correction:
    dims: tuple[int, ...]
    reason: str  # partner_stalled, at_table_edge, tilt, release_early, lower_alone, held_alone, lift_alone


RELEASE_EARLY = Correction(tuple(sorted((*ARMS, *GRIPPERS))), "release_early")
AT_TABLE_EDGE = Correction(BASE, "at_table_edge")
HELD_ALONE = Correction(RELEASE_EARLY.dims, "held_alone")
# Corrections that put the object down (with the partner, or alone once it let go).
PLACING = ("release_early", "lower_alone", "held_alone")


class Corrector:
    def __init__(self, task: str, robot: str = "A", partner: str = "B", reaction_s: float = 0.0) -> None:
        if not 0.0 <= reaction_s < GIVE_UP_S:
            raise ValueError(f"reaction_s must be in [0, {GIVE_UP_S}) s, got {reaction_s}")
        self.task, self.robot, self.partner = task, robot, partner
        self.reaction_s = reaction_s
        self._paused_s = 0.0  # how long the partner has been paused, as told
        self.active: Correction | None = None
        self.corrections: list[tuple[Correction, int]] = []  # what it did, and at which tick it began
        self._frozen: np.ndarray | None = None  # the watched robot's pose when the correction began
        self._calm_s = 0.0
        self._letting_go = False  # a placing correction opens the grippers before it hands back
        # A placing correction handed back because the partner would not lower: not again until the
        # partner moves (stepping in again would only record the same stall as more interventions).
        self._partner_wont_lower = False
        self._partner_pose_given_up: np.ndarray | None = None  # the partner's pose then
        self._tick = 0
        self._partner_still_s = 0.0
        self._partner_resumed = False
        self._base_still_s = 0.0
        # Both bases (x, y) when the partner last moved: what a base correction measures the
        # partner's catching up from.
        self._bases_when_partner_moved = (np.zeros(2), np.zeros(2))
        self._caught_up = False
        self._lifted_together = False
        self._own_moving_s = 0.0
        self._own_lowering_s = 0.0
        self._own_arms_still_s = 0.0  # the watched robot's shoulders at rest this long
        self._rest_z: float | None = None  # the object's height when the corrector started watching
        self._edge_margin = np.inf  # the board's centre to the table's edge, the tick before
        self._nearing_edge = False  # ... and it is within TABLE_EDGE_STOP_M, closer than then
        self._alone_up_s = 0.0  # the watched robot alone holds the object up, after lifting it together
        self._follow = np.zeros(3)  # base velocity that moves with the partner (watched robot's frame)
        self._partner_shoulders = np.zeros(2)  # the partner's shoulder lifts now
        self._partner_shoulders_then = np.zeros(2)  # ... when the correction began
        lower_s = next(phase.seconds for phase in PHASES[task] if phase.name == "lower")
        self._lead_step = LIFT_RAD / lower_s * TICK_S  # rad per tick: the demonstrators' lowering
        self._lead = 0.0  # rad the correction has lowered the shoulders by, leading the partner
        self._lead_idle_s = 0.0  # time since the lead reached the placing pose (or could not go on)

    def _observe(self, own: m.RobotState, partner: m.RobotState, paused: bool) -> None:
        """Advance the motion timers, every tick whether or not a correction is active."""
        own_speed = float(np.hypot(own.velocity[0], own.velocity[1]))
        self._own_moving_s = self._own_moving_s + TICK_S if own_speed > MOVING else 0.0
        lowering = min(own.velocity[i] for i in SHOULDERS) > LIFTING
        self._own_lowering_s = self._own_lowering_s + TICK_S if lowering else 0.0
        resting = max(abs(own.velocity[i]) for i in SHOULDERS) < LIFTING
        self._own_arms_still_s = self._own_arms_still_s + TICK_S if resting else 0.0
        partner_base = float(np.hypot(partner.velocity[0], partner.velocity[1]))
        partner_arms = float(np.abs(np.asarray(partner.velocity)[list(ARMS)]).max())
        self._partner_still_s = (
            self._partner_still_s + TICK_S if partner_base < MOVING / 3 and partner_arms < STILL_JOINTS else 0.0
        )
        correcting_base = self.active is not None and self.active.reason == "partner_stalled"
        if self._partner_still_s == 0.0 and not paused and not correcting_base:
            self._bases_when_partner_moved = (np.array(own.position[:2]), np.array(partner.position[:2]))
        if self._partner_wont_lower:  # until it has moved on: a jitter in place is no move
            assert self._partner_pose_given_up is not None
            moved = np.abs(np.asarray(partner.position) - self._partner_pose_given_up)
            self._partner_wont_lower = moved[list(BASE[:2])].max() < MOVED_M and moved[list(ARMS)].max() < MOVED_RAD

    def _observe_edge(self, env: m.EnvState) -> None:
        """Whether the painting's board is near the table's edge and going towards it (the cloth
        stays over its table)."""
        margin = table_edge_margin(env.object_pose) if self.task == "painting" and len(env.object_pose) == 7 else np.inf
        self._nearing_edge = margin < TABLE_EDGE_STOP_M and margin < self._edge_margin
        self._edge_margin = margin

    def _observe_alone(self, env: m.EnvState) -> None:
        """How long the watched robot has held the object up alone, after lifting it together."""
        holders = self._holders(env)
        alone = self._lifted_together and self._lifted(env) and self.robot in holders and self.partner not in holders
        self._alone_up_s = self._alone_up_s + TICK_S if alone else 0.0

    def _carrying_to_edge(self, env: m.EnvState) -> bool:
        """The watched robot's base carries the lifted painting on towards the table's edge, near it."""
        return (
            self._lifted(env)
            and self.robot in self._holders(env)
            and self._own_moving_s >= CARRYING_S
            and self._nearing_edge
        )

    def _failure(self, own: m.RobotState, partner: m.RobotState, env: m.EnvState, paused: bool) -> Correction | None:
        partner_still = self._partner_still_s >= STALL_S
        holders = self._holders(env)
        if self._rest_z is None:
            self._rest_z = object_height(env)
        lifted = self._lifted(env)
        both_hold = {self.robot, self.partner} <= holders
        if lifted and both_hold and (paused or partner_still) and self._own_moving_s >= CARRYING_S:
            return Correction(BASE, "partner_stalled")
        if self._carrying_to_edge(env):
            return AT_TABLE_EDGE
        if self._alone_up_s >= GIVE_UP_S:
            return HELD_ALONE
        if lifted and both_hold and board_tilt(env.object_pose) > TILT_RAD:
            return Correction(ARMS, "tilt")
        if self._releasing(own, env):
            return RELEASE_EARLY
        if self._lowering_alone(env, paused):
            return Correction(ARMS, "lower_alone")
        lifting = max(-own.velocity[i] for i in SHOULDERS) > LIFTING
        alone = self.partner not in holders or paused  # its side not held yet, or held by a paused partner
        if not self._lifted_together and self.robot in holders and alone and lifting:
            return Correction(ARMS, "lift_alone")
        self._lifted_together |= lifting and both_hold
        return None

    def _made_up_distance(self, own: m.RobotState, partner: m.RobotState) -> bool:
        """The partner has moved, in the direction the watched robot went on without it (mirrored
        in x where the pair moves apart), as far as it went."""
        own_then, partner_then = self._bases_when_partner_moved
        lost = np.array(own.position[:2]) - own_then
        if MIRROR_X[self.task]:
            lost[0] = -lost[0]
        distance = float(np.hypot(*lost))
        if distance < CAUGHT_UP_M:
            return True
        made_up = float(np.dot(np.array(partner.position[:2]) - partner_then, lost / distance))
        return made_up >= distance - CAUGHT_UP_M

    def _resolved(
        self, correction: Correction, own: m.RobotState, partner: m.RobotState, env: m.EnvState, paused: bool
    ) -> bool:
        if correction.reason == "partner_stalled":
            moving = float(np.hypot(partner.velocity[0], partner.velocity[1])) > MOVING / 3
            self._partner_resumed |= moving and not paused
            # Its move is over (it stopped again), or it never came: still, unpaused, for GIVE_UP_S.
            self._base_still_s = 0.0 if moving or paused else self._base_still_s + TICK_S
            gave_up = self._base_still_s >= GIVE_UP_S
            self._caught_up |= self._partner_resumed and self._made_up_distance(own, partner)
            return self._caught_up or (self._partner_resumed and not moving) or gave_up
        if correction.reason == "tilt":
            return board_tilt(env.object_pose) < TILT_RAD / 2
        holders = self._holders(env)
        if correction.reason == "at_table_edge":
            return self._down(object_height(env)) or self.robot not in holders
        if correction.reason in PLACING:
            # Down with the partner's lowering over (a board still levered up on its side springs
            # back when let go), or it will not lower; once it let go, down alone.
            if self.partner not in holders:  # it let go: the side this robot holds goes down, alone
                return self._down(object_height(env)) or self._lead_idle_s >= GIVE_UP_S
            settled = self._partner_still_s >= STALL_S
            led = correction.reason != "release_early" or self._lead_idle_s >= GIVE_UP_S  # a lead waits for B
            stuck = self._partner_still_s >= GIVE_UP_S and not paused and led
            return (self._down(object_height(env)) and settled) or stuck
        return (self.partner in holders and not paused) or self.robot not in holders

    def _lowering_alone(self, env: m.EnvState, paused: bool) -> bool:
        """The watched robot lowers the lifted object while the partner, holding it, is stalled
        or paused."""
        lifted = self._lifted(env)
        both_hold = {self.robot, self.partner} <= self._holders(env)
        placing_stalled = (paused or self._partner_still_s >= STALL_S) and not self._partner_wont_lower
        return lifted and both_hold and placing_stalled and self._own_lowering_s >= LOWERING_S

    def _escalation(self, env: m.EnvState, own: m.RobotState, paused: bool) -> Correction | None:
        """A failure of dims the correction under way does not hold yet: it grows to take them on
        (a person adds them to the same intervention rather than handing back first)."""
        assert self.active is not None
        found = None
        if self.active.reason != "release_early" and self._releasing(own, env):
            found = RELEASE_EARLY
        elif not set(ARMS) <= set(self.active.dims) and self._lowering_alone(env, paused):
            found = Correction(ARMS, "lower_alone")
        elif self.active.reason not in PLACING and self._alone_up_s >= GIVE_UP_S:
            found = HELD_ALONE
        elif not set(BASE) <= set(self.active.dims) and self._carrying_to_edge(env):
            found = AT_TABLE_EDGE  # the correction under way keeps its rule, with the base still
        if found is None:
            return None
        return Correction(tuple(sorted({*self.active.dims, *found.dims})), found.reason)

    def _releasing(self, own: m.RobotState, env: m.EnvState) -> bool:
        """The watched robot opens its grippers on an object still up that the partner holds."""
        opening = min(own.velocity[i] for i in GRIPPERS) < -OPENING
        holders = self._holders(env)
        up = not self._down(object_height(env))
        return opening and {self.robot, self.partner} <= holders and up and not self._partner_wont_lower

    def _lifted(self, env: m.EnvState) -> bool:
        """The object is off the table: LIFTED_M above where it rested (never before that is known)."""
        return self._rest_z is not None and object_height(env) - self._rest_z > LIFTED_M

    def _down(self, height: float) -> bool:
        assert self._rest_z is not None
        return height - self._rest_z < DOWN_M[self.task]

    def _holders(self, env: m.EnvState) -> set[str]:
        return holding_sides(env, OBJECT_PREFIX[self.task])

    def decide(
        self, own: m.RobotState, partner: m.RobotState, env: m.EnvState, paused: bool = False
    ) -> Correction | None:
        """The correction to apply this tick (None: the policy drives alone). `paused`: the
        partner is paused by the console (a person knows: they pressed Pause)."""
        self._tick += 1
        self._paused_s = self._paused_s + TICK_S if paused else 0.0
        self._observe(own, partner, paused)
        self._observe_edge(env)
        self._observe_alone(env)
        self._follow = partner_base_command(self.task, own.position, partner)
        holders = self._holders(env)
        partner_holds = self.partner in holders
        placing = self.active is not None and self.active.reason in PLACING
        if partner_holds or not placing:  # once it let go, its arms (retreating) no longer move the object
            self._partner_shoulders = np.asarray(partner.position, dtype=float)[list(SHOULDERS)]
        grown = self._escalation(env, own, paused) if self.active is not None else None
        if self.active is None or grown is not None:
            # A pause starts a correction only once the corrector has reacted to it.
            reacted = paused and self._paused_s >= self.reaction_s + TICK_S / 2
            found = grown or self._failure(own, partner, env, reacted)
            if found is not None:
                self._take(found, np.asarray(own.position, dtype=float))
            return self.active
        self._lead_down(partner, paused, partner_holds)
        if self._resolved(self.active, own, partner, env, paused):
            # Put down (together, or alone once the partner let go), and this robot's side come to
            # rest (led to the placing pose, or as far as it goes): let go here, arms still, before
            # handing back (a policy that is ahead would lift its arms while its grippers open and
            # drag the object up). Not while its side is still going down: the board's centre is
            # down with one side on the table, and a let-go mid-lowering is no release a policy
            # meets on its own (Stage 1's demonstrators stop at the placing pose, then let go).
            put_down = self.active.reason in PLACING and (self._down(object_height(env)) or not partner_holds)
            self._letting_go |= put_down and self._own_arms_still_s >= STALL_S
            released = self._letting_go and self.robot not in holders
            let_go = released if put_down or self._letting_go else True
            # In phase only once it has let go: HAND_BACK_S with the grippers open is part of the
            # correction (handed back as they opened, the opening was a label for 2 ticks).
            self._calm_s = self._calm_s + TICK_S if let_go else 0.0
            if self._calm_s >= HAND_BACK_S:
                self._partner_wont_lower = self.active.reason in PLACING and not self._letting_go and partner_holds
                self._partner_pose_given_up = np.asarray(partner.position, dtype=float)
                self.active = None
                self._frozen = None
        else:
            self._calm_s = 0.0
        return self.active

    def _take(self, found: Correction, position: np.ndarray) -> None:
        """Begin a correction, or grow the one under way: the dims it held keep their targets,
        the others are held from where they are now (escalated from a base correction, the arms
        are held here, not where they were when the base was taken)."""
        held = set(self.active.dims) if self.active is not None and self._frozen is not None else set()
        if not held:
            self._frozen = position.copy()
        assert self._frozen is not None
        taken = [dim for dim in found.dims if dim not in held]
        self._frozen[taken] = position[taken]
        if not held.intersection(SHOULDERS):
            self._partner_shoulders_then = self._partner_shoulders.copy()
            self._lead = 0.0
        # Grown by the table's edge, a correction keeps its own rule (a held release still leads
        # the board down and lets go), the base held still too; the record says why it grew.
        kept = found.reason
        if self.active is not None and held and found.reason == AT_TABLE_EDGE.reason:
            kept = self.active.reason
        self.active = Correction(found.dims, kept)
        self.corrections.append((found, self._tick))
        self._calm_s = 0.0
        self._lead_idle_s = 0.0
        self._letting_go = False
        self._partner_resumed = False
        self._base_still_s = 0.0
        self._caught_up = False

    def _lead_down(self, partner: m.RobotState, paused: bool, partner_holds: bool) -> None:
        """Lead a held release down to the placing pose while the partner is free to follow (not
        paused, its base not carrying on), and any placing correction once the partner has let go
        (nobody to wait for: this robot puts its side down alone)."""
        carrying = float(np.hypot(partner.velocity[0], partner.velocity[1])) > MOVING / 3
        reason = self.active.reason if self.active is not None else ""
        with_partner = LEADS_LOWERING[self.task] and reason == "release_early" and not (paused or carrying)
        alone = reason in PLACING and not partner_holds
        if not (with_partner or alone) or self._letting_go:
            self._lead_idle_s += TICK_S  # not leading
            return
        assert self._frozen is not None
        shoulders = self._frozen[list(SHOULDERS)] + self._partner_shoulders - self._partner_shoulders_then
        room = float((PLACED_SHOULDER - (shoulders + self._lead)).min())  # lowering raises the angle
        step = min(self._lead_step, max(room, 0.0))
        self._lead += step
        self._lead_idle_s = 0.0 if step > 0 else self._lead_idle_s + TICK_S

    def target(self) -> np.ndarray:
        """The teleop action while correcting: the base stopped until the partner has caught up
        and moving with it after, the arms held where they were (lifting and lowering with
        the partner's shoulders around a release or a lowering out of phase), the grippers
        closed (only the corrected dims count; the policy keeps the others)."""
        assert self._frozen is not None, "no correction is active"
        action = self._frozen.copy()
        base_follows = self.active is not None and self.active.reason == "partner_stalled" and self._caught_up
        action[list(BASE)] = self._follow if base_follows else 0.0
        action[list(GRIPPERS)] = 0.0 if self._letting_go else 1.0
        if self.active and self.active.reason in PLACING:
            # Lift or lower with the partner (its shoulders' change since the correction began),
            # and lower further where this correction leads; but not past the placing pose, hands
            # at the table (the partner lowering its side by 0.35 rad from the lift would push a
            # side already down 0.27 rad into the table).
            held = self._frozen[list(SHOULDERS)]
            shoulders = held + self._partner_shoulders - self._partner_shoulders_then + self._lead
            action[list(SHOULDERS)] = np.minimum(shoulders, np.maximum(held, PLACED_SHOULDER))
        return np.clip(action, ACTION_LOW, ACTION_HIGH)
