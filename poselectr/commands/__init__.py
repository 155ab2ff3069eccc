"""CLI subcommands of the torch side."""
