"""Device drivers: projector windows and cameras behind small protocols (see base.py)."""
