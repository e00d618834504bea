"""Dense intra-fringe reconstruction: phase inside each half-period, matched across the stereo pair.

Between two successive change-overs on a row the phase runs monotonically over [0, pi].  Only
``sin(phi)`` is measured, ill-conditioned at the fringe peak (``d phi = d s / cos phi``), so each
half-period takes its phase from the arcsin on its two flanks and bridges the peak zone by linear
interpolation between the flanks, anchored at the two crossings; a weighted isotonic fit keeps it
monotonic.  The change-overs matched by the sparse stage give every half-period its counterpart in
the other camera, so a pixel's phase finds its sub-pixel partner there and the 180 mm stereo
baseline, not the short camera-projector triangle, gives its depth.  A weighted local-plane
regression of the disparity (edge-aware) then averages the remaining noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from .fringes import Crossings

HALF_PI = np.pi / 2


@dataclass(frozen=True)
class DenseOptions:
    """Options of the dense stage.

    peak_sine : |sin(phi)| above which the arcsin is not trusted (peak zone, bridged by interpolation).
    max_gap_factor : a half-period longer than this many times the row's median is not one fringe.
    smooth_radius_px : (rows, cols) half-size of the disparity regression window; (0, 0) disables it.
    edge_px : neighbours whose disparity differs more than this from the pixel's are other surfaces.
    min_weight : weights below this fraction of full confidence are clipped to it.
    smooth_order : 1 (local plane) or 2 (local quadric, unbiased on curved surfaces).
    """

    peak_sine: float = 0.9
    max_gap_factor: float = 2.5
    smooth_radius_px: tuple[int, int] = (6, 5)
    smooth_order: int = 2
    edge_px: float = 1.5
    min_weight: float = 0.1

    def __post_init__(self) -> None:
        if not 0 < self.peak_sine <= 1:
            raise ValueError(f"DenseOptions.peak_sine must be in (0, 1], got {self.peak_sine}")
        if not self.max_gap_factor > 1:
            raise ValueError(f"DenseOptions.max_gap_factor must be > 1, got {self.max_gap_factor}")
        if len(self.smooth_radius_px) != 2 or min(self.smooth_radius_px) < 0:
            raise ValueError(f"DenseOptions.smooth_radius_px must be two values >= 0, got {self.smooth_radius_px}")
        if not self.edge_px > 0:
            raise ValueError(f"DenseOptions.edge_px must be > 0, got {self.edge_px}")


@dataclass(frozen=True, eq=False)
class HalfPeriodPhase:
    """Unfolded phase of one view.

    psi : (H, W) float32 in [0, pi], phase inside the half-period (0 at its first crossing), NaN outside.
    segment : (H, W) int64, index of the crossing the pixel's half-period is tied to, -1 outside:
        the crossing opening it (side 0 or +1) or the one closing it (side -1).
    weight : (H, W) float32 in (0, 1], confidence of psi (about 1 / its variance, relative).
    side : (H, W) int8: 0 a closed half-period (both crossings), +1 the open flank after the last
        crossing of a run, -1 the open flank before its first crossing.
    """

    psi: np.ndarray
    segment: np.ndarray
    weight: np.ndarray
    side: np.ndarray | None = None


@numba.njit(cache=True)
def _pava(v, w, val, wt, cnt):
    # weighted isotonic (non-decreasing) regression, pool-adjacent-violators, in place;
    # val, wt, cnt : scratch at least v.size long (no allocation per half-period)
    n = v.size
    k = 0
    for i in range(n):
        val[k] = v[i]
        wt[k] = w[i]
        cnt[k] = 1
        while k > 0 and val[k - 1] > val[k]:
            tw = wt[k - 1] + wt[k]
            val[k - 1] = (val[k - 1] * wt[k - 1] + val[k] * wt[k]) / tw
            wt[k - 1] = tw
            cnt[k - 1] += cnt[k]
            k -= 1
        k += 1
    i = 0
    for b in range(k):
        for _ in range(cnt[b]):
            v[i] = val[b]
            i += 1


@numba.njit(cache=True)  # prange marks independent rows; serial: cheap, compiles 4x faster
def _phase_kernel(sine, mod, x, pol, rs, peak, gap_factor, min_w, min_mod, psi, seg, wgt, side):
    # rows are independent: each thread keeps its own scratch, one allocation per row
    h, w = sine.shape
    for y in numba.prange(h):
        a0, a1 = rs[y], rs[y + 1]
        gaps = np.empty(max(a1 - a0, 1), np.float64)
        s_b = np.empty(w + 1)
        v_b = np.empty(w + 1)
        wt_b = np.empty(w + 1)
        rel_b = np.empty(w + 1, np.bool_)
        pv_b = np.empty(w + 1)
        pw_b = np.empty(w + 1)
        pc_b = np.empty(w + 1, np.int64)
        if a1 - a0 < 2:
            continue
        ng = 0
        for a in range(a0, a1 - 1):
            gaps[ng] = x[a + 1] - x[a]
            ng += 1
        med = np.median(gaps[:ng])
        closed = np.zeros(a1 - a0, np.bool_)  # closed[k]: a half-period starts at crossing a0 + k
        for a in range(a0, a1 - 1):
            xa = x[a]
            xb = x[a + 1]
            if pol[a] == pol[a + 1] or xb - xa > gap_factor * med or xb - xa < 1.0:
                continue
            lobe = 1.0 if pol[a] > 0 else -1.0
            p0 = int(np.ceil(xa))
            p1 = int(np.floor(xb))
            if p1 >= w:
                p1 = w - 1
            if p1 < p0:
                continue
            n = p1 - p0 + 1
            s = s_b[:n]
            for i in range(n):
                s[i] = min(max(lobe * sine[y, p0 + i], 0.0), 1.0)
            # the peak: the pixel of highest |sin|
            imax = 0
            for i in range(1, n):
                if s[i] > s[imax]:
                    imax = i
            # blur (defocus, pixel integration) shrinks the fringe's amplitude but not Ia: rescale so
            # the half-period peaks at 1, the top taken from a parabola through the 3 highest samples
            top = s[imax]
            if 0 < imax < n - 1:
                c2 = s[imax - 1] - 2.0 * s[imax] + s[imax + 1]
                if c2 < 0:
                    dv = 0.5 * (s[imax - 1] - s[imax + 1]) / c2
                    top = s[imax] - 0.25 * (s[imax - 1] - s[imax + 1]) * dv
            top = min(max(top, s[imax]), 1.25 * s[imax])
            if top > 0.2:
                for i in range(n):
                    s[i] = min(s[i] / top, 1.0)
            # rising and falling flanks split in the middle of the peak zone, which noise moves far
            # less than it moves the single highest sample of a wide, flat top
            i1 = imax
            while i1 > 0 and s[i1 - 1] >= peak:
                i1 -= 1
            i2 = imax
            while i2 < n - 1 and s[i2 + 1] >= peak:
                i2 += 1
            split = 0.5 * (i1 + i2)
            v = v_b[:n]
            wt = wt_b[:n]
            reliable = rel_b[:n]
            for i in range(n):
                asn = np.arcsin(s[i])
                v[i] = asn if i < split or (i == split and p0 + i - xa < xb - p0 - i) else np.pi - asn
                reliable[i] = s[i] < peak
                wt[i] = max(1.0 - s[i] * s[i], min_w)
            # bridge the peak zone linearly between the nearest reliable flank samples (or crossings)
            i = 0
            while i < n:
                if reliable[i]:
                    i += 1
                    continue
                j = i
                while j < n and not reliable[j]:
                    j += 1
                if i > 0:
                    xl, vl = float(p0 + i - 1), v[i - 1]
                else:
                    xl, vl = xa, 0.0
                if j < n:
                    xr, vr = float(p0 + j), v[j]
                else:
                    xr, vr = xb, np.pi
                for q in range(i, j):
                    t = (p0 + q - xl) / (xr - xl) if xr > xl else 0.5
                    v[q] = vl + t * (vr - vl)
                    wt[q] = max(min_w, 1.0 - peak * peak)
                i = j
            _pava(v, wt, pv_b, pw_b, pc_b)
            closed[a - a0] = True
            for i in range(n):
                psi[y, p0 + i] = min(max(v[i], 0.0), np.pi)
                seg[y, p0 + i] = a
                wgt[y, p0 + i] = wt[i]
                side[y, p0 + i] = 0
        # open half-periods where a run of fringes ends (object border, shadow, occlusion): only the
        # flank next to the last crossing is known, up to the peak zone; one more quarter fringe
        for a in range(a0, a1):
            k = a - a0
            after_ok = not closed[k]
            before_ok = k == 0 or not closed[k - 1]
            if after_ok:
                lobe = 1.0 if pol[a] > 0 else -1.0
                last = 0.0
                q = int(np.ceil(x[a]))
                while 0 <= q < w and q - x[a] <= 0.75 * med and seg[y, q] < 0 and mod[y, q] >= min_mod:
                    sv = min(max(lobe * sine[y, q], 0.0), 1.0)
                    if sv >= peak or sv < last - 0.05:
                        break
                    last = max(last, sv)
                    psi[y, q] = np.arcsin(last)
                    seg[y, q] = a
                    wgt[y, q] = max(1.0 - last * last, min_w)
                    side[y, q] = 1
                    q += 1
            if before_ok:
                lobe = -1.0 if pol[a] > 0 else 1.0
                last = 0.0
                q = int(np.floor(x[a]))
                while 0 <= q < w and x[a] - q <= 0.75 * med and seg[y, q] < 0 and mod[y, q] >= min_mod:
                    sv = min(max(lobe * sine[y, q], 0.0), 1.0)
                    if sv >= peak or sv < last - 0.05:
                        break
                    last = max(last, sv)
                    psi[y, q] = np.pi - np.arcsin(last)
                    seg[y, q] = a
                    wgt[y, q] = max(1.0 - last * last, min_w)
                    side[y, q] = -1
                    q -= 1
    return psi


def half_period_phase(sine: np.ndarray, crossings: Crossings, options: DenseOptions | None = None,
                      modulation: np.ndarray | None = None, min_modulation: float = 4.0) -> HalfPeriodPhase:
    """Unfold ``sin(phi)`` to a monotonic phase in [0, pi] inside every half-period of a view.

    sine : (H, W) float32, ``sin(phi)`` (see :func:`fringescan.core.fringes.fringe_maps`).
    crossings : the view's change-overs; a half-period is a pair of successive crossings of opposite
        polarity, not longer than ``max_gap_factor`` times the row's median.
    """
    o = options or DenseOptions()
    h, w = sine.shape
    if crossings.row_start.size != h + 1:
        raise ValueError(f"crossings hold {crossings.row_start.size - 1} rows, the sine map {h}")
    psi = np.full((h, w), np.nan, np.float32)
    seg = np.full((h, w), -1, np.int64)
    wgt = np.zeros((h, w), np.float32)
    side = np.zeros((h, w), np.int8)
    mod = (np.full((h, w), np.inf, np.float32) if modulation is None else np.asarray(modulation, np.float32))
    _phase_kernel(sine.astype(np.float32, copy=False), mod, crossings.x, crossings.polarity, crossings.row_start,
                  float(o.peak_sine), float(o.max_gap_factor), float(o.min_weight), float(min_modulation),
                  psi, seg, wgt, side)
    return HalfPeriodPhase(psi=psi, segment=seg, weight=wgt, side=side)


@numba.njit(cache=True)
def _collect(y, j, start, xb, rs_b, psi_b, seg_b, side_b, sx, sv):
    # samples (column, phase) of view b's half-period tied to crossing j: opening it (start) or
    # closing it (not start), anchors included, in increasing column order
    wb = psi_b.shape[1]
    k = 0
    if start:
        sx[k] = xb[j]
        sv[k] = 0.0
        k += 1
        q = int(np.ceil(xb[j]))
        closed = False
        while q < wb and seg_b[y, q] == j and side_b[y, q] >= 0 and k < sx.size - 1:
            sx[k] = q
            sv[k] = psi_b[y, q]
            closed = side_b[y, q] == 0
            k += 1
            q += 1
        if closed and j + 1 < rs_b[y + 1]:
            sx[k] = xb[j + 1]
            sv[k] = np.pi
            k += 1
    else:
        q = int(np.floor(xb[j]))
        lo = q
        # closed half-period ending at j (opened by j - 1), or the open flank before j
        while lo >= 0 and ((seg_b[y, lo] == j and side_b[y, lo] == -1) or
                           (j - 1 >= rs_b[y] and seg_b[y, lo] == j - 1 and side_b[y, lo] == 0)):
            lo -= 1
        if j - 1 >= rs_b[y] and lo + 1 <= q and seg_b[y, lo + 1] == j - 1:
            sx[k] = xb[j - 1]
            sv[k] = 0.0
            k += 1
        for qq in range(lo + 1, q + 1):
            if k >= sx.size - 1:
                break
            sx[k] = qq
            sv[k] = psi_b[y, qq]
            k += 1
        sx[k] = xb[j]
        sv[k] = np.pi
        k += 1
    return k


@numba.njit(cache=True)  # prange marks independent rows; serial: cheap, compiles 4x faster
def _match_kernel(psi_a, seg_a, side_a, rs_a, xb_cross, rs_b, psi_b, seg_b, side_b, match, wgt_a, wgt_b,
                  out_x, out_w):
    # rows are independent (each thread has its own sample buffers); every output pixel is written
    h, w = psi_a.shape
    wb = psi_b.shape[1]
    for y in numba.prange(h):
        sx = np.empty(4 * w + 8)
        sv = np.empty(4 * w + 8)
        for x in range(w):
            out_x[y, x] = np.nan
            out_w[y, x] = 0.0
        x = 0
        while x < w:
            a = seg_a[y, x]
            if a < 0:
                x += 1
                continue
            sd = side_a[y, x]
            # which crossing of view b the half-period hangs on, and from which end
            k = 0
            j = match[a]
            if sd == 0:
                j1 = match[a + 1] if a + 1 < rs_a[y + 1] else -1
                if j >= 0 and j1 >= 0 and j1 != j + 1:
                    k = 0  # the two ends disagree: leave the half-period out
                elif j >= 0 and rs_b[y] <= j < rs_b[y + 1]:
                    k = _collect(y, j, True, xb_cross, rs_b, psi_b, seg_b, side_b, sx, sv)
                elif j1 >= 0 and rs_b[y] <= j1 < rs_b[y + 1]:
                    k = _collect(y, j1, False, xb_cross, rs_b, psi_b, seg_b, side_b, sx, sv)
            elif j >= 0 and rs_b[y] <= j < rs_b[y + 1]:
                k = _collect(y, j, sd > 0, xb_cross, rs_b, psi_b, seg_b, side_b, sx, sv)
            lo_v = sv[0] if k > 0 else 0.0
            hi_v = sv[k - 1] if k > 0 else 0.0
            while x < w and seg_a[y, x] == a and side_a[y, x] == sd:
                t = psi_a[y, x]
                if k >= 2 and lo_v - 1e-3 <= t <= hi_v + 1e-3:
                    lo = 0
                    while lo < k - 2 and sv[lo + 1] < t:
                        lo += 1
                    hi = lo + 1
                    if sv[hi] > sv[lo]:
                        f = min(max((t - sv[lo]) / (sv[hi] - sv[lo]), 0.0), 1.0)
                        xm = sx[lo] + f * (sx[hi] - sx[lo])
                    else:
                        xm = 0.5 * (sx[lo] + sx[hi])
                    out_x[y, x] = xm
                    # confidence combining both views' phase conditioning, the partner's taken at
                    # the nearest pixel of the matched column
                    qb = min(max(int(np.rint(xm)), 0), wb - 1) if np.isfinite(xm) else 0
                    wa_ = wgt_a[y, x]
                    wb_ = wgt_b[y, qb]
                    if wa_ > 0 and wb_ > 0 and np.isfinite(xm):
                        out_w[y, x] = 1.0 / (1.0 / max(wa_, 1e-6) + 1.0 / max(wb_, 1e-6))
                x += 1
    return out_x


def match_dense(phase_a: HalfPeriodPhase, crossings_a: Crossings, crossings_b: Crossings,
                phase_b: HalfPeriodPhase, match_ab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel of view a, the sub-pixel column in view b where the phase is the same.

    phase_a, phase_b : unfolded phases of the two views (same rectified rows).
    crossings_a, crossings_b : the views' change-overs.  match_ab : (N_a,) int64 partner in b of each crossing of a.
    Returns (x_b, weight): (H, W) float64 column in b (NaN where unmatched) and (H, W) float32
    confidence combining both views' phase conditioning.
    """
    h, w = phase_a.psi.shape
    out_x = np.empty((h, w))
    out_w = np.empty((h, w), np.float32)
    side_a = phase_a.side if phase_a.side is not None else np.zeros(phase_a.psi.shape, np.int8)
    side_b = phase_b.side if phase_b.side is not None else np.zeros(phase_b.psi.shape, np.int8)
    _match_kernel(phase_a.psi, phase_a.segment, side_a, crossings_a.row_start, crossings_b.x,
                  crossings_b.row_start, phase_b.psi, phase_b.segment, side_b, match_ab, phase_a.weight,
                  phase_b.weight, out_x, out_w)
    return out_x, out_w


