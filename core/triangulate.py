"""Vectorised ray-ray triangulation (midpoint of the common perpendicular)."""
from __future__ import annotations

import numpy as np


def triangulate_rays(o1: np.ndarray, d1: np.ndarray, o2: np.ndarray, d2: np.ndarray,
                     min_angle_rad: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of ray pairs: the midpoint of their common perpendicular.

    o1, o2 : (N, 3) or (3,) ray origins, mm.  d1, d2 : (N, 3) directions (any length).
    min_angle_rad : rays closer to parallel than this give NaN.
    Returns (points (N, 3) float64 mm, gap (N,) float64 mm: distance between the two rays there).
    Points behind either origin are NaN.
    """
    o1, d1, o2, d2 = (np.asarray(a, np.float64) for a in (o1, d1, o2, d2))
    d1 = d1 / np.linalg.norm(d1, axis=-1, keepdims=True)
    d2 = d2 / np.linalg.norm(d2, axis=-1, keepdims=True)
    w0 = o1 - o2
    b = np.sum(d1 * d2, axis=-1)
    dd = np.sum(d1 * w0, axis=-1)
    e = np.sum(d2 * w0, axis=-1)
    den = 1.0 - b * b
    ok = den > min_angle_rad ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(ok, (b * e - dd) / den, np.nan)
        t = np.where(ok, (e - b * dd) / den, np.nan)
    p1 = o1 + s[..., None] * d1
    p2 = o2 + t[..., None] * d2
    with np.errstate(invalid="ignore"):
        bad = ~ok | ~(s > 0) | ~(t > 0)
    pts = np.where(bad[..., None], np.nan, 0.5 * (p1 + p2))
    gap = np.where(bad, np.nan, np.linalg.norm(p1 - p2, axis=-1))
    return pts, gap
