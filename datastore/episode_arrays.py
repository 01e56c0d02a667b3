"""One recorded episode as per-robot arrays at the robot's own control ticks.

The time base is each robot's ExecutedCommand stream: one message per control tick, stamped by
the robot, carrying the action it applied (zeros on the base while holding). The intervention
mask of a tick is the one the console recorded with the command that tick applied (matched by
the command's seq, not by time), so masks align with actions exactly. State and torques are
the latest ones stamped at or before the tick; camera frames the latest received at or before it.
Each tick also knows the first tick of its stretch: the ticks between two offline gaps of the
robot (offline.py), which no sample may cross.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.protocol import messages as m
from server.protocol.layout import ACTION_DIM, TORQUE_DIM

from . import channels as ch
from .catalog import EpisodeInfo, read_info
from .decode import decoded, episode_reader
from .offline import OfflineTracker, segment_starts


@dataclass
class RobotArrays:
    stamp_ns: np.ndarray  # (T,) the robot's tick stamps
    position: np.ndarray  # (T, 17)
    velocity: np.ndarray  # (T, 17)
    torques: np.ndarray  # (T, 12)
    action: np.ndarray  # (T, 17) what the robot applied
    mask: np.ndarray  # (T, 17) bool: dims a person drove on that tick
    override: np.ndarray  # (T,) bool: a safety override drove it (never a training label)
    log_ns: np.ndarray  # (T,) when the console received each tick
    stretch_start: np.ndarray  # (T,) first tick of the tick's stretch: ticks between offline gaps (offline.py)


@dataclass
class FrameStream:
    log_ns: np.ndarray  # (N,) receipt times, ascending
    data: list[bytes]  # JPEG/PNG bytes
    encoding: list[str]
    stamp_ns: np.ndarray  # (N,) source stamps: a partner mask carries its image's stamp

    def index_at(self, when_ns: np.ndarray) -> np.ndarray:
        """For each time, the frame received last at or before it (the first frame before any)."""
        return np.clip(np.searchsorted(self.log_ns, when_ns, side="right") - 1, 0, None)


@dataclass
class EpisodeArrays:
    info: EpisodeInfo
    robots: dict[str, RobotArrays]
    frames: dict[str, FrameStream] = field(default_factory=dict)  # camera topic -> frames


def _latest_at_or_before(stamps: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Index of the last of `stamps` (ascending) <= each of `at`, or -1 where none is."""
    return np.searchsorted(stamps, at, side="right") - 1


def _hold(values: np.ndarray, index: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((len(index), width))
    valid = index >= 0
    if len(values):
        out[valid] = values[index[valid]]
    return out


def load_events(path: Path) -> list[m.Event]:
    """The console's events recorded in an episode (pauses, interventions, grasps...), in order."""
    with open(path, "rb") as stream:
        return [event for _, _, _, event in decoded(episode_reader(stream), [ch.EVENTS.key()])]


def load_episode(path: Path, robots: tuple[str, ...] = ("A", "B"), images: bool = False) -> EpisodeArrays:
    info = read_info(path)
    rows: dict[str, list[tuple[int, int, Any]]] = {}
    frames: dict[str, tuple[list[int], list[bytes], list[str], list[int]]] = {}
    wanted = {channel.key(robot) for robot in robots for channel in (ch.STATE, ch.TORQUES, ch.EXECUTED, ch.MASK)}
    cameras = [topic for topic in info.channels if "/camera/" in topic] if images else []
    offline = OfflineTracker()
    with open(path, "rb") as stream:
        topics = sorted({*wanted, ch.EVENTS.key(), *cameras})
        for topic, log_ns, publish_ns, message in decoded(episode_reader(stream), topics):
            if isinstance(message, m.Event):
                offline.feed_event(message, log_ns)
            elif topic in wanted:
                rows.setdefault(topic, []).append((log_ns, publish_ns, message))
            else:  # a camera frame (foxglove.CompressedImage)
                entry = frames.setdefault(topic, ([], [], [], []))
                entry[0].append(log_ns)
                entry[1].append(message.data)
                entry[2].append(message.format)
                entry[3].append(publish_ns)
    arrays: dict[str, RobotArrays] = {}
    for robot in robots:
        executed: list[tuple[int, int, m.ExecutedCommand]] = rows.get(ch.EXECUTED.key(robot), [])
        if not executed:
            continue
        executed.sort(key=lambda row: row[1])
        stamps = np.array([row[1] for row in executed], dtype=np.int64)
        states: list[tuple[int, int, m.RobotState]] = sorted(rows.get(ch.STATE.key(robot), []), key=lambda row: row[1])
        torques: list[tuple[int, int, m.ArmTorques]] = sorted(
            rows.get(ch.TORQUES.key(robot), []), key=lambda row: row[1]
        )
        state_at = _latest_at_or_before(np.array([row[1] for row in states], dtype=np.int64), stamps)
        torque_at = _latest_at_or_before(np.array([row[1] for row in torques], dtype=np.int64), stamps)
        masks: dict[int, m.InterventionMask] = {row[2].header.seq: row[2] for row in rows.get(ch.MASK.key(robot), [])}
        tick_masks = [masks.get(row[2].command_seq) for row in executed]
        arrays[robot] = RobotArrays(
            stamp_ns=stamps,
            position=_hold(np.array([row[2].position for row in states]), state_at, ACTION_DIM),
            velocity=_hold(np.array([row[2].velocity for row in states]), state_at, ACTION_DIM),
            torques=_hold(np.array([row[2].torques for row in torques]), torque_at, TORQUE_DIM),
            action=np.array([row[2].action for row in executed], dtype=np.float64),
            mask=np.array([mask.mask if mask else [False] * ACTION_DIM for mask in tick_masks], dtype=bool),
            override=np.array([bool(mask) and not mask.label for mask in tick_masks], dtype=bool),
            log_ns=np.array([row[0] for row in executed], dtype=np.int64),
            stretch_start=segment_starts(
                stamps,
                np.maximum.accumulate(np.array([row[0] for row in executed], dtype=np.int64)),
                [span for span in offline.spans() if span.robot == robot],
            ),
        )
    streams = {
        topic: FrameStream(np.array(times, dtype=np.int64), data, encoding, np.array(stamps, dtype=np.int64))
        for topic, (times, data, encoding, stamps) in frames.items()
    }
    return EpisodeArrays(info, arrays, streams)
