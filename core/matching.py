"""Left/right matching of fringe change-overs on each rectified row by dynamic programming.

Cox et al.'s maximum-likelihood stereo, on primitives instead of pixels: the ordering constraint
holds along a row of a face, polarities must agree, a match costs the dissimilarity of what
surrounds the two crossings (texture of the white image, local fringe widths) and every crossing
left unmatched (occluded, out of view, or a false crossing) costs a fixed occlusion penalty.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from .fringes import Crossings
from .selection import median

# sample offsets across the fringe (local half-periods) and along it (rows) for the texture
# descriptor: wide enough that smooth texture still tells a fringe from its neighbour one period away
_OFFSETS_X = np.array([-4.0, -2.0, -1.0, 0.0, 1.0, 2.0, 4.0], np.float32)
_OFFSETS_Y = np.array([-5.0, 0.0, 5.0], np.float32)
# the close-up descriptor of the final pass: differences of foreshortening between the views grow
# with the span, so once the alignment is known a short span keeps more true matches
_NEAR_X = np.array([-1.0, -0.5, 0.0, 0.5, 1.0], np.float32)
_NEAR_Y = np.array([-2.0, 0.0, 2.0], np.float32)
# extend_runs' tolerances (local half-periods): the disparity step from the matched neighbour, and the
# distance from the prior
_EXTEND_STEP_TOL = 0.75
_EXTEND_PRIOR_TOL = 0.9

# ``map_rows(fn, ranges) -> [fn(lo, hi) for (lo, hi) in ranges]``, the results in order: a caller may
# run the calls on its own threads (the kernels release the GIL); core runs them here in turn
MapRows = Callable[[Callable, Sequence[tuple[int, int]]], list]


def _in_turn(fn: Callable, ranges: Sequence[tuple[int, int]]) -> list:
    return [fn(lo, hi) for lo, hi in ranges]


def _together(map_rows: MapRows | None, *fns: Callable) -> list:
    """``[fn() for fn in fns]`` through ``map_rows`` (one call a range), e.g. the two views side by side."""
    return (map_rows or _in_turn)(lambda i, _: fns[i](), [(i, i + 1) for i in range(len(fns))])


def _split(weights: np.ndarray, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous (lo, hi) ranges of ``weights``' indices holding about equal sums."""
    n = len(weights)
    if parts < 2 or n < 2:
        return [(0, n)]
    weights = np.asarray(weights)
    # whole weights (counts, flags) add up exactly in integers, in any order
    whole = weights.dtype.kind in "biu"
    total = (int(np.count_nonzero(weights)) if weights.dtype == np.bool_ else int(weights.sum())) if whole else None
    cuts = _cuts(weights, parts, 0 if whole else 0.0, total)
    bounds = [0, *cuts.tolist(), n]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


@numba.njit(cache=True, nogil=True)
def _cuts(weights, parts, zero, total):
    # np.searchsorted(np.cumsum(weights, float64), total * k / parts) for k = 1..parts-1 without the (N,)
    # sums (many calls a frame, on arrays of every crossing): the same running sum, walked to the last cut
    if total is None:
        total = zero
        for v in weights:
            total += v
    out = np.empty(parts - 1, np.int64)
    acc = zero
    i = 0
    for k in range(1, parts):
        t = np.float64(total) * k / parts
        while i < weights.size and acc + weights[i] < t:
            acc += weights[i]
            i += 1
        out[k - 1] = i
    return out


@dataclass(frozen=True)
class MatchOptions:
    """Costs of the row matcher (dimensionless; a match is kept when it costs less than two skips).

    occlusion_cost : cost of leaving one crossing unmatched between matches (occluded, false).
    edge_skip_fraction : the cost of one left unmatched before the first or after the last match of
        a row (out of the other camera's view), as a fraction of ``occlusion_cost``.
    texture_scale : mean absolute difference of gain-normalised white samples that costs 1.
    coarse_texture_scale : the same for the first (coarse, wide-descriptor) pass, which fixes the
        alignment of whole rows: texture is the only thing that tells a fringe from the one a period
        away on a large surface, so it weighs more there.
    width_scale : |log| ratio of local fringe widths that costs 1.
    prior_scale : cost 1 at this distance (in local half-periods) from a prior right position.
    disparity_range_px : (min, max) allowed ``x_left - x_right`` in rectified pixels.
    order_correction : re-decide each region's fringe order from the texture of the whole region
        (:func:`correct_fringe_order`).  order_z_threshold : standard errors its evidence must reach.
    edge_slides : unmatch regions that slid whole periods against the edge of the right view
        (:func:`unmatch_edge_slides`); with ``beyond_view`` also the matches that a run on their row
        puts beyond that edge (:func:`unmatch_beyond_view`).
    join_slips : move back by whole periods the small regions that meet a much larger one with a jump
        of whole periods along most of their boundary (:func:`join_slipped_regions`): where the texture
        cannot tell a fringe from the next, the surface's continuity can.
    wide_order_search : the order corrections of the row passes and of the grown matches weigh every
        shift by whole periods that stays on the rows, not only the near ones: a large surface of smooth
        texture, or one only partly in the other view, can slide by tens of periods as a whole.  A
        region moves to a far order when its evidence there covers ``wide_min_share`` of its
        half-periods and its mean cost drops below ``wide_cost_ratio`` of the current order's.
    grow_passes : extra passes that match what is left unmatched to the right crossing its matched
        neighbours along the fringe curve (within ``grow_rows_radius`` rows) predict, so steep bumps
        (a nose) that the long-curve prior of the row matcher misses are not lost.  Each pass also
        extends the runs of matches along the rows by fringe order (:func:`extend_runs`, a pair costing
        at most ``extend_max_cost``: the order and the smooth disparity step are the main evidence there).
    """

    occlusion_cost: float = 1.0
    edge_skip_fraction: float = 0.8
    texture_scale: float = 0.06
    coarse_texture_scale: float = 0.035
    width_scale: float = 0.7
    prior_scale: float = 0.5
    disparity_range_px: tuple[float, float] = (-1e9, 1e9)
    order_correction: bool = True
    order_z_threshold: float = 4.0
    edge_slides: bool = True
    beyond_view: bool = True
    join_slips: bool = True
    wide_order_search: bool = True
    wide_min_share: float = 0.2
    wide_cost_ratio: float = 0.7
    grow_passes: int = 6
    grow_rows_radius: int = 6
    grow_tol_widths: float = 0.3
    grow_max_cost: float = 1.6
    extend_max_cost: float = 3.0

    def __post_init__(self) -> None:
        for name in ("occlusion_cost", "texture_scale", "coarse_texture_scale", "width_scale", "prior_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MatchOptions.{name} must be > 0, got {getattr(self, name)}")
        lo, hi = self.disparity_range_px
        if not lo < hi:
            raise ValueError(f"MatchOptions.disparity_range_px must be (min, max) with min < max, got {(lo, hi)}")


def _row_parts(c: Crossings, map_rows: MapRows | None) -> list[tuple[int, int]]:
    """Row ranges of about equal crossings for ``map_rows`` (all rows in one without it)."""
    h = c.row_start.size - 1
    return _split(np.diff(c.row_start) + 1, 2) if map_rows is not None else [(0, h)]


def log_side_gaps(c: Crossings) -> tuple[np.ndarray, np.ndarray]:
    """:func:`side_gaps` as logarithms (what the width cost compares), NaN where there is no neighbour."""
    out = []
    for g in side_gaps(c):
        with np.errstate(divide="ignore", invalid="ignore"):
            out.append(np.where(g > 0, np.log(np.maximum(g, 1e-30)), np.nan).astype(np.float32))
    return out[0], out[1]


def side_gaps(c: Crossings) -> tuple[np.ndarray, np.ndarray]:
    """(gap to the previous crossing, gap to the next) on the same row, (N,) float32 px; 0 where none."""
    x = c.x
    n = x.size
    gl = np.zeros(n, np.float32)
    gr = np.zeros(n, np.float32)
    if n > 1:
        same = np.diff(c.rows) == 0
        d = np.diff(x).astype(np.float32)
        gr[:-1] = np.where(same, d, 0)
        gl[1:] = np.where(same, d, 0)
    return gl, gr


def local_widths(c: Crossings, radius: int = 3, map_rows: MapRows | None = None) -> np.ndarray:
    """(N,) float32: local half-period, the median gap between crossings within ``radius`` places
    on the row, px.  A median, because a missed, occluded or false crossing spoils one or two gaps.
    map_rows : optional runner of row ranges (see ``MapRows``)."""
    out = np.zeros(len(c), np.float32)
    (map_rows or _in_turn)(lambda y0, y1: _widths_kernel(c.x, c.row_start, radius, y0, y1, out), _row_parts(c, map_rows))
    return out


