"""Benchmarks: `python -m benchmarks` (all) or `python -m benchmarks sim|latency`."""
