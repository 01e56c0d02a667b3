"""Per-stream health: message rate, age of the last message, transport latency, rejections."""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

WINDOW_S = 2.0


@dataclass(frozen=True)
class StreamHealth:
    key: str
    rate_hz: float
    age_s: float  # since the last message; inf before the first
    latency_ms: float  # median receipt time minus source stamp over the window (same-clock hosts)
    count: int


class StreamMonitor:
    """Thread-safe: bus callbacks call seen(); the GUI and status read snapshot()."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._arrivals: dict[str, deque[tuple[float, float]]] = {}
        self._counts: dict[str, int] = {}

    def seen(self, key: str, stamp_ns: int) -> None:
        now = time.monotonic()
        latency_ms = (time.time_ns() - stamp_ns) / 1e6
        with self._lock:
            window = self._arrivals.setdefault(key, deque())
            window.append((now, latency_ms))
            while window and now - window[0][0] > WINDOW_S:
                window.popleft()
            self._counts[key] = self._counts.get(key, 0) + 1

    def snapshot(self) -> list[StreamHealth]:
        now = time.monotonic()
        out = []
        with self._lock:
            for key, window in sorted(self._arrivals.items()):
                recent = [(t, lat) for t, lat in window if now - t <= WINDOW_S]
                age = now - window[-1][0] if window else float("inf")
                rate = len(recent) / WINDOW_S
                latencies = sorted(lat for _, lat in recent)
                latency = latencies[len(latencies) // 2] if latencies else float("nan")
                out.append(StreamHealth(key, rate, age, latency, self._counts[key]))
        return out