@numba.njit(cache=True, parallel=True)
def _smooth_kernel(d, wt, todo, ry, rx, edge, order, out):
    # weighted least squares of a local polynomial (order 1: plane, 2: quadric) in a window;
    # the fitted value at the centre replaces the pixel.  Rows are independent (each thread keeps
    # its own scratch); only the pixels in ``todo`` are refitted
    h, w = d.shape
    nb = 3 if order == 1 else 6
    for y in numba.prange(h):
        A = np.zeros((nb, nb))
        rhs = np.zeros(nb)
        phi = np.zeros(nb)
        L = np.zeros((nb, nb))
        inv = np.zeros(nb)
        z = np.zeros(nb)
        bsol = np.zeros(nb)
        for x in range(w):
            c = d[y, x]
            if np.isnan(c) or not todo[y, x]:
                continue
            A[:, :] = 0.0
            rhs[:] = 0.0
            cnt = 0
            for yy in range(max(0, y - ry), min(h, y + ry + 1)):
                dy = float(yy - y)
                for xx in range(max(0, x - rx), min(w, x + rx + 1)):
                    v = d[yy, xx]
                    if np.isnan(v):
                        continue
                    dx = float(xx - x)
                    # edge-aware: a neighbour beyond the slope-tolerant threshold is another surface
                    if abs(v - c) > edge * (1.0 + 0.5 * abs(dx)):
                        continue
                    q = wt[yy, xx]
                    if q <= 0:
                        continue
                    cnt += 1
                    if nb == 3:  # the plane (the refit's case), written out
                        qx, qy = q * dx, q * dy
                        A[0, 0] += q
                        A[0, 1] += qx
                        A[0, 2] += qy
                        A[1, 1] += qx * dx
                        A[1, 2] += qx * dy
                        A[2, 2] += qy * dy
                        rhs[0] += q * v
                        rhs[1] += qx * v
                        rhs[2] += qy * v
                        continue
                    phi[0] = 1.0
                    phi[1] = dx
                    phi[2] = dy
                    phi[3] = dx * dx
                    phi[4] = dx * dy
                    phi[5] = dy * dy
                    for i in range(nb):
                        qi = q * phi[i]
                        rhs[i] += qi * v
                        for j in range(i, nb):
                            A[i, j] += qi * phi[j]
            if cnt == 0:
                continue
            m = nb if cnt >= 3 * nb else (3 if cnt >= 9 else 1)
            # Cholesky solve of the m x m normal equations (symmetric, upper triangle filled)
            okc = True
            for i in range(m):
                for j in range(i + 1):
                    sacc = A[j, i]
                    for k in range(j):
                        sacc -= L[i, k] * L[j, k]
                    if i == j:
                        if sacc <= 1e-9 * A[0, 0]:
                            okc = False
                            break
                        L[i, i] = np.sqrt(sacc)
                        inv[i] = 1.0 / L[i, i]
                    else:
                        L[i, j] = sacc * inv[j]
                if not okc:
                    break
            if not okc:
                out[y, x] = rhs[0] / A[0, 0]
                continue
            for i in range(m):
                sacc = rhs[i]
                for k in range(i):
                    sacc -= L[i, k] * z[k]
                z[i] = sacc * inv[i]
            for i in range(m - 1, -1, -1):
                sacc = z[i]
                for k in range(i + 1, m):
                    sacc -= L[k, i] * bsol[k]
                bsol[i] = sacc * inv[i]
            out[y, x] = bsol[0]
    return out


