"""Subcommands of the `fringescan` CLI, one module each (add_parser, run)."""
