from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

# Offscreen rendering in every backend the tests start (chosen before mujoco makes a context).
os.environ.setdefault("MUJOCO_GL", "egl")

# A worker of `pytest -n N` (and every process it starts) gets its share of the cores for torch and
# OpenMP: each taking all of them, two workers training at once ran 5x slower than with one thread
# each (measured on 2 cores: 130 s against 25 s for the same 300 steps).
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    _share = max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
    os.environ.setdefault("OMP_NUM_THREADS", str(_share))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The `longest` tests first (a stable sort keeps the rest in order): with `-n 2` a worker
    starts each at once and the other worker runs everything else meanwhile."""
    items.sort(key=lambda item: item.get_closest_marker("longest") is None)


@pytest.fixture(autouse=True)
def _realtime_lane(request: pytest.FixtureRequest) -> Iterator[None]:
    """Tells harness.processes whether this test is marked `realtime` (./test.sh runs those alone), so
    that starting a real-time simulator from an unmarked test fails at once instead of missing its
    timing, now and then, beside the CPU-heavy tests."""
    from harness import processes as support  # here, not at the top: it imports mujoco, before MUJOCO_GL is set

    support.realtime_lane = request.node.get_closest_marker("realtime") is not None
    yield
    support.realtime_lane = None
