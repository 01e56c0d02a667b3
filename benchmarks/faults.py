"""The fault suite: every fault of harness/faults.py injected into its own recorded Stage-3 episode
(harness/fault_rig.py), and a table of what happened against the documented bounds. Then the
distribution of what a console SIGKILL loses, over `benchmarks crash`'s 20 kills.
`python -m benchmarks faults [--only NAME ...] [--no-crash-distribution]`.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from harness.faults import SCENARIOS, FaultResult, run_fault


def run_scenarios(names: list[str]) -> list[FaultResult]:
    results = []
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            result = run_fault(name, Path(tmp))
        if isinstance(result, str):
            print(f"faults: {name}: skipped: {result}", flush=True)
            continue
        print(f"faults: {name}: {result.happened}", flush=True)
        results.append(result)
    return results


def print_table(results: list[FaultResult]) -> None:
    print("\nFaults injected into a recorded Stage-3 episode (both policies deployed, A corrected)")
    print(f"  {'fault':44s} {'figure':>8s} {'bound':>8s}  {'within':6s} {'moved on bad input':18s} {'says why':8s}")
    for r in results:
        within, moved = ("yes" if r.within else "NO"), ("YES" if r.moved_on_bad_input else "no")
        why = "yes" if r.records_why else "NO"
        print(f"  {r.fault:44s} {r.figure_ms:6.0f}ms {r.bound_ms:6.0f}ms  {within:6s} {moved:18s} {why}")
        print(f"      {r.happened}; recording lost {r.lost}")


def run(argv: list[str] | None = None) -> list[FaultResult]:
    parser = argparse.ArgumentParser(prog="python -m benchmarks faults")
    parser.add_argument("--only", nargs="*", choices=sorted(SCENARIOS), default=list(SCENARIOS))
    parser.add_argument("--no-crash-distribution", action="store_true")
    args = parser.parse_args([] if argv is None else argv)
    results = run_scenarios(args.only)
    print_table(results)
    if not args.no_crash_distribution:
        from benchmarks import crash

        crash.run()
    return results


if __name__ == "__main__":
    run(sys.argv[1:])
