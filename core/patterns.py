"""Projected patterns: vertical sinusoidal fringes, the pi-shifted negative, white and black."""
from __future__ import annotations

import numpy as np

PATTERNS = ("pos", "neg", "white", "black")


def fringe_phase(width: int, period_px: float, phase0_rad: float = 0.0) -> np.ndarray:
    """Phase of each projector column: (width,) float64, radians; column centres at x = 0..width-1."""
    if period_px <= 0:
        raise ValueError(f"period_px must be > 0, got {period_px}")
    x = np.arange(width, dtype=np.float64)
    return 2.0 * np.pi * x / period_px + phase0_rad


def pattern_image(name: str, size: tuple[int, int], period_px: float, phase0_rad: float = 0.0,
                  inverse_response: np.ndarray | None = None) -> np.ndarray:
    """One projector image, (height, width) uint8.

    ``pos = 0.5 + 0.5 sin(phi)``, ``neg = 0.5 - 0.5 sin(phi)``, ``white = 1``, ``black = 0``,
    so the emitted light follows the ideal model ``I = Ib + Ia sin(phi)`` with ``white = Ib + Ia``.
    inverse_response : optional (256,) uint8 LUT applied last (gamma pre-compensation).
    """
    width, height = int(size[0]), int(size[1])
    if name == "white":
        row = np.ones(width)
    elif name == "black":
        row = np.zeros(width)
    elif name in ("pos", "neg"):
        s = np.sin(fringe_phase(width, period_px, phase0_rad))
        row = 0.5 + (0.5 if name == "pos" else -0.5) * s
    else:
        raise ValueError(f"pattern must be one of {PATTERNS}, got {name!r}")
    img = np.broadcast_to(np.round(row * 255.0).astype(np.uint8), (height, width)).copy()
    if inverse_response is not None:
        img = np.asarray(inverse_response, dtype=np.uint8)[img]
    return img


def inverse_response_lut(response_lut: np.ndarray) -> np.ndarray:
    """(256,) uint8 LUT mapping a wanted linear level i/255 to the command whose response is closest."""
    resp = np.asarray(response_lut, dtype=np.float64)
    if resp.shape != (256,):
        raise ValueError(f"response_lut must have 256 entries, got {resp.shape}")
    want = np.arange(256) / 255.0
    cmd = np.interp(want, resp, np.arange(256.0))
    return np.clip(np.round(cmd), 0, 255).astype(np.uint8)
