"""./test.sh's two lanes: a test that starts a real-time simulator must be marked `realtime`."""

from __future__ import annotations

import pytest

from harness.processes import sim_process


def test_an_unmarked_test_cannot_start_a_real_time_simulator(tmp_path) -> None:
    with pytest.raises(AssertionError, match=r"mark it @pytest.mark.realtime"), sim_process(tmp_path=str(tmp_path)):
        pass


@pytest.mark.realtime
def test_a_marked_test_can(tmp_path) -> None:
    with sim_process("--cameras.no-enabled", tmp_path=str(tmp_path)) as backend:
        assert backend.process is not None and backend.process.poll() is None
