"""Outlier removal on disparity maps and the fusion of the left and right dense maps into one cloud."""
from __future__ import annotations

import cv2
import numba
import numpy as np

from .records import DenseMaps, PointCloud


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _range_kernel(d):
    # (min, max, count) of the valid values
    lo, hi, n = np.inf, -np.inf, 0
    for v in d.ravel():
        if np.isfinite(v):
            lo = min(lo, v)
            hi = max(hi, v)
            n += 1
    return lo, hi, n


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _push_kernel(d, d0, step, hi, lo, vf):
    # the disparity quantised to uint16 (d0 + k * step, k in [1, 65534]) with invalid pixels pushed
    # to either end (hi: 65535, lo: 0); vf: 1 where valid
    h, w = d.shape
    inv = 1.0 / step
    for y in range(h):
        for x in range(w):
            v = d[y, x]
            if np.isfinite(v):
                k = np.uint16(min(max(np.rint((v - d0) * inv) + 1.0, 1.0), 65534.0))
                hi[y, x] = k
                lo[y, x] = k
                vf[y, x] = 1.0
            else:
                hi[y, x] = 65535
                lo[y, x] = 0
                vf[y, x] = 0.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _median_jump_kernel(d, mh, ml, d0, step, count, median_px, edge_px, core):
    # drops (NaN, in d) the pixels far from their valid neighbours' median or nearly alone, and
    # marks in core the kept pixels with no jump above edge_px to a kept left or upper neighbour;
    # one raster pass: those neighbours are final when the pixel is reached.  Returns the kept count
    h, w = d.shape
    n = 0
    for y in range(h):
        for x in range(w):
            v = d[y, x]
            core[y, x] = 0
            if not np.isfinite(v):
                continue
            c = count[y, x]
            if c >= 13:
                med = d0 + step * (0.5 * (np.float64(mh[y, x]) + np.float64(ml[y, x])) - 1.0)
                if abs(v - med) > median_px:
                    d[y, x] = np.nan
                    continue
            elif c < 5:
                d[y, x] = np.nan
                continue
            n += 1
            if x > 0 and np.isfinite(d[y, x - 1]) and not (abs(v - d[y, x - 1]) <= edge_px):
                continue
            if y > 0 and np.isfinite(d[y - 1, x]) and not (abs(v - d[y - 1, x]) <= edge_px):
                continue
            core[y, x] = 1
    return n


@numba.njit(cache=True, nogil=True, error_model="numpy")
def label_areas(lab, n):
    # pixels of each of the n labels of lab, counted in runs: one increment per run of a label, not a
    # dependent one per pixel
    area = np.zeros(n, np.int64)
    if lab.shape[1] == 0:
        return area
    for y in range(lab.shape[0]):
        cur = lab[y, 0]
        run = 0
        for x in range(lab.shape[1]):
            v = lab[y, x]
            if v == cur:
                run += 1
            else:
                area[cur] += run
                cur = v
                run = 1
        area[cur] += run
    return area


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _keep_kernel(d, lab, keep, continuity_px):
    # a valid pixel stays when it belongs to a kept part, or (a pixel on a jump) touches one: a 3x3
    # neighbour in a kept part (holding its disparity within continuity_px unless that is < 0)
    h, w = d.shape
    for y in range(h):
        for x in range(w):
            v = d[y, x]
            if keep[lab[y, x]] or not np.isfinite(v):
                continue
            ok = False
            for yy in range(max(0, y - 1), min(h, y + 2)):
                for xx in range(max(0, x - 1), min(w, x + 2)):
                    if keep[lab[yy, xx]] and (continuity_px < 0 or abs(d[yy, xx] - v) <= continuity_px):
                        ok = True
            if not ok:
                d[y, x] = np.nan


