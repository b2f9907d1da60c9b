"""Benchmarks a user runs to measure this stack on a machine: ``python -m apps.bench.<name>`` (docs/BENCHMARKS.md)."""
