"""Debian's chromium as the browser tests and the page benchmark drive it (through playwright,
never a downloaded browser), and the page counters both read: frames requested, frames drawn,
draw calls."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from harness.processes import BackendProcess, OperatorClient, RobotClient, wait_until
from server.console.config import ConsoleConfig

if TYPE_CHECKING:
    from web_panels.app import ConsoleApp

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEWPORT: Final = {"width": 1280, "height": 800}
# Counts frames in which the page drew new WebGL content (viser renders on demand: an animation
# frame without a draw call shows nothing new) and the draw calls they took.
DRAW_COUNTERS = """
window.__rafFrames = 0;
window.__drawnFrames = 0;
window.__drawCalls = 0;
let drewThisFrame = false;
for (const C of [WebGLRenderingContext, WebGL2RenderingContext]) {
  for (const name of ["drawElements", "drawArrays", "drawElementsInstanced", "drawArraysInstanced"]) {
    const original = C.prototype[name];
    C.prototype[name] = function (...args) {
      drewThisFrame = true;
      window.__drawCalls += 1;
      return original.apply(this, args);
    };
  }
}
const tick = () => {
  window.__rafFrames += 1;
  if (drewThisFrame) window.__drawnFrames += 1;
  drewThisFrame = false;
  requestAnimationFrame(tick);
};
requestAnimationFrame(tick);
"""
READ_COUNTERS = "[window.__rafFrames, window.__drawnFrames, window.__drawCalls]"
# A few instanced meshes (geom_batches.py) plus floor grid, background and cloth; one mesh per
# body would be ~35 for two robots and a table.


@dataclass
class WebStack:
    app: ConsoleApp
    robots: RobotClient  # watches the robots' own topics
    operator: OperatorClient  # a script's operator-API client ("script")


@contextlib.contextmanager
def console_with_web_ui(config: ConsoleConfig, backend: BackendProcess) -> Iterator[WebStack]:
    """The console and its web UI in this process (the browser tests reach into it), on `backend`,
    with a robot-watching client and an operator-API client; yields once the UI has the scene."""
    from web_panels.app import ConsoleApp  # viser: only where a web UI runs

    app = ConsoleApp(config)
    app.start()
    robots = RobotClient(backend)
    try:
        robots.wait_ready()
        operator = OperatorClient(robots.bus, "script")
        operator.wait_console()
        assert wait_until(lambda: app.web.scene is not None, 30.0, 0.1), "console never got the scene"
        yield WebStack(app, robots, operator)
    finally:
        robots.close()
        app.close()
