from __future__ import annotations

import os

import pytest

# Offscreen rendering in every backend the tests start (chosen before mujoco makes a context).
os.environ.setdefault("MUJOCO_GL", "egl")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The `longest` tests first (a stable sort keeps the rest in order): with `-n 2` a worker
    starts each at once and the other worker runs everything else meanwhile."""
    items.sort(key=lambda item: item.get_closest_marker("longest") is None)
