"""Pure algorithms: arrays and frozen dataclasses in and out (no threads, files, clocks or viewer)."""
