"""When a robot was off the bus during an episode, and the stretches of its ticks between.

The console raises `robot_offline` when a robot's liveliness token goes (its backend was killed,
froze past its 600 ms lease, or lost its link) and `robot_online` when it comes back; both are
recorded in the episode, and the recorder writes the spans into the episode's end record
(`offline`, JSON) for `data ls` / `info`. The training reader and the export never let a sample's
history or action chunk cross such a span, nor a stretch of the robot's own tick stamps longer
than STATE_GAP_S (a robot silent that long was not being driven: its watchdog held it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from server.protocol import messages as m

OFFLINE_EVENT = "robot_offline"
ONLINE_EVENT = "robot_online"
STATE_GAP_S = 0.25  # the robots' 200 ms watchdog and a tick: a gap this long splits a robot's ticks
METADATA_KEY = "offline"  # in the episode's end record


@dataclass(frozen=True)
class OfflineSpan:
    robot: str
    start_ns: int  # console receipt (log) time of robot_offline
    end_ns: int  # of robot_online; -1 while it was still offline when the episode ended


class OfflineTracker:
    """Fed the episode's events in order (kind, robot, log time)."""

    def __init__(self) -> None:
        self._open: dict[str, int] = {}
        self._closed: list[OfflineSpan] = []

    def feed(self, kind: str, robot: str, log_ns: int) -> None:
        if kind == OFFLINE_EVENT and robot not in self._open:
            self._open[robot] = log_ns
        elif kind == ONLINE_EVENT and robot in self._open:
            self._closed.append(OfflineSpan(robot, self._open.pop(robot), log_ns))

    def feed_event(self, event: m.Event, log_ns: int) -> None:
        """An event as recorded on /events."""
        self.feed(event.kind, event.detail.get("robot", ""), log_ns)

    def spans(self) -> list[OfflineSpan]:
        still = [OfflineSpan(robot, start, -1) for robot, start in self._open.items()]
        return sorted([*self._closed, *still], key=lambda span: span.start_ns)

    def record(self) -> str:
        return json.dumps([[span.robot, span.start_ns, span.end_ns] for span in self.spans()])


def parse_spans(text: str) -> list[OfflineSpan]:
    """The end record's `offline` value ("" or absent: none)."""
    return [OfflineSpan(str(robot), int(start), int(end)) for robot, start, end in json.loads(text or "[]")]


def segment_starts(stamp_ns: np.ndarray, log_ns: np.ndarray, spans: list[OfflineSpan]) -> np.ndarray:
    """(T,) for each of a robot's ticks, the index of the first tick of its stretch: a new
    stretch starts after a tick-stamp gap over STATE_GAP_S or where an offline span of the robot
    falls between two ticks (by log time)."""
    n = len(stamp_ns)
    breaks = np.zeros(n, dtype=bool)
    if n > 1:
        breaks[1:] = np.diff(stamp_ns) > STATE_GAP_S * 1e9
        for span in spans:
            after = int(np.searchsorted(log_ns, span.start_ns, side="left"))  # the first tick after it went
            if 0 < after < n:
                breaks[after] = True
    starts = np.where(breaks, np.arange(n), 0)
    return np.maximum.accumulate(starts) if n else starts


def segment_ends(starts: np.ndarray) -> np.ndarray:
    """(T,) one past the last tick of each tick's stretch."""
    n = len(starts)
    ends = np.full(n, n, dtype=np.int64)
    for first in np.unique(starts)[1:]:
        ends[starts < first] = np.minimum(ends[starts < first], first)
    return ends
