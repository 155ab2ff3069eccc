"""Command modules of the benchmark: `bench`."""
