"""Part of the fault suite (`python -m benchmarks faults` runs all of it): faults injected into a
recorded Stage-3 episode with both policy nodes deployed and the operator correcting robot A, each
within its documented bound, no robot moving on stale input or after its driver went, and the
episode saying what happened."""

from __future__ import annotations

from pathlib import Path

import pytest

from harness.faults import run_fault

pytestmark = pytest.mark.realtime


@pytest.mark.parametrize("fault", ["policy_freeze", "backend_freeze", "clock_console_ahead"])
def test_a_fault_mid_episode_is_held_within_its_bound_and_recorded(fault: str, tmp_path: Path) -> None:
    result = run_fault(fault, tmp_path)
    if isinstance(result, str):
        pytest.skip(result)
    print(f"{result.fault}: {result.happened}; lost {result.lost}")
    assert result.within, f"{result.fault}: {result.figure_ms:.0f} ms, bound {result.bound_ms:.0f} ms"
    assert not result.moved_on_bad_input, f"{result.fault}: a robot moved on stale input or with nobody driving it"
    assert result.records_why, f"{result.fault}: {result.happened}"