@numba.njit(cache=True, nogil=True)
def _widths_kernel(x, rs, radius, y0, y1, out):
    # the gaps lo..hi of each crossing's window kept sorted: the window slides along the row, so each
    # crossing removes and inserts a gap or two instead of sorting all (small_median's value)
    win = np.empty(2 * radius + 2)
    for y in range(y0, y1):
        a0, a1 = rs[y], rs[y + 1]
        w_lo, w_hi, wn = a0, a0, 0  # win[:wn] = sorted gaps w_lo..w_hi (gap b: x[b + 1] - x[b])
        for a in range(a0, a1):
            lo = max(a0, a - radius)
            hi = min(a1 - 1, a + radius)
            for b in range(w_lo, min(lo, w_hi)):
                v = x[b + 1] - x[b]
                i = 0
                while i < wn - 1 and win[i] != v:  # a short window: a scan finds it sooner than a bisection
                    i += 1
                wn -= 1
                for q in range(i, wn):
                    win[q] = win[q + 1]
            for b in range(max(w_hi, lo), hi):
                wn = _sorted_insert(win, wn, x[b + 1] - x[b])
            w_lo, w_hi = lo, hi
            out[a] = (win[wn // 2] if wn % 2 == 1 else 0.5 * (win[wn // 2 - 1] + win[wn // 2])) if wn > 0 else 0.0
    return out


@numba.njit(cache=True, nogil=True)
def _descriptor_kernel(img, mask, x, rs, widths, ox, oy, wanted, y0, y1, out):
    # the crossings of rows y0..y1: samples on the wanted rows, -1 on the others
    h, w = img.shape
    for y in range(y0, y1):
        if not wanted[y]:
            out[rs[y]:rs[y + 1]] = -1.0
            continue
        for a in range(rs[y], rs[y + 1]):
            wa = np.float64(widths[a])
            hw = 1.0 if wa < 1.0 else wa  # np.maximum(widths, 1.0), NaN kept
            tot = 0.0
            cnt = 0
            k = 0
            for yo in oy:
                yy = y + yo
                y_in = 0.0 <= yy <= h - 1.001
                yi = int(yy)
                fy = yy - yi
                ym = int(yy + 0.5)
                for xo in ox:
                    xx = x[a] + xo * hw
                    if not (y_in and 0.0 <= xx <= w - 1.001):
                        out[a, k] = -1.0  # off the image: no evidence either way
                        k += 1
                        continue
                    if not mask[ym, int(xx + 0.5)]:
                        # off the lit object: what lies there differs between the views (a limb, the
                        # background), so it is no evidence either way
                        out[a, k] = -1.0
                        k += 1
                        continue
                    x0 = int(xx)
                    fx = xx - x0
                    v = img[yi, x0] * (1 - fx) + img[yi, x0 + 1] * fx
                    if fy != 0.0:  # on a pixel row (the offsets are whole rows) the row below weighs 0 exactly
                        v = v * (1 - fy) + (img[yi + 1, x0] * (1 - fx) + img[yi + 1, x0 + 1] * fx) * fy
                    out[a, k] = v
                    tot += v
                    cnt += 1
                    k += 1
            mean = max(tot / max(cnt, 1), 1.0)  # grey levels: a black patch is not amplified into noise
            for q in range(k):
                if out[a, q] >= 0.0:
                    out[a, q] /= mean
    return out


def texture_descriptors(white: np.ndarray, c: Crossings, widths: np.ndarray,
                        mask: np.ndarray | None = None, near: bool = False,
                        rows: np.ndarray | None = None, map_rows: MapRows | None = None) -> np.ndarray:
    """(N, K) float32 gain-normalised samples of the white image around each crossing.

    Samples sit at multiples of the local half-period across the fringe and a few rows along it, so
    the descriptor is the same in both views whatever the fringe width and the camera gain; wide
    enough that smooth texture still tells a fringe from the one a period away.  Samples off
    ``mask`` (the object's lit region) or the image are -1 (samples are never negative) and left
    out of the comparison: a sentinel rather than NaN keeps the comparison loop free of branches.
    near : the short-span descriptor (for matching once the alignment is known).
    rows : optional image rows whose crossings are wanted; the others get no samples (-1).
    map_rows : optional runner of row ranges (see ``MapRows``).
    """
    out, fn, weights = _descriptor_job(white, c, widths, mask, near, rows)
    (map_rows or _in_turn)(fn, _split(weights, 2) if map_rows is not None else [(0, weights.size)])
    return out


def _descriptor_job(white, c, widths, mask, near, rows):
    """texture_descriptors' (output, fn(y0, y1) filling it for those rows, work weight of each row);
    ``widths`` is read when fn runs."""
    ox, oy = (_NEAR_X, _NEAR_Y) if near else (_OFFSETS_X, _OFFSETS_Y)
    out = np.empty((len(c), ox.size * oy.size), np.float32)
    h = c.row_start.size - 1
    if rows is None:
        wanted = np.ones(h, np.bool_)
    else:
        wanted = np.zeros(h, np.bool_)
        wanted[np.asarray(rows, np.int64)] = True
    m = np.ones(white.shape, np.bool_) if mask is None else np.asarray(mask, np.bool_)
    img, ox, oy = np.asarray(white, np.float32), ox.astype(np.float64), oy.astype(np.float64)
    widths = np.asarray(widths)
    # a crossing's samples cost about its K entries' fill times 20
    weights = np.diff(c.row_start) * np.where(wanted, 20, 1) + 1
    return out, lambda y0, y1: _descriptor_kernel(img, m, c.x, c.row_start, widths, ox, oy, wanted, y0, y1, out), weights


def _rows_of_both(map_rows: MapRows | None, left_job: tuple, right_job: tuple) -> None:
    """``fn(y0, y1)`` of each view's ``(fn, weight of each row)`` over all its rows, the two views' rows
    handed to ``map_rows`` together (one hand-out, ranges of about equal weight)."""
    (fl, wl), (fr, wr) = left_job, right_job
    hl = wl.size

    def run(lo: int, hi: int) -> None:
        if lo < hl:
            fl(lo, min(hi, hl))
        if hi > hl:
            fr(max(lo, hl) - hl, hi - hl)

    (map_rows or _in_turn)(run, _split(np.r_[wl, wr], 2) if map_rows is not None else [(0, hl + wr.size)])


@numba.njit(cache=True, nogil=True)
def _pair_cost(a, b, lf, rf, lgl, lgr, rgl, rgr, tex_s, wid_s):
    """Cost of pairing left crossing a with right crossing b: (texture cost, width cost, samples).

    Texture: mean |difference| of the descriptors over the samples both on the object (>= 0), capped
    at 3.  Width: the best of the two sides' log width ratios (an occlusion next to one crossing
    spoils one side only), capped at 3; ``lgl`` etc. are log gaps, NaN where there is no neighbour.
    """
    c, nq = _texture_cost(a, b, lf, rf, tex_s)
    return c, _width_cost(a, b, lgl, lgr, rgl, rgr, wid_s), nq


@numba.njit(cache=True, nogil=True)
def _texture_cost(a, b, lf, rf, tex_s):
    # the texture part of _pair_cost: (cost, samples compared)
    tc, nq = _abs_diff_sum(a, b, lf, rf)
    return min(tc / max(nq, 1) / tex_s, 3.0), nq


@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def _abs_diff_sum(a, b, lf, rf):
    # sum of |lf[a] - rf[b]| over the samples both have, and their number.  The sum may be taken in
    # any order (it vectorises): float32 differences of gain-normalised samples add up exactly in float64
    tc = 0.0
    nq = 0
    for q in range(lf.shape[1]):
        u = lf[a, q]
        v = rf[b, q]
        both = (u >= 0.0) & (v >= 0.0)
        tc += both * abs(u - v)
        nq += both
    return tc, nq


@numba.njit(cache=True, nogil=True)
def _width_cost(a, b, lgl, lgr, rgl, rgr, wid_s):
    # the width part of _pair_cost
    wc = 3.0
    t = abs(lgl[a] - rgl[b])  # NaN (compares false) where a side has no neighbour
    if t < 3.0 * wid_s:
        wc = t / wid_s
    t = abs(lgr[a] - rgr[b])
    if t < wc * wid_s:
        wc = t / wid_s
    return wc


@numba.njit(cache=True, nogil=True)
def _dp_rows(lx, lp, lrs, lw, lgl, lgr, lf, rx, rp, rrs, rw, rgl, rgr, rf, prior, occ, edge_frac, tex_s, wid_s, pri_s,
             dlo, dhi, rows, match):
    for y in rows:
        la, lb = lrs[y], lrs[y + 1]
        ra, rb = rrs[y], rrs[y + 1]
        n = lb - la
        m = rb - ra
        if n == 0 or m == 0:
            continue
        D = np.empty((n + 1, m + 1), np.float64)
        B = np.empty((n + 1, m + 1), np.int8)
        # crossings before the first match or after the last one are out of the other view, not
        # occluded: they cost less, so slipping a whole run by a fringe (two interior skips to gain
        # two matches at the row's end) is no longer a tie that faint texture alone must break
        oe = edge_frac * occ
        for j in range(m + 1):
            D[0, j] = j * oe
            B[0, j] = 2
        for i in range(1, n + 1):
            D[i, 0] = i * oe
            B[i, 0] = 1
            a = la + i - 1
            xlo = lx[a] - dhi[a]
            xhi = lx[a] - dlo[a]
            for j in range(1, m + 1):
                best = D[i - 1, j] + occ
                bb = 1
                t = D[i, j - 1] + occ
                if t < best:
                    best = t
                    bb = 2
                b = ra + j - 1
                # outside the disparity window only skips are possible: the cell stays cheap
                if lp[a] == rp[b] and rx[b] >= xlo and rx[b] <= xhi:
                    # texture last, and only where the other terms leave the match cheaper than a skip
                    # (it is >= 0 and rounding is monotone: the same choice as with it)
                    wc = _width_cost(a, b, lgl, lgr, rgl, rgr, wid_s)
                    pc = 0.0
                    if prior[a] == prior[a]:  # not NaN
                        hw = max(lw[a], 1.0)
                        pc = min(abs(rx[b] - prior[a]) / (hw * pri_s), 3.0)
                    if D[i - 1, j - 1] + (wc + pc) < best:
                        c, nq = _texture_cost(a, b, lf, rf, tex_s)
                        t = D[i - 1, j - 1] + ((c + wc) + pc)
                        if t < best:
                            best = t
                            bb = 0
                D[i, j] = best
                B[i, j] = bb
        # best end state: a row ends on its last match, the rest left unmatched at the edge cost
        bi, bj = n, m
        best_end = D[n, m]
        for i in range(n + 1):
            for j in range(m + 1):
                if not ((i == 0 and j == 0) or B[i, j] == 0):
                    continue
                t = D[i, j] + ((n - i) + (m - j)) * oe
                if t < best_end - 1e-12:
                    best_end = t
                    bi, bj = i, j
        i, j = bi, bj
        while i > 0 and j > 0:
            bb = B[i, j]
            if bb == 0:
                match[la + i - 1] = ra + j - 1
                i -= 1
                j -= 1
            elif bb == 1:
                i -= 1
            else:
                j -= 1
    return match


@numba.njit(cache=True, nogil=True)
def _dp_rows_sparse(lx, lp, lrs, lw, lgl, lgr, lf, rx, rp, rrs, rw, rgl, rgr, rf, prior, occ, edge_frac, tex_s, wid_s,
                    pri_s, dlo, dhi, rows, match):
    # The row DP of _dp_rows over its candidate pairs only (same polarity, inside the disparity
    # window): a path's cost is its match costs plus occ per interior skip and oe per skip before
    # the first or after the last match, so the best path ending in pair (i, j) is
    #   F(i, j) = c(i, j) + min(lead(i, j), occ (i + j) + min over i' < i, j' < j of G(i', j')),
    #   G = F - occ (i' + j' + 2),
    # a prefix minimum over j kept in a Fenwick tree while i advances.  With narrow windows (the
    # passes after the first) this costs the candidates, not the n x m cells.
    oe = edge_frac * occ
    useless = 2.0 * occ if edge_frac <= 1.0 else np.inf
    for y in rows:
        la, lb = lrs[y], lrs[y + 1]
        ra, rb = rrs[y], rrs[y + 1]
        n = lb - la
        m = rb - ra
        if n == 0 or m == 0:
            continue
        # candidates, in order of i then j
        cap = 16 * n + 16
        ci = np.empty(cap, np.int64)
        cj = np.empty(cap, np.int64)
        cf = np.empty(cap, np.float64)
        k = 0
        j0, j1 = 0, 0
        for i in range(n):
            a = la + i
            xlo = lx[a] - dhi[a]
            xhi = lx[a] - dlo[a]
            # the window in the right row (np.searchsorted left and right), walked on from the last
            # crossing's: windows move along the row with it
            while j0 < m and rx[ra + j0] < xlo:
                j0 += 1
            while j0 > 0 and rx[ra + j0 - 1] >= xlo:
                j0 -= 1
            while j1 < m and rx[ra + j1] <= xhi:
                j1 += 1
            while j1 > 0 and rx[ra + j1 - 1] > xhi:
                j1 -= 1
            for j in range(j0, j1):
                b = ra + j
                if lp[a] != rp[b]:
                    continue
                # a pair costing at least two skips is never on a best path (two interior skips, or
                # cheaper edge ones, replace it at no more cost): it is no candidate, and its texture
                # is only compared where the other terms leave it below that
                pc = 0.0
                if prior[a] == prior[a]:  # not NaN
                    hw = max(lw[a], 1.0)
                    pc = min(abs(rx[b] - prior[a]) / (hw * pri_s), 3.0)
                if pc >= useless:
                    continue
                wc = _width_cost(a, b, lgl, lgr, rgl, rgr, wid_s)
                if wc + pc >= useless:
                    continue
                c, nq = _texture_cost(a, b, lf, rf, tex_s)
                c = (c + wc) + pc
                if c >= useless:
                    continue
                if k == cap:  # wide windows: grow the candidate buffers
                    cap *= 2
                    ci2, cj2, cf2 = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float64)
                    ci2[:k] = ci[:k]
                    cj2[:k] = cj[:k]
                    cf2[:k] = cf[:k]
                    ci, cj, cf = ci2, cj2, cf2
                ci[k] = i
                cj[k] = j
                cf[k] = c
                k += 1
        if k == 0:
            continue
        # Fenwick tree over j (1-based) of (min G, candidate index) for the candidates of earlier rows i
        tv = np.full(m + 1, np.inf)
        ti = np.full(m + 1, -1, np.int64)
        F = np.empty(k, np.float64)
        pred = np.empty(k, np.int64)
        s = 0
        best_end = (n + m) * oe  # nothing matched
        best_k = -1
        while s < k:
            e = s
            while e < k and ci[e] == ci[s]:
                e += 1
            for q in range(s, e):
                i, j = ci[q], cj[q]
                # leading skips: along one border at oe, then inside at occ
                a_, b_ = i, j
                lead = min(oe * a_ + occ * b_, oe * b_ + occ * a_)
                g = np.inf
                gi = -1
                p = j  # prefix j' < j: tree positions 1..j
                while p > 0:
                    if tv[p] < g:
                        g = tv[p]
                        gi = ti[p]
                    p -= p & (-p)
                via = occ * (i + j) + g
                if via < lead:
                    F[q] = cf[q] + via
                    pred[q] = gi
                else:
                    F[q] = cf[q] + lead
                    pred[q] = -1
                t = F[q] + ((n - 1 - i) + (m - 1 - j)) * oe
                if t < best_end - 1e-12:
                    best_end = t
                    best_k = q
            for q in range(s, e):
                gq = F[q] - occ * (ci[q] + cj[q] + 2)
                p = cj[q] + 1
                while p <= m:
                    if gq < tv[p]:
                        tv[p] = gq
                        ti[p] = q
                    p += p & (-p)
            s = e
        q = best_k
        while q >= 0:
            match[la + ci[q]] = ra + cj[q]
            q = pred[q]
    return match


def crossing_features(left: Crossings, right: Crossings, white_left: np.ndarray, white_right: np.ndarray,
                      masks: tuple[np.ndarray, np.ndarray] | None = None, near: bool = False,
                      widths: tuple[np.ndarray, np.ndarray] | None = None, rows: np.ndarray | None = None,
                      map_rows: MapRows | None = None):
    """(left widths, left descriptors, right widths, right descriptors) for :func:`match_rows`
    (``widths``: the two local widths if already known; ``rows``: only the crossings of these rows
    get descriptors; ``map_rows``: optional runner of row ranges, see ``MapRows``)."""
    ml, mr = masks if masks is not None else (None, None)
    lw, rw = widths if widths is not None else (np.zeros(len(left), np.float32), np.zeros(len(right), np.float32))
    jobs = []
    for c, white, w, mask in ((left, white_left, lw, ml), (right, white_right, rw, mr)):
        out, fn, weights = _descriptor_job(white, c, w, mask, near, rows)
        if widths is None:  # a row's descriptors need its own crossings' widths only: found first, by row
            def fn(y0, y1, c=c, w=w, descr=fn):
                _widths_kernel(c.x, c.row_start, 3, y0, y1, w)  # local_widths(c)
                descr(y0, y1)

            weights = weights + np.diff(c.row_start)
        jobs.append((out, fn, weights))
    _rows_of_both(map_rows, jobs[0][1:], jobs[1][1:])
    return lw, jobs[0][0], rw, jobs[1][0]


def match_rows(left: Crossings, right: Crossings, white_left: np.ndarray, white_right: np.ndarray,
               options: MatchOptions | None = None, prior_x_right: np.ndarray | None = None,
               disparity_window_px: tuple[np.ndarray, np.ndarray] | None = None,
               rows: np.ndarray | None = None, features: tuple | None = None,
               gaps: tuple | None = None, map_rows: MapRows | None = None) -> np.ndarray:
    """Match left to right crossings, row by row.

    left, right : crossings of the two rectified views (same number of rows).
    white_left, white_right : (H, W) rectified white images (grey levels), for the texture cost.
    prior_x_right : optional (N_left,) float64 expected right column of each left crossing (NaN: none).
    disparity_window_px : optional per-left-crossing (lo, hi) arrays of allowed ``x_left - x_right``,
        intersected with ``options.disparity_range_px``.
    rows : optional rows to match (default all); crossings of other rows stay unmatched.
    features : optional (left widths, left descriptors, right widths, right descriptors) computed
        once by :func:`crossing_features` (reused across passes).
    gaps : optional (log_side_gaps(left), log_side_gaps(right)), likewise.
    map_rows : optional runner of ranges of ``rows`` (see ``MapRows``): the rows are independent.
    Returns (N_left,) int64: index into ``right`` of each left crossing's match, -1 where unmatched.
    """
    o = options or MatchOptions()
    if left.row_start.size != right.row_start.size:
        raise ValueError("left and right crossings must come from images with the same number of rows")
    lw, lf, rw, rf = features if features is not None else crossing_features(left, right, white_left, white_right)
    prior = (np.full(len(left), np.nan) if prior_x_right is None
             else np.asarray(prior_x_right, np.float64).reshape(-1))
    if prior.size != len(left):
        raise ValueError(f"prior_x_right must have one value per left crossing ({len(left)}), got {prior.size}")
    match = np.full(len(left), -1, np.int64)
    lo, hi = o.disparity_range_px
    dlo = np.full(len(left), float(lo))
    dhi = np.full(len(left), float(hi))
    if disparity_window_px is not None:
        dlo = np.maximum(dlo, np.nan_to_num(np.asarray(disparity_window_px[0], np.float64), nan=-np.inf))
        dhi = np.minimum(dhi, np.nan_to_num(np.asarray(disparity_window_px[1], np.float64), nan=np.inf))
    rows = (np.arange(left.row_start.size - 1) if rows is None else np.asarray(rows, np.int64))
    (lgl, lgr), (rgl, rgr) = gaps if gaps is not None else (log_side_gaps(left), log_side_gaps(right))
    # the same optimum two ways: over all n x m cells when most pairs are candidates (the full range),
    # over the candidate pairs alone when a window leaves a few per crossing (cost linear in them)
    dp = _dp_rows_sparse if disparity_window_px is not None else _dp_rows

    def run(i0: int, i1: int) -> np.ndarray:
        return dp(left.x, left.polarity, left.row_start, lw, lgl, lgr, lf, right.x, right.polarity,
                  right.row_start, rw, rgl, rgr, rf, prior, o.occlusion_cost, o.edge_skip_fraction,
                  o.texture_scale, o.width_scale, o.prior_scale, dlo, dhi, rows[i0:i1], match)

    if map_rows is None:
        return run(0, rows.size)
    # a row costs about its cells (the full DP) or its crossings (the candidate DP)
    nl, nr = np.diff(left.row_start)[rows], np.diff(right.row_start)[rows]
    map_rows(run, _split(nl * nr + 1 if disparity_window_px is None else nl + 1, 2))
    return match


@dataclass(frozen=True, eq=False)
class CurveOrder:
    """Left crossings by fringe curve, then row (``order = np.lexsort((rows, labels))``), with their
    labels and rows in that order: what every prior pass walks, sorted once."""

    order: np.ndarray
    labels: np.ndarray
    rows: np.ndarray
    starts: np.ndarray | None = None  # where each curve starts in that order, then len(order) (found if not given)

    def __post_init__(self) -> None:
        if self.starts is None:
            lab = self.labels
            object.__setattr__(self, "starts", np.r_[0, np.flatnonzero(lab[1:] != lab[:-1]) + 1, lab.size])

    @classmethod
    def of(cls, rows: np.ndarray, labels: np.ndarray) -> CurveOrder:
        lab = np.asarray(labels, np.int64)
        rows = np.asarray(rows)
        if lab.size and lab.min() >= 0 and lab.max() < lab.size and np.all(np.diff(rows) >= 0):
            # crossings come row by row, so a stable sort by label alone is the lexsort; labels that
            # are crossing indices (link_fringe_curves) sort by counting
            order = _counting_sort(lab, lab.size)
        else:
            order = np.lexsort((rows, lab))
        return cls(order, lab[order], rows[order])


@numba.njit(cache=True, nogil=True)
def _counting_sort(keys, nkeys):
    # stable argsort of keys in 0..nkeys-1
    n = keys.size
    start = np.zeros(nkeys + 1, np.int64)
    for i in range(n):
        start[keys[i] + 1] += 1
    for k in range(nkeys):
        start[k + 1] += start[k]
    order = np.empty(n, np.int64)
    for i in range(n):
        order[start[keys[i]]] = i
        start[keys[i]] += 1
    return order


def disparity_prior(left: Crossings, right: Crossings, match: np.ndarray, labels: np.ndarray | None = None,
                    rows_radius: int = 12, cols_radius_widths: float = 4.0, min_votes: int = 3,
                    widths: np.ndarray | None = None, need: np.ndarray | None = None,
                    curve_order: np.ndarray | CurveOrder | None = None, fallback_rows_radius: int | None = None,
                    map_rows: MapRows | None = None) -> np.ndarray:
    """Robust expected right column of every left crossing from its neighbours' matches.

    With ``labels`` (fringe curves, see :func:`fringescan.core.axis.link_fringe_curves`), the
    neighbours are the matched crossings of the same curve within ``rows_radius`` rows: disparity
    varies slowly along a fringe even on a steep nose side.  Without (or where the curve has fewer
    than ``min_votes`` matches), those within ``rows_radius`` rows and ``cols_radius_widths`` local
    fringe widths.  The median of their disparities outvotes a row whose matcher slipped by a fringe.
    need : optional (N_left,) bool, the crossings whose prior is wanted (the rest stay NaN).
    curve_order : optional ``np.lexsort((left.rows, labels))`` or :class:`CurveOrder` when the caller has it.
    fallback_rows_radius : rows of the neighbourhood without curves (default ``rows_radius``): a long
        stretch of one fringe curve outvotes a slip, but a tall window of other fringes mixes in the
        disparities of rows far away (a slanted surface) and biases the prior.
    map_rows : optional runner of ranges of crossings (see ``MapRows``).
    Returns (N_left,) float64, NaN where no neighbour matched.
    """
    out = np.full(len(left), np.nan)
    need = np.ones(len(left), np.bool_) if need is None else np.asarray(need, np.bool_)
    if not (match >= 0).any():
        return out
    disp = _disparities(left.x, right.x, match)
    run = map_rows or _in_turn
    n = len(left)
    if labels is not None:
        if not isinstance(curve_order, CurveOrder):
            rows = left.rows
            curve_order = (CurveOrder.of(rows, labels) if curve_order is None
                           else CurveOrder(curve_order, np.asarray(labels, np.int64)[curve_order], rows[curve_order]))
        order, lab_s, rows_s = curve_order.order, curve_order.labels, curve_order.rows
        parts = [(0, n)]
        if map_rows is not None:  # halves of about equal need, cut between two curves
            cut = _curve_cut(order, need, curve_order.starts)
            parts = [(0, cut), (cut, n)]
        run(lambda s0, s1: _curve_prior_kernel(order, lab_s, rows_s, disp, need, left.x, rows_radius, min_votes,
                                               s0, s1, out), parts)
    widths = np.maximum(local_widths(left) if widths is None else widths, 1.0)
    rr_fb = rows_radius if fallback_rows_radius is None else int(fallback_rows_radius)
    mrs, mx, md, nxt = _matched_by_row(left.x, left.row_start, disp)
    left_to_do = need & np.isnan(out)
    parts = [(0, n)]
    if map_rows is not None:  # halves of about equal work: a crossing costs about the matches its window holds
        cut = _window_cut(left_to_do, left.row_start, mrs, rr_fb, 2.0 * cols_radius_widths)
        parts = [(0, cut), (cut, n)]
    run(lambda a0, a1: _prior_kernel(left.x, left.row_start, mrs, mx, md, nxt, widths, rr_fb, cols_radius_widths,
                                     min_votes, left_to_do, a0, a1, out), parts)
    return out


@numba.njit(cache=True, nogil=True)
def _curve_cut(order, need, starts):
    # the start of the first curve at or after the middle of the work in curve order: every crossing
    # is walked, a needed one costs a window median besides (about 8 walks)
    total = order.size
    for v in need:
        total += 8 * v
    t = total / 2
    acc = 0
    k = 0
    while k < order.size and acc + 1 + 8 * need[order[k]] < t:
        acc += 1 + 8 * need[order[k]]
        k += 1
    return starts[min(np.searchsorted(starts, k), starts.size - 1)]


@numba.njit(cache=True, nogil=True)
def _window_cut(todo, rs, mrs, rr, span):
    # the crossing at the middle of the fallback prior's work: a crossing to do costs 1 plus about the
    # matches in its window, span local widths (one crossing each) on each row of rr rows around
    h = rs.size - 1
    share = np.empty(h + 1)  # running sum of the rows' matched shares
    share[0] = 0.0
    for y in range(h):
        share[y + 1] = share[y] + (mrs[y + 1] - mrs[y]) / max(rs[y + 1] - rs[y], 1)
    cost = np.empty(h)
    total = 0.0
    for y in range(h):
        cost[y] = 1.0 + span * (share[min(y + rr + 1, h)] - share[max(y - rr, 0)])
        for a in range(rs[y], rs[y + 1]):
            if todo[a]:
                total += cost[y]
    acc = 0.0
    for y in range(h):
        for a in range(rs[y], rs[y + 1]):
            if todo[a]:
                acc += cost[y]
                if acc >= 0.5 * total:
                    return a
    return rs[h]


@numba.njit(cache=True, nogil=True)
def _disparities(lx, rx, match):
    # x_left - x_right of each matched left crossing, NaN where unmatched
    out = np.empty(lx.size)
    for a in range(lx.size):
        out[a] = lx[a] - rx[match[a]] if match[a] >= 0 else np.nan
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _sorted_insert(win, wn, v):
    # insert v into the sorted win[:wn]; returns the new length
    i = wn
    while i > 0 and win[i - 1] > v:
        win[i] = win[i - 1]
        i -= 1
    win[i] = v
    return wn + 1


@numba.njit(cache=True, nogil=True, inline="always")
def _sorted_remove(win, wn, v):
    # remove one value equal to v from the sorted win[:wn]; returns the new length
    i = np.searchsorted(win[:wn], v)
    for q in range(i, wn - 1):
        win[q] = win[q + 1]
    return wn - 1


@numba.njit(cache=True, nogil=True)
def _curve_prior_kernel(order, lab_s, rows_s, disp, need, x, rr, min_votes, s0, s1, out):
    # per fringe curve (crossings sorted by row; ``*_s`` are in that order), the median disparity of
    # its matched crossings in a window centred on the row: centred so that a trend along the fringe
    # (a slanted surface) gives its value at the row, not a value pulled towards the curve's middle
    # near its ends.  The curve's matched crossings are gathered once; each window is found by
    # bisection in them.  Sorted places s0..s1 (whole curves); disp and need by crossing.
    n = s1
    mrow = np.empty(n, np.int64)
    mval = np.empty(n, np.float64)
    buf = np.empty(2 * rr + 2, np.float64)
    win = np.empty(2 * rr + 2, np.float64)
    s = s0
    while s < n:
        e = s
        lab = lab_s[s]
        wanted = False
        while e < n and lab_s[e] == lab:
            wanted |= need[order[e]]
            e += 1
        if not wanted:  # (most curves, in the grow passes): their matches are not gathered
            s = e
            continue
        cnt_m = 0
        for q in range(s, e):
            v = disp[order[q]]
            if not np.isnan(v):
                mrow[cnt_m] = rows_s[q]
                mval[cnt_m] = v
                cnt_m += 1
        if cnt_m >= min_votes:
            y_first = rows_s[s]
            y_last = rows_s[e - 1]
            # the window's matches kept sorted (win[:wn] = mval[w_lo:w_hi]): the window slides down the
            # curve, so each row removes and inserts a few values instead of selecting among all
            w_lo, w_hi, wn = 0, 0, 0
            lo, hi = 0, 0
            for k in range(s, e):
                if not need[order[k]]:
                    continue
                y = rows_s[k]
                r = min(rr, y - y_first, y_last - y)
                if r < 8:
                    r = min(rr, 8)  # too close to an end for a centred window: take a short one
                # the window's bounds in the matches (np.searchsorted left and right), walked on from
                # the last ones: both move down the curve with the row
                while lo < cnt_m and mrow[lo] < y - r:
                    lo += 1
                while lo > 0 and mrow[lo - 1] >= y - r:
                    lo -= 1
                while hi < cnt_m and mrow[hi] <= y + r:
                    hi += 1
                while hi > 0 and mrow[hi - 1] > y + r:
                    hi -= 1
                cnt = min(hi - lo, buf.size)
                if cnt < min_votes:
                    continue
                if hi - lo > buf.size:  # more than one match per row: the first ones, as they come
                    for q in range(cnt):
                        buf[q] = mval[lo + q]
                    out[order[k]] = x[order[k]] - median(buf, cnt)
                    continue
                if lo < w_lo or hi < w_hi or lo >= w_hi:
                    w_lo, w_hi, wn = lo, lo, 0  # not a slide: start afresh
                for q in range(w_lo, lo):
                    wn = _sorted_remove(win, wn, mval[q])
                for q in range(max(w_hi, lo), hi):
                    wn = _sorted_insert(win, wn, mval[q])
                w_lo, w_hi = lo, hi
                med = win[wn // 2] if wn % 2 == 1 else 0.5 * (win[wn // 2 - 1] + win[wn // 2])
                out[order[k]] = x[order[k]] - med
        s = e
    return out


@numba.njit(cache=True, nogil=True)
def _matched_by_row(x, rs, disp):
    # the matched crossings alone, row by row, and for each row the next row holding any: a window of
    # rows costs what it holds, not its height (a coarse pass matched one row in several)
    h = rs.size - 1
    n = x.size
    mrs = np.zeros(h + 1, np.int64)
    mx = np.empty(n, np.float64)
    md = np.empty(n, np.float64)
    k = 0
    for y in range(h):
        for b in range(rs[y], rs[y + 1]):
            if disp[b] == disp[b]:
                mx[k] = x[b]
                md[k] = disp[b]
                k += 1
        mrs[y + 1] = k
    nxt = np.empty(h + 1, np.int64)
    nxt[h] = h
    for y in range(h - 1, -1, -1):
        nxt[y] = y if mrs[y + 1] > mrs[y] else nxt[y + 1]
    return mrs, mx[:k], md[:k], nxt


@numba.njit(cache=True, nogil=True)
def _prior_kernel(x, rs, mrs, mx, md, nxt, widths, rr, cw, min_votes, need, a0, a1, out):
    # the crossings a0..a1 (see _matched_by_row for mrs..nxt; rs: the crossings' row starts)
    h = mrs.size - 1
    buf = np.empty(4096, np.float64)
    # where the last window began in each row: the crossings of a row come in order, so each window
    # row's start is walked on from there (np.searchsorted's answer, found in a few steps)
    hint = mrs[:-1].copy()
    y_last = -1
    y = np.searchsorted(rs, a0, side="right") - 1  # the row of crossing a, walked on with a
    for a in range(a0, a1):
        while rs[y + 1] <= a:
            y += 1
        if out[a] == out[a] or not need[a]:
            continue  # already set from its fringe curve, or not wanted
        if y != y_last:
            for yy in range(max(0, y - rr), min(h - 1, y + rr) + 1):
                hint[yy] = mrs[yy]
            y_last = y
        rad = cw * widths[a]
        cnt = 0
        yy = nxt[max(0, y - rr)]
        y_end = min(h - 1, y + rr)
        while yy <= y_end:
            b = hint[yy]
            t = x[a] - rad
            while b < mrs[yy + 1] and mx[b] < t:
                b += 1
            while b > mrs[yy] and mx[b - 1] >= t:
                b -= 1
            hint[yy] = b
            while b < mrs[yy + 1] and mx[b] <= x[a] + rad:
                if cnt < 4096:
                    buf[cnt] = md[b]
                    cnt += 1
                b += 1
            yy = nxt[yy + 1]
        if cnt >= min_votes:
            out[a] = x[a] - median(buf, cnt)
    return out


@numba.njit(cache=True, nogil=True)
def _near_mask(x, rows, rs, seeds, widths, rr, cw, a0, a1):
    """(N,) bool: crossings within ``rr`` rows and ``cw`` local widths of a seed among a0..a1 (its prior
    neighbourhood)."""
    h = rs.size - 1
    out = np.zeros(x.size, np.bool_)
    # per window row, the last seed's marked range [first, end): the seeds of a row come in order, so
    # the next range starts from there and skips what that one marked
    first = rs[:-1].copy()
    end = rs[:-1].copy()
    y_last = -1
    for a in range(a0, a1):
        if not seeds[a]:
            continue
        y = rows[a]
        if y != y_last:
            for yy in range(max(0, y - rr), min(h, y + rr + 1)):
                first[yy] = rs[yy]
                end[yy] = rs[yy]
            y_last = y
        rad = cw * widths[a]
        t = x[a] - rad
        for yy in range(max(0, y - rr), min(h, y + rr + 1)):
            b = first[yy]  # np.searchsorted(row, t), walked on from the last range's start
            while b < rs[yy + 1] and x[b] < t:
                b += 1
            while b > rs[yy] and x[b - 1] >= t:
                b -= 1
            start = max(b, end[yy]) if b >= first[yy] else b
            first[yy] = b
            while start < rs[yy + 1] and x[start] <= x[a] + rad:
                out[start] = True
                start += 1
            end[yy] = max(start, b)
    return out


def match_crossings(left: Crossings, right: Crossings, white_left: np.ndarray, white_right: np.ndarray,
                    options: MatchOptions | None = None, coarse_rows: int = 160,
                    window_widths: float = 3.0, masks: tuple[np.ndarray, np.ndarray] | None = None,
                    with_row_matches: bool = False, map_rows: MapRows | None = None,
                    right_view: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Match change-overs in three passes, coarse rows first, then every row near what they agree on.

    1. Every few rows (about ``coarse_rows`` rows in all) with the full disparity range and the
       wide texture descriptor.
    2. Every row, each crossing searched within ``window_widths`` local half-periods of the
       disparity its fringe curve agrees on (the median over a long stretch of the curve), with
       that position as a prior cost and the close-up descriptor.
    3. A match further than half a half-period from the median of its own neighbours is dropped.
    masks : optional (left, right) (H, W) bool regions of interest for the texture descriptors.
    Returns (N_left,) int64 partner index in ``right`` or -1; with ``with_row_matches`` also the
    matches of the row passes alone, before growing (what a fit that must not see a grown slip uses).
    map_rows : optional runner of row (or crossing) ranges, ``map_rows(fn, [(lo, hi), ...]) -> [fn(lo, hi), ...]``,
        e.g. on a caller's two threads (the kernels release the GIL); the matches are the same without it.
    right_view : per-row (first, last) column of the right camera's view on its rectified grid
        (:func:`view_columns` of its valid mask), for ``options.edge_slides``; default the whole width.
    """
    from .axis import link_fringe_curves

    o = options or MatchOptions()
    h = left.row_start.size - 1
    step = max(1, h // max(1, coarse_rows))
    coarse = np.arange(step // 2, h, step)
    # the wide descriptors serve the coarse rows only (unless the coarse pass fails and every row runs)
    feats = crossing_features(left, right, white_left, white_right, masks, rows=coarse, map_rows=map_rows)

    def fringe_curves():
        labels = link_fringe_curves(left.x, left.polarity, left.row_start)
        return labels, CurveOrder.of(left.rows, labels)  # every prior pass walks the crossings by curve, then row

    # the fringe curves beside the gaps every pass below compares (numpy's loops release the GIL)
    (labels, curves), gaps = _together(map_rows, fringe_curves, lambda: (log_side_gaps(left), log_side_gaps(right)))
    o1 = dataclasses.replace(o, texture_scale=o.coarse_texture_scale)
    m1 = match_rows(left, right, white_left, white_right, o1, rows=coarse, features=feats, gaps=gaps, map_rows=map_rows)
    if (m1 >= 0).sum() < 20:
        feats = crossing_features(left, right, white_left, white_right, masks, widths=(feats[0], feats[2]),
                                  map_rows=map_rows)
        m1 = match_rows(left, right, white_left, white_right, o1, features=feats, gaps=gaps, map_rows=map_rows)
        return (m1, m1.copy()) if with_row_matches else m1
    # a long stretch of the fringe curve votes: a run of rows that slipped by a period together is
    # outvoted by the rest of the curve (the median of a smooth trend is its middle value)
    prior = disparity_prior(left, right, m1, labels, rows_radius=max(3 * step + 1, h // 8), widths=feats[0],
                            curve_order=curves, fallback_rows_radius=max(6, 2 * step), map_rows=map_rows)
    hw = np.maximum(feats[0], 1.0)
    ok1 = m1 >= 0
    d1 = left.x[ok1] - right.x[m1[ok1]]
    glo, ghi = np.percentile(d1, [0.5, 99.5])
    pad = 4.0 * float(np.median(hw))
    lo = np.full(len(left), glo - pad)
    hi = np.full(len(left), ghi + pad)
    has = np.isfinite(prior)
    dp = left.x - prior
    lo[has] = dp[has] - window_widths * hw[has]
    hi[has] = dp[has] + window_widths * hw[has]
    # the final pass follows the prior: close-up texture, and a row's end skips cost as much as
    # interior ones again (the prior, not the skip price, now keeps runs from slipping)
    near = crossing_features(left, right, white_left, white_right, masks, near=True, widths=(feats[0], feats[2]),
                             map_rows=map_rows)
    o2 = dataclasses.replace(o, edge_skip_fraction=1.0)
    m2 = match_rows(left, right, white_left, white_right, o2, prior_x_right=prior, disparity_window_px=(lo, hi),
                    features=near, gaps=gaps, map_rows=map_rows)
    samples = None  # the white samples both order corrections compare (they depend on no match)
    # a wide order search: every shift that keeps a row's partners on the row (a row's crossings / 2
    # periods), moving a region far only by a clear margin, on a fifth of its half-periods (the rest
    # can lie beyond the view at the right order).  Not on the coarse rows: their regions are single
    # rows' runs, too little texture to tell a far order from chance (a sphere at 4 px a period slid)
    wide = dict(shifts=int(np.max(np.diff(right.row_start))) // 2 + 1, min_share=o.wide_min_share,
                max_cost_ratio=o.wide_cost_ratio) if o.wide_order_search else {}
    if o.order_correction:
        m2, info = correct_fringe_order(left, right, m2, white_left, white_right, labels,
                                        disparity_range_px=o.disparity_range_px, z_threshold=o.order_z_threshold,
                                        widths=feats[0], curve_order=curves, map_rows=map_rows, samples=samples,
                                        **wide)
        samples = info.get("samples")
        if not info["far"]:
            wide = {}  # no region had slid far: growing from the row matches, which hold none, slides near
    row_matches = m2.copy()
    # the long-curve prior cannot follow a steep bump (a nose sticks out by several half-periods of
    # disparity from the rest of its fringe): grow the matches from close neighbours along the curve
    # (each pass recomputes the prior only near the matches the last one added: elsewhere it is unchanged)
    prior3 = np.full(len(left), np.nan)
    need = m2 < 0
    for p in range(o.grow_passes):
        fresh = disparity_prior(left, right, m2, labels, rows_radius=o.grow_rows_radius, widths=feats[0], need=need,
                                curve_order=curves, map_rows=map_rows)
        prior3[need] = fresh[need]
        before = m2
        if not ((m2 < 0) & np.isfinite(prior3)).any():
            break
        m2, added, extended = _grow_and_extend(left, right, m2, prior3, hw, near, gaps, o, map_rows)
        if added + extended == 0 or p == o.grow_passes - 1:
            break
        seeds = (m2 >= 0) & (before < 0)
        near_new = (map_rows or _in_turn)(
            lambda a0, a1, seeds=seeds: _near_mask(left.x, left.rows, left.row_start, seeds, hw, o.grow_rows_radius,
                                                   4.0, a0, a1),
            _split(seeds, 2) if map_rows is not None else [(0, len(left))])
        need = (m2 < 0) & np.logical_or.reduce(near_new)
    regions = None  # of m2, when known
    if o.order_correction and o.grow_passes > 0:
        m2, info = correct_fringe_order(left, right, m2, white_left, white_right, labels,
                                        disparity_range_px=o.disparity_range_px, z_threshold=o.order_z_threshold,
                                        widths=feats[0], curve_order=curves, map_rows=map_rows, samples=samples,
                                        **wide)
        regions = info["region"] if info["moved"] == 0 else None  # nothing moved: the same matches
    if o.edge_slides:
        if right_view is None:
            hr, wr = np.asarray(white_right).shape[:2]
            right_view = (np.zeros(hr), np.full(hr, wr - 1.0))
        m2, dropped = unmatch_edge_slides(left, right, m2, labels, feats[0], right_view, curve_order=curves,
                                          regions=regions)
        if o.beyond_view:
            m2, beyond = unmatch_beyond_view(left, right, m2, feats[0], right_view)
            dropped += beyond
        if dropped:
            regions = None  # of other matches now
    if o.join_slips:
        m2, _ = join_slipped_regions(left, right, m2, labels, feats[0], curve_order=curves,
                                     whites=(white_left, white_right), regions=regions)
    prior2 = disparity_prior(left, right, m2, labels, cols_radius_widths=0.75, widths=feats[0], need=m2 >= 0,
                             curve_order=curves, map_rows=map_rows)
    ok = m2 >= 0
    xr = right.x[np.maximum(m2, 0)]
    bad = ok & np.isfinite(prior2) & (np.abs(xr - prior2) > 0.5 * hw)
    m2[bad] = -1
    if with_row_matches:
        row_matches[row_matches != m2] = -1  # a row match the later passes moved or dropped is not kept
        return m2, row_matches
    return m2


# order shifts a correction always weighs on every half-period (a wider search screens first), and
# the share of a region's half-periods the evidence for one of them must cover
_LOCAL_SHIFTS = 2
_NEAR_SHARE = 0.5
# positions within a half-period at which the white images are compared (fractions of the gap)
_ORDER_U = np.array([0.125, 0.375, 0.625, 0.875])


@numba.njit(cache=True, nogil=True)
def _sample_row(img, y, x):
    # linear interpolation along row y (NaN off the image)
    w = img.shape[1]
    if not (x >= 0.0):
        return np.nan
    x0 = int(np.floor(x))
    if x0 >= w - 1:
        return np.nan
    f = x - x0
    return img[y, x0] * (1.0 - f) + img[y, x0 + 1] * f


@numba.njit(cache=True, nogil=True)
def _interval_samples(img, x, rs, us, y0, y1, out):
    # (N, S): the white image at the fractions ``us`` of each half-period c..c+1 of rows y0..y1 (NaN
    # for the last crossing of a row, and off the image)
    for y in range(y0, y1):
        for c in range(rs[y], rs[y + 1]):
            for q in range(us.size):
                out[c, q] = _sample_row(img, y, x[c] + us[q] * (x[c + 1] - x[c])) if c + 1 < rs[y + 1] else np.nan
    return out


@numba.njit(cache=True, nogil=True)
def _intervals(match, rs, reg):
    # the half-periods between row neighbours matched to neighbouring right crossings: (left crossing a,
    # its partner, row, region), in the order of a
    n = match.size
    a, b, y, r = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    k = 0
    for yy in range(rs.size - 1):
        for i in range(rs[yy], rs[yy + 1] - 1):
            if match[i] >= 0 and match[i + 1] == match[i] + 1:
                a[k], b[k], y[k], r[k] = i, match[i], yy, reg[i]
                k += 1
    return a[:k], b[:k], y[:k], r[:k]


@numba.njit(cache=True, nogil=True)
def _order_sums(wl, wr, lx, rx, a, b, y, rrs, lo_d, hi_d, ks, ra, k0, k1, sl, sr):
    # per shift k0..k1 and region, the sums of the left and right samples compared (for the gain);
    # wl, wr: _interval_samples of the two views, interval i being (a[i], partner b[i]), compared with
    # the right half-period ks[kk] fringes (2 ks[kk] crossings) on where that stays on the row and in
    # the disparity range
    s = wl.shape[1]
    for i in range(a.size):
        ai = a[i]
        r = ra[i]
        r0, r1 = rrs[y[i]], rrs[y[i] + 1]
        for kk in range(k0, k1):
            b2 = b[i] + 2 * ks[kk]
            if not (b2 >= r0 and b2 + 1 < r1 and lo_d <= lx[ai] - rx[b2] <= hi_d):
                continue
            acc_l = sl[kk, r]  # the same additions in the same order, in registers
            acc_r = sr[kk, r]
            for q in range(s):
                v = wr[b2, q]
                if not np.isnan(v) and not np.isnan(wl[ai, q]):
                    acc_l += wl[ai, q]
                    acc_r += v
            sl[kk, r] = acc_l
            sr[kk, r] = acc_r
    return sl, sr


@numba.njit(cache=True, nogil=True)
def _order_costs_kernel(wl, wr, lx, rx, a, b, y, rrs, lo_d, hi_d, ks, ra, sl, sr, i0, i1, costs):
    """costs[:, i0:i1] of (K, M): the cost of each interval at each order shift, mean |left white -
    gain * right white| over its samples, with a gain per region and shift (NaN where fewer than 3
    samples or no gain)."""
    s = wl.shape[1]
    for i in range(i0, i1):
        ai = a[i]
        r0, r1 = rrs[y[i]], rrs[y[i] + 1]
        for kk in range(ks.size):
            costs[kk, i] = np.nan
            g = sr[kk, ra[i]]
            b2 = b[i] + 2 * ks[kk]
            if not (g > 0 and b2 >= r0 and b2 + 1 < r1 and lo_d <= lx[ai] - rx[b2] <= hi_d):
                continue
            gain = sl[kk, ra[i]] / max(g, 1e-9)
            tot = 0.0
            cnt = 0
            for q in range(s):
                v = wr[b2, q]
                if not np.isnan(v) and not np.isnan(wl[ai, q]):
                    tot += abs(wl[ai, q] - gain * v)
                    cnt += 1
            if cnt >= 3:
                costs[kk, i] = tot / cnt
    return costs


@numba.njit(cache=True, nogil=True)
def _shift_stats(costs, i0, ra, k0, k1, cnt, s1, s2, s0):
    # per shift k0..k1 and region: the intervals costed at both that shift and the current order, the
    # sum and sum of squares of the cost differences, and the sum of the current order's costs
    # (cnt, s1, s2, s0 (K, R) zeros)
    m = costs.shape[1]
    for k in range(k0, k1):
        if k == i0:
            continue  # the current order against itself: no evidence
        for i in range(m):
            if np.isfinite(costs[k, i]) and np.isfinite(costs[i0, i]):
                d = costs[k, i] - costs[i0, i]
                cnt[k, ra[i]] += 1.0
                s1[k, ra[i]] += d
                s2[k, ra[i]] += d * d
                s0[k, ra[i]] += costs[i0, i]
    return cnt, s1, s2, s0


@numba.njit(cache=True, nogil=True)
def _find(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]  # path halving
        a = parent[a]
    return a


@numba.njit(cache=True, nogil=True)
def _regions_kernel(match, lx, rx, rs, widths, max_jump, order, lab_s, rows_s):
    # union-find over the two kinds of links of match_regions, then regions numbered 0..R-1 in the
    # order of their smallest member.  A union hangs the larger root under the smaller, so a root is
    # its region's smallest member.  lab_s, rows_s: labels and rows in curve order.
    n = match.size
    parent = np.arange(n)
    for y in range(rs.size - 1):  # row neighbours matched to neighbouring right crossings
        for a in range(rs[y], rs[y + 1] - 1):
            if match[a] >= 0 and match[a + 1] == match[a] + 1:
                # a + 1 is still alone and parent[a] is a's root (its run's first): the union, without finds
                parent[a + 1] = parent[a]
    for k in range(n - 1):  # neighbours along a fringe curve without a jump
        if lab_s[k] != lab_s[k + 1] or rows_s[k + 1] - rows_s[k] > 2:
            continue
        s0, s1 = order[k], order[k + 1]
        if match[s0] < 0 or match[s1] < 0:
            continue
        w0 = np.float64(widths[s0])
        hw = 1.0 if w0 < 1.0 else w0  # np.maximum(widths, 1.0), NaN kept
        if abs((lx[s0] - rx[match[s0]]) - (lx[s1] - rx[match[s1]])) < max_jump * hw:
            ra, rb = _find(parent, s0), _find(parent, s1)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    out = np.full(n, -1, np.int64)
    r = 0
    for a in range(n):
        if match[a] < 0:
            continue
        root = _find(parent, a)
        parent[a] = root  # flat from here: a later member finds it in one step
        if root == a:
            out[a] = r
            r += 1
        else:
            out[a] = out[root]  # root < a: numbered already
    return out


def match_regions(left: Crossings, right: Crossings, match: np.ndarray, labels: np.ndarray,
                  widths: np.ndarray | None = None, max_jump_widths: float = 0.5,
                  curve_order: np.ndarray | CurveOrder | None = None) -> np.ndarray:
    """(N_left,) int64 region label of each matched left crossing (-1 where unmatched).

    A region is a set of matches that hold together without a fringe-order jump: neighbours on a
    row matched to neighbouring right crossings, and neighbours along a fringe curve whose
    disparities differ by less than ``max_jump_widths`` local half-periods.
    curve_order : optional ``np.lexsort((left.rows, labels))`` or :class:`CurveOrder` (of these labels) when the
        caller has it.
    """
    n = len(left)
    match = np.asarray(match, np.int64)
    if not (match >= 0).any():
        return np.full(n, -1, np.int64)
    if not isinstance(curve_order, CurveOrder):
        rows, lab = left.rows, np.asarray(labels, np.int64)
        order = np.lexsort((rows, lab)) if curve_order is None else np.asarray(curve_order, np.int64)
        curve_order = CurveOrder(order, lab[order], rows[order])
    widths = local_widths(left) if widths is None else np.asarray(widths)
    return _regions_kernel(match, left.x, right.x, left.row_start, widths, float(max_jump_widths), curve_order.order,
                           curve_order.labels, curve_order.rows)


def view_columns(view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) (H,) float64: the first and last column of each row of a (H, W) bool mask of the
    pixels a camera sees on its rectified grid (those a raw pixel maps to); (inf, -inf) for an empty row."""
    seen = np.asarray(view, bool)
    w = seen.shape[1]
    anyr = seen.any(axis=1)
    first = np.where(anyr, np.argmax(seen, axis=1), np.inf).astype(np.float64)
    last = np.where(anyr, w - 1 - np.argmax(seen[:, ::-1], axis=1), -np.inf).astype(np.float64)
    return first, last


def unmatch_edge_slides(left: Crossings, right: Crossings, match: np.ndarray, labels: np.ndarray,
                        widths: np.ndarray, right_view: tuple[np.ndarray, np.ndarray],
                        curve_order: np.ndarray | CurveOrder | None = None, tol_periods: float = 0.25,
                        min_share: float = 0.6, max_passes: int = 4,
                        regions: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Unmatch the regions of matches that slid a whole number of fringe periods against the edge of
    the right view.  Left change-overs whose partners lie beyond that edge (the cameras toed in past
    their convergence, a wall filling the view) have no partner; a row matcher would rather pair them,
    periods off, with the last right change-overs than leave them all unmatched.  Such a region meets
    its row neighbour region with a disparity jump of k whole periods, and moved back by those k
    periods (continuing the neighbour's disparity) its partners land outside the right view.  A real
    depth edge jumps by a whole number of periods only by chance, and its nearer side, moved back,
    stays mostly in view.

    widths : (N_left,) local half-periods, px.  right_view : per-row (first, last) column of the right
        view (:func:`view_columns`).  min_share : share of a region's partners that must land outside.
    regions : optional :func:`match_regions` of ``match`` (with these labels and widths) when the caller has it.
    Returns (match with those regions unmatched, number of crossings unmatched).
    """
    match = np.asarray(match, np.int64).copy()
    dropped = 0
    # a pass unmatches whole regions, which leaves the others as they were: the regions are found once
    # (the numbers of the dropped ones then unused)
    reg = match_regions(left, right, match, labels, widths, curve_order=curve_order) if regions is None else regions
    # slid regions can lie side by side, each a few periods off the next: once one is unmatched, its
    # neighbours meet the region beyond it, with the summed jump
    for _ in range(max_passes):
        match, n = _unmatch_edge_slides_once(left, right, match, reg, widths, right_view, tol_periods, min_share)
        dropped += n
        if n == 0:
            break
        reg = np.where(match >= 0, reg, -1)
    return match, dropped


def join_slipped_regions(left: Crossings, right: Crossings, match: np.ndarray, labels: np.ndarray,
                         widths: np.ndarray, curve_order: np.ndarray | CurveOrder | None = None,
                         min_ratio: float = 4.0, min_boundary: int = 8, min_share: float = 0.7,
                         max_periods: int = 3, max_passes: int = 3,
                         whites: tuple[np.ndarray, np.ndarray] | None = None,
                         texture_z: float = 3.0, regions: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Move back the small regions of matches that slid whole fringe periods against a larger surface.

    Where the texture is faint (a smooth wall, a sphere, skin) a row matcher can pair a patch of
    change-overs one or more periods off, and the texture pooled over the patch
    (:func:`correct_fringe_order`) may not tell either.  Such a patch is a region of its own
    (:func:`match_regions`).  Across a row from a match of a larger region to one of the patch, a
    continuous surface passes as many right change-overs as left ones; the patch's partners are off
    that count by the same even number (two per period) all along the boundary, where a real depth
    edge (a nose over a cheek) hides a varying number.  A region meeting regions ``min_ratio`` times
    larger on at least ``min_boundary`` row neighbours, ``min_share`` of them off by one even count
    (at most ``max_periods`` periods), moves its partners back by it; partners that would leave the row,
    or take a right change-over another match holds, are unmatched.  Repeated (``max_passes``) for patches
    that only meet the large surface once their neighbour has joined it.

    A real edge that hides the same whole number of periods on every row looks the same; where the
    texture can tell, it decides: with ``whites`` (the rectified white images, left and right) a region
    stays where the white image around its crossings matches the partners it has better than the moved
    ones by ``texture_z`` standard errors (7 px along the row, gain-normalised).

    widths : (N_left,) local half-periods, px (for :func:`match_regions`).
    regions : optional :func:`match_regions` of ``match`` (with these labels and widths) when the caller has it.
    Returns (match, number of left crossings moved).
    """
    match = np.asarray(match, np.int64).copy()
    rs = right.row_start
    moved_total = 0
    for p in range(max_passes):
        reg = regions if p == 0 and regions is not None else \
            match_regions(left, right, match, labels, widths, curve_order=curve_order)
        if reg.max() < 1:
            break
        size = np.bincount(reg[reg >= 0])
        a, b, _ = _region_boundaries(match, left.row_start, reg, left.x, right.x)
        if a.size == 0:
            break
        # right change-overs passed beyond the left ones from a to b on the row: 0 on a continuous surface
        extra = (match[b] - match[a]) - (b - a)
        # each boundary from both sides: how far the smaller region's partners sit off the count
        small = np.concatenate([reg[b], reg[a]])
        big = np.concatenate([reg[a], reg[b]])
        off = np.concatenate([extra, -extra])
        keep = size[big] >= min_ratio * size[small]
        small, off = small[keep], off[keep]
        if small.size == 0:
            break
        slid = (off != 0) & (off % 2 == 0) & (np.abs(off) <= 2 * max_periods)
        nreg = size.size
        n_bound = np.bincount(small, minlength=nreg)
        votes = np.zeros((nreg, 2 * max_periods + 1), np.int64)
        np.add.at(votes, (small[slid], off[slid] // 2 + max_periods), 1)
        best = np.argmax(votes, axis=1)
        ok_reg = (n_bound >= min_boundary) & (votes[np.arange(nreg), best] >= min_share * n_bound)
        if not ok_reg.any():
            break
        back = np.where(ok_reg, 2 * (best - max_periods), 0)  # right change-overs each partner moves back
        movers = np.flatnonzero((reg >= 0) & ok_reg[np.maximum(reg, 0)])
        new = match[movers] - back[reg[movers]]
        rows = left.rows[movers]
        inside = (new >= rs[rows]) & (new < rs[rows + 1])
        if whites is not None:
            # the texture's word: per region, the paired window costs at the moved partners against the kept ones
            sel = np.flatnonzero(inside)
            around = _row_windows(whites[0], left.x[movers[sel]], rows[sel])
            worse = _window_cost(around, _row_windows(whites[1], right.x[new[sel]], rows[sel])) - \
                _window_cost(around, _row_windows(whites[1], right.x[match[movers[sel]]], rows[sel]))
            r_sel = reg[movers[sel]]
            n = np.bincount(r_sel, minlength=nreg).astype(np.float64)
            mean = np.bincount(r_sel, worse, minlength=nreg) / np.maximum(n, 1)
            var = np.bincount(r_sel, worse ** 2, minlength=nreg) / np.maximum(n, 1) - mean ** 2
            keep_reg = (n >= 2) & (mean > texture_z * np.sqrt(np.maximum(var, 0) / np.maximum(n, 1)))
            stay = keep_reg[reg[movers]]
            movers, new, rows, inside = movers[~stay], new[~stay], rows[~stay], inside[~stay]
            if movers.size == 0:
                break
        match[movers] = np.where(inside, new, -1)
        moved_total += int(np.count_nonzero(inside))
        # a right change-over claimed twice (the moved patch now overlaps its neighbour): the neighbour keeps it
        twice = np.bincount(match[match >= 0], minlength=len(right)) > 1
        lost = movers[(match[movers] >= 0) & twice[np.maximum(match[movers], 0)]]
        match[lost] = -1
        moved_total -= lost.size
    return match, moved_total


def _row_windows(img: np.ndarray, x: np.ndarray, rows: np.ndarray, half: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2 half + 1) the image along each row ``rows`` about column ``x`` (linear interpolation), less its
    mean; (N,) bool: the window lies inside the image."""
    img = np.asarray(img, np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    w = img.shape[1]
    xs = np.asarray(x, np.float64)[:, None] + np.arange(-half, half + 1, dtype=np.float64)[None, :]
    x0 = np.clip(np.floor(xs).astype(np.int64), 0, w - 2)
    fr = np.clip(xs - x0, 0.0, 1.0)
    y = np.clip(rows, 0, img.shape[0] - 1)[:, None]
    v = img[y, x0] * (1 - fr) + img[y, x0 + 1] * fr
    return v - v.mean(axis=1, keepdims=True), (xs >= 0).all(axis=1) & (xs <= w - 1).all(axis=1)


def _window_cost(left: tuple[np.ndarray, np.ndarray], right: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(N,) 1 - normalised correlation of two sets of :func:`_row_windows` (1 where one is flat or outside)."""
    (a, ok_a), (b, ok_b) = left, right
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        ncc = np.where((den > 1e-6) & ok_a & ok_b, (a * b).sum(axis=1) / den, 0.0)
    return 1.0 - ncc


def unmatch_beyond_view(left: Crossings, right: Crossings, match: np.ndarray, widths: np.ndarray,
                        right_view: tuple[np.ndarray, np.ndarray], min_run: int = 5,
                        tol_periods: float = 0.25) -> tuple[np.ndarray, int]:
    """Unmatch the change-overs that a run of matches on their row says are out of the right view.

    A run (row neighbours whose disparities differ by less than a local half-period, at least
    ``min_run`` long) continued along its row at its last disparity tells where the surface's next
    change-overs land in the right image.  Where that is beyond the right view's edge (the side the
    row continues to), a match further along the row that jumps from the run by a whole number of
    fringe periods is a left change-over with no partner, paired periods off with one in view (the
    row passes and the growing along the curves would rather pair it than leave it); a real depth edge
    jumps by whole periods only by chance.  :func:`unmatch_edge_slides` removes whole regions that slid
    so; this removes what is left of them on rows the run reaches.

    widths : (N_left,) local half-periods, px.  right_view : per-row (first, last) column of the right
        view (:func:`view_columns`).
    Returns (match with those unmatched, number unmatched).
    """
    match = np.asarray(match, np.int64).copy()
    first, last = (np.asarray(v, np.float64) for v in right_view)
    drop = np.zeros(match.size, np.bool_)
    _beyond_view_kernel(match, left.x, right.x, left.row_start, np.asarray(widths, np.float64), first, last,
                        int(min_run), float(tol_periods), drop)
    match[drop] = -1
    return match, int(np.count_nonzero(drop))


@numba.njit(cache=True, nogil=True)
def _whole_periods(k, tol):
    # k (periods, a number or an array) is a non-zero whole number: the local half-period is known to a
    # few percent, so over many periods the test loosens with k
    rk = np.rint(k)
    return (rk != 0) & (np.abs(k - rk) < np.maximum(tol, 0.05 * np.abs(k)))


@numba.njit(cache=True, nogil=True)
def _beyond_view_kernel(match, lx, rx, rs, widths, first, last, min_run, tol, drop):
    for y in range(rs.size - 1):
        a0, a1 = rs[y], rs[y + 1]
        idx = np.empty(a1 - a0, np.int64)
        n = 0
        for i in range(a0, a1):
            if match[i] >= 0:
                idx[n] = i
                n += 1
        if n < min_run + 1:
            continue
        d = np.empty(n)
        run = np.zeros(n, np.int64)
        for q in range(n):
            d[q] = lx[idx[q]] - rx[match[idx[q]]]
            if q > 0:
                w = widths[idx[q]]
                hw = 1.0 if not (w >= 1.0) else w
                run[q] = run[q - 1] + (1 if abs(d[q] - d[q - 1]) >= hw else 0)
        size = np.zeros(run[n - 1] + 1, np.int64)
        for q in range(n):
            size[run[q]] += 1
        for forward in (True, False):
            anchor = -1
            for t in range(n):
                q = t if forward else n - 1 - t
                i = idx[q]
                w = widths[i]
                hw = 1.0 if not (w >= 1.0) else w
                if anchor >= 0 and run[q] != run[anchor]:
                    pred = lx[i] - d[anchor]
                    out = pred > last[y] + hw if forward else pred < first[y] - hw
                    if out and _whole_periods((d[q] - d[anchor]) / (2.0 * hw), tol):
                        drop[i] = True
                        continue
                if size[run[q]] >= min_run and not drop[i]:
                    anchor = q


def _unmatch_edge_slides_once(left, right, match, reg, widths, right_view, tol_periods, min_share):
    a, b, jump = _region_boundaries(match, left.row_start, reg, left.x, right.x)  # jump: of b's region against a's
    if a.size == 0:
        return match, 0
    k = jump / (2.0 * np.maximum(np.asarray(widths, np.float64)[b], 1.0))
    whole = _whole_periods(k, tol_periods)
    if not whole.any():
        return match, 0  # no boundary jumps by whole periods: no region can have slid
    # each side of such a boundary, moved to continue the other side: the side further right on the
    # row can only have slid off the right view's right edge, the side further left off its left edge
    # (the matches keep the rows' order)
    first, last = (np.asarray(v, np.float64) for v in right_view)
    nreg = int(reg.max()) + 1
    # each region's partners' extent: a region that even moved by its largest shift stays inside the
    # narrowest of its rows of the view cannot pass (most regions; the test below loops over the rest)
    x_hi, x_lo, view_hi, view_lo = _region_extents(match, left.row_start, reg, nreg, right.x, first, last)
    sides = []
    for side_reg, shifts, beyond_right in ((reg[b][whole], jump[whole], True), (reg[a][whole], -jump[whole], False)):
        reach = np.full(nreg, -np.inf if beyond_right else np.inf)
        if beyond_right:
            np.maximum.at(reach, side_reg, shifts)
            maybe = np.flatnonzero(x_hi + reach > view_hi)
        else:
            np.minimum.at(reach, side_reg, shifts)
            maybe = np.flatnonzero(x_lo + reach < view_lo)
        sides.append((side_reg, shifts, beyond_right, maybe))
    if not any(side[3].size for side in sides):
        return match, 0
    members = np.flatnonzero(reg >= 0)
    by_reg = members[_counting_sort(reg[members], nreg)]  # np.argsort(reg[members], kind="stable")
    starts = np.searchsorted(reg[by_reg], np.arange(nreg + 1))
    rows = left.rows
    dropped = 0
    for side_reg, shifts, beyond_right, maybe in sides:
        # each region's shifts together (their median does not depend on their order)
        by_side = np.argsort(side_reg, kind="stable")
        s_starts = np.searchsorted(side_reg[by_side], np.arange(nreg + 1))
        dropped += _drop_slid(match, by_reg, starts, maybe, shifts[by_side], s_starts, beyond_right, right.x, rows,
                              first, last, float(min_share))
    return match, dropped


@numba.njit(cache=True, nogil=True)
def _drop_slid(match, by_reg, starts, maybe, shifts, s_starts, beyond_right, rx, rows, first, last, min_share):
    # each candidate region r (members by_reg[starts[r]:starts[r + 1]]), moved by the median of its
    # boundary shifts (shifts[s_starts[r]:s_starts[r + 1]]), is unmatched when min_share of its partners
    # land outside the view; returns the crossings unmatched
    dropped = 0
    for r in maybe:
        m0, m1 = starts[r], starts[r + 1]
        if match[by_reg[m0]] < 0:
            continue  # dropped from the other side already
        sh = np.sort(shifts[s_starts[r]:s_starts[r + 1]])
        k = sh.size
        med = sh[k // 2] if k % 2 == 1 else (sh[k // 2 - 1] + sh[k // 2]) / 2  # np.median's value
        out = 0
        for q in range(m0, m1):
            i = by_reg[q]
            moved = rx[match[i]] + med
            y = rows[i]
            out += moved > last[y] + 0.5 if beyond_right else moved < first[y] - 0.5
        if out / (m1 - m0) >= min_share:
            for q in range(m0, m1):
                match[by_reg[q]] = -1
            dropped += m1 - m0
    return dropped


@numba.njit(cache=True, nogil=True)
def _region_boundaries(match, rs, reg, lx, rx):
    # the matches next to each other on a row (unmatched crossings between them skipped) in two regions:
    # (a, b, disparity of b - disparity of a)
    n = match.size
    a, b, jump = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n)
    k = 0
    for y in range(rs.size - 1):
        prev = -1
        for i in range(rs[y], rs[y + 1]):
            if match[i] < 0:
                continue
            if prev >= 0 and reg[prev] != reg[i]:
                a[k], b[k] = prev, i
                jump[k] = (lx[i] - rx[match[i]]) - (lx[prev] - rx[match[prev]])
                k += 1
            prev = i
    return a[:k], b[:k], jump[:k]


@numba.njit(cache=True, nogil=True)
def _region_extents(match, rs, reg, nreg, rx, first, last):
    # per region: the largest and smallest partner column, the narrowest view columns over its rows
    x_hi, x_lo = np.full(nreg, -np.inf), np.full(nreg, np.inf)
    view_hi, view_lo = np.full(nreg, np.inf), np.full(nreg, -np.inf)
    for y in range(rs.size - 1):
        for i in range(rs[y], rs[y + 1]):
            r = reg[i]
            if r < 0:
                continue
            v = rx[match[i]]
            x_hi[r] = max(x_hi[r], v)
            x_lo[r] = min(x_lo[r], v)
            view_hi[r] = min(view_hi[r], last[y])
            view_lo[r] = max(view_lo[r], first[y])
    return x_hi, x_lo, view_hi, view_lo


def order_samples(left: Crossings, right: Crossings, white_left: np.ndarray, white_right: np.ndarray,
                  map_rows: MapRows | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(left (N_left, S), right (N_right, S)) float64: each view's white image at the fractions
    ``_ORDER_U`` of every half-period between a crossing and the next on its row (NaN after a row's
    last crossing), what :func:`correct_fringe_order` compares; they depend on no match, so a caller
    correcting twice samples once.  map_rows : optional runner of row ranges (``MapRows``)."""
    out, jobs = [], []
    for c, img in ((left, white_left), (right, white_right)):
        img = np.asarray(img, np.float32)
        o = np.empty((len(c), _ORDER_U.size))
        out.append(o)
        jobs.append((lambda y0, y1, c=c, img=img, o=o: _interval_samples(img, c.x, c.row_start, _ORDER_U, y0, y1, o),
                     np.diff(c.row_start) + 1))
    _rows_of_both(map_rows, *jobs)
    return out[0], out[1]


def correct_fringe_order(left: Crossings, right: Crossings, match: np.ndarray, white_left: np.ndarray,
                         white_right: np.ndarray, labels: np.ndarray, shifts: int = 2,
                         disparity_range_px: tuple[float, float] = (-1e9, 1e9), min_intervals: int = 20,
                         z_threshold: float = 4.0, widths: np.ndarray | None = None,
                         curve_order: np.ndarray | CurveOrder | None = None, map_rows: MapRows | None = None,
                         samples: tuple | None = None, min_share: float = 0.5,
                         max_cost_ratio: float = 1.0, screen_stride: int = 8) -> tuple[np.ndarray, dict]:
    """Re-decide the fringe order of every region of matches from the texture of the whole region.

    A fringe cannot be told from the one a period away by the fringes themselves; a row matcher
    decides from the texture near each crossing, which a smooth surface makes faint.  Here the
    evidence of a whole region (see :func:`match_regions`) is pooled: every half-period between two
    matched neighbours is compared, at several points, between the left white image and the right
    one at the same phase ``k`` fringes further (k in -shifts..shifts, i.e. ``2k`` crossings on the
    right row), after a per-region gain.  A region moves to the order whose paired per-half-period
    differences are lower than those of the current order by more than ``z_threshold`` standard
    errors (a textureless region keeps its order).  Right crossings claimed twice afterwards are
    unmatched.

    white_left, white_right : (H, W) rectified white images, grey levels.
    labels : fringe curve labels of the left crossings (:func:`fringescan.core.axis.link_fringe_curves`).
    disparity_range_px : allowed ``x_left - x_right``; an order that leaves it is not considered.
    curve_order : as in :func:`match_regions`.  map_rows : optional runner of ranges of intervals (``MapRows``).
    samples : optional :func:`order_samples` of these crossings and images (``info["samples"]`` of an
        earlier call), computed here otherwise.
    min_share : share of a region's half-periods the evidence for an order more than 2 fringes away
        must cover (a nearer one: half).
    max_cost_ratio : below 1, an order more than 2 fringes away must also bring the region's mean cost
        under this fraction of the current order's (a wide search weighs many orders: it moves a region
        far only by a clear margin).
    screen_stride : with ``shifts`` beyond 2, every shift is first weighed on every ``screen_stride``-th
        half-period (at looser thresholds), and the decision on all of them is between the near shifts
        and those some region preferred there.
    Returns (corrected match (N_left,) int64, info dict: regions, shifted (regions moved), far (of them, by
    more than 2 fringes), moved (crossings moved), region (:func:`match_regions` of the match given),
    samples (what ``samples`` takes; absent when no interval was compared)).
    """
    match = np.asarray(match, np.int64).copy()
    reg = match_regions(left, right, match, labels, widths, curve_order=curve_order)
    info = {"regions": 0, "shifted": 0, "moved": 0, "far": 0, "region": reg}
    nreg = int(reg.max()) + 1 if (reg >= 0).any() else 0
    info["regions"] = nreg
    if nreg == 0:
        return match, info
    rrs = right.row_start
    a, b, y, ra = _intervals(match, left.row_start, reg)
    if a.size == 0:
        return match, info
    lo_d, hi_d = float(disparity_range_px[0]), float(disparity_range_px[1])
    wl, wr = samples if samples is not None else order_samples(left, right, white_left, white_right, map_rows)
    info["samples"] = (wl, wr)
    ks = np.arange(-shifts, shifts + 1)
    decide = functools.partial(_order_shifts, wl, wr, left, right, lo_d, hi_d, nreg, map_rows=map_rows,
                               min_share=min_share, max_cost_ratio=max_cost_ratio)
    if shifts > _LOCAL_SHIFTS and screen_stride > 1:
        # a wide search screens every screen_stride-th half-period at every shift, at lower thresholds,
        # then decides between the shifts some region preferred there and the near ones on all of them
        pick = slice(None, None, screen_stride)
        cheap = decide(ks, a[pick], b[pick], y[pick], ra[pick], max(3, min_intervals // screen_stride),
                       z_threshold / np.sqrt(screen_stride), screen=True)
        ks = np.union1d(np.arange(-_LOCAL_SHIFTS, _LOCAL_SHIFTS + 1), cheap[cheap != 0])
    shift_of = decide(ks, a, b, y, ra, min_intervals, z_threshold)
    moved = (reg >= 0) & (shift_of[np.maximum(reg, 0)] != 0)
    if moved.any():
        r_idx = np.flatnonzero(moved)
        new = match[r_idx] + 2 * shift_of[reg[r_idx]]
        rows = left.rows[r_idx]
        inrow = (new >= rrs[rows]) & (new < rrs[rows + 1])
        match[r_idx] = np.where(inrow, new, -1)
        info["shifted"] = int(np.count_nonzero(shift_of))
        info["far"] = int(np.count_nonzero(np.abs(shift_of) > _LOCAL_SHIFTS))
        info["moved"] = int(r_idx.size)
        # a right crossing claimed twice (a moved region now overlaps its neighbour) is ambiguous
        okm = match >= 0
        cnt = np.bincount(match[okm], minlength=len(right))
        dup = okm & (cnt[np.maximum(match, 0)] > 1)
        match[dup] = -1
    return match, info


def _order_shifts(wl, wr, left, right, lo_d, hi_d, nreg, ks, a, b, y, ra, min_intervals, z_threshold, map_rows=None,
                  min_share=_NEAR_SHARE, max_cost_ratio=1.0, screen=False):
    # correct_fringe_order's decision: per region, the shift among ks (0 = keep) whose paired interval
    # costs beat the current order's by z_threshold standard errors, over at least half the region's
    # intervals (a far shift, beyond _LOCAL_SHIFTS: min_share of them, and by a mean below
    # max_cost_ratio of the current cost; looser when screening)
    # samples and costs by ranges of intervals (on the caller's threads, if any), the per-region
    # gains in between from all of them in order (the same sums either way)
    run = map_rows or _in_turn
    rrs = right.row_start
    halves = [(0, ks.size // 2), (ks.size // 2, ks.size)] if map_rows is not None else [(0, ks.size)]
    sl, sr = np.zeros((ks.size, nreg)), np.zeros((ks.size, nreg))
    run(lambda k0, k1: _order_sums(wl, wr, left.x, right.x, a, b, y, rrs, lo_d, hi_d, ks, ra, k0, k1, sl, sr), halves)
    costs = np.empty((ks.size, a.size))  # NaN-filled by the ranges
    run(lambda i0, i1: _order_costs_kernel(wl, wr, left.x, right.x, a, b, y, rrs, lo_d, hi_d, ks, ra, sl, sr, i0, i1,
                                           costs), _split(np.ones(a.size), 2) if map_rows is not None else [(0, a.size)])
    i0 = int(np.flatnonzero(ks == 0)[0])
    shift_of = np.zeros(nreg, np.int64)
    best_mean = np.zeros(nreg)
    n_int = np.bincount(ra, minlength=nreg)
    counts, sums, sums2, base = (np.zeros((ks.size, nreg)) for _ in range(4))
    run(lambda k0, k1: _shift_stats(costs, i0, ra, k0, k1, counts, sums, sums2, base), halves)
    ratio = min(1.0, max_cost_ratio + 0.15) if screen else max_cost_ratio
    for i, k in enumerate(ks):
        if k == 0:
            continue
        far = abs(k) > _LOCAL_SHIFTS  # the near shifts weigh as in a near search
        cnt, s1, s2 = counts[i], sums[i], sums2[i]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = s1 / cnt
            var = np.maximum(s2 / cnt - mean ** 2, 1e-12)
            z = mean / np.sqrt(var / np.maximum(cnt - 1, 1))
            # enough paired evidence (half the region's half-periods, min_share of them for a far shift)
            # and clearly better
            cand = (cnt >= min_intervals) & (cnt >= (min_share if far else _NEAR_SHARE) * n_int) & (z < -z_threshold)
            if far and ratio < 1.0:
                cand &= mean < -(1.0 - ratio) * base[i] / cnt
        if not cand.any():
            continue
        # keep the best order per region (most negative mean difference to the current one)
        better = cand & (mean < best_mean)
        shift_of[better] = k
        best_mean[better] = mean[better]
    return shift_of


@numba.njit(cache=True, nogil=True)
def _grow_kernel(lx, lp, lrs, rx, rp, rrs, match, prior, hw, tol, dlo, dhi, used, lf, rf, lgl, lgr, rgl, rgr,
                 tex_s, wid_s, max_cost, y0, y1):
    # rows y0..y1 (a row's matches and used right crossings are its own)
    added = 0
    for y in range(y0, y1):
        a0, a1 = lrs[y], lrs[y + 1]
        b0, b1 = rrs[y], rrs[y + 1]
        if b1 == b0:
            continue
        prev_b = -1  # partner of the last matched crossing to the left on this row
        for a in range(a0, a1):
            if match[a] >= 0:
                prev_b = match[a]
                continue
            p = prior[a]
            if p != p:
                continue
            # next matched partner to the right: the new partner must lie between (ordering)
            next_b = b1
            for q in range(a + 1, a1):
                if match[q] >= 0:
                    next_b = match[q]
                    break
            # nearest right crossing of the same polarity to the predicted column
            best = -1
            bd = tol * hw[a]
            lo = max(prev_b + 1, b0)
            for b in range(lo, next_b):
                if rx[b] > p + bd:
                    break
                if rp[b] == lp[a] and not used[b] and abs(rx[b] - p) < bd:
                    d = lx[a] - rx[b]
                    if d >= dlo and d <= dhi:
                        bd = abs(rx[b] - p)
                        best = b
            if best >= 0:
                # the same evidence the row matcher weighs: close-up texture and fringe widths
                b = best
                c, wc, nq = _pair_cost(a, b, lf, rf, lgl, lgr, rgl, rgr, tex_s, wid_s)
                if nq == 0 or c + wc > max_cost:
                    best = -1
            if best >= 0:
                match[a] = best
                used[best] = True
                prev_b = best
                added += 1
    return added


def grow_matches(left: Crossings, right: Crossings, match: np.ndarray, prior_x_right: np.ndarray,
                 half_widths: np.ndarray, features: tuple, disparity_range_px: tuple[float, float] = (-1e9, 1e9),
                 tol_widths: float = 0.3, options: MatchOptions | None = None,
                 max_cost: float = 1.6, gaps: tuple | None = None,
                 map_rows: MapRows | None = None) -> tuple[np.ndarray, int]:
    """Match each unmatched left crossing to the free right crossing of its polarity nearest its prior.

    gaps : optional (log_side_gaps(left), log_side_gaps(right)), computed once by a caller that calls often.
    map_rows : optional runner of row ranges (``MapRows``): the rows are independent.
    prior_x_right : (N_left,) predicted right column (NaN: none), e.g. from :func:`disparity_prior`
    of the matched neighbours.  A partner is taken only within ``tol_widths`` local half-periods of
    the prediction (the next crossing of the same polarity is two half-periods away, so the choice is
    unambiguous), between the partners of the row's matched neighbours (ordering) and inside the
    disparity range, and only where the close-up texture and fringe widths (``features``, from
    :func:`crossing_features` with ``near=True``) cost at most ``max_cost`` as the row matcher
    prices them (``options``).  Returns (new match (N_left,) int64, number of matches added).
    """
    o = options or MatchOptions()
    _, lf, _, rf = features
    (lgl, lgr), (rgl, rgr) = gaps if gaps is not None else (log_side_gaps(left), log_side_gaps(right))
    m = np.asarray(match, np.int64).copy()
    used = np.zeros(len(right), np.bool_)
    used[m[m >= 0]] = True
    lo, hi = disparity_range_px
    prior = np.asarray(prior_x_right, np.float64)
    hw = np.maximum(np.asarray(half_widths, np.float64), 1.0)
    added = (map_rows or _in_turn)(
        lambda y0, y1: _grow_kernel(left.x, left.polarity, left.row_start, right.x, right.polarity, right.row_start, m,
                                    prior, hw, float(tol_widths), float(lo), float(hi), used, lf, rf, lgl, lgr, rgl, rgr,
                                    float(o.texture_scale), float(o.width_scale), float(max_cost), y0, y1),
        _row_parts(left, map_rows))
    return m, int(sum(added))


@numba.njit(cache=True, nogil=True)
def _extend_kernel(lx, lp, lrs, rx, rp, rrs, match, prior, hw, step_tol, prior_tol, dlo, dhi, used, lf, rf, lgl, lgr,
                   rgl, rgr, tex_s, wid_s, max_cost, y0, y1):
    # rows y0..y1, as in _grow_kernel
    added = 0
    for y in range(y0, y1):
        a0, a1 = lrs[y], lrs[y + 1]
        b0, b1 = rrs[y], rrs[y + 1]
        if b1 == b0:
            continue
        for direction in (1, -1):
            a = a0 + 1 if direction == 1 else a1 - 2
            while a0 <= a < a1:
                prev = a - direction
                if match[a] < 0 and prev >= a0 and prev < a1 and match[prev] >= 0:
                    c = match[prev] + direction
                    ok = b0 <= c < b1 and rp[c] == lp[a] and not used[c]
                    if ok:
                        # the next matched partner further along the row bounds the new one (ordering)
                        q = a + direction
                        while a0 <= q < a1 and match[q] < 0:
                            q += direction
                        if a0 <= q < a1 and (match[q] - c) * direction <= 0:
                            ok = False
                    if ok:
                        d_new = lx[a] - rx[c]
                        d_old = lx[prev] - rx[match[prev]]
                        ok = d_new >= dlo and d_new <= dhi and abs(d_new - d_old) <= step_tol * hw[a]
                    if ok and prior[a] == prior[a]:
                        ok = abs(rx[c] - prior[a]) <= prior_tol * hw[a]
                    if ok:
                        tc, wc, nq = _pair_cost(a, c, lf, rf, lgl, lgr, rgl, rgr, tex_s, wid_s)
                        ok = nq > 0 and tc + wc <= max_cost
                    if ok:
                        match[a] = c
                        used[c] = True
                        added += 1
                a += direction
    return added


def extend_runs(left: Crossings, right: Crossings, match: np.ndarray, half_widths: np.ndarray, features: tuple,
                prior_x_right: np.ndarray | None = None, disparity_range_px: tuple[float, float] = (-1e9, 1e9),
                step_tol_widths: float = _EXTEND_STEP_TOL, prior_tol_widths: float = _EXTEND_PRIOR_TOL,
                options: MatchOptions | None = None,
                max_cost: float = 1.6, gaps: tuple | None = None,
                map_rows: MapRows | None = None) -> tuple[np.ndarray, int]:
    """Extend each row's runs of matches by fringe order: the crossing after a matched one is matched
    to the right crossing after its partner.

    Towards the rim of an object the disparity changes fast across fringes, so a prior from further
    in misses, but the order of the fringes still holds on a continuous surface.  A proposal is taken
    only where the disparity steps by at most ``step_tol_widths`` local half-periods from the matched
    neighbour (no depth jump: an occlusion edge is not crossed), agrees with ``prior_x_right`` (the
    crossings along its fringe curve, when known) within ``prior_tol_widths``, keeps the row's order,
    stays in the disparity range and costs at most ``max_cost`` in close-up texture and widths
    (``features`` from :func:`crossing_features` with ``near=True``); ``gaps``, ``map_rows`` as in :func:`grow_matches`.
    Returns (new match (N_left,) int64, number of matches added).
    """
    o = options or MatchOptions()
    _, lf, _, rf = features
    (lgl, lgr), (rgl, rgr) = gaps if gaps is not None else (log_side_gaps(left), log_side_gaps(right))
    m = np.asarray(match, np.int64).copy()
    used = np.zeros(len(right), np.bool_)
    used[m[m >= 0]] = True
    prior = (np.full(len(left), np.nan) if prior_x_right is None else np.asarray(prior_x_right, np.float64))
    lo, hi = disparity_range_px
    hw = np.maximum(np.asarray(half_widths, np.float64), 1.0)
    added = (map_rows or _in_turn)(
        lambda y0, y1: _extend_kernel(left.x, left.polarity, left.row_start, right.x, right.polarity, right.row_start, m,
                                      prior, hw, float(step_tol_widths), float(prior_tol_widths), float(lo), float(hi),
                                      used, lf, rf, lgl, lgr, rgl, rgr, float(o.texture_scale), float(o.width_scale),
                                      float(max_cost), y0, y1),
        _row_parts(left, map_rows))
    return m, int(sum(added))


def _grow_and_extend(left: Crossings, right: Crossings, match: np.ndarray, prior: np.ndarray, hw: np.ndarray,
                     features: tuple, gaps: tuple, o: MatchOptions, map_rows: MapRows | None) -> tuple[np.ndarray, int, int]:
    """:func:`grow_matches` then :func:`extend_runs` as match_crossings calls them, (match, grown, extended),
    both row by row in one pass (the matches of a row pair crossings of that row, so a row's grow and
    extend see what the two calls would): one hand-out to ``map_rows`` and no serial bookkeeping.
    ``hw`` >= 1 (``np.maximum(widths, 1.0)``)."""
    _, lf, _, rf = features
    (lgl, lgr), (rgl, rgr) = gaps
    m = np.array(match, np.int64)
    used = np.zeros(len(right), np.bool_)
    lo, hi = (float(v) for v in o.disparity_range_px)
    prior = np.asarray(prior, np.float64)
    counts = (map_rows or _in_turn)(
        lambda y0, y1: _grow_extend_kernel(left.x, left.polarity, left.row_start, right.x, right.polarity, right.row_start,
                                           m, prior, hw, float(o.grow_tol_widths), lo, hi, used, lf, rf, lgl, lgr, rgl,
                                           rgr, float(o.texture_scale), float(o.width_scale), float(o.grow_max_cost),
                                           float(o.extend_max_cost), y0, y1),
        _row_parts(left, map_rows))
    return m, int(sum(c[0] for c in counts)), int(sum(c[1] for c in counts))


@numba.njit(cache=True, nogil=True)
def _grow_extend_kernel(lx, lp, lrs, rx, rp, rrs, match, prior, hw, grow_tol, dlo, dhi, used, lf, rf, lgl, lgr, rgl, rgr,
                        tex_s, wid_s, grow_max, extend_max, y0, y1):
    # rows y0..y1: the right crossings the row's matches use, then _grow_kernel and _extend_kernel on
    # the row (with extend_runs' default tolerances)
    grown = 0
    extended = 0
    for y in range(y0, y1):
        for a in range(lrs[y], lrs[y + 1]):
            if match[a] >= 0:
                used[match[a]] = True
        grown += _grow_kernel(lx, lp, lrs, rx, rp, rrs, match, prior, hw, grow_tol, dlo, dhi, used, lf, rf, lgl, lgr,
                              rgl, rgr, tex_s, wid_s, grow_max, y, y + 1)
        extended += _extend_kernel(lx, lp, lrs, rx, rp, rrs, match, prior, hw, _EXTEND_STEP_TOL, _EXTEND_PRIOR_TOL, dlo,
                                   dhi, used, lf, rf, lgl, lgr, rgl, rgr, tex_s, wid_s, extend_max, y, y + 1)
    return grown, extended
