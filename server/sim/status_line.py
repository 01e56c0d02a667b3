"""A one-line text status of a backend: rates, rejected messages, watchdog holds, step-limited ticks."""

from __future__ import annotations

import sys
import time

from server.protocol.messages import BackendStatus

NON_TTY_INTERVAL_S = 5.0


def format_status(status: BackendStatus) -> str:
    robots = []
    for robot, health in sorted(status.robots.items()):
        mode = f"hold({health.hold_reason})" if health.holding else "active"
        robots.append(
            f"{robot}: {mode} cmds {health.commands_accepted} holds {health.watchdog_holds}"
            f" slowed {health.step_limited}"
        )
    rejected = sum(sum(reasons.values()) for reasons in status.rejected.values())
    return (
        f"{status.backend} {status.pacing} | t {status.sim_time_ns / 1e9:7.1f} s"
        f" | rtf {status.real_time_factor:4.2f} | "
        + " | ".join(robots)
        + f" | rejected {rejected} | "
        + (
            f"cameras OFF ({status.camera_error[:60]})"
            if status.camera_error
            else f"frames {status.frames_published} dropped {status.frames_dropped}"
        )
    )


class StatusLine:
    """Rewrites one line on a terminal; prints a line every few seconds to a pipe or file."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._tty = sys.stderr.isatty()
        self._last = 0.0
        self._shown = False

    def show(self, status: BackendStatus) -> None:
        if not self.enabled:
            return
        line = format_status(status)
        if self._tty:
            sys.stderr.write("\r\x1b[2K" + line)
            sys.stderr.flush()
            self._shown = True
        elif time.monotonic() - self._last >= NON_TTY_INTERVAL_S:
            self._last = time.monotonic()
            print(line, file=sys.stderr, flush=True)

    def finish(self) -> None:
        if self._shown:
            sys.stderr.write("\n")
            self._shown = False
