"""Triplet consistency: where the subject moved between the pos, neg and white exposures.

A projector shows one pattern at a time, so a real rig grabs pos, neg and white one after another.
With the image model of METHOD.md (``pos = Ib + Ia sin(phi)``, ``neg = Ib - Ia sin(phi)``) the
fringes cancel in ``pos + neg``: what is left is the scene under fringe-free light, the white image
times a smooth ratio (ambient plus projector mean over ambient plus projector white), so
``R = pos + neg - k white`` (k the local ratio) holds neither fringes nor texture.  If the fringe
moved by ``delta`` between pos and neg (the surface moved along the pixel's ray), pos and neg no
longer cancel: with the mid phase ``theta``, ``pos - neg = 2 Ia cos(delta / 2) sin(theta)`` and
``R = -2 Ia sin(delta / 2) cos(theta)``, the quadrature of ``pos - neg`` scaled by ``-tan(delta / 2)``.
Correlating R with the quadrature (and with ``pos - neg`` itself, for a change of brightness)
over a window of about a period measures ``delta`` in radians, whatever the texture, the ambient
light, the exposure or the fringe contrast (blur, defocus).  A projector response that is not
linear (gamma) puts only even harmonics of the fringe into ``pos + neg`` (shifting by half a
period swaps pos and neg), which do not correlate with the fundamental: a still triplet reads 0.

Limits: where the fringes moved by about half a period, ``pos - neg`` (the reference) fades and the
estimate falls back towards 0 (3 rad reads as about 1.4; those pixels decode poorly anyway: their
``pos - neg`` keeps under 7% of its amplitude); an uncompensated gamma's odd harmonics, kept by sharp
long fringes, make a shift read up to 20% short; texture moving with the surface adds noise (and
reads a shift a few percent short), which the error estimate takes in.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from .fringes import gray


@dataclass(frozen=True, eq=False)
class TripletMotion:
    """Where one view's triplet is inconsistent (the fringes moved between pos and neg).

    moved : (H, W) bool, the pixels of the blocks whose fringes moved by more than ``max_shift_rad``
        between pos and neg (their ``pos - neg`` no longer encodes one phase).
    shift_rad : (H // f, W // f) float32, the fringes' shift from pos to neg, radians of phase,
        positive where neg's fringes lie towards +x of pos's (0 where not tested), per block of
        ``block_px`` pixels.
    block_px : int f, the side of a block of ``shift_rad`` (block (i, j) covers rows f i .. f i + f - 1).
    moved_share : float, moved blocks over lit blocks (0 where none is lit).
    lit_pixels : int, pixels of the lit blocks (most of their window lit).
    period_px : float, the fringe period along the rows the window was sized for, pixels.
    """

    moved: np.ndarray
    shift_rad: np.ndarray
    block_px: int
    moved_share: float
    lit_pixels: int
    period_px: float


# the moments summed per block (channels of _moment_sums)
_S, _W, _SQ, _WQ, _SD, _WD, _QQ, _DD, _SS, _SW, _WW, _LIT = range(12)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _moment_sums(p, n, w, f, row_step, floor, out):
    # per f x f block (every row_step-th row of it), the sums of s, w, s q, w q, s d, w d, q q, d d,
    # s s, s w, w w with s = pos + neg, d = pos - neg and q the central difference of d along the row
    # (its quadrature, times sin(omega)), and the count of lit pixels (Ia = w - s / 2 over floor).
    # R = s - k w with k about constant over the window, so the moments of R follow from these after
    # the window's average: one pass over the images.  The products are summed over a block's rows
    # first, a whole row at a time (the loops vectorise), then over its columns.
    bh, bw = out.shape[0], out.shape[1]
    wd = p.shape[1]
    sr = np.empty(wd, np.float32)
    dr = np.empty(wd, np.float32)
    wr = np.empty(wd, np.float32)
    qr = np.empty(wd, np.float32)
    m = bw * f
    acc = np.zeros((12, m), np.float32)
    a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11 = (acc[0], acc[1], acc[2], acc[3], acc[4], acc[5], acc[6],
                                                        acc[7], acc[8], acc[9], acc[10], acc[11])
    for by in range(bh):
        acc[:] = 0.0
        for y in range(by * f, by * f + f, row_step):
            pr, nr, cr = p[y], n[y], w[y]
            for x in range(wd):
                a = np.float32(pr[x])
                b = np.float32(nr[x])
                sr[x] = a + b
                dr[x] = a - b
                wr[x] = np.float32(cr[x])
            qr[0] = dr[1] - dr[0]
            for x in range(1, wd - 1):
                qr[x] = np.float32(0.5) * (dr[x + 1] - dr[x - 1])
            qr[wd - 1] = dr[wd - 1] - dr[wd - 2]
            for x in range(m):
                sv = sr[x]
                cv = wr[x]
                qv = qr[x]
                dv = dr[x]
                a0[x] += sv
                a1[x] += cv
                a2[x] += sv * qv
                a3[x] += cv * qv
                a4[x] += sv * dv
                a5[x] += cv * dv
                a6[x] += qv * qv
                a7[x] += dv * dv
                a8[x] += sv * sv
                a9[x] += sv * cv
                a10[x] += cv * cv
                a11[x] += np.float32(1.0) if cv - np.float32(0.5) * sv > floor else np.float32(0.0)
        for bx in range(bw):
            o = out[by, bx]
            for i in range(12):
                t = np.float32(0.0)
                for x in range(bx * f, bx * f + f):
                    t += acc[i, x]
                o[i] = t


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _block_shift(m, f, row_step, sigma, max_shift, min_z, shift, flags):
    # per block from the window's moments m (means over the window, per block of f x f): the fringes'
    # shift pos -> neg (rad), and the flag where it is over max_shift by min_z standard errors, on a
    # block whose window is lit throughout (where the lit part ends, at a shadow or the edge of the
    # rectified view, the cut fringe and its cut quadrature do not cancel).  Returns (lit blocks,
    # flagged blocks): a block is lit where most of its window is.
    bh, bw = shift.shape
    npx = np.float32(f * ((f + row_step - 1) // row_step))
    neff = np.float32(4.0 * np.pi * sigma * sigma / row_step)  # a Gaussian window's samples, for the error
    lit = 0
    moved = 0
    for by in range(bh):
        for bx in range(bw):
            o = m[by, bx]
            s, w = o[_S] / npx, o[_W] / npx
            shift[by, bx] = 0.0
            flags[by, bx] = False
            frac = o[_LIT] / npx
            if not frac > 0.5:
                continue
            lit += 1
            if not (frac > 0.95 and w > 0):
                continue
            k = s / w
            qq, dd = o[_QQ] / npx, o[_DD] / npx
            if not (qq > 0 and dd > 0):
                continue
            rq = (o[_SQ] - k * o[_WQ]) / npx
            rd = (o[_SD] - k * o[_WD]) / npx
            rr = max((o[_SS] - np.float32(2.0) * k * o[_SW] + k * k * o[_WW]) / npx, np.float32(0.0))
            v = rq / np.sqrt(qq * dd)  # tan(delta / 2), sign aside
            u = rd / dd  # pos's and neg's fringes differ in amplitude
            # pos's fringe is (d + R) / 2 = (1 + u) + i v in the basis (d, its quadrature), -neg's
            # (1 - u) - i v: the shift is the phase of one times the other's conjugate
            re = (np.float32(1.0) + u) * (np.float32(1.0) - u) - v * v
            im = np.float32(2.0) * v
            dlt = np.float32(np.arctan2(im, re))
            shift[by, bx] = dlt
            # what the fitted fringe leaves of R (noise, texture moved), over the window's samples,
            # against the fringe's power; through delta = 2 atan(v)
            res = max(rr - rq * rq / qq - rd * rd / dd, np.float32(0.0))
            se = np.float32(2.0) * np.sqrt(res / (neff * dd)) / (np.float32(1.0) + v * v)
            if abs(dlt) > max_shift + min_z * se:
                flags[by, bx] = True
                moved += 1
    return lit, moved


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _upsample(flags, f, out):
    # out[y, x] = the flag of the pixel's block (pixels past the last whole block take the last one):
    # one row per block row, copied to its f rows
    h, w = out.shape
    bh, bw = flags.shape
    row = np.empty(w, np.uint8)
    for by in range(bh):
        fr = flags[by]
        for x in range(w):
            row[x] = fr[min(x // f, bw - 1)]
        for y in range(by * f, h if by == bh - 1 else by * f + f):
            o = out[y]
            for x in range(w):
                o[x] = row[x]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _row_crossings(p, n, w, step, floor):
    # along every step-th row, over runs of lit pixels (Ia over floor): the pixels and the sign
    # changes of pos - neg with a hysteresis of 0.15 Ia (noise about zero makes no change-over)
    h, wd = p.shape
    length = 0
    changes = 0
    for y in range(0, h, step):
        sign = 0
        for x in range(wd):
            a = np.float32(p[y, x])
            b = np.float32(n[y, x])
            m = np.float32(w[y, x]) - np.float32(0.5) * (a + b)
            if not (m > floor):
                sign = 0
                continue
            length += 1
            d = a - b
            t = np.float32(0.15) * m
            s = 1 if d > t else (-1 if d < -t else 0)
            if s != 0:
                if sign != 0 and s != sign:
                    changes += 1
                sign = s
    return length, changes


def estimate_period_px(pos: np.ndarray, neg: np.ndarray, white: np.ndarray, min_modulation: float = 8.0) -> float:
    """The fringe period along the rows (pixels): twice the lit length over the change-overs of
    ``pos - neg`` on every 8th row (a hysteresis of 0.15 ``Ia`` keeps noise about zero from counting).
    NaN where fewer than 20 change-overs are seen."""
    p, n, w = (np.ascontiguousarray(a) for a in (pos, neg, white))
    length, changes = _row_crossings(p, n, w, 8, np.float32(min_modulation))
    return 2.0 * length / changes if changes >= 20 else float("nan")


def triplet_motion(pos: np.ndarray, neg: np.ndarray, white: np.ndarray, period_px: float | None = None,
                   max_shift_rad: float = 0.8, min_modulation: float = 4.0, min_z: float = 3.0,
                   window_periods: float = 0.5) -> TripletMotion:
    """Find where the fringes moved between the pos and neg exposures of one (rectified) view.

    pos, neg, white : (H, W) or (H, W, 3) real arrays of one shape, grey levels (fringes about
        vertical: the quadrature is taken along the rows).
    period_px : the fringe period along the rows, pixels; estimated from the images when None
        (:func:`estimate_period_px`).  The window (Gaussian, sigma ``window_periods`` periods, at
        least 3 px) must span about a period for the even harmonics of a gamma to cancel: a period
        given too long only coarsens the map.
    max_shift_rad : a lit pixel is moved where the fringes' shift from pos to neg exceeds this
        (0.8 rad, an eighth of a period: ``pos - neg`` then keeps 92% of its amplitude, but its
        decoded phase is a mean of two moments and order slips begin) by ``min_z`` standard errors
        (the window's noise and texture residue, measured on the residual itself).
    min_modulation : ``Ia = white - (pos + neg) / 2`` below which a pixel is not lit (grey levels).  A
        block is lit where most of its window is; only a block whose window is lit throughout (95%)
        is tested (the fringe cut at a shadow or at the edge of the rectified view fakes a shift).
    Returns a :class:`TripletMotion`.
    """
    p, n, w = (np.asarray(a) for a in (pos, neg, white))
    if not (p.shape == n.shape == w.shape and p.ndim in (2, 3)):
        raise ValueError(f"pos, neg and white must be (H, W) or (H, W, 3) arrays of one shape: {p.shape} {n.shape} {w.shape}")
    if any(a.dtype.kind not in "uif" for a in (p, n, w)):
        raise ValueError("pos, neg and white must be real images")
    # grey images go to the kernels as they are (uint8, uint16 or float); colour as fringe_maps reads it
    p, n, w = (np.ascontiguousarray(a) if a.ndim == 2 else gray(a) for a in (p, n, w))
    if not (max_shift_rad > 0 and min_z >= 0 and window_periods > 0):
        raise ValueError("max_shift_rad and window_periods must be > 0 and min_z >= 0")
    h, wd = p.shape
    if period_px is None:
        period_px = estimate_period_px(p, n, w, max(8.0, 2.0 * min_modulation))
    elif not period_px > 0:
        raise ValueError(f"period_px must be > 0, got {period_px}")
    period = float(period_px) if np.isfinite(period_px) else 8.0
    sigma = max(3.0, window_periods * min(period, 200.0))
    # the moments are summed on f x f blocks (9x fewer at least), on every 2nd or 3rd row (the motion
    # is smooth across rows, the quadrature is along them), then averaged over the window there
    # (sigma / f >= 1 block: a short fringe's terms at the blocks' Nyquist rate go too)
    f = int(max(3, min(sigma // 1.0, h // 4, wd // 4)))
    row_step = 2 if f < 6 else 3
    bh, bw = h // f, wd // f
    if bh < 2 or bw < 2:
        raise ValueError(f"images of {wd}x{h} pixels are too small")
    mom = np.zeros((bh, bw, 12), np.float32)
    _moment_sums(p, n, w, f, row_step, np.float32(min_modulation), mom)
    mom = cv2.GaussianBlur(mom, (0, 0), sigma / f, borderType=cv2.BORDER_REFLECT)
    shift = np.empty((bh, bw), np.float32)
    flags = np.empty((bh, bw), np.bool_)
    lit, nm = _block_shift(mom, f, row_step, np.float32(sigma), np.float32(max_shift_rad),
                           np.float32(min_z), shift, flags)
    moved = np.empty((h, wd), np.bool_)
    _upsample(flags, f, moved)
    return TripletMotion(moved=moved, shift_rad=shift, block_px=f, moved_share=float(nm) / lit if lit else 0.0,
                         lit_pixels=int(lit) * f * f, period_px=float(period_px))
