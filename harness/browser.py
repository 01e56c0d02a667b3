"""Debian's chromium as the browser tests and the page benchmark drive it (through playwright,
never a downloaded browser), and the page counters both read: frames requested, frames drawn,
draw calls."""

from __future__ import annotations

import shutil
from typing import Final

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
