"""Outlier removal on disparity maps and the fusion of the left and right dense maps into one cloud."""
from __future__ import annotations

import cv2
import numpy as np

from .records import DenseMaps, PointCloud


def remove_outliers(disparity: np.ndarray, median_px: float = 1.0, edge_px: float = 1.5,
                    min_component_frac: float = 0.01, min_component_px: int = 50) -> np.ndarray:
    """Clean a disparity map; returns a copy with outliers set to NaN.

    disparity : (H, W) float px, NaN where invalid.
    median_px : a pixel further than this from its 5x5 median is dropped (isolated wrong phase).
    edge_px : neighbours whose disparity differs more than this are not connected; parts smaller than
        ``min_component_frac`` of the valid pixels (and than ``min_component_px``) are dropped, which
        removes islands left by a fringe matched to the wrong partner.
    """
    d = np.asarray(disparity, np.float64).copy()
    valid = np.isfinite(d)
    if not valid.any():
        return d
    fill = np.where(valid, d, 0).astype(np.float32)
    # median of valid neighbours: median-filter with invalid pixels pushed far away on alternate sides
    hi = np.where(valid, fill, 1e6).astype(np.float32)
    lo = np.where(valid, fill, -1e6).astype(np.float32)
    mh, ml = cv2.medianBlur(hi, 5), cv2.medianBlur(lo, 5)
    count = cv2.boxFilter(valid.astype(np.float32), -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
    # with most of the 5x5 valid both medians are the median of the valid values; at a border (fewer
    # valid) the pixel is only judged against the nearer of the two, and dropped when nearly alone
    med = np.where(count >= 13, 0.5 * (mh + ml), np.where(np.abs(fill - mh) < np.abs(fill - ml), mh, ml))
    bad = (count >= 13) & (np.abs(fill - med) > median_px)
    d[valid & (bad | (count < 5))] = np.nan
    valid = np.isfinite(d)
    # break the grid where the disparity jumps, then drop small connected parts
    dx = np.abs(np.diff(np.where(valid, d, np.nan), axis=1))
    dy = np.abs(np.diff(np.where(valid, d, np.nan), axis=0))
    jump = np.zeros_like(valid)
    jump[:, 1:] |= ~(dx <= edge_px) & valid[:, 1:] & valid[:, :-1]
    jump[1:, :] |= ~(dy <= edge_px) & valid[1:, :] & valid[:-1, :]
    core = (valid & ~jump).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=4)
    if n > 1:
        min_area = max(min_component_px, min_component_frac * valid.sum())
        keep = np.zeros(n, bool)
        keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
        good = keep[lab]
        # pixels on a jump belong to the part they touch
        good = cv2.dilate(good.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & valid
        d[~good] = np.nan
    return d


def left_right_consistent(disp_left: np.ndarray, disp_right: np.ndarray, tol_px: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the pixels whose disparity the other view confirms.

    disp_left : (H, W) ``x_left - x_right`` on the left grid; disp_right : (H, W) the same quantity
    on the right grid (NaN where invalid).  A left pixel x is confirmed when the right map at
    ``x - d`` holds the same disparity within ``tol_px``, and symmetrically.  A half-period matched
    to the wrong partner in one direction only fails this.  Returns (left_ok, right_ok) bools.
    """
    out = []
    h, w = disp_left.shape
    for d_a, d_b, sign in ((disp_left, disp_right, -1.0), (disp_right, disp_left, 1.0)):
        ok = np.zeros((h, w), bool)
        ys, xs = np.nonzero(np.isfinite(d_a))
        if ys.size:
            xb = np.rint(xs + sign * d_a[ys, xs]).astype(np.int64)
            inside = (xb >= 0) & (xb < w)
            db = np.full(ys.size, np.nan)
            db[inside] = d_b[ys[inside], xb[inside]]
            with np.errstate(invalid="ignore"):
                agree = np.abs(db - d_a[ys, xs]) < tol_px
            ok[ys[agree], xs[agree]] = True
        out.append(ok)
    return out[0], out[1]


def fuse_maps(maps: dict[str, DenseMaps], disp_left: np.ndarray) -> PointCloud:
    """One cloud from the per-camera maps, on the left grid.

    Each valid left pixel's point is averaged with the right map's point at its partner column
    (linear interpolation along the row) where the right map has one: the two rest on the same
    matches but were smoothed on different grids, so their mean is less noisy.
    maps : {"left": DenseMaps, "right": DenseMaps}.  disp_left : (H, W) left disparity, px.
    Returns a PointCloud with ``source`` 0 (left map) or 2 (both maps averaged).
    """
    L = maps["left"]
    ys, xs = np.nonzero(L.valid)
    pts = L.xyz[ys, xs].astype(np.float64)
    src = np.zeros(ys.size, np.uint8)
    if "right" in maps and ys.size:
        R = maps["right"]
        w = L.valid.shape[1]
        xr = xs - disp_left[ys, xs]
        x0 = np.floor(np.nan_to_num(xr, nan=-1)).astype(np.int64)
        ok = (x0 >= 0) & (x0 + 1 < w)
        x0c = np.clip(x0, 0, w - 2)
        fx = (xr - x0c)[:, None]
        pr = R.xyz[ys, x0c] * (1 - fx) + R.xyz[ys, x0c + 1] * fx
        ok &= np.all(np.isfinite(pr), axis=1)
        pts[ok] = 0.5 * (pts[ok] + pr[ok])
        src[ok] = 2
    return PointCloud(pts.astype(np.float32), L.texture[ys, xs].astype(np.uint8), src)
