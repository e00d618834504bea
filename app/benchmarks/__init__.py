"""Benchmarks printed by `fringescan bench`: one module per area, each with `run(args) -> None`."""