@numba.njit(cache=True)
def _finite_mean(d):
    acc = 0.0
    n = 0
    for v in d.ravel():
        if np.isfinite(v):
            acc += v
            n += 1
    return acc / max(n, 1)


@numba.njit(cache=True)  # prange marks independent rows; serial: cheap, compiles 4x faster
def _prep_kernel(d, wgt, edge, c0, jump, q, qv):
    # jump: the pixel or a 4-neighbour differs by more than edge (a depth edge); q: the weight of
    # the valid pixels off edges (0 elsewhere); qv: q times the disparity less c0
    h, w = d.shape
    for y in numba.prange(h):
        for x in range(w):
            c = d[y, x]
            j = False
            if x + 1 < w and abs(d[y, x + 1] - c) > edge:
                j = True
            elif x > 0 and abs(c - d[y, x - 1]) > edge:
                j = True
            elif y + 1 < h and abs(d[y + 1, x] - c) > edge:
                j = True
            elif y > 0 and abs(c - d[y - 1, x]) > edge:
                j = True
            jump[y, x] = j
            if np.isfinite(c) and not j:
                q[y, x] = wgt[y, x]
                qv[y, x] = np.float32(wgt[y, x] * (c - c0))
            else:
                q[y, x] = 0.0
                qv[y, x] = 0.0


