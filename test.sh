#!/usr/bin/env bash
# The whole suite as CI runs it, in two lanes. The tests on simulated time (lockstep, in-process
# worlds, training, unit tests) first, on two workers: they only share CPU. Then the `realtime`
# tests (real-time simulator, console or browser, timing bounds) on one, with the machine to
# themselves: beside the CPU-heavy tests they miss their timing now and then. Arguments go to both
# pytest runs (e.g. ./test.sh -x).
set -uo pipefail
cd "$(dirname "$0")"
.venv/bin/python -m pytest -n 2 -m "not realtime" "$@"
simulated=$?
.venv/bin/python -m pytest -m realtime "$@"
realtime=$?
# pytest's 5 is "no tests collected": a lane that a selection empties is not a failure, but a
# selection that empties both is (5, as pytest says).
for rc in $simulated $realtime; do
  if [ "$rc" -ne 0 ] && [ "$rc" -ne 5 ]; then exit "$rc"; fi
done
if [ "$simulated" -eq 5 ] && [ "$realtime" -eq 5 ]; then exit 5; fi
