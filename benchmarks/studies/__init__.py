"""Studies: what the simulator, the shield and the trained policies do, measured on held-out
episodes; their figures do not depend on the load (docs/benchmarks.md)."""