@numba.njit(cache=True)  # prange marks independent rows; serial: cheap, compiles 4x faster
def _todo_kernel(d, out, near_jump, tol, todo):
    # pixels to refit edge-aware: near a depth edge, or where the fit drifted from the data
    h, w = d.shape
    for y in numba.prange(h):
        for x in range(w):
            c = d[y, x]
            o = out[y, x]
            todo[y, x] = np.isfinite(c) and (near_jump[y, x] or not np.isfinite(o) or abs(o - c) > tol)
    return todo


def smooth_disparity(disparity: np.ndarray, weight: np.ndarray, radius_px: tuple[int, int],
                     edge_px: float, order: int = 2, weighted: bool = True) -> np.ndarray:
    """Edge-aware weighted local-polynomial regression of a disparity map.

    disparity : (H, W) float64 px, NaN where invalid.  weight : (H, W) float, confidence.
    radius_px : (rows, cols) half-window.  order : 1 fits a plane, 2 a quadric.  A plane (not a
    mean) keeps slanted surfaces unbiased where the window is cut by an edge; a quadric also keeps
    curved ones (a sphere's sag inside the window) unbiased.  weighted : use the confidence weights
    everywhere (else pixels whose whole window is valid get the unweighted fit, a fixed separable
    Savitzky-Golay filter, about 4x faster).  Returns (H, W) float64, NaN where the input is.
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order}")
    ry, rx = int(radius_px[0]), int(radius_px[1])
    if ry == 0 and rx == 0:
        return disparity.copy()
    d = np.asarray(disparity, np.float64)
    valid = np.isfinite(d)
    out = np.full(d.shape, np.nan)
    if not valid.any():
        return out
    if not weighted:
        jump = np.zeros_like(valid)
        with np.errstate(invalid="ignore"):
            dx = np.abs(np.diff(d, axis=1)) > edge_px
            dy = np.abs(np.diff(d, axis=0)) > edge_px
        jump[:, 1:] |= dx
        jump[:, :-1] |= dx
        jump[1:, :] |= dy
        jump[:-1, :] |= dy
        return _smooth_unweighted(d, valid, jump, np.asarray(weight, np.float64), ry, rx, edge_px, order)
    # the fit is linear and holds a constant term: fitting d - c0 and adding c0 back is exact, and
    # keeps the float32 moments' magnitudes small; coordinates scaled to [-1, 1] keep the normal
    # equations well conditioned, so float32 correlations (twice as fast) lose no precision
    c0 = _finite_mean(d)
    jump = np.empty(d.shape, np.bool_)
    q = np.empty(d.shape, np.float32)
    qv = np.empty(d.shape, np.float32)
    _prep_kernel(d, np.asarray(weight, np.float32), float(edge_px), c0, jump, q, qv)
    sx, sy = 1.0 / max(rx, 1), 1.0 / max(ry, 1)
    ux = np.arange(-rx, rx + 1, dtype=np.float64) * sx
    uy = np.arange(-ry, ry + 1, dtype=np.float64) * sy
    exps = _EXPS[:3] if order == 1 else _EXPS
    need = sorted({(ea[0] + eb[0], ea[1] + eb[1]) for ea in exps for eb in exps})
    # separable correlations sharing their vertical passes: q and qv filtered along columns with
    # uy^b once, then along rows with ux^a for each moment
    col = {}
    for src, powers in (("q", {ab[1] for ab in need}), ("qv", {e[1] for e in exps})):
        img = q if src == "q" else qv
        for b in powers:
            col[src, b] = cv2.filter2D(img, cv2.CV_32F, (uy ** b).astype(np.float32)[:, None],
                                       borderType=cv2.BORDER_CONSTANT)
    Mom = np.empty((len(need),) + d.shape, np.float32)
    for i, ab in enumerate(need):
        cv2.filter2D(col["q", ab[1]], cv2.CV_32F, (ux ** ab[0]).astype(np.float32)[None, :], dst=Mom[i],
                     borderType=cv2.BORDER_CONSTANT)
    Rv = np.empty((len(exps),) + d.shape, np.float32)
    for i, e in enumerate(exps):
        cv2.filter2D(col["qv", e[1]], cv2.CV_32F, (ux ** e[0]).astype(np.float32)[None, :], dst=Rv[i],
                     borderType=cv2.BORDER_CONSTANT)
    idx = np.array([[need.index((ea[0] + eb[0], ea[1] + eb[1])) for eb in exps] for ea in exps], np.int64)
    # the Cholesky pivots scale with the squared basis scale: the same singularity test as unscaled
    piv = np.array([(sx ** e[0] * sy ** e[1]) ** 2 for e in exps], np.float64) * 1e-6
    _solve_kernel(Mom, idx, Rv, valid, piv, c0, out)
    # where the window straddles a depth edge the fit drifts from the data: refit those pixels with
    # the edge-aware kernel, which drops neighbours of another surface
    near_jump = cv2.dilate(jump.astype(np.uint8), np.ones((2 * ry + 1, 2 * rx + 1), np.uint8)).astype(bool)
    todo = _todo_kernel(d, out, near_jump, 0.5 * float(edge_px), np.empty(d.shape, np.bool_))
    if todo.any():
        # a plane on a smaller window there: on a window cut by the edge a quadric extrapolates and
        # amplifies noise, and a surface edge calls for a shorter reach
        _smooth_kernel(d, np.asarray(weight, np.float64), todo, ry // 2 + 1, rx // 2 + 1, float(edge_px), 1, out)
    return out


_EXPS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))


def _smooth_unweighted(d, valid, jump, weight, ry, rx, edge_px, order):
    out = np.full(d.shape, np.nan)
    good = (valid & ~jump).astype(np.uint8)
    full = cv2.erode(good, np.ones((2 * ry + 1, 2 * rx + 1), np.uint8), borderType=cv2.BORDER_CONSTANT,
                     borderValue=0).astype(bool)
    if full.any():
        fill = np.where(valid, d, 0.0)
        total = np.zeros(d.shape)
        for kx, ky in _sg_terms(ry, rx, order):
            total += cv2.sepFilter2D(fill, cv2.CV_64F, kx, ky, borderType=cv2.BORDER_CONSTANT)
        out[full] = total[full]
    todo = valid & ~full
    if todo.any():
        _smooth_kernel(d, weight, todo, ry, rx, float(edge_px), 1, out)
    return out


@numba.njit(cache=True)
def _centre6(a00, a01, a02, a03, a04, a05, a11, a12, a13, a14, a15, a22, a23, a24, a25, a33, a34, a35,
             a44, a45, a55, r0, r1, r2, r3, r4, r5, p0, p1, p2, p3, p4, p5):
    # Cholesky solve of the 6x6 normal equations written out (a quarter faster than loops); returns
    # the fitted centre value b0, NaN when a pivot is below its limit p_i (caller drops parameters)
    s = a00
    if s <= p0:
        return np.nan
    l00 = np.sqrt(s)
    i0 = 1.0 / l00
    l10 = (a01) * i0
    s = a11 - l10 * l10
    if s <= p1:
        return np.nan
    l11 = np.sqrt(s)
    i1 = 1.0 / l11
    l20 = (a02) * i0
    l21 = (a12 - l20 * l10) * i1
    s = a22 - l20 * l20 - l21 * l21
    if s <= p2:
        return np.nan
    l22 = np.sqrt(s)
    i2 = 1.0 / l22
    l30 = (a03) * i0
    l31 = (a13 - l30 * l10) * i1
    l32 = (a23 - l30 * l20 - l31 * l21) * i2
    s = a33 - l30 * l30 - l31 * l31 - l32 * l32
    if s <= p3:
        return np.nan
    l33 = np.sqrt(s)
    i3 = 1.0 / l33
    l40 = (a04) * i0
    l41 = (a14 - l40 * l10) * i1
    l42 = (a24 - l40 * l20 - l41 * l21) * i2
    l43 = (a34 - l40 * l30 - l41 * l31 - l42 * l32) * i3
    s = a44 - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43
    if s <= p4:
        return np.nan
    l44 = np.sqrt(s)
    i4 = 1.0 / l44
    l50 = (a05) * i0
    l51 = (a15 - l50 * l10) * i1
    l52 = (a25 - l50 * l20 - l51 * l21) * i2
    l53 = (a35 - l50 * l30 - l51 * l31 - l52 * l32) * i3
    l54 = (a45 - l50 * l40 - l51 * l41 - l52 * l42 - l53 * l43) * i4
    s = a55 - l50 * l50 - l51 * l51 - l52 * l52 - l53 * l53 - l54 * l54
    if s <= p5:
        return np.nan
    l55 = np.sqrt(s)
    i5 = 1.0 / l55
    z0 = (r0) * i0
    z1 = (r1 - l10 * z0) * i1
    z2 = (r2 - l20 * z0 - l21 * z1) * i2
    z3 = (r3 - l30 * z0 - l31 * z1 - l32 * z2) * i3
    z4 = (r4 - l40 * z0 - l41 * z1 - l42 * z2 - l43 * z3) * i4
    z5 = (r5 - l50 * z0 - l51 * z1 - l52 * z2 - l53 * z3 - l54 * z4) * i5
    b5 = (z5) * i5
    b4 = (z4 - l54 * b5) * i4
    b3 = (z3 - l43 * b4 - l53 * b5) * i3
    b2 = (z2 - l32 * b3 - l42 * b4 - l52 * b5) * i2
    b1 = (z1 - l21 * b2 - l31 * b3 - l41 * b4 - l51 * b5) * i1
    b0 = (z0 - l10 * b1 - l20 * b2 - l30 * b3 - l40 * b4 - l50 * b5) * i0
    return b0


@numba.njit(cache=True, parallel=True)
def _solve_kernel(Mom, idx, R, valid, piv, c0, out):
    # rows are independent: each thread solves its rows' pixels with its own scratch
    nb = idx.shape[0]
    h, w = valid.shape
    for y in numba.prange(h):
        L = np.zeros((nb, nb))
        inv = np.zeros(nb)
        z = np.zeros(nb)
        bsol = np.zeros(nb)
        for x in range(w):
            if not valid[y, x]:
                continue
            a00 = np.float64(Mom[idx[0, 0], y, x])
            if a00 <= 0:
                continue
            if nb == 6:
                b0 = _centre6(a00, Mom[idx[0, 1], y, x], Mom[idx[0, 2], y, x], Mom[idx[0, 3], y, x],
                              Mom[idx[0, 4], y, x], Mom[idx[0, 5], y, x], Mom[idx[1, 1], y, x],
                              Mom[idx[1, 2], y, x], Mom[idx[1, 3], y, x], Mom[idx[1, 4], y, x],
                              Mom[idx[1, 5], y, x], Mom[idx[2, 2], y, x], Mom[idx[2, 3], y, x],
                              Mom[idx[2, 4], y, x], Mom[idx[2, 5], y, x], Mom[idx[3, 3], y, x],
                              Mom[idx[3, 4], y, x], Mom[idx[3, 5], y, x], Mom[idx[4, 4], y, x],
                              Mom[idx[4, 5], y, x], Mom[idx[5, 5], y, x], R[0, y, x], R[1, y, x], R[2, y, x],
                              R[3, y, x], R[4, y, x], R[5, y, x], piv[0] * a00, piv[1] * a00, piv[2] * a00,
                              piv[3] * a00, piv[4] * a00, piv[5] * a00)
                if not np.isnan(b0):
                    out[y, x] = b0 + c0
                    continue
            # fewer parameters where the window holds too little data for a quadric
            m = nb
            ok = False
            while not ok:
                ok = True
                for i in range(m):
                    for j in range(i + 1):
                        sacc = np.float64(Mom[idx[j, i], y, x])
                        for k in range(j):
                            sacc -= L[i, k] * L[j, k]
                        if i == j:
                            if sacc <= piv[i] * a00:
                                ok = False
                                break
                            L[i, i] = np.sqrt(sacc)
                            inv[i] = 1.0 / L[i, i]  # divisions dominate a 6x6 solve: one per pivot
                        else:
                            L[i, j] = sacc * inv[j]
                    if not ok:
                        break
                if not ok:
                    m = 3 if m > 3 else 1
                    if m == 1:
                        break
            if not ok:
                out[y, x] = R[0, y, x] / a00 + c0
                continue
            for i in range(m):
                sacc = np.float64(R[i, y, x])
                for k in range(i):
                    sacc -= L[i, k] * z[k]
                z[i] = sacc * inv[i]
            for i in range(m - 1, -1, -1):
                sacc = z[i]
                for k in range(i + 1, m):
                    sacc -= L[k, i] * bsol[k]
                bsol[i] = sacc * inv[i]
            out[y, x] = bsol[0] + c0
    return out


def _sg_terms(ry: int, rx: int, order: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Separable pieces of the Savitzky-Golay centre kernel of a (2ry+1) x (2rx+1) window."""
    xs = np.arange(-rx, rx + 1, dtype=np.float64)
    ys = np.arange(-ry, ry + 1, dtype=np.float64)
    X, Y = np.meshgrid(xs, ys)
    cols = [np.ones_like(X), X, Y] + ([X * X, X * Y, Y * Y] if order == 2 else [])
    Phi = np.stack([c.ravel() for c in cols], 1)
    k = np.linalg.pinv(Phi)[0].reshape(Y.shape)  # centre value = k . window
    # k = a + b x^2 + c y^2 (odd and cross terms vanish by symmetry): fit it exactly
    basis = np.stack([np.ones(X.size), (X * X).ravel(), (Y * Y).ravel()], 1)
    coef, *_ = np.linalg.lstsq(basis, k.ravel(), rcond=None)
    one_x, one_y = np.ones_like(xs), np.ones_like(ys)
    terms = [(coef[0] * one_x, one_y), (coef[1] * xs * xs, one_y), (coef[2] * one_x, ys * ys)]
    return [(kx, ky) for kx, ky in terms if np.any(kx != 0)]
