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

import msgspec
import numpy as np
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import EpisodeInfo, read_info
from datastore.labels import AUTO, CheckpointLabel, EpisodeLabels, YieldLabel
from server.protocol import messages as m
from server.protocol.layout import ARM_DOF, BASE, LEFT_ARM, RIGHT_ARM

from .checkpoints import SYNC_TOLERANCE_S, CheckpointTracker, checkpoints

OBJECT_PREFIX = {"painting": "board", "tablecloth": "cloth"}
PER_ROBOT_CHECKPOINTS = ("grasp", "place")  # judged by each robot's own grasp / release time
YIELD_RATIO = 0.5
STILL = 0.01  # motion (rad/s of arm joints plus m/s, rad/s of base) below which a robot is still
REACTION_S = 1.0  # a robot sensing its partner through the object reacts with some lag
WINDOW_S = 0.25
BEFORE_S = 1.0
ARM_DIMS = [*LEFT_ARM, *RIGHT_ARM]
assert len(ARM_DIMS) == 2 * ARM_DOF


class _Recording:
    def __init__(self, path: Path) -> None:
        self.env: list[m.EnvState] = []
        self.events: list[m.Event] = []
        self.executed: dict[str, list[tuple[int, np.ndarray]]] = {"A": [], "B": []}
        topics = [ch.ENV_STATE.key(), ch.EVENTS.key(), *(ch.EXECUTED.key(r) for r in self.executed)]
        env_decoder = msgspec.json.Decoder(m.EnvState)
        event_decoder = msgspec.json.Decoder(m.Event)
        executed_decoder = msgspec.json.Decoder(m.ExecutedCommand)
        with open(path, "rb") as stream:
            for _, channel, message in make_reader(stream).iter_messages(topics=topics, log_time_order=True):
                if channel.topic == ch.ENV_STATE.key():
                    self.env.append(env_decoder.decode(message.data))
                elif channel.topic == ch.EVENTS.key():
                    self.events.append(event_decoder.decode(message.data))
                else:
                    executed = executed_decoder.decode(message.data)
                    row = (executed.header.stamp_ns, np.array(executed.action))
                    self.executed[executed.header.robot].append(row)


def _side_times(env: list[m.EnvState], prefix: str) -> dict[str, tuple[int, int]]:
    """Side -> (first, last) stamp it held the object."""
    out: dict[str, tuple[int, int]] = {}
    for state in env:
        for grasp in state.grasps:
            if grasp.target.startswith(prefix):
                side = grasp.gripper.split("/")[0]
                first, _ = out.get(side, (state.header.stamp_ns, 0))
                out[side] = (first, state.header.stamp_ns)
    return out


def propose_checkpoints(task: str, env: list[m.EnvState], start_ns: int) -> list[CheckpointLabel]:
    tracker = CheckpointTracker(task)
    for state in env:
        tracker.update(state)
    held = _side_times(env, OBJECT_PREFIX[task])
    tolerance_ns = SYNC_TOLERANCE_S[task] * 1e9
    labels = []
    for reached in tracker.reached:
        synced = True
        if reached.name in PER_ROBOT_CHECKPOINTS:
            sides = [held[side] for side in held]
            if len(sides) < 2:
                synced = False
            else:
                which = 0 if reached.name == "grasp" else 1
                times = [s[which] for s in sides]
                synced = max(times) - min(times) <= tolerance_ns
        time_s = (reached.stamp_ns - start_ns) / 1e9
        labels.append(CheckpointLabel(reached.index, reached.name, True, synced, time_s, AUTO))
    for checkpoint in checkpoints(task)[len(labels) :]:
        index = len(labels) + 1
        labels.append(CheckpointLabel(index, checkpoint.name, False, False, -1.0, AUTO))
    return labels


def motion(executed: list[tuple[int, np.ndarray]], start_ns: int, end_ns: int) -> float:
    """Mean arm joint speed norm plus base speed over the window, from executed actions."""
    rows = [(stamp, action) for stamp, action in executed if start_ns <= stamp <= end_ns]
    if len(rows) < 3:
        return 0.0
    stamps = np.array([stamp for stamp, _ in rows], dtype=np.float64) * 1e-9
    actions = np.stack([action for _, action in rows])
    dt = np.maximum(np.diff(stamps), 1e-3)
    arm_speed = np.linalg.norm(np.diff(actions[:, ARM_DIMS], axis=0), axis=1) / dt
    base_speed = np.linalg.norm(actions[1:, list(BASE)], axis=1)
    return float(np.mean(arm_speed + base_speed))


def slowest_motion(executed: list[tuple[int, np.ndarray]], start_ns: int, end_ns: int) -> float:
    """The least motion over any WINDOW_S window in [start, end] (50 ms steps)."""
    window, step = int(WINDOW_S * 1e9), 50_000_000
    starts = range(start_ns, max(start_ns + 1, end_ns - window + 1), step)
    return min(motion(executed, lo, lo + window) for lo in starts)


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


def propose_yields(recording: _Recording, start_ns: int) -> list[YieldLabel]:
    labels: list[YieldLabel] = []
    for robot, begin, end in pause_windows(recording.events):
        responder = "A" if robot == "B" else "B"
        executed = recording.executed[responder]
        before = motion(executed, begin - int(BEFORE_S * 1e9), begin)
        slowest = slowest_motion(executed, begin, end + int(REACTION_S * 1e9))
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
    info = info or read_info(path)
    recording = _Recording(path)
    proposed_checkpoints: list[CheckpointLabel] = []
    if recording.env and info.task in OBJECT_PREFIX:
        proposed_checkpoints = propose_checkpoints(info.task, recording.env, info.start_ns)
    complete = bool(proposed_checkpoints) and all(c.reached for c in proposed_checkpoints)
    return EpisodeLabels(
        outcome=("success" if complete else "failure") if proposed_checkpoints else "",
        method=method_of(info),
        checkpoints=proposed_checkpoints,
        yields=propose_yields(recording, info.start_ns),
    )
