"""Implementations of the `dhoi-bench` subcommands (one module per command)."""
