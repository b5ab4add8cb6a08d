"""Benchmarks (not shipped): run them from the repository root as `python -m bench.NAME`."""
