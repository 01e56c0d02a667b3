from __future__ import annotations

import os

# Offscreen rendering in every backend the tests start (chosen before mujoco makes a context).
os.environ.setdefault("MUJOCO_GL", "egl")
