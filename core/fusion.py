"""Outlier removal on disparity maps and the fusion of the left and right dense maps into one cloud."""
from __future__ import annotations

import cv2
import numba
import numpy as np

from .records import DenseMaps, PointCloud


@numba.njit(cache=True)  # prange marks independent rows; serial: cheap, compiles 4x faster
def _push_kernel(d, hi, lo):
    h, w = d.shape
    for y in numba.prange(h):
        for x in range(w):
            v = d[y, x]
            if np.isfinite(v):
                hi[y, x] = np.float32(v)
                lo[y, x] = np.float32(v)
            else:
                hi[y, x] = 1e6
                lo[y, x] = -1e6


@numba.njit(cache=True)  # prange marks independent rows; serial: cheap, compiles 4x faster
def _median_jump_kernel(d, mh, ml, count, median_px, edge_px, core):
    # drops (NaN, in d) the pixels far from their valid neighbours' median or nearly alone, then
    # marks in core the kept pixels with no jump above edge_px to a kept left or upper neighbour
    h, w = d.shape
    for y in numba.prange(h):
        for x in range(w):
            v = d[y, x]
            if not np.isfinite(v):
                continue
            f = np.float32(v)
            c = count[y, x]
            if c >= 13:
                med = np.float32(0.5) * (mh[y, x] + ml[y, x])
                if abs(f - med) > median_px:
                    d[y, x] = np.nan
            elif c < 5:
                d[y, x] = np.nan
    for y in numba.prange(h):  # after the first loop: reads the neighbours it dropped
        for x in range(w):
            v = d[y, x]
            if not np.isfinite(v):
                core[y, x] = 0
                continue
            j = False
            if x > 0 and np.isfinite(d[y, x - 1]) and not (abs(v - d[y, x - 1]) <= edge_px):
                j = True
            if y > 0 and np.isfinite(d[y - 1, x]) and not (abs(v - d[y - 1, x]) <= edge_px):
                j = True
            core[y, x] = 0 if j else 1


