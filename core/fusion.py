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
    med = 0.5 * (cv2.medianBlur(hi, 5) + cv2.medianBlur(lo, 5))
    d[valid & (np.abs(fill - med) > median_px)] = np.nan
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


def fuse_maps(maps: dict[str, DenseMaps], right_partner_x: np.ndarray | None = None) -> PointCloud:
    """One cloud from the per-camera maps: every left point, plus the right points the left lacks.

    maps : {"left": DenseMaps, "right": DenseMaps} on their rectified grids.
    right_partner_x : (H, W) float, for each right pixel its matched column in the left grid
        (NaN where none); a right point whose left partner pixel is valid is a duplicate.
    Returns a PointCloud with ``source`` 0 (left map) or 1 (right map).
    """
    L = maps["left"]
    pts = [L.xyz[L.valid]]
    cols = [L.texture[L.valid]]
    src = [np.zeros(int(L.valid.sum()), np.uint8)]
    if "right" in maps:
        R = maps["right"]
        extra = R.valid.copy()
        if right_partner_x is not None:
            ys, xs = np.nonzero(extra)
            xl = right_partner_x[ys, xs]
            xi = np.clip(np.rint(np.nan_to_num(xl, nan=-1)).astype(np.int64), 0, L.valid.shape[1] - 1)
            dup = np.isfinite(xl) & L.valid[ys, xi]
            extra[ys[dup], xs[dup]] = False
        pts.append(R.xyz[extra])
        cols.append(R.texture[extra])
        src.append(np.ones(int(extra.sum()), np.uint8))
    return PointCloud(np.concatenate(pts).astype(np.float32), np.concatenate(cols).astype(np.uint8),
                      np.concatenate(src))
