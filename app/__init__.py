"""fringescan: a live 3D face scanner (stereo cameras, uncalibrated fringe projector)."""

__version__ = "0.1.0"
