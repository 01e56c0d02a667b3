"""Health panel: per-stream rate, age, latency and rejections; each robot's hold state."""

from __future__ import annotations

import math
from collections.abc import Callable

import viser

from server.console.facade import StreamsView, WorldView


def _fmt(value: float, unit: str) -> str:
    return "-" if not math.isfinite(value) else f"{value:.0f} {unit}"


class HealthPanel:
    def __init__(self, server: viser.ViserServer, streams: Callable[[], StreamsView]) -> None:
        self.streams = streams
        with server.gui.add_folder("Health", order=4, expand_by_default=False):
            self.robots = server.gui.add_markdown("waiting for robots ...")
            self.table = server.gui.add_markdown("")

    def refresh(self, world: WorldView) -> None:
        states, backend = world.states, world.backend
        lines = []
        for robot in ("A", "B"):
            state = states.get(robot)
            if state is None:
                lines.append(f"- Robot {robot}: **offline**")
                continue
            mode = f"holding ({state.hold_reason})" if state.holding else "moving on commands"
            health = backend.robots.get(robot) if backend else None
            holds, slowed = (health.watchdog_holds, health.step_limited) if health else (0, 0)
            # Ticks the backend slowed a command to its step limit: commands arriving bunched.
            lines.append(f"- Robot {robot}: {mode}, watchdog holds {holds}, step-limited ticks {slowed}")
        if backend is not None:
            rejected = sum(sum(r.values()) for r in backend.rejected.values())
            lines.append(f"- Backend {backend.backend}: rtf {backend.real_time_factor:.2f}, rejected {rejected}")
        robots = "\n".join(lines)
        if robots != self.robots.content:
            self.robots.content = robots
        streams = self.streams()
        rows = ["| stream | rate | age | latency | rejected |", "|---|---|---|---|---|"]
        for health in streams.streams:
            short = health.key.removeprefix("sai/v1/")
            bad = sum(streams.rejected.get(health.key, {}).values())
            rows.append(
                f"| {short} | {health.rate_hz:.0f} Hz | {_fmt(health.age_s * 1e3, 'ms')} | "
                f"{_fmt(health.latency_ms, 'ms')} | {bad} |"
            )
        self.table.content = "\n".join(rows)
