"""One recorded episode, ready to scrub: what happened at any time, found by MCAP index seeks.

The small per-tick streams used for plots (each robot's executed actions and masks) and the
events are read once; states, environment and camera frames at the cursor are read on demand,
from the chunk index (the recorder closes a chunk every 0.25 s), so a seek costs a chunk or
two whatever the episode's length.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import msgspec
import numpy as np
from mcap.reader import SeekingReader
from mcap.records import Channel, Schema

from datastore import channels as ch
from datastore.catalog import EpisodeInfo, read_info
from datastore.decode import decode_one, decoded, episode_reader
from server.protocol import messages as m

LOOKBACK_NS = 2_000_000_000  # the latest message of each stream is searched this far back


@dataclass
class PlotArrays:
    """One robot's executed actions over the episode, with who drove each tick."""

    log_ns: np.ndarray  # (T,)
    action: np.ndarray  # (T, 17)
    mask: np.ndarray  # (T, 17) bool: dims a person drove
    override: np.ndarray  # (T,) bool: a safety override drove it


@dataclass
class Moment:
    t_ns: int  # absolute log time
    states: dict[str, m.RobotState]
    env: m.EnvState | None
    frames: dict[str, bytes]  # camera topic -> JPEG (received at or before t)


def scene_description(reader: SeekingReader) -> m.DescriptionReply | None:
    """The backend's scene as recorded (MJCF, assets, the robots' mapping), if it was."""
    mjcf, scene, assets = None, None, {}
    for attachment in reader.iter_attachments():
        if attachment.name == ch.MODEL_ATTACHMENT:
            mjcf = attachment.data.decode()
        elif attachment.name == ch.SCENE_ATTACHMENT:
            scene = msgspec.json.decode(attachment.data, type=m.DescriptionReply)
        elif attachment.name.startswith("assets/"):
            assets[attachment.name.removeprefix("assets/")] = attachment.data
    if mjcf is None or scene is None:
        return None
    return msgspec.structs.replace(scene, mjcf=mjcf, assets=assets)


class StreamListener(Protocol):
    """Something else that wants messages of some topics from the timeline's opening pass
    (the label proposals), so the file is read once."""

    topics: tuple[str, ...]

    def feed(self, topic: str, message: object) -> None: ...


class EpisodeTimeline:
    def __init__(self, path: Path, info: EpisodeInfo | None = None, listeners: Sequence[StreamListener] = ()) -> None:
        self.path = Path(path)
        self.info: EpisodeInfo = info or read_info(self.path)
        self.start_ns, self.end_ns = self.info.start_ns, self.info.end_ns
        self._stream = open(self.path, "rb")  # noqa: SIM115  (held for seeks; closed by close())
        self._reader = episode_reader(self._stream)
        assert isinstance(self._reader, SeekingReader)
        self._lock = threading.Lock()  # one seek at a time on the shared file handle
        self.description = scene_description(self._reader)
        robots = tuple(r for r in ("A", "B") if ch.EXECUTED.key(r) in self.info.channels)
        self.events: list[m.Event] = []
        self.robots = self._plot_arrays(robots, listeners)
        self.cameras = sorted(t for t in self.info.channels if "/camera/" in t and not t.endswith("_partner_mask"))
        self._states = {ch.STATE.key(r): r for r in robots}

    def _plot_arrays(self, robots: tuple[str, ...], listeners: Sequence[StreamListener]) -> dict[str, PlotArrays]:
        """One pass over the small streams: executed actions, masks, events, and whatever the
        listeners want."""
        executed = {ch.EXECUTED.key(r): r for r in robots}
        masks = {ch.MASK.key(r): r for r in robots}
        rows: dict[str, list[tuple[int, m.ExecutedCommand]]] = {r: [] for r in robots}
        by_seq: dict[str, dict[int, m.InterventionMask]] = {r: {} for r in robots}
        wanted: dict[str, list[StreamListener]] = {}
        for listener in listeners:
            for topic in listener.topics:
                wanted.setdefault(topic, []).append(listener)
        topics = sorted({*executed, *masks, ch.EVENTS.key(), *wanted})
        for topic, log_ns, _, message in decoded(self._reader, topics):
            for listener in wanted.get(topic, ()):
                listener.feed(topic, message)
            if topic in executed:
                rows[executed[topic]].append((log_ns, message))
            elif topic in masks:
                by_seq[masks[topic]][message.header.seq] = message
            elif topic == ch.EVENTS.key():
                self.events.append(message)
        out = {}
        for robot in robots:
            ticks = rows[robot]
            tick_masks = [by_seq[robot].get(e.command_seq) for _, e in ticks]
            out[robot] = PlotArrays(
                log_ns=np.array([log_ns for log_ns, _ in ticks], dtype=np.int64),
                action=np.array([e.action for _, e in ticks], dtype=np.float64).reshape(len(ticks), 17),
                mask=np.array([k.mask if k else [False] * 17 for k in tick_masks], dtype=bool).reshape(len(ticks), 17),
                override=np.array([bool(k) and not k.label for k in tick_masks], dtype=bool),
            )
        return out

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9

    def seek(self, t_s: float) -> Moment:
        """The episode at `t_s` seconds from its start: the latest state, environment state and
        camera frame of each stream at or before it. A stream whose first message comes after
        `t_s` (each stream starts a tick or so after the episode's first message) shows that
        first message, so the opening view never shows a robot that has no pose yet."""
        t_ns = self.start_ns + int(max(0.0, min(t_s, self.duration_s)) * 1e9)
        wanted = {*self._states, ch.ENV_STATE.key(), *self.cameras}
        found: dict[str, tuple[Schema | None, Channel, bytes]] = {}
        with self._lock:
            for schema, channel, message in self._reader.iter_messages(
                topics=list(wanted), starting_at=t_ns - LOOKBACK_NS, ending_at=t_ns, reverse=True
            ):
                if channel.topic not in found:
                    found[channel.topic] = (schema, channel, message.data)
                    if len(found) == len(wanted):
                        break
            not_started = wanted - found.keys()
            if not_started and t_ns - self.start_ns < LOOKBACK_NS:
                for schema, channel, message in self._reader.iter_messages(
                    topics=list(not_started), starting_at=t_ns, ending_before=t_ns + LOOKBACK_NS, log_time_order=True
                ):
                    if channel.topic not in found:
                        found[channel.topic] = (schema, channel, message.data)
                        if len(found) == len(wanted):
                            break
        # Only the messages shown are decoded (a seek passes many camera frames on its way back).
        value = {topic: decode_one(*record) for topic, record in found.items()}
        states = {robot: value[topic] for topic, robot in self._states.items() if topic in value}
        env = value.get(ch.ENV_STATE.key())
        frames = {topic: value[topic].data for topic in self.cameras if topic in value}
        return Moment(t_ns, states, env, frames)

    def close(self) -> None:
        self._stream.close()