def remove_outliers(disparity: np.ndarray, median_px: float = 1.0, edge_px: float = 1.5,
                    min_component_frac: float = 0.01, min_component_px: int = 50) -> np.ndarray:
    """Clean a disparity map; returns a copy with outliers set to NaN.

    disparity : (H, W) float px, NaN where invalid.
    median_px : a pixel further than this from its 5x5 median is dropped (isolated wrong phase).
    edge_px : neighbours whose disparity differs more than this are not connected; parts smaller than
        ``min_component_frac`` of the valid pixels (and than ``min_component_px``) are dropped, which
        removes islands left by a fringe matched to the wrong partner.
    """
    d = np.array(disparity, np.float64)
    valid = np.isfinite(d)
    if not valid.any():
        return d
    # median of valid neighbours: median-filter with invalid pixels pushed far away on alternate sides
    hi = np.empty(d.shape, np.float32)
    lo = np.empty(d.shape, np.float32)
    _push_kernel(d, hi, lo)
    mh, ml = cv2.medianBlur(hi, 5), cv2.medianBlur(lo, 5)
    count = cv2.boxFilter(valid.astype(np.float32), -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
    # with most of the 5x5 valid both medians are the median of the valid values; at a border (fewer
    # valid) the pixel is only judged against the nearer of the two, and dropped when nearly alone;
    # then the grid is broken where the disparity jumps (core: valid pixels off jumps)
    core = np.empty(d.shape, np.uint8)
    _median_jump_kernel(d, mh, ml, count, float(median_px), float(edge_px), core)
    valid = np.isfinite(d)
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


@numba.njit(cache=True)  # prange marks independent rows; serial: cheap, compiles 4x faster
def _lr_kernel(d_a, d_b, sign, tol, ok):
    h, w = d_a.shape
    for y in numba.prange(h):
        for x in range(w):
            da = d_a[y, x]
            ok[y, x] = False
            if not np.isfinite(da):
                continue
            xb = int(np.rint(x + sign * da))
            if 0 <= xb < w and abs(d_b[y, xb] - da) < tol:  # NaN partner: not confirmed
                ok[y, x] = True
    return ok


def left_right_consistent(disp_left: np.ndarray, disp_right: np.ndarray, tol_px: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the pixels whose disparity the other view confirms.

    disp_left : (H, W) ``x_left - x_right`` on the left grid; disp_right : (H, W) the same quantity
    on the right grid (NaN where invalid).  A left pixel x is confirmed when the right map at
    ``x - d`` (nearest pixel) holds the same disparity within ``tol_px``, and symmetrically.  A
    half-period matched to the wrong partner in one direction only fails this.  Returns (left_ok,
    right_ok) (H, W) bools.
    """
    dl = np.ascontiguousarray(disp_left, np.float64)
    dr = np.ascontiguousarray(disp_right, np.float64)
    if dl.shape != dr.shape or dl.ndim != 2:
        raise ValueError(f"disp_left and disp_right must be the same (H, W) shape, got {dl.shape} and {dr.shape}")
    ok_l = _lr_kernel(dl, dr, -1.0, float(tol_px), np.empty(dl.shape, np.bool_))
    ok_r = _lr_kernel(dr, dl, 1.0, float(tol_px), np.empty(dl.shape, np.bool_))
    return ok_l, ok_r


@numba.njit(cache=True)
def _row_counts(valid):
    h, w = valid.shape
    start = np.zeros(h + 1, np.int64)
    for y in range(h):
        c = 0
        for x in range(w):
            c += valid[y, x]
        start[y + 1] = start[y] + c
    return start


@numba.njit(cache=True)  # prange marks independent rows; serial: cheap, compiles 4x faster
def _fuse_kernel(valid, xyz_l, tex_l, disp_l, xyz_r, use_right, start, pts, cols, src):
    h, w = valid.shape
    for y in numba.prange(h):
        n = start[y]
        for x in range(w):
            if not valid[y, x]:
                continue
            p0 = np.float64(xyz_l[y, x, 0])
            p1 = np.float64(xyz_l[y, x, 1])
            p2 = np.float64(xyz_l[y, x, 2])
            s = 0
            if use_right:
                xr = x - disp_l[y, x]
                if np.isfinite(xr):
                    x0 = int(np.floor(xr))
                    if x0 >= 0 and x0 + 1 < w:
                        fx = xr - x0
                        # the right map's point at the partner column, linear along the row
                        r0 = xyz_r[y, x0, 0] * (1.0 - fx) + xyz_r[y, x0 + 1, 0] * fx
                        r1 = xyz_r[y, x0, 1] * (1.0 - fx) + xyz_r[y, x0 + 1, 1] * fx
                        r2 = xyz_r[y, x0, 2] * (1.0 - fx) + xyz_r[y, x0 + 1, 2] * fx
                        if np.isfinite(r0) and np.isfinite(r1) and np.isfinite(r2):
                            p0 = 0.5 * (p0 + r0)
                            p1 = 0.5 * (p1 + r1)
                            p2 = 0.5 * (p2 + r2)
                            s = 2
            pts[n, 0] = p0
            pts[n, 1] = p1
            pts[n, 2] = p2
            for k in range(3):
                cols[n, k] = tex_l[y, x, k]
            src[n] = s
            n += 1


def fuse_maps(maps: dict[str, DenseMaps], disp_left: np.ndarray) -> PointCloud:
    """One cloud from the per-camera maps, on the left grid.

    Each valid left pixel's point is averaged with the right map's point at its partner column
    (linear interpolation along the row) where the right map has one: the two rest on the same
    matches but were smoothed on different grids, so their mean is less noisy.
    maps : {"left": DenseMaps, "right": DenseMaps}.  disp_left : (H, W) left disparity, px.
    Returns a PointCloud (row-major pixel order) with ``source`` 0 (left map) or 2 (both maps averaged).
    """
    L = maps["left"]
    valid = np.ascontiguousarray(L.valid, np.bool_)
    h, w = valid.shape
    xyz_l = np.ascontiguousarray(L.xyz)
    if xyz_l.shape != (h, w, 3):
        raise ValueError(f"maps['left'].xyz must be (H, W, 3) matching its valid mask {valid.shape}, got {xyz_l.shape}")
    tex = np.asarray(L.texture)
    tex = np.ascontiguousarray(np.repeat(tex[..., None], 3, axis=2) if tex.ndim == 2 else tex[..., :3])
    dl = np.ascontiguousarray(disp_left, np.float64)
    if dl.shape != (h, w):
        raise ValueError(f"disp_left must be {(h, w)}, got {dl.shape}")
    use_right = "right" in maps
    xyz_r = np.ascontiguousarray(maps["right"].xyz) if use_right else xyz_l
    start = _row_counts(valid)
    n = int(start[-1])
    pts = np.empty((n, 3), np.float32)
    cols = np.empty((n, 3), np.uint8)
    src = np.empty(n, np.uint8)
    _fuse_kernel(valid, xyz_l, tex.astype(np.uint8, copy=False), dl, xyz_r, use_right, start, pts, cols, src)
    return PointCloud(pts, cols, src)
