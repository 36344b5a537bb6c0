"""Benchmarks: accuracy and speed, each runnable as `python -m benchmarks.<name>`."""