def remove_outliers(disparity: np.ndarray, median_px: float = 1.0, edge_px: float = 1.5,
                    min_component_frac: float = 0.01, min_component_px: int = 50,
                    attach_px: float | None = None) -> np.ndarray:
    """Clean a disparity map; returns a copy with outliers set to NaN.

    disparity : (H, W) float px, NaN where invalid.
    median_px : a pixel further than this from its 5x5 median is dropped (isolated wrong phase).
    edge_px : neighbours whose disparity differs more than this are not connected; parts smaller than
        ``min_component_frac`` of the valid pixels (and than ``min_component_px``) are dropped, which
        removes islands left by a fringe matched to the wrong partner.
    attach_px : a pixel on a jump stays with a kept part it touches (3x3); with a value, only when
        that part's neighbour holds its disparity within attach_px (else the first column of a
        dropped island next to the kept surface stays too).  None: any kept neighbour.
    """
    d = np.array(disparity, np.float64)
    d_min, d_max, n_valid = _range_kernel(d)
    if n_valid == 0:
        return d
    # median of valid neighbours: median-filter with invalid pixels pushed far away on alternate
    # sides; on uint16 (3x faster than float32), steps of 1/64 px or finer (well below median_px)
    step = max(1.0 / 64, (d_max - d_min) / 65000.0)
    hi = np.empty(d.shape, np.uint16)
    lo = np.empty(d.shape, np.uint16)
    vf = np.empty(d.shape, np.float32)
    _push_kernel(d, d_min, step, hi, lo, vf)
    mh, ml = cv2.medianBlur(hi, 5), cv2.medianBlur(lo, 5)
    count = cv2.boxFilter(vf, -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
    # with most of the 5x5 valid both medians are the median of the valid values; at a border (fewer
    # valid) the pixel is only judged against the nearer of the two, and dropped when nearly alone;
    # then the grid is broken where the disparity jumps (core: valid pixels off jumps)
    core = np.empty(d.shape, np.uint8)
    n_valid = _median_jump_kernel(d, mh, ml, d_min, step, count, float(median_px), float(edge_px), core)
    # labels only (the statistics would cost 3x the labelling), areas counted here
    n, lab = cv2.connectedComponents(core, connectivity=4, ltype=cv2.CV_32S)
    if n > 1:
        min_area = max(min_component_px, min_component_frac * n_valid)
        keep = label_areas(lab, n) >= min_area
        keep[0] = False
        _keep_kernel(d, lab, keep, -1.0 if attach_px is None else float(attach_px))
    return d


def _faint_box(faint: np.ndarray, pad: int) -> tuple[slice, slice] | None:
    rows, cols = np.flatnonzero(faint.any(axis=1)), np.flatnonzero(faint.any(axis=0))
    if rows.size == 0:
        return None
    h, w = faint.shape
    return (slice(max(0, rows[0] - pad), min(h, rows[-1] + pad + 1)),
            slice(max(0, cols[0] - pad), min(w, cols[-1] + pad + 1)))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _no_step_kernel(d, edge_px, out):
    # out = 1 where d is valid and no valid 4-neighbour differs from it by more than edge_px
    h, w = d.shape
    for y in range(h):
        for x in range(w):
            v = d[y, x]
            ok = np.isfinite(v)
            if ok and y > 0 and abs(d[y - 1, x] - v) > edge_px:
                ok = False
            if ok and y + 1 < h and abs(d[y + 1, x] - v) > edge_px:
                ok = False
            if ok and x > 0 and abs(d[y, x - 1] - v) > edge_px:
                ok = False
            if ok and x + 1 < w and abs(d[y, x + 1] - v) > edge_px:
                ok = False
            out[y, x] = 1 if ok else 0
    return out


def attached(disparity: np.ndarray, faint: np.ndarray, edge_px: float = 1.5) -> np.ndarray:
    """(H, W) bool: the valid ``faint`` pixels of ``disparity`` joined to a valid pixel that is not
    faint by a path of 4-neighbours, none of them at a disparity step over ``edge_px``: those on a
    surface that is also decoded plainly somewhere.

    A region decoded from faint fringes alone can be off by a whole fringe period (nothing in it
    tells one period from the next); the surface it really continues meets a better-lit one
    without a jump, a slipped one does not."""
    d = np.asarray(disparity)
    out = np.zeros(d.shape, bool)
    box = _faint_box(np.asarray(faint, bool) & np.isfinite(d), 2)
    if box is None:
        return out
    db, fb = d[box], np.asarray(faint, bool)[box]
    # a pixel next to a step joins nothing: the steps cut the surfaces apart
    smooth = _no_step_kernel(np.ascontiguousarray(db, np.float64), float(edge_px), np.empty(db.shape, np.uint8))
    n, lab = cv2.connectedComponents(smooth, connectivity=4)
    plain = np.zeros(n, bool)
    plain[lab[(smooth > 0) & ~fb]] = True
    plain[0] = False
    out[box] = fb & plain[lab]
    return out


def scattered(raw: np.ndarray, smooth: np.ndarray, faint: np.ndarray, fb: float, off: float, max_mm: float,
              radius: int = 4) -> np.ndarray:
    """(H, W) bool: the valid ``faint`` pixels of ``smooth`` whose neighbourhood's ``raw`` disparity
    scatters about it by more than ``max_mm`` of depth, RMS over (2 radius + 1)^2 pixels (``fb`` =
    focal x baseline, ``off`` the disparity offset of the rectified pair: depth = fb / (d - off))."""
    s_ = np.asarray(smooth)
    out = np.zeros(s_.shape, bool)
    sel = np.asarray(faint, bool) & np.isfinite(s_)
    box = _faint_box(sel, radius)
    if box is None:
        return out
    e = (np.asarray(raw)[box] - s_[box]).astype(np.float32)
    fin = np.isfinite(e)
    e[~fin] = 0.0
    k = (2 * radius + 1, 2 * radius + 1)
    r2 = cv2.blur(e * e, k, borderType=cv2.BORDER_CONSTANT)
    cnt = cv2.blur(fin.astype(np.float32), k, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(divide="ignore", invalid="ignore"):
        mm = np.sqrt(r2 / cnt) * np.float32(fb) / (s_[box] - off) ** 2
    out[box] = sel[box] & ~(mm <= max_mm)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _touch_kernel(stereo, single, lab, state, max_gap, tol, touch, cont):
    # along each row, every run of a pending area's pixels (state 0) that ends within max_gap pixels of the
    # surface (a stereo pixel, or a pixel of an area that joined it: state 1), with only empty pixels (or a
    # dropped area's: state 2) between: one touch of its label, continuous when the run's end, extrapolated
    # at the run's own slope across the gap, lands within tol of the surface's disparity
    h, w = lab.shape
    for y in range(h):
        for x in range(w):
            c = lab[y, x]
            if c == 0 or state[c] != 0:
                continue
            for step in (-1, 1):
                nx = x + step
                if 0 <= nx < w and lab[y, nx] == c:
                    continue  # not this run's end on that side
                # the run's slope over up to 3 of its own pixels behind the end (0 for a single pixel)
                k = 0
                while k < 3 and 0 <= x - step * (k + 1) < w and lab[y, x - step * (k + 1)] == c:
                    k += 1
                slope = (single[y, x] - single[y, x - step * k]) / k if k > 0 else 0.0
                for g in range(1, max_gap + 1):
                    qx = x + step * g
                    if qx < 0 or qx >= w:
                        break
                    q = lab[y, qx]
                    if q != 0 and state[q] == 0:
                        break  # another pending area (or this one) first
                    if q != 0 and state[q] == 2:
                        continue  # dropped: empty
                    v = single[y, qx] if q != 0 else stereo[y, qx]
                    if np.isfinite(v):
                        touch[c] += 1
                        if abs(v - (single[y, x] + slope * g)) <= tol:
                            cont[c] += 1
                        break


def detached_single(stereo: np.ndarray, single: np.ndarray, only: np.ndarray, max_gap_px: int = 8,
                    tol_px: float = 2.0, min_touch: int = 10, min_share: float = 0.1, join_share: float = 0.5,
                    passes: int = 4) -> np.ndarray:
    """(H, W) bool: the single-view pixels (``only``) of the connected single-view areas that meet the
    surface beside them on at least ``min_touch`` rows and continue it on fewer than ``min_share`` of them.

    A camera-projector depth rests on fringe orders counted from the matched change-overs; a count that
    slipped (strays matched fringes off where one camera's image ends) moves a whole area by a fringe,
    and nothing in the area tells.  What does is its border: an area only one camera sees continues the
    surface beside it somewhere (the cheek behind the nose, the side of a ball), a slipped one meets it
    everywhere with a jump.  The surface beside an area is the stereo one and, pass by pass, the areas
    found to continue it on at least ``join_share`` of the rows where they meet it, those being at least
    half the rows they span (the others are decided against the grown surface, or kept).

    ``stereo`` and ``single``: (H, W) disparities, NaN where none.  Along each row an area's end meets the
    surface when only empty pixels (at most ``max_gap_px``) lie between, and continues it when the area's
    end, carried across the gap at its own slope, lands within ``tol_px``."""
    st_full, sv_full, only_full = np.asarray(stereo), np.asarray(single), np.asarray(only, bool)
    if st_full.shape != sv_full.shape or only_full.shape != sv_full.shape:
        raise ValueError(f"stereo, single and only must share one (H, W) shape, got {st_full.shape}, "
                         f"{sv_full.shape}, {only_full.shape}")
    out = np.zeros(only_full.shape, bool)
    box = _faint_box(only_full, int(max_gap_px) + 1)
    if box is None:
        return out
    st = np.array(st_full[box], np.float32)   # a copy: the single-view pixels are blanked in it
    sv = np.ascontiguousarray(sv_full[box], np.float32)
    m = only_full[box] & np.isfinite(sv)
    # the areas are cut apart at disparity steps (a slipped area may touch the right one at a corner)
    smooth = _no_step_kernel(np.where(m, sv, np.float32(np.nan)), float(tol_px), np.empty(m.shape, np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(smooth, connectivity=4)
    lab = np.where(smooth > 0, lab, 0).astype(np.int32)
    rows = stats[:, cv2.CC_STAT_HEIGHT]
    st[m] = np.nan                      # a single-view pixel is the surface only once its area joined it
    state = np.zeros(n, np.int8)        # per area: 0 pending, 1 joined the surface, 2 dropped
    state[0] = 1
    for _ in range(passes):
        touch = np.zeros(n, np.int64)
        cont = np.zeros(n, np.int64)
        _touch_kernel(st, sv, lab, state, int(max_gap_px), float(tol_px), touch, cont)
        pending = state == 0
        # an area joins on the evidence of a good share of its rows: one that meets the surface on a few rows
        # so far (its other side borders an area still pending) waits for the surface to grow
        joins = pending & (touch > 0) & (cont >= join_share * touch) & (touch >= 0.5 * rows)
        slips = pending & (touch >= min_touch) & (cont < min_share * touch)
        state[joins] = 1
        state[slips] = 2
        if not slips.any() and not (joins.any() and (state == 0).any()):
            break   # nothing dropped, and nothing left that the grown surface could decide
    bad = state == 2
    if not bad.any():
        return out
    drop = (lab > 0) & bad[lab]
    # and the pixels on the steps around a dropped area
    out[box] = drop | (m & (lab == 0) & (cv2.dilate(drop.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0))
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")  # prange marks independent rows; serial: cheap, compiles 4x faster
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _row_counts(valid):
    h, w = valid.shape
    start = np.zeros(h + 1, np.int64)
    for y in range(h):
        c = 0
        for x in range(w):
            c += valid[y, x]
        start[y + 1] = start[y] + c
    return start


@numba.njit(cache=True, nogil=True, error_model="numpy")  # prange marks independent rows; serial: cheap, compiles 4x faster
def _fuse_kernel(valid, xyz_l, tex_l, disp_l, xyz_r, use_right, start, pts, cols, src):
    h, w = valid.shape
    for y in numba.prange(h):
        n = start[y]
        if start[y + 1] == n:
            continue  # an empty row (most rows outside the face)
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
