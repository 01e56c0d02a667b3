"""Labels proposed from a recorded simulator episode's privileged state (source "auto"); a
person's labels override them (datastore.labels.merge).

- Checkpoints: the task's CheckpointTracker over the recorded /env/state. A reached grasp or
  place checkpoint is synchronized when the two robots grasped (released) the object within the
  task's tolerance of each other; the others are joint conditions (lifted level, carried), so
  reaching them is being in sync.
- Yield/Wait opportunities: each partner pause the console recorded. The other robot responded
  correctly when, at some point from the pause's start until a reaction time after its end, it
  moved at most half as much (over a quarter second) as in the second before the pause, or
  was still: it slowed or waited. Judged from the actions it executed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datastore import channels as ch
from datastore.catalog import EpisodeInfo, read_info
from datastore.decode import decoded, episode_reader
from datastore.labels import AUTO, CheckpointLabel, EpisodeLabels, YieldLabel
from server.protocol import messages as m
from server.protocol.layout import ACTION_DIM, ARM_DOF, BASE, LEFT_ARM, RIGHT_ARM, ROBOT_IDS

from .checkpoints import OBJECT_PREFIX, PARTNER, SYNC_TOLERANCE_S, CheckpointTracker, checkpoints

PER_ROBOT_CHECKPOINTS = ("grasp", "place")  # judged by each robot's own grasp / release time
YIELD_RATIO = 0.5
STILL = 0.01  # motion (rad/s of arm joints plus m/s, rad/s of base) below which a robot is still
REACTION_S = 1.0  # a robot sensing its partner through the object reacts with some lag
WINDOW_S = 0.25
BEFORE_S = 1.0
ARM_DIMS = [*LEFT_ARM, *RIGHT_ARM]
assert len(ARM_DIMS) == 2 * ARM_DOF


class _CheckpointProposer:
    """The task's checkpoints over env states fed in order, and when each side first and last
    held the object (for the per-robot grasp / place sync)."""

    def __init__(self, task: str) -> None:
        self.task = task
        self.tracker = CheckpointTracker(task)
        self.prefix = OBJECT_PREFIX[task]
        self.held: dict[str, tuple[int, int]] = {}  # side -> (first, last) stamp holding the object

    def update(self, state: m.EnvState) -> None:
        self.tracker.update(state)
        for grasp in state.grasps:
            if grasp.target.startswith(self.prefix):
                side = grasp.gripper.split("/")[0]
                first, _ = self.held.get(side, (state.header.stamp_ns, 0))
                self.held[side] = (first, state.header.stamp_ns)

    def labels(self, start_ns: int) -> list[CheckpointLabel]:
        tolerance_ns = SYNC_TOLERANCE_S[self.task] * 1e9
        labels = []
        for reached in self.tracker.reached:
            synced = True
            if reached.name in PER_ROBOT_CHECKPOINTS:
                # The Stage-1 helper holds its side from reset to the end and follows the robot:
                # it is in step by construction, so only the robots' own times are compared.
                robots = [held for side, held in self.held.items() if side != PARTNER]
                if len(robots) == 1 and PARTNER in self.held:
                    synced = True
                elif len(robots) < 2:
                    synced = False
                else:
                    which = 0 if reached.name == "grasp" else 1
                    times = [side[which] for side in robots]
                    synced = max(times) - min(times) <= tolerance_ns
            time_s = (reached.stamp_ns - start_ns) / 1e9
            labels.append(CheckpointLabel(reached.index, reached.name, True, synced, time_s, AUTO))
        for checkpoint in checkpoints(self.task)[len(labels) :]:
            index = len(labels) + 1
            labels.append(CheckpointLabel(index, checkpoint.name, False, False, -1.0, AUTO))
        return labels


class _Executed:
    """A robot's executed actions by stamp, for motion over time windows."""

    def __init__(self, rows: list[tuple[int, list[float]]]) -> None:
        self.stamps = np.array([stamp for stamp, _ in rows], dtype=np.int64)
        self.actions = np.array([action for _, action in rows], dtype=np.float64).reshape(len(rows), ACTION_DIM)

    def motion(self, start_ns: int, end_ns: int) -> float:
        """Mean arm joint speed norm plus base speed over the window."""
        lo = int(np.searchsorted(self.stamps, start_ns, side="left"))
        hi = int(np.searchsorted(self.stamps, end_ns, side="right"))  # both ends included
        if hi - lo < 3:
            return 0.0
        stamps = self.stamps[lo:hi].astype(np.float64) * 1e-9
        actions = self.actions[lo:hi]
        dt = np.maximum(np.diff(stamps), 1e-3)
        arm_speed = np.linalg.norm(np.diff(actions[:, ARM_DIMS], axis=0), axis=1) / dt
        base_speed = np.linalg.norm(actions[1:, list(BASE)], axis=1)
        return float(np.mean(arm_speed + base_speed))

    def slowest_motion(self, start_ns: int, end_ns: int) -> float:
        """The least motion over any WINDOW_S window in [start, end] (50 ms steps)."""
        window, step = int(WINDOW_S * 1e9), 50_000_000
        starts = range(start_ns, max(start_ns + 1, end_ns - window + 1), step)
        return min(self.motion(lo, lo + window) for lo in starts)


