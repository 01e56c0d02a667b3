"""The timeline plot: one robot's action dims over the episode (thick where a person drove
that dim), with intervention segments, safety overrides, partner pauses and events marked. The
cursor is drawn on a cached base image, so scrubbing costs a copy and a line."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from server.eval.proposals import pause_windows
from server.protocol import messages as m
from server.protocol.layout import GROUPS

from .timeline import EpisodeTimeline

WIDTH, HEIGHT = 760, 240
MARGIN = 6
LINE_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
INTERVENTION = (200, 240, 200)  # a person corrected some dims
OVERRIDE = (250, 200, 200)  # a safety override: not a label
PAUSE = (215, 215, 215)  # a partner pause
CHECKPOINT = (30, 90, 220)
EVENT = (150, 150, 150)
MASKED_WIDTH = 3
CURSOR = (220, 0, 120)  # RGB; the test finds the cursor by this colour


@dataclass(frozen=True)
class PlotView:
    robot: str
    group: str  # a layout group: base, left_arm, left_gripper, right_arm, right_gripper


class TimelinePlot:
    def __init__(self, timeline: EpisodeTimeline, view: PlotView) -> None:
        self.timeline = timeline
        self.view = view
        self.base = self._render()

    def x_of(self, t_s: float) -> int:
        duration = max(self.timeline.duration_s, 1e-6)
        return MARGIN + round((WIDTH - 2 * MARGIN - 1) * min(max(t_s / duration, 0.0), 1.0))

    def _segments(self, flags: np.ndarray, times: np.ndarray) -> list[tuple[float, float]]:
        out, start = [], None
        for flag, t in zip(flags, times, strict=True):
            if flag and start is None:
                start = t
            elif not flag and start is not None:
                out.append((start, t))
                start = None
        if start is not None:
            out.append((start, times[-1]))
        return out

    def _render(self) -> np.ndarray:
        image = np.full((HEIGHT, WIDTH, 3), 255, np.uint8)
        timeline = self.timeline
        arrays = timeline.robots.get(self.view.robot)
        start = timeline.start_ns
        for _, begin_ns, end_ns in pause_windows(timeline.events):
            begin, end = (begin_ns - start) / 1e9, (end_ns - start) / 1e9
            cv2.rectangle(image, (self.x_of(begin), 0), (self.x_of(end), HEIGHT - 1), PAUSE, -1)
        if arrays is not None and len(arrays.log_ns):
            times = (arrays.log_ns - start) / 1e9
            human = arrays.mask.any(axis=1)
            for flags, color in ((human & ~arrays.override, INTERVENTION), (human & arrays.override, OVERRIDE)):
                for begin, end in self._segments(flags, times):
                    cv2.rectangle(image, (self.x_of(begin), 0), (self.x_of(end), HEIGHT - 1), color, -1)
            dims = list(GROUPS[self.view.group])
            values = arrays.action[:, dims]
            low, high = float(values.min()), float(values.max())
            span = max(high - low, 1e-6)
            xs = np.array([self.x_of(t) for t in times])
            for i, dim in enumerate(dims):
                ys = (HEIGHT - MARGIN - (values[:, i] - low) / span * (HEIGHT - 2 * MARGIN)).astype(np.int32)
                points = np.stack([xs, ys], axis=1).reshape(-1, 1, 2)
                color = LINE_COLORS[i % len(LINE_COLORS)]
                cv2.polylines(image, [points], False, color, 1, cv2.LINE_AA)
                # The dim's own mask: drawn thick where a person drove this dim.
                for begin, end in self._segments(arrays.mask[:, dim], times):
                    inside = (times >= begin) & (times <= end)
                    cv2.polylines(image, [points[inside]], False, color, MASKED_WIDTH, cv2.LINE_AA)
        for event in timeline.events:
            x = self.x_of((event.header.stamp_ns - start) / 1e9)
            color = CHECKPOINT if event.kind == "phase_checkpoint" else EVENT
            cv2.line(image, (x, 0), (x, 12 if color == EVENT else HEIGHT - 1), color, 1)
        return image

    def at(self, t_s: float) -> np.ndarray:
        image = self.base.copy()
        x = self.x_of(t_s)
        cv2.line(image, (x, 0), (x, HEIGHT - 1), CURSOR, 2)
        return image


def event_lines(events: list[m.Event], start_ns: int, t_s: float, window_s: float = 5.0) -> list[str]:
    """Events within `window_s` before the cursor, newest last, for the panel."""
    out = []
    for event in events:
        t = (event.header.stamp_ns - start_ns) / 1e9
        if t_s - window_s <= t <= t_s:
            detail = ", ".join(f"{k}={v}" for k, v in sorted(event.detail.items()))
            out.append(f"{t:7.2f} s  {event.kind}  {detail}")
    return out
