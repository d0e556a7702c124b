"""Timing benchmarks: throughput and latency, whose figures depend on the machine and its load
(docs/benchmarks.md)."""
