"""Command modules of the torch-free runtime: `run`."""
