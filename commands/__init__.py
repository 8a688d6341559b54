"""Subcommands of the safecontract CLI, one module each (see cli.py)."""
