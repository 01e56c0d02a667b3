"""Helpers the tests and the benchmarks share: real processes on free loopback ports, bus clients
that record what they hear, the browser's flags and page counters, small synthetic recordings.
Nothing here is imported by production code (import-linter checks it)."""
