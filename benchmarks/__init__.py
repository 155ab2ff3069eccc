"""Benchmark scripts that print tables of ratios measured in one run; run each one from the
repository root as ``python -m benchmarks.<name>`` (see benchmarks/README.md)."""
