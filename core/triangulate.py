"""Vectorised ray-ray triangulation (midpoint of the common perpendicular)."""
from __future__ import annotations

import numba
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _disparity_points_kernel(disp, y0, x0, right, f, B, cxl, cxr, cy, R, max_d, xyz, valid, disp_full):
    # the outputs come filled with NaN / False: only the crop's valid pixels are written
    ch, cw = disp.shape
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2],
                                                   R[2, 0], R[2, 1], R[2, 2])
    for yc in range(ch):
        y = yc + y0
        yy = y - cy
        for xc in range(cw):
            x = xc + x0
            dv = disp[yc, xc]
            # the rectified disparity (x_left - cx_left) - (x_right - cx_right), on either grid
            d = dv + (cxr - cxl)
            # positive, and not nearer than the near limit (f B / d beyond it); a NaN fails both
            if not (d > 0) or not (d < max_d):
                continue
            s = B / d  # = z / f
            a = ((x + dv if right else float(x)) - cxl) * s
            b = yy * s
            z = f * s
            # world = R1^T (a, b, z)
            xyz[y, x, 0] = r00 * a + r10 * b + r20 * z
            xyz[y, x, 1] = r01 * a + r11 * b + r21 * z
            xyz[y, x, 2] = r02 * a + r12 * b + r22 * z
            valid[y, x] = True
            disp_full[y, x] = dv


def disparity_map_points(rect, disparity: np.ndarray, origin: tuple[int, int], camera: str,
                         near_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Organised point map of one camera's rectified disparity map, in the world frame.

    rect : the rig's :class:`fringescan.core.rectify.Rectification`.
    disparity : (h, w) float px ``x_left - x_right`` on a crop of ``camera``'s rectified grid, NaN where none.
    origin : (y0, x0) of the crop on the rectified grid, px.  camera : "left" or "right" (the grid).
    near_mm : points nearer than this depth are dropped.
    Returns (xyz (H, W, 3) float32 mm, NaN where invalid; valid (H, W) bool; disparity (H, W)
    float64 px on the whole rectified grid, NaN where not valid), H, W the rectified size.
    """
    if camera not in ("left", "right"):
        raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
    if not near_mm > 0:
        raise ValueError(f"near_mm must be > 0, got {near_mm}")
    d = np.ascontiguousarray(disparity, np.float64)
    W, H = rect.size
    y0, x0 = int(origin[0]), int(origin[1])
    if d.ndim != 2 or y0 < 0 or x0 < 0 or y0 + d.shape[0] > H or x0 + d.shape[1] > W:
        raise ValueError(f"disparity crop {d.shape} at origin {origin} does not fit the {W}x{H} rectified grid")
    f, B = rect.focal_px, rect.baseline_mm
    # numpy's fills run at memory speed: faster than writing NaN pixel by pixel in the kernel
    xyz = np.full((H, W, 3), np.nan, np.float32)
    valid = np.zeros((H, W), np.bool_)
    full = np.full((H, W), np.nan)
    _disparity_points_kernel(d, y0, x0, camera == "right", f, B, rect.cx_left, rect.cx_right, rect.cy,
                             np.ascontiguousarray(rect.R1, np.float64), f * B / near_mm, xyz, valid, full)
    return xyz, valid, full
