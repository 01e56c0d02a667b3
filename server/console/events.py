"""The console's events (control taken, e-stop, pauses, ...), queued by the core's parts under
its lock and drained by the node, which publishes and records them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CoreEvent:
    kind: str
    detail: dict[str, str]


class EventLog:
    def __init__(self) -> None:
        self._events: list[CoreEvent] = []

    def emit(self, kind: str, **detail: str) -> None:
        self._events.append(CoreEvent(kind, detail))

    def drain(self) -> list[CoreEvent]:
        events, self._events = self._events, []
        return events
