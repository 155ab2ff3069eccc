"""Command modules of the export stage: `export` and `parity`."""
