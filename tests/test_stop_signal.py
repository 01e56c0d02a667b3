"""SIGTERM stops every long-lived command once, however many arrive."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from harness.processes import sim_process

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

# A stop that holds a lock (as Event.set does) when a second SIGTERM comes: the handler Python
# runs for it, inside the lock, must not ask for the lock again.
SECOND_SIGTERM_DURING_STOP = textwrap.dedent(
    """
    import signal, threading
    from server.stop_signal import stop_on_sigterm

    lock = threading.Lock()
    stops = []

    def stop():
        with lock:
            stops.append(1)
            signal.raise_signal(signal.SIGTERM)
            sum(range(1000))  # bytecodes at which Python runs the second handler

    stop_on_sigterm(stop)
    signal.raise_signal(signal.SIGTERM)
    sum(range(1000))
    print("stops", len(stops))
    """
)


def test_a_second_sigterm_during_the_stop_it_asked_for_neither_hangs_nor_stops_twice() -> None:
    done = subprocess.run(
        [sys.executable, "-c", SECOND_SIGTERM_DURING_STOP], capture_output=True, text=True, timeout=30
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["stops", "1"]


def test_a_simulator_sent_sigterm_again_and_again_exits(tmp_path) -> None:
    with sim_process("--lockstep", tmp_path=str(tmp_path)) as backend:
        assert backend.process is not None
        for _ in range(20):
            os.kill(backend.process.pid, signal.SIGTERM)
        assert backend.process.wait(timeout=20) == 0
