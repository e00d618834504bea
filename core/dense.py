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
from .selection import median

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
    segment : (H, W) int32, index of the crossing the pixel's half-period is tied to, -1 outside:
        the crossing opening it (side 0 or +1) or the one closing it (side -1).
    weight : (H, W) float32 in (0, 1], confidence of psi (about 1 / its variance, relative).
    side : (H, W) int8: 0 a closed half-period (both crossings), +1 the open flank after the last
        crossing of a run, -1 the open flank before its first crossing.
    """

    psi: np.ndarray
    segment: np.ndarray
    weight: np.ndarray
    side: np.ndarray | None = None


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _asin01(s):
    # arcsin on [0, 1] within 2.2e-8 rad (Abramowitz & Stegun 4.4.46), inlined and cheaper than libm; psi
    # is stored in float32 (resolution 2.4e-7 rad at pi)
    p = -0.0012624911
    p = p * s + 0.0066700901
    p = p * s - 0.0170881256
    p = p * s + 0.0308918810
    p = p * s - 0.0501743046
    p = p * s + 0.0889789874
    p = p * s - 0.2145988016
    p = p * s + 1.5707963050
    return HALF_PI - np.sqrt(1.0 - s) * p


@numba.njit(cache=True, nogil=True, error_model="numpy")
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _phase_kernel(sine, mod, x, pol, rs, peak, gap_factor, min_w, min_mod, psi, seg, wgt, side):
    # rows are independent; scratch allocated once per call
    h, w = sine.shape
    nmax = 1
    for y in range(h):
        nmax = max(nmax, rs[y + 1] - rs[y])
    gaps = np.empty(nmax, np.float64)
    closed_b = np.empty(nmax, np.bool_)
    s_b = np.empty(w + 1)
    v_b = np.empty(w + 1)
    wt_b = np.empty(w + 1)
    rel_b = np.empty(w + 1, np.bool_)
    pv_b = np.empty(w + 1)
    pw_b = np.empty(w + 1)
    pc_b = np.empty(w + 1, np.int64)
    for y in range(h):
        a0, a1 = rs[y], rs[y + 1]
        if a1 - a0 < 2:
            continue
        ng = 0
        for a in range(a0, a1 - 1):
            gaps[ng] = x[a + 1] - x[a]
            ng += 1
        med = median(gaps, ng)  # in place, no copy per row
        closed = closed_b[:a1 - a0]  # closed[k]: a half-period starts at crossing a0 + k
        closed[:] = False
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
                asn = _asin01(s[i])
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
            mono = True  # as a rule the phase already rises: the isotonic fit is then the identity
            for i in range(1, n):
                mono &= v[i - 1] <= v[i]
            if not mono:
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
                    psi[y, q] = _asin01(last)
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
                    psi[y, q] = np.pi - _asin01(last)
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
    seg = np.full((h, w), -1, np.int32)
    wgt = np.zeros((h, w), np.float32)
    side = np.zeros((h, w), np.int8)
    mod = (np.full((h, w), np.inf, np.float32) if modulation is None else np.asarray(modulation, np.float32))
    _phase_kernel(sine.astype(np.float32, copy=False), mod, crossings.x, crossings.polarity, crossings.row_start,
                  float(o.peak_sine), float(o.max_gap_factor), float(o.min_weight), float(min_modulation),
                  psi, seg, wgt, side)
    return HalfPeriodPhase(psi=psi, segment=seg, weight=wgt, side=side)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")  # called per half-period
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _match_kernel(psi_a, seg_a, side_a, rs_a, xa_cross, xb_cross, rs_b, psi_b, seg_b, side_b, match, wgt_a, wgt_b,
                  rows, out_x, out_w, box):
    # rows are independent; every pixel of the (ascending) rows is written.  box gets (x0, y0, x1, y1),
    # end-exclusive, of the finite out_x on them (all 0 when none): it comes free with the writes
    h, w = psi_a.shape
    bx0, by0, bx1, by1 = w, h, 0, 0
    wb = psi_b.shape[1]
    sx = np.empty(4 * w + 8)
    sv = np.empty(4 * w + 8)
    for yi in range(rows.size):
        y = rows[yi]
        for x in range(w):
            out_x[y, x] = np.nan
            out_w[y, x] = 0.0
        a0, a1 = rs_a[y], rs_a[y + 1]
        if a1 - a0 < 2:
            continue  # no half-period on the row
        # a row's phase lies between its first and last crossings, open flanks (at most 0.75 of the
        # median gap) included: scan that span only
        gmax = 0.0
        for a in range(a0, a1 - 1):
            gmax = max(gmax, xa_cross[a + 1] - xa_cross[a])
        x = min(max(int(np.floor(xa_cross[a0] - gmax)) - 1, 0), w)
        x_end = min(max(int(np.ceil(xa_cross[a1 - 1] + gmax)) + 2, 0), w)
        while x < x_end:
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
            lo = 0
            t_prev = -1.0
            while x < w and seg_a[y, x] == a and side_a[y, x] == sd:
                t = psi_a[y, x]
                if k >= 2 and lo_v - 1e-3 <= t <= hi_v + 1e-3:
                    # the phase rises along the half-period: the search goes on from the last sample
                    if t < t_prev:
                        lo = 0
                    t_prev = t
                    while lo < k - 2 and sv[lo + 1] < t:
                        lo += 1
                    hi = lo + 1
                    if sv[hi] > sv[lo]:
                        f = min(max((t - sv[lo]) / (sv[hi] - sv[lo]), 0.0), 1.0)
                        xm = sx[lo] + f * (sx[hi] - sx[lo])
                    else:
                        xm = 0.5 * (sx[lo] + sx[hi])
                    out_x[y, x] = xm
                    if np.isfinite(xm):
                        bx0 = min(bx0, x)
                        bx1 = max(bx1, x + 1)
                        by0 = min(by0, y)
                        by1 = y + 1
                    # confidence combining both views' phase conditioning, the partner's taken at
                    # the nearest pixel of the matched column
                    qb = min(max(int(np.rint(xm)), 0), wb - 1) if np.isfinite(xm) else 0
                    wa_ = wgt_a[y, x]
                    wb_ = wgt_b[y, qb]
                    if wa_ > 0 and wb_ > 0 and np.isfinite(xm):
                        # 1 / (1 / wa + 1 / wb), one division
                        wa_ = max(wa_, 1e-6)
                        wb_ = max(wb_, 1e-6)
                        out_w[y, x] = wa_ * wb_ / (wa_ + wb_)
                x += 1
    if by1 == 0:
        bx0, by0, bx1 = 0, 0, 0
    box[0], box[1], box[2], box[3] = bx0, by0, bx1, by1
    return out_x


def match_dense(phase_a: HalfPeriodPhase, crossings_a: Crossings, crossings_b: Crossings,
                phase_b: HalfPeriodPhase, match_ab: np.ndarray, with_box: bool = False,
                rows: np.ndarray | None = None, out: tuple[np.ndarray, np.ndarray] | None = None):
    """For every pixel of view a, the sub-pixel column in view b where the phase is the same.

    phase_a, phase_b : unfolded phases of the two views (same rectified rows).
    crossings_a, crossings_b : the views' change-overs.  match_ab : (N_a,) int64 partner in b of each crossing of a.
    Returns (x_b, weight): (H, W) float64 column in b (NaN where unmatched) and (H, W) float32
    confidence combining both views' phase conditioning.  with_box : also return the (x0, y0, x1, y1)
    box of the finite x_b, as :func:`fringescan.core.localize.finite_box` gives it (without its
    full-image scan).
    rows, out : redo only these (ascending) rows of an earlier result ``out`` = (x_b, weight), in place
    (rows are independent: after some matches changed); the box is then that of these rows.
    """
    h, w = phase_a.psi.shape
    if rows is None:
        rows = np.arange(h, dtype=np.int64)
        out_x = np.empty((h, w))
        out_w = np.empty((h, w), np.float32)
    else:
        rows = np.asarray(rows, np.int64)
        out_x, out_w = out
    side_a = phase_a.side if phase_a.side is not None else np.zeros(phase_a.psi.shape, np.int8)
    side_b = phase_b.side if phase_b.side is not None else np.zeros(phase_b.psi.shape, np.int8)
    box = np.zeros(4, np.int64)
    _match_kernel(phase_a.psi, phase_a.segment, side_a, crossings_a.row_start, crossings_a.x, crossings_b.x,
                  crossings_b.row_start, phase_b.psi, phase_b.segment, side_b, match_ab, phase_a.weight,
                  phase_b.weight, rows, out_x, out_w, box)
    if with_box:
        return out_x, out_w, tuple(int(v) for v in box)
    return out_x, out_w


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _col_add(d, wt, yy, yr, c0, sgn, S, dq):
    # adds (sgn +1) or removes (-1) row yy to the column sums S of the usable pixels (finite, weight
    # > 0): q, q t, q t^2, q v, q v t, count, with t = yy - yr and v = d - c0; writes the row of dq
    # (d where usable, else NaN)
    t = float(yy - yr)
    drow = d[yy]
    wrow = wt[yy]
    dqr = dq[yy]
    s0 = S[0]
    s1 = S[1]
    s2 = S[2]
    v0 = S[3]
    v1 = S[4]
    nn = S[5]
    for x in range(d.shape[1]):
        v = drow[x]
        q = np.float64(wrow[x])
        ok = (q > 0) & (v == v)
        dqr[x] = v if ok else np.nan
        q = sgn * q if ok else 0.0
        v = v - c0 if ok else 0.0
        qt = q * t
        s0[x] += q
        s1[x] += qt
        s2[x] += qt * t
        v0[x] += q * v
        v1[x] += qt * v
        nn[x] += sgn if ok else 0.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _refit_plane(d, wt, todo, ry, rx, edge, c0, out):
    # weighted least-squares plane in a window, edge-aware: a neighbour beyond the slope-tolerant
    # threshold is another surface; the fitted centre value replaces the pixels in ``todo``.
    # The moments of all usable neighbours come from column sums rolled down the rows (anchored
    # afresh every 16 rows: small coordinates, no drift); the neighbours of another surface, a few
    # as a rule, are then taken out pixel by pixel (cheaper than summing every window: 1.7x here)
    h, w = d.shape
    thr = np.empty(2 * rx + 1)
    for i in range(2 * rx + 1):
        thr[i] = edge * (1.0 + 0.5 * abs(i - rx))
    y_first = h
    y_last = -1
    for y in range(h):
        for x in range(w):
            if todo[y, x]:
                y_first = min(y_first, y)
                y_last = y
                break
    S = np.zeros((6, w))
    C = np.zeros((6, w))  # the row's column sums centred on it: q, q dy, q dy^2, q v, q v dy, count
    dq = np.empty((h, w))
    yr = -1
    lo_row = 0
    hi_row = -1  # rows [lo_row, hi_row] are in S
    for y in range(y_first, y_last + 1):
        a = max(0, y - ry)
        b = min(h - 1, y + ry)
        if yr < 0 or y - yr >= 16:
            S[:] = 0.0
            yr = y
            for yy in range(a, b + 1):
                _col_add(d, wt, yy, yr, c0, 1.0, S, dq)
        else:
            for yy in range(lo_row, a):
                _col_add(d, wt, yy, yr, c0, -1.0, S, dq)
            for yy in range(hi_row + 1, b + 1):
                _col_add(d, wt, yy, yr, c0, 1.0, S, dq)
        lo_row, hi_row = a, b
        x0 = 0
        while x0 < w and not todo[y, x0]:
            x0 += 1
        if x0 == w:
            continue
        x1 = w
        while not todo[y, x1 - 1]:
            x1 -= 1
        t = float(y - yr)
        for x in range(max(0, x0 - rx), min(w, x1 + rx)):
            s0 = S[0, x]
            s1 = S[1, x]
            C[0, x] = s0
            C[1, x] = s1 - t * s0
            C[2, x] = S[2, x] - 2.0 * t * s1 + t * t * s0
            C[3, x] = S[3, x]
            C[4, x] = S[4, x] - t * S[3, x]
            C[5, x] = S[5, x]
        for x in range(x0, x1):
            c = d[y, x]
            if np.isnan(c) or not todo[y, x]:
                continue
            xa, xb = max(0, x - rx), min(w, x + rx + 1)
            a00 = a01 = a02 = a11 = a12 = a22 = r0 = r1 = r2 = cnt = 0.0
            for xx in range(xa, xb):
                dx = float(xx - x)
                k0 = C[0, xx]
                k1 = C[1, xx]
                k3 = C[3, xx]
                a00 += k0
                a01 += dx * k0
                a11 += dx * dx * k0
                a02 += k1
                a12 += dx * k1
                a22 += C[2, xx]
                r0 += k3
                r1 += dx * k3
                r2 += C[4, xx]
                cnt += C[5, xx]
            # take out the neighbours of another surface
            t0 = xa - x + rx
            for yy in range(a, b + 1):
                drow = dq[yy, xa:xb]
                for i in range(xb - xa):
                    v = drow[i]
                    if abs(v - c) > thr[t0 + i]:  # NaN (not usable): false
                        q = np.float64(wt[yy, xa + i])
                        dx = float(xa + i - x)
                        dy = float(yy - y)
                        qx = q * dx
                        qy = q * dy
                        vv = v - c0
                        a00 -= q
                        a01 -= qx
                        a02 -= qy
                        a11 -= qx * dx
                        a12 -= qx * dy
                        a22 -= qy * dy
                        r0 -= q * vv
                        r1 -= qx * vv
                        r2 -= qy * vv
                        cnt -= 1.0
            if cnt < 0.5:
                continue
            # the right-hand sides of the data relative to the centre (better conditioned)
            e = c - c0
            r0 -= e * a00
            r1 -= e * a01
            r2 -= e * a02
            out[y, x] = c + r0 / a00
            if cnt < 8.5:  # too few for a plane: the weighted mean
                continue
            # the centre value by Cramer's rule: no square roots or chained divisions on the path;
            # singular (a line of data): the mean.  The tests are Cholesky's pivots s1 = m2 / a00 and
            # s2 = det / m2 against 1e-9 a00, on the leading minors
            m2 = a00 * a11 - a01 * a01
            if m2 <= 1e-9 * a00 * a00:
                continue
            c00 = a11 * a22 - a12 * a12
            c01 = a02 * a12 - a01 * a22
            c02 = a01 * a12 - a02 * a11
            det = a00 * c00 + a01 * c01 + a02 * c02
            if det <= 1e-9 * a00 * m2:
                continue
            out[y, x] = c + (c00 * r0 + c01 * r1 + c02 * r2) / det
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _finite_mean(d):
    acc = 0.0
    n = 0
    for v in d.ravel():
        if np.isfinite(v):
            acc += v
            n += 1
    return acc / max(n, 1)


@numba.njit(cache=True, nogil=True, error_model="numpy")  # prange marks independent rows; serial: cheap, compiles 4x faster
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


@numba.njit(cache=True, nogil=True, error_model="numpy")  # prange marks independent rows; serial: cheap, compiles 4x faster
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
    # contiguous copies of crop views: the kernels then compile once for every caller (a view has
    # another layout, and a first frame with one would compile them again mid-scan)
    d = np.ascontiguousarray(disparity, np.float64)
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
        return _smooth_unweighted(d, valid, jump, np.ascontiguousarray(weight, np.float64), ry, rx, edge_px, order)
    # the fit is linear and holds a constant term: fitting d - c0 and adding c0 back is exact, and
    # keeps the float32 moments' magnitudes small; coordinates scaled to [-1, 1] keep the normal
    # equations well conditioned, so float32 correlations (twice as fast) lose no precision
    c0 = _finite_mean(d)
    jump = np.empty(d.shape, np.bool_)
    # q, qv with r0 zero rows above and below: the fit reads rows y - ry .. y + ry without tests
    r0 = max(ry, 6)
    qp = np.zeros((d.shape[0] + 2 * r0, d.shape[1]), np.float32)
    qvp = np.zeros_like(qp)
    wt32 = np.ascontiguousarray(weight, np.float32)
    _prep_kernel(d, wt32, float(edge_px), c0, jump, qp[r0:r0 + d.shape[0]], qvp[r0:r0 + d.shape[0]])
    sx, sy = 1.0 / max(rx, 1), 1.0 / max(ry, 1)
    exps = _EXPS[:3] if order == 1 else _EXPS
    need = sorted({(ea[0] + eb[0], ea[1] + eb[1]) for ea in exps for eb in exps})
    idx = np.array([[need.index((ea[0] + eb[0], ea[1] + eb[1])) for eb in exps] for ea in exps], np.int64)
    # the Cholesky pivots scale with the squared basis scale: the same singularity test as unscaled
    piv = np.array([(sx ** e[0] * sy ** e[1]) ** 2 for e in exps], np.float64) * 1e-6
    _fit_kernel(qp, qvp, r0, valid, ry, rx, sx, sy, np.array(need, np.int64), np.array(exps, np.int64), idx, piv, c0, out)
    # where the window straddles a depth edge the fit drifts from the data: refit those pixels with
    # the edge-aware kernel, which drops neighbours of another surface
    near_jump = cv2.dilate(jump.astype(np.uint8), np.ones((2 * ry + 1, 2 * rx + 1), np.uint8)).astype(bool)
    todo = _todo_kernel(d, out, near_jump, 0.5 * float(edge_px), np.empty(d.shape, np.bool_))
    if todo.any():
        # a plane on a smaller window there: on a window cut by the edge a quadric extrapolates and
        # amplifies noise, and a surface edge calls for a shorter reach
        _refit_plane(d, wt32, todo, ry // 2 + 1, rx // 2 + 1, float(edge_px), c0, out)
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
        _refit_plane(d, weight, todo, ry, rx, float(edge_px), _finite_mean(d), out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _row6(m, rows, x0, x1, piv, b6):
    # Cholesky solve of the 6x6 normal equations of each pixel of a row span, written out and
    # branch-free so that LLVM vectorises the loop; m : (27, W) the moments, rows : (21,) the row of m
    # holding each upper-triangle entry, rows 21 .. 26 of m the 6 right-hand sides.  b6 gets the
    # fitted centre value b0, NaN when a pivot is at or below
    # its limit (the caller then drops parameters)
    # float32 throughout (m, piv, b6): twice the lanes, and shorter sqrt / division latencies
    one = np.float32(1.0)
    nan = np.float32(np.nan)
    # the rows of the 21 entries, read once (repeated moments are not copied: they share a row)
    q0, q1, q2, q3, q4, q5, q6, q7, q8, q9, q10 = rows[0], rows[1], rows[2], rows[3], rows[4], rows[5], rows[6], rows[7], \
        rows[8], rows[9], rows[10]
    q11, q12, q13, q14, q15, q16, q17, q18, q19, q20 = rows[11], rows[12], rows[13], rows[14], rows[15], rows[16], \
        rows[17], rows[18], rows[19], rows[20]
    for x in range(x0, x1):
        a00 = m[q0, x]
        a01 = m[q1, x]
        a02 = m[q2, x]
        a03 = m[q3, x]
        a04 = m[q4, x]
        a05 = m[q5, x]
        a11 = m[q6, x]
        a12 = m[q7, x]
        a13 = m[q8, x]
        a14 = m[q9, x]
        a15 = m[q10, x]
        a22 = m[q11, x]
        a23 = m[q12, x]
        a24 = m[q13, x]
        a25 = m[q14, x]
        a33 = m[q15, x]
        a34 = m[q16, x]
        a35 = m[q17, x]
        a44 = m[q18, x]
        a45 = m[q19, x]
        a55 = m[q20, x]
        r0 = m[21, x]
        r1 = m[22, x]
        r2 = m[23, x]
        r3 = m[24, x]
        r4 = m[25, x]
        r5 = m[26, x]
        p0 = piv[0] * a00
        p1 = piv[1] * a00
        p2 = piv[2] * a00
        p3 = piv[3] * a00
        p4 = piv[4] * a00
        p5 = piv[5] * a00
        s0 = a00
        l00 = np.sqrt(s0)
        i0 = one / l00
        l10 = (a01) * i0
        s1 = a11 - l10 * l10
        l11 = np.sqrt(s1)
        i1 = one / l11
        l20 = (a02) * i0
        l21 = (a12 - l20 * l10) * i1
        s2 = a22 - l20 * l20 - l21 * l21
        l22 = np.sqrt(s2)
        i2 = one / l22
        l30 = (a03) * i0
        l31 = (a13 - l30 * l10) * i1
        l32 = (a23 - l30 * l20 - l31 * l21) * i2
        s3 = a33 - l30 * l30 - l31 * l31 - l32 * l32
        l33 = np.sqrt(s3)
        i3 = one / l33
        l40 = (a04) * i0
        l41 = (a14 - l40 * l10) * i1
        l42 = (a24 - l40 * l20 - l41 * l21) * i2
        l43 = (a34 - l40 * l30 - l41 * l31 - l42 * l32) * i3
        s4 = a44 - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43
        l44 = np.sqrt(s4)
        i4 = one / l44
        l50 = (a05) * i0
        l51 = (a15 - l50 * l10) * i1
        l52 = (a25 - l50 * l20 - l51 * l21) * i2
        l53 = (a35 - l50 * l30 - l51 * l31 - l52 * l32) * i3
        l54 = (a45 - l50 * l40 - l51 * l41 - l52 * l42 - l53 * l43) * i4
        s5 = a55 - l50 * l50 - l51 * l51 - l52 * l52 - l53 * l53 - l54 * l54
        l55 = np.sqrt(s5)
        i5 = one / l55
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
        ok = (s0 > p0) & (s1 > p1) & (s2 > p2) & (s3 > p3) & (s4 > p4) & (s5 > p5)
        b6[x] = b0 if ok else nan


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _add_tap_pair(dst, k, plus, minus, odd):
    # dst += k (plus -/+ minus): the taps at +u and -u of an even or odd power of the offset
    if odd:
        for x in range(dst.size):
            dst[x] += k * (plus[x] - minus[x])
    else:
        for x in range(dst.size):
            dst[x] += k * (plus[x] + minus[x])


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _fit_kernel(qp, qvp, r0, valid, ry, rx, sx, sy, need, exps, idx, piv, c0, out):
    # the weighted local-polynomial fit of every valid pixel, row by row: the window moments
    # sum_w q u^a v^b (need) and sum_w q (d - c0) u^a v^b (exps) as separable correlations (along
    # columns with v^b, then along rows with u^a, u = dx * sx, v = dy * sy), kept for one row only
    # (in cache), then the normal equations solved; zero outside the image (constant border).
    # qp, qvp : q and q (d - c0) with r0 >= max(ry, 6) zero rows above and below the image
    h, w = valid.shape
    nb = exps.shape[0]
    nm = need.shape[0]
    ncb = 0
    for i in range(nm):
        ncb = max(ncb, need[i, 1] + 1)
    nvb = 0
    for i in range(nb):
        nvb = max(nvb, exps[i, 1] + 1)
    ky = np.empty((ncb, 2 * ry + 1), np.float32)
    for bb in range(ncb):
        for t in range(2 * ry + 1):
            ky[bb, t] = ((t - ry) * sy) ** bb
    kx = np.empty((5, 2 * rx + 1), np.float32)
    for aa in range(5):
        for t in range(2 * rx + 1):
            kx[aa, t] = ((t - rx) * sx) ** aa
    # radii up to (6, 5), the usual ones: every correlation is one pass over the row with a fixed
    # tap count (zero taps past the radius), far fewer loads and stores than a pass per tap
    pc = max(rx, 5)
    pw = w + 2 * pc
    # float32 sums (twice the lanes of float64): the data are centred and the coordinates scaled
    colq = np.zeros((5, pw), np.float32)  # column sums, padded by pc zeros on both sides
    colv = np.zeros((3, pw), np.float32)
    # the row's moments and right-hand sides, laid out as _row6 takes them (the 21 upper-triangle
    # entries, then the 6 right-hand sides): each distinct moment computed once into its first
    # entry (home), which the repeated entries read (rows6)
    buf = np.empty((27, w), np.float32)
    b6 = np.empty(w, np.float32)
    piv32 = (piv * 100.0).astype(np.float32)  # float32 rounding: marginal pivots go to the float64 solve
    home = np.arange(nm)
    rrow = np.arange(nm, nm + nb)
    pair = np.empty(21, np.int64)  # upper triangle of idx, row-major: the order _row6 takes
    if nb == 6:
        home[:] = -1
        k = 0
        for i in range(6):
            for j in range(i, 6):
                pair[k] = idx[i, j]
                if home[idx[i, j]] < 0:
                    home[idx[i, j]] = k
                k += 1
        rrow = np.arange(21, 27)
    rows6 = np.empty(21, np.int64)  # the buf row of each upper-triangle entry (its moment's home)
    for i in range(21):
        rows6[i] = home[pair[i]] if nb == 6 else 0
    # each column sum (q v^b: source b, qv v^b: source 5 + b) feeds the moments u^a of a = 0 .. na - 1,
    # buf rows dest[source, a]
    dest = np.zeros((8, 5), np.int64)
    na = np.zeros(8, np.int64)
    for i in range(nm + nb):
        if i < nm:
            src_i, aa, row = need[i, 1], need[i, 0], home[i]
        else:
            src_i, aa, row = 5 + exps[i - nm, 1], exps[i - nm, 0], rrow[i - nm]
        dest[src_i, aa] = row
        na[src_i] = max(na[src_i], aa + 1)
    L = np.zeros((nb, nb))
    inv = np.zeros(nb)
    z = np.zeros(nb)
    bsol = np.zeros(nb)
    for y in range(h):
        x0 = 0
        while x0 < w and not valid[y, x0]:
            x0 += 1
        x1 = w
        while x1 > x0 and not valid[y, x1 - 1]:
            x1 -= 1
        if x1 <= x0:
            continue
        # columns feeding the span [x0, x1): [c0x, c1x) of the image, padded index + pc
        c0x, c1x = max(0, x0 - rx), min(w, x1 + rx)
        n = c1x - c0x
        for bb in range(ncb):
            for x in range(x0 - rx + pc, x1 + rx + pc):
                colq[bb, x] = 0.0
        for bb in range(nvb):
            for x in range(x0 - rx + pc, x1 + rx + pc):
                colv[bb, x] = 0.0
        # the taps pair up symmetrically (v^b is even or odd in dy): rows y + u and y - u once per u
        qr = qp[r0 + y, c0x:c1x]
        vr = qvp[r0 + y, c0x:c1x]
        cr = colq[0, c0x + pc:c1x + pc]
        for x in range(n):
            cr[x] += qr[x]
        cr = colv[0, c0x + pc:c1x + pc]
        for x in range(n):
            cr[x] += vr[x]
        for u in range(1, ry + 1):
            # slices indexed from 0 (no offsets): the loops vectorise; rows off the image are zero
            qpl = qp[r0 + y + u, c0x:c1x]
            qm = qp[r0 + y - u, c0x:c1x]
            vp = qvp[r0 + y + u, c0x:c1x]
            vm = qvp[r0 + y - u, c0x:c1x]
            for bb in range(ncb):
                _add_tap_pair(colq[bb, c0x + pc:c1x + pc], ky[bb, ry + u], qpl, qm, bb % 2 == 1)
            for bb in range(nvb):
                _add_tap_pair(colv[bb, c0x + pc:c1x + pc], ky[bb, ry + u], vp, vm, bb % 2 == 1)
        for i in range(nm + nb):
            if i < nm:
                dst = buf[home[i]]
                src = colq[need[i, 1]]
                aa = need[i, 0]
            else:
                dst = buf[rrow[i - nm]]
                src = colv[exps[i - nm, 1]]
                aa = exps[i - nm, 0]
            dst = dst[x0:x1]
            m = x1 - x0
            sc = src[x0 + pc:x1 + pc]
            if aa == 0:
                for x in range(m):
                    dst[x] = sc[x]
            else:
                for x in range(m):
                    dst[x] = 0.0
            for u in range(1, rx + 1):
                _add_tap_pair(dst, kx[aa, rx + u], src[x0 + pc + u:x1 + pc + u], src[x0 + pc - u:x1 + pc - u],
                              aa % 2 == 1)
        if nb == 6:
            _row6(buf, rows6, x0, x1, piv32, b6)
        for x in range(x0, x1):
            if not valid[y, x]:
                continue
            a00 = np.float64(buf[home[idx[0, 0]], x])
            if a00 <= 0:
                continue
            if nb == 6 and not np.isnan(b6[x]):
                out[y, x] = b6[x] + c0
                continue
            # fewer parameters where the window holds too little data for a quadric
            m = nb
            ok = False
            while not ok:
                ok = True
                for i in range(m):
                    for j in range(i + 1):
                        sacc = np.float64(buf[home[idx[j, i]], x])
                        for kq in range(j):
                            sacc -= L[i, kq] * L[j, kq]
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
                out[y, x] = np.float64(buf[rrow[0], x]) / a00 + c0
                continue
            for i in range(m):
                sacc = np.float64(buf[rrow[i], x])
                for kq in range(i):
                    sacc -= L[i, kq] * z[kq]
                z[i] = sacc * inv[i]
            for i in range(m - 1, -1, -1):
                sacc = z[i]
                for kq in range(i + 1, m):
                    sacc -= L[kq, i] * bsol[kq]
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