def pause_windows(events: list[m.Event]) -> list[tuple[str, int, int]]:
    """(paused robot, start stamp, end stamp) of each partner pause the console recorded."""
    starts: dict[str, int] = {}
    out = []
    for event in events:
        robot = event.detail.get("robot", "")
        if event.kind == "pause_started":
            starts[robot] = event.header.stamp_ns
        elif event.kind == "pause_ended" and robot in starts:
            out.append((robot, starts.pop(robot), event.header.stamp_ns))
    return out


class ProposalBuilder:
    """Labels proposed from one pass over a recording: `feed` it every message on `topics` in
    log-time order (the review app does so during the pass that builds its timeline), then
    call `labels`. Env states are used as they come and not kept, so a long cloth episode does
    not sit in memory."""

    def __init__(self, info: EpisodeInfo) -> None:
        self.info = info
        self.topics: tuple[str, ...] = (ch.ENV_STATE.key(), ch.EVENTS.key(), *(ch.EXECUTED.key(r) for r in ROBOT_IDS))
        self._checkpoints = _CheckpointProposer(info.task) if info.task in OBJECT_PREFIX else None
        self._saw_env = False
        self._events: list[m.Event] = []
        self._executed: dict[str, list[tuple[int, list[float]]]] = {robot: [] for robot in ROBOT_IDS}

    def feed(self, topic: str, message: object) -> None:
        """One recorded message, decoded (datastore.decode)."""
        if isinstance(message, m.EnvState):
            self._saw_env = True
            if self._checkpoints is not None:
                self._checkpoints.update(message)
        elif isinstance(message, m.Event):
            self._events.append(message)
        elif isinstance(message, m.ExecutedCommand) and topic in self.topics:
            self._executed[message.header.robot].append((message.header.stamp_ns, message.action))

    def labels(self) -> EpisodeLabels:
        proposed_checkpoints: list[CheckpointLabel] = []
        if self._saw_env and self._checkpoints is not None:
            proposed_checkpoints = self._checkpoints.labels(self.info.start_ns)
        complete = bool(proposed_checkpoints) and all(c.reached for c in proposed_checkpoints)
        return EpisodeLabels(
            outcome=("success" if complete else "failure") if proposed_checkpoints else "",
            method=method_of(self.info),
            checkpoints=proposed_checkpoints,
            yields=self._yields(),
        )

    def _yields(self) -> list[YieldLabel]:
        executed = {robot: _Executed(rows) for robot, rows in self._executed.items()}
        labels: list[YieldLabel] = []
        start_ns = self.info.start_ns
        for robot, begin, end in pause_windows(self._events):
            responder = "A" if robot == "B" else "B"
            before = executed[responder].motion(begin - int(BEFORE_S * 1e9), begin)
            slowest = executed[responder].slowest_motion(begin, end + int(REACTION_S * 1e9))
            correct = slowest < STILL or slowest <= YIELD_RATIO * before
            labels.append(
                YieldLabel(len(labels) + 1, responder, (begin - start_ns) / 1e9, (end - start_ns) / 1e9, correct, AUTO)
            )
        return labels


def method_of(info: EpisodeInfo) -> str:
    """'pi-A + pi-B': the deployed policies (checkpoint file names where there are any)."""
    names = []
    for robot in ("A", "B"):
        policy = info.policies.get(robot)
        if policy:
            names.append(Path(policy["checkpoint"]).name if policy.get("checkpoint") else policy["policy"])
    return " + ".join(names) or "(no policy)"


def propose(path: Path, info: EpisodeInfo | None = None) -> EpisodeLabels:
    """Labels proposed for one episode; checkpoints only where the task has them and the
    recording has environment state."""
    builder = ProposalBuilder(info or read_info(path))
    with open(path, "rb") as stream:
        for topic, _, _, message in decoded(episode_reader(stream), list(builder.topics)):
            builder.feed(topic, message)
    return builder.labels()
