"""Run the benchmarks: `python -m benchmarks [sim] [latency] [console] [recording] [policy] [review]
[crash] [fanout] [wan] [faults]` (default: all; wan needs root for its network namespaces;
`faults --only NAME ...` runs some of the fault suite)."""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks import console, crash, fan_out, faults, latency, policy, recording, review, sim_speed, wan

SUITES = {
    "sim": sim_speed.run,
    "latency": latency.run,
    "console": console.run,
    "recording": recording.run,
    "policy": policy.run,
    "review": review.run,
    "crash": crash.run,
    "fanout": fan_out.run,
    "wan": wan.run,
    "faults": faults.run,
}


def main() -> None:
    if sys.argv[1:2] == ["faults"]:  # the one suite with options of its own
        faults.run(sys.argv[2:])
        return
    chosen = sys.argv[1:] or list(SUITES)
    unknown = [name for name in chosen if name not in SUITES]
    if unknown:
        raise SystemExit(f"unknown benchmark {unknown}; choose from {sorted(SUITES)}")
    for name in chosen:
        SUITES[name]()


if __name__ == "__main__":
    main()
