"""Benchmarks and studies of safecav: run each as `python -m benchmarks.timing.NAME` or
`python -m benchmarks.studies.NAME` from the repository root (docs/benchmarks.md)."""
