"""Fringe primitives: the sine of the local phase, sub-pixel change-overs with polarity, intra-fringe phase.

Image model per pixel (METHOD.md): ``pos = Ib + Ia sin(phi)``, ``neg = Ib - Ia sin(phi)``,
``white = Ib + Ia``.  The change-overs are the zeros of ``pos - neg`` along a rectified row; a
*rising* one (polarity +1) has ``pos - neg`` going from negative to positive with increasing x.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np


def gray(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 intensity of an (H, W) or (H, W, 3) image (RGB -> luma)."""
    a = np.asarray(image)
    if a.ndim == 3:
        a = a[..., 0] * np.float32(0.299) + a[..., 1] * np.float32(0.587) + a[..., 2] * np.float32(0.114)
    return a.astype(np.float32, copy=False)


def sine_lut_from_response(response_lut: np.ndarray, samples: int = 4097) -> tuple[np.ndarray, np.ndarray]:
    """Tables mapping ``g = (white - pos) / (2 white - pos - neg)`` to ``sin(phi)`` under a projector response.

    The projector shows the command ``c = (1 + sin(phi)) / 2`` for pos and ``1 - c`` for neg and emits
    ``r(c)``; with an unknown ambient level ``a`` and gain ``k`` per pixel the camera sees
    ``a + k r(.)``.  Ambient and gain cancel in ``g = (r(1) - r(c)) / (2 r(1) - r(c) - r(1 - c))``,
    a decreasing function of c alone, so inverting it linearises the fringe exactly.

    response_lut : (256,) float in 0..1, non-decreasing (rig.json's projector.response_lut).
    Returns (g_table, sine_table): increasing (samples,) float64 arrays for ``np.interp``.
    """
    lut = np.asarray(response_lut, np.float64).reshape(-1)
    if lut.shape != (256,) or not np.all(np.isfinite(lut)) or np.any(np.diff(lut) < 0):
        raise ValueError("response_lut must be 256 finite, non-decreasing values")
    if lut[-1] - lut[0] <= 0:
        raise ValueError("response_lut is flat: the projector shows no contrast")
    c = np.linspace(0.0, 1.0, samples)
    grid = np.arange(256) / 255.0
    rc, rn, r1 = np.interp(c, grid, lut), np.interp(1.0 - c, grid, lut), lut[-1]
    den = 2.0 * r1 - rc - rn
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(den > 0, (r1 - rc) / den, np.nan)
    ok = np.isfinite(g)
    g, s = g[ok][::-1], (2.0 * c[ok] - 1.0)[::-1]
    g = np.maximum.accumulate(g)  # monotone for np.interp even where the response is flat
    return g, s


@dataclass(frozen=True, eq=False)
class FringeMaps:
    """Per-pixel fringe signals of one rectified camera view.

    diff : (H, W) float32, ``pos - neg`` in grey levels (its zeros are the change-overs).
    sine : (H, W) float32 in [-1, 1], ``sin(phi)`` (linearised when a projector response is given).
    modulation : (H, W) float32, ``Ia = white - (pos + neg) / 2`` in grey levels.
    white : (H, W) float32, the white image (texture), grey levels.
    averaged : (H, W) bool where the signals were averaged along the fringes (see
        :func:`average_faint_fringes`), or None.
    """

    diff: np.ndarray
    sine: np.ndarray
    modulation: np.ndarray
    white: np.ndarray
    averaged: np.ndarray | None = None


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _sine_value(c_minus_a, d, two, use_lut, s_tab):
    # sin(phi) of one pixel (two > 0): through the linearisation table of g = (white - pos) / two,
    # resampled on a uniform grid of g in [0, 1] (an index, not a search; float32, clamped without
    # branches: the loops stay cheap), else d / two = (pos - neg) / two; clamped to [-1, 1]
    if use_lut:
        g = min(max(c_minus_a / two * np.float32(s_tab.size - 1), np.float32(0.0)), np.float32(s_tab.size - 1.001))
        i = int(g)
        f = g - np.float32(i)
        v = s_tab[i] + f * (s_tab[i + 1] - s_tab[i])
    else:
        v = d / two
    return min(max(v, -1.0), 1.0)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _maps_kernel(p, n, w, s_tab, use_lut, diff, sine, mod, white):
    # p, n, w contiguous, of any real dtype: raw uint8 / uint16 images need no float copy first
    h, wd = p.shape
    if not use_lut:
        # the plain ratio, written without a branch around the division: this loop vectorises (7x
        # faster than the per-pixel branch below)
        for y in range(h):
            pr, nr, wr = p[y], n[y], w[y]
            dr, sr, mr, whr = diff[y], sine[y], mod[y], white[y]
            for x in range(wd):
                a = np.float32(pr[x])
                b = np.float32(nr[x])
                c = np.float32(wr[x])
                whr[x] = c
                d = a - b
                two = np.float32(2.0) * c - a - b
                dr[x] = d
                mr[x] = np.float32(0.5) * two
                v = min(max(d / max(two, np.float32(1e-30)), np.float32(-1.0)), np.float32(1.0))
                sr[x] = v if two > 0 else np.float32(0.0)
        return
    for y in range(h):
        for x in range(wd):
            a = np.float32(p[y, x])
            b = np.float32(n[y, x])
            c = np.float32(w[y, x])
            white[y, x] = c
            d = a - b
            two = 2.0 * c - a - b
            diff[y, x] = d
            mod[y, x] = 0.5 * two
            sine[y, x] = _sine_value(c - a, d, two, use_lut, s_tab) if two > 0 else 0.0


def fringe_maps(pos: np.ndarray, neg: np.ndarray, white: np.ndarray,
                sine_lut: tuple[np.ndarray, np.ndarray] | None = None, faint_snr: float = 0.0,
                faint_sigma_px: tuple[float, float] = (2.0, 0.7), plain_floor: float = 0.0,
                faint_tier2: float = 0.0) -> FringeMaps:
    """Compute the fringe signals of one view from its three (rectified) images.

    pos, neg, white : (H, W) or (H, W, 3) arrays of one dtype, grey levels.
    sine_lut : optional tables from :func:`sine_lut_from_response` (gamma linearisation).
    faint_snr, faint_sigma_px : where the fringes are faint, average them along the fringes (see
        :func:`average_faint_fringes`); 0 leaves every pixel alone.
    plain_floor : with averaging, a pixel left alone whose ``Ia`` is under this gets ``Ia = 0`` (whether
        or not any pixel was faint): the averaged ones may decode below the floor that pixels decoded
        alone need.  An averaged pixel gets ``Ia = 0`` where its fringe, after the average, stands out
        of the noise less than a pixel at this floor does alone (see :func:`fringe_contrast`).
    faint_tier2 : with a floor, where an averaged pixel is still faint (its averaged ``Ia`` under
        ``faint_snr`` times the average's noise) it is averaged again along the fringe's curve over
        this many times the length, and decodes down to that average's floor; 0 (or 1) does not.
    """
    # single-channel images go to the kernel as they are (it converts each pixel as gray() would);
    # a strided view is copied first: the kernel is several times slower on one
    p, n, w = (np.ascontiguousarray(a) if a.ndim == 2 and a.dtype.kind in "uif" else gray(a)
               for a in map(np.asarray, (pos, neg, white)))
    if not (p.shape == n.shape == w.shape):
        raise ValueError(f"pos, neg and white differ in shape: {p.shape} {n.shape} {w.shape}")
    diff = np.empty(p.shape, np.float32)
    sine = np.empty(p.shape, np.float32)
    mod = np.empty(p.shape, np.float32)
    wf = np.empty(p.shape, np.float32)
    s_tab = _sine_table(sine_lut)
    _maps_kernel(p, n, w, s_tab, sine_lut is not None, diff, sine, mod, wf)
    fm = FringeMaps(diff=diff, sine=sine, modulation=mod, white=wf)
    if faint_snr > 0:
        # the maps are this call's own: averaged in place
        fm = _average_faint(fm, faint_snr, faint_sigma_px, None, s_tab, sine_lut is not None, in_place=True,
                            floor=plain_floor, tier2=faint_tier2)
        if fm.averaged is None and plain_floor > 0:
            fm.modulation[fm.modulation < plain_floor] = 0.0  # nothing was faint: every pixel is left alone
    return fm


def _local_modulation(fm: FringeMaps) -> np.ndarray:
    # the modulation's 9x9 local mean, at half resolution (it is smooth at that scale)
    h, w = fm.modulation.shape
    half = cv2.resize(fm.modulation, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    return cv2.blur(half, (5, 5))


def _bright_end(local: np.ndarray) -> float:
    # the bright end of the local modulation (its 98th percentile over the lit pixels, every 4th row
    # and column), NaN where fewer than 100 are lit
    lit = local[::4, ::4]
    lit = lit[lit > 0]
    return float(np.percentile(lit, 98)) if lit.size >= 100 else float("nan")


def fringe_contrast(fm: FringeMaps, local: np.ndarray | None = None) -> float:
    """The share of the modulation the fringes keep in ``pos - neg``: its amplitude over ``2 Ia``
    (``sqrt(2)`` times the RMS ratio, on the well-lit pixels: local modulation over half the bright
    end).  About 1 for sharp fringes; the optics' blur lowers it at a short period (0.2 at 4.2 px a
    period and 1 px of blur).  NaN where too few pixels are lit.  ``local`` : ``_local_modulation(fm)``."""
    local = _local_modulation(fm) if local is None else local
    top = _bright_end(local)
    if not np.isfinite(top):
        return float("nan")
    # every 4th row and column is plenty (the local mean is smooth), each row's columns shifted by
    # one more pixel: a fringe of any period, even 4 px, is sampled at all its phases
    ys, xs = np.nonzero(local[::2, ::2] > 0.5 * top)
    if ys.size < 100:
        return float("nan")
    step = max(1, ys.size // 20000)
    ys, xs = ys[::step], xs[::step]
    ys, xs = 4 * ys, np.minimum(4 * xs + (ys & 3), fm.diff.shape[1] - 1)
    d, m = fm.diff[ys, xs].astype(np.float64), fm.modulation[ys, xs].astype(np.float64)
    den = 2.0 * float(np.sum(m))
    return float(np.sqrt(2.0 * np.sum(d * d) * d.size) / den) if den > 0 else float("nan")


def _gray_at(image: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    # gray(image)[ys, xs] without converting the whole image
    a = np.asarray(image)[ys, xs].astype(np.float64)
    return a @ np.array([0.299, 0.587, 0.114]) if a.ndim == 2 else a


def white_noise(pos: np.ndarray, neg: np.ndarray, white: np.ndarray, mask: np.ndarray, samples: int = 20000) -> float:
    """The white image's noise relative to its level on ``mask`` (a fraction; NaN with too few pixels).

    ``pos + neg`` is the scene under fringe-free light, a fixed fraction ``k`` of the white image (plus
    a black level): ``pos + neg - (a + k white)``, the line fitted over the samples, holds neither
    fringes nor texture, only the three images' noise (``(2 + k^2) sigma^2``), read by its median
    absolute deviation (a moved patch or a saturated one barely counts).
    """
    mask = np.asarray(mask, bool)
    idx = np.flatnonzero(mask)  # one index array, not two: the same samples, half the time
    if idx.size < 100:
        return float("nan")
    ys, xs = np.divmod(idx[::max(1, idx.size // samples)], mask.shape[1])
    p, n, w = (_gray_at(a, ys, xs) for a in (pos, neg, white))
    lit = w > 0
    if lit.sum() < 100:
        return float("nan")
    p, n, w = p[lit], n[lit], w[lit]
    # pos + neg = a + k white: k the projector's mean over its white plus the ambient's share, a the
    # camera's black level (twice in pos + neg, once in white)
    k, a = np.polyfit(w, p + n, 1)
    r = p + n - (a + k * w)
    sigma = 1.4826 * float(np.median(np.abs(r - np.median(r)))) / np.sqrt(2.0 + k * k)
    return sigma / float(np.median(w))


def diff_noise(fm: FringeMaps, faint: tuple[float, float] = (0.01, 0.1), local: np.ndarray | None = None) -> float:
    """Noise of ``pos - neg`` (grey levels, one sigma, as the row-to-row differences of the view see
    it: a rectified view's interpolation lowers it), where the fringes are lit but faint (local
    modulation within ``faint`` times the bright end, the 98th percentile): there the fringes,
    about vertical on a rectified view, change little from one row to the next, and the noise is
    what is left.  NaN where too few such pixels are.  ``local`` : ``_local_modulation(fm)``."""
    local = _local_modulation(fm) if local is None else local
    top = _bright_end(local)
    if not np.isfinite(top):
        return float("nan")
    sel = (local > faint[0] * top) & (local < faint[1] * top)
    if np.count_nonzero(sel) < 500:
        return float("nan")
    ys, xs = np.nonzero(sel)
    step = max(1, ys.size // 20000)  # a median of 20k samples is plenty
    ys, xs = 2 * ys[::step], 2 * xs[::step]
    r = fm.diff[ys + 1, xs] - fm.diff[ys, xs]
    return float(1.4826 * np.median(np.abs(r)) / np.sqrt(2.0))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _steered_kernel(sig, jxx, jxy, faint, hy0, hx0, y0, x0, taps, use_lut, s_tab, floor, avg_floor, diff, sine, mod,
                    averaged, mv_box):
    # Every pixel of the full image: averaged[y, x] from the half-resolution ``faint`` (its box at
    # (hy0, hx0)); a faint one gets the weighted averages of the two interleaved signals sig (diff,
    # Ia; its box at (y0, x0)) along the fringe, tap t (weight taps[t]) at row y + t - r and column
    # x + slant (t - r), linear between columns, the slant -jxy / jxx at half resolution (the box's
    # grid); sin(phi) from them as the maps kernel computes it; a pixel that is not faint and under
    # ``floor`` of Ia gets Ia = 0 (too faint to decode alone), an averaged one under ``avg_floor`` too.
    # mv_box (the box's shape, filled with -1 by the caller): each averaged pixel's averaged Ia.
    h, w = diff.shape
    bh, bw = sig.shape[0], sig.shape[1]
    r = (taps.size - 1) // 2
    for y in range(h):
        for x in range(w):
            qy, qx = y // 2 - hy0, x // 2 - hx0
            f_ = 0 <= qy < faint.shape[0] and 0 <= qx < faint.shape[1] and faint[qy, qx]
            averaged[y, x] = f_
            if not f_:
                if mod[y, x] < floor:
                    mod[y, x] = 0.0
                continue
            by, bx = y - y0, x - x0
            jy, jx = min(by // 2, jxx.shape[0] - 1), min(bx // 2, jxx.shape[1] - 1)
            s = np.float32(0.0)
            if jxx[jy, jx] > 0:
                s = min(max(-jxy[jy, jx] / jxx[jy, jx], np.float32(-2.0)), np.float32(2.0))
            a0 = np.float32(0.0)
            a1 = np.float32(0.0)
            wt = np.float32(0.0)
            for t in range(taps.size):
                yy = by + t - r
                xf = np.float32(bx) + s * np.float32(t - r)
                xi = int(xf) if xf >= 0 else -1  # xf >= 0: the truncation is the floor
                if yy < 0 or yy >= bh or xi < 0 or xi + 1 >= bw:
                    continue
                f = xf - np.float32(xi)
                g = taps[t]
                gf = g * f
                g0 = g - gf
                a0 += g0 * sig[yy, xi, 0] + gf * sig[yy, xi + 1, 0]
                a1 += g0 * sig[yy, xi, 1] + gf * sig[yy, xi + 1, 1]
                wt += g
            if wt <= 0:
                continue
            dv = a0 / wt
            mv = a1 / wt
            mv_box[by, bx] = mv
            diff[y, x] = dv
            mod[y, x] = mv
            # as the maps kernel computes it: 2 white - pos - neg = 2 Ia, white - pos = Ia - diff / 2
            sine[y, x] = _sine_value(mv - np.float32(0.5) * dv, dv, np.float32(2.0) * mv, use_lut, s_tab) \
                if mv > 0 else 0.0
            if mv < avg_floor:
                mod[y, x] = 0.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _streamline_kernel(sig, slant, mv_box, y0, x0, taps, gain_max, reach, reach_x, use_lut, s_tab, lo, hi, diff, sine,
                       mod):
    # The second tier: a box pixel whose first-tier average has Ia (mv_box) in [lo, hi) gets the
    # weighted averages of sig along the fringe's own curve, traced row by row from the pixel up and
    # down by the local ``slant`` (dx/dy, at half resolution: a curved fringe is followed, not cut
    # across), tap t weighted taps[t]; the trace stops where the first tier's Ia falls under lo (off
    # the lit surface, unlit, not averaged).  The pixel keeps its first-tier values unless
    # - the first tier's Ia is over lo ``reach_x`` columns either side and the trace goes on for
    #   ``reach`` rows both ways (both beyond the first tier's reach: a pixel just off a rim, whose
    #   first-tier Ia the average drew in from the lit side, has unlit pixels on its other side),
    # - the traced average's noise gain is under gain_max (the first tier's),
    # - its own first-tier Ia is at least half the traced average's (no dip: a thin shadow);
    # Ia under lo afterwards is set to 0.
    bh, bw = mv_box.shape
    r = (taps.size - 1) // 2
    for by in range(bh):
        for bx in range(bw):
            m0 = mv_box[by, bx]
            if not (lo <= m0 < hi) or bx < reach_x or bx + reach_x >= bw:
                continue
            if mv_box[by, bx - reach_x] < lo or mv_box[by, bx + reach_x] < lo:
                continue  # a rim along the fringe (a silhouette) within the first tier's reach
            a0 = taps[r] * sig[by, bx, 0]
            a1 = taps[r] * sig[by, bx, 1]
            wt = taps[r]
            w2 = taps[r] * taps[r]
            short = False
            for step in (-1, 1):
                xf = np.float32(bx)
                yy = by
                for t in range(1, r + 1):
                    s = slant[min(yy // 2, slant.shape[0] - 1), min(max(int(xf + 0.5), 0) // 2, slant.shape[1] - 1)]
                    yy += step
                    xf += s * np.float32(step)
                    xi = int(xf) if xf >= 0 else -1
                    if yy < 0 or yy >= bh or xi < 0 or xi + 1 >= bw:
                        short = short or t <= reach
                        break
                    f = xf - np.float32(xi)
                    if mv_box[yy, xi if f < 0.5 else xi + 1] < lo:
                        short = short or t <= reach
                        break
                    g = taps[r + step * t]
                    gf = g * f
                    g0 = g - gf
                    a0 += g0 * sig[yy, xi, 0] + gf * sig[yy, xi + 1, 0]
                    a1 += g0 * sig[yy, xi, 1] + gf * sig[yy, xi + 1, 1]
                    wt += g
                    w2 += g * g
                if short:
                    break
            if short or np.sqrt(w2) >= gain_max * wt:
                continue
            dv = a0 / wt
            mv = a1 / wt
            if m0 < np.float32(0.5) * mv:
                continue  # a dip: a thin shadow the trace crosses, its fringe drawn in from the lit rows
            y, x = by + y0, bx + x0
            diff[y, x] = dv
            mod[y, x] = mv if mv >= lo else np.float32(0.0)
            sine[y, x] = _sine_value(mv - np.float32(0.5) * dv, dv, np.float32(2.0) * mv, use_lut, s_tab) \
                if mv > 0 else 0.0


def average_faint_fringes(fm: FringeMaps, snr: float = 7.5, sigma_px: tuple[float, float] = (2.0, 0.7),
                          noise: float | None = None,
                          sine_lut: tuple[np.ndarray, np.ndarray] | None = None) -> FringeMaps:
    """Average the fringe signals along the fringes where they are too faint to decode pixel by pixel.

    Where the local modulation (9x9 mean) is under ``snr`` times the ``noise`` of ``pos - neg``
    (:func:`diff_noise`, measured on ``fm`` unless given; dark hair, grazing light), noise makes
    false change-overs and a noisy phase.  There ``pos - neg`` and ``Ia`` are replaced by their
    Gaussian averages, and ``sin(phi)`` computed from them (through ``sine_lut`` when the maps were
    linearised with it), ``sigma_px`` = (along, across): along the fringe (its slant
    from the structure tensor), short along the row, so the change-overs stay in place and the
    fringe keeps its contrast (a plain vertical average washes out a slanted fringe; a longer one
    bends a curved fringe's change-overs: 3 px doubles the error on a sphere's rim).  Unlit pixels
    (no modulation over 25x25) are left alone.  Returns the new maps with their ``averaged`` mask
    (``fm`` itself where nothing is faint).
    """
    return _average_faint(fm, snr, sigma_px, noise, _sine_table(sine_lut), sine_lut is not None, in_place=False)


def _sine_table(sine_lut: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    # sin(phi) on a uniform grid of g in [0, 1], as the kernels take it (two unused zeros without one)
    if sine_lut is None:
        return np.zeros(2, np.float32)
    grid = np.linspace(0.0, 1.0, 8193)
    return np.interp(grid, np.asarray(sine_lut[0], np.float64), np.asarray(sine_lut[1], np.float64)).astype(np.float32)


def _average_faint(fm: FringeMaps, snr: float, sigma_px: tuple[float, float], noise: float | None,
                   s_tab: np.ndarray, use_lut: bool, in_place: bool, floor: float = 0.0, tier2: float = 0.0) -> FringeMaps:
    # floor : pixels left alone under it get Ia = 0 (see fringe_maps), averaged ones under the same
    # signal to noise
    local = _local_modulation(fm)
    noise = diff_noise(fm, local=local) if noise is None else float(noise)
    if not (np.isfinite(noise) and noise > 0 and snr > 0):
        return fm
    h, w = fm.modulation.shape
    faint_half = (local < snr * noise) & (cv2.blur(local, (13, 13)) > 0.15 * noise)
    # the box of the faint parts (the subject, not the whole frame: rows and columns with a few faint
    # pixels, so that a speck in the background does not stretch it), padded by the kernel's reach:
    # 3 sigma down and up to twice that sideways (slant at most 2)
    rows = np.flatnonzero(np.count_nonzero(faint_half, axis=1) >= 3)
    cols = np.flatnonzero(np.count_nonzero(faint_half, axis=0) >= 3)
    if rows.size == 0 or cols.size == 0:
        return fm
    hy0, hy1, hx0, hx1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    sy, sx = float(sigma_px[0]), float(sigma_px[1])
    py, px = int(np.ceil(3 * sy)) + 2, int(np.ceil(6 * sy + 3 * sx)) + 2
    y0, y1 = max(0, 2 * hy0 - py), min(h, 2 * hy1 + py)
    x0, x1 = max(0, 2 * hx0 - px), min(w, 2 * hx1 + px)
    box = (slice(y0, y1), slice(x0, x1))
    # the across-fringe part of the average first, along the rows (then the kernel goes along); the
    # two signals interleaved, so that one tap reads one cache line.  sin(phi) is not averaged: where
    # noise swamps the fringe it is clipped at +-1, and its average would lose contrast
    sig = cv2.merge([fm.diff[box], fm.modulation[box]])
    if sx > 0:
        sig = cv2.GaussianBlur(sig, (2 * int(np.ceil(2.5 * sx)) + 1, 1), sigmaX=sx, sigmaY=0,
                               borderType=cv2.BORDER_REFLECT)
    # the fringes' slant dx/dy from the structure tensor at half resolution, of the signal averaged
    # down the rows first (that keeps a straight fringe's direction and takes most of the noise out)
    dh = cv2.resize(fm.diff[box], ((x1 - x0) // 2, (y1 - y0) // 2), interpolation=cv2.INTER_AREA)
    dh = cv2.GaussianBlur(dh, (1, 2 * int(np.ceil(1.5 * sy)) + 1), sigmaX=0, sigmaY=0.5 * sy,
                          borderType=cv2.BORDER_REFLECT)
    gx = cv2.Sobel(dh, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(dh, cv2.CV_32F, 0, 1, ksize=3)
    jxx = cv2.blur(gx * gx, (7, 7))
    jxy = cv2.blur(gx * gy, (7, 7))
    r = int(np.ceil(2.5 * sy))
    taps = np.exp(-0.5 * (np.arange(-r, r + 1) / sy) ** 2).astype(np.float32)
    # an averaged pixel decodes where its fringe stands out of the average's noise as much as a sharp
    # one at ``floor`` stands out of one pixel's: the fringe's amplitude in pos - neg is the contrast
    # c times 2 Ia, the average's noise one pixel's times the taps' gain.  Sharp fringes (c ~ 1) put
    # this under the floor averaged pixels decode at anyway (0.6 against 1 grey level); a blurred
    # 4.2 px fringe keeps c = 0.2, and the pixels it then clears lie 1.5-4 px beyond the rim or in
    # shadow: change-overs of noise, in lines along the fringe, which the matcher slid on
    across_gain = 1.0
    if sx > 0:
        across = cv2.getGaussianKernel(2 * int(np.ceil(2.5 * sx)) + 1, sx).astype(np.float64)
        across_gain = float(np.sqrt(np.sum(across ** 2)))
    gain = across_gain * float(np.sqrt(np.sum(taps.astype(np.float64) ** 2)) / np.sum(taps))
    c = fringe_contrast(fm, local) if floor > 0 else float("nan")
    c = min(c, 1.0) if np.isfinite(c) and c > 0 else float("nan")
    avg_floor = gain * floor / c if np.isfinite(c) else 0.0
    diff, sine, mod = (fm.diff, fm.sine, fm.modulation) if in_place else (fm.diff.copy(), fm.sine.copy(),
                                                                          fm.modulation.copy())
    averaged = np.empty((h, w), np.bool_)
    mv_box = np.full((y1 - y0, x1 - x0), -1.0, np.float32)
    _steered_kernel(sig, jxx, jxy, np.ascontiguousarray(faint_half[hy0:hy1, hx0:hx1]), hy0, hx0, y0, x0, taps,
                    use_lut, s_tab, np.float32(floor), np.float32(avg_floor), diff, sine, mod, averaged, mv_box)
    if tier2 > 1 and np.isfinite(c):
        # where the first tier's average is itself faint (its Ia under snr times its own noise, as
        # pixels alone are faint under snr times theirs), a longer average along the fringe's curve:
        # sqrt(tier2) less noise, and a lower floor by the same rule as the first tier's
        r2 = int(np.ceil(2.5 * tier2 * sy))
        taps2 = np.exp(-0.5 * (np.arange(-r2, r2 + 1) / (tier2 * sy)) ** 2).astype(np.float32)
        gain2 = across_gain * float(np.sqrt(np.sum(taps2.astype(np.float64) ** 2)) / np.sum(taps2))
        slant = np.where(jxx > 0, np.clip(-jxy / np.where(jxx > 0, jxx, 1), -2, 2), 0).astype(np.float32)
        _streamline_kernel(sig, slant, mv_box, y0, x0, taps2, np.float32(gain / across_gain), r + 1,
                           int(np.ceil(2.5 * sx)) + 1, use_lut, s_tab,
                           np.float32(gain2 * floor / c), np.float32(snr * gain * noise), diff, sine, mod)
    return FringeMaps(diff=diff, sine=sine, modulation=mod, white=fm.white, averaged=averaged)


@dataclass(frozen=True, eq=False)
class Crossings:
    """Sub-pixel fringe change-overs of one view, grouped by rectified row (CSR layout).

    x : (N,) float64, rectified column, pixels.  polarity : (N,) int8, +1 rising, -1 falling.
    row_start : (H + 1,) int64; crossings of row y are ``x[row_start[y]:row_start[y + 1]]``, sorted.
    slope : (N,) float32, |d(pos - neg)/dx| at the crossing, grey levels per pixel.
    """

    x: np.ndarray
    polarity: np.ndarray
    row_start: np.ndarray
    slope: np.ndarray

    def __len__(self) -> int:
        return int(self.x.size)

    @property
    def rows(self) -> np.ndarray:
        """(N,) int64 row of each crossing."""
        return np.repeat(np.arange(self.row_start.size - 1), np.diff(self.row_start))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _crossings_kernel(diff, sine, modulation, mask, min_mod, min_slope_frac):
    h, w = diff.shape
    cap = h * w // 2 + 1
    xs = np.empty(cap, np.float64)
    pol = np.empty(cap, np.int8)
    slope = np.empty(cap, np.float32)
    row_start = np.zeros(h + 1, np.int64)
    n = 0
    for y in range(h):
        row_start[y] = n
        last = -10.0
        # only the row's masked span is searched (the mask is read a byte at a time, the signal not at all)
        lo = 0
        while lo < w and not mask[y, lo]:
            lo += 1
        if lo == w:
            continue
        hi = w - 1
        while not mask[y, hi]:
            hi -= 1
        for x in range(max(1, lo), min(w - 2, hi)):
            a = diff[y, x]
            b = diff[y, x + 1]
            if (a < 0.0) == (b < 0.0):
                continue
            if not (mask[y, x] and mask[y, x + 1]):
                continue
            m = 0.5 * (modulation[y, x] + modulation[y, x + 1])
            if m < min_mod:
                continue
            # least-squares line over x-1 .. x+2: the zero of a sinusoid is its inflection point,
            # so a line is unbiased there and four samples halve the noise of two
            d0 = diff[y, x - 1]
            d3 = diff[y, x + 2]
            # the phase, not the signal, is locally linear: fit a line to arcsin(sin phi) so a
            # sinusoid's curvature does not bias the zero; four samples where they are monotone and
            # off the peaks (a fringe wider than about 6 px), else the two around the change-over
            s0 = sine[y, x - 1]
            s1 = sine[y, x]
            s2 = sine[y, x + 1]
            s3 = sine[y, x + 2]
            rising = b > a
            mono = (d0 < a < b < d3) if rising else (d0 > a > b > d3)
            xr = -1.0
            if mono and max(abs(s0), abs(s3)) < 0.95:
                t0 = np.arcsin(s0)
                t1 = np.arcsin(s1)
                t2 = np.arcsin(s2)
                t3 = np.arcsin(s3)
                slp = (-3.0 * t0 - t1 + t2 + 3.0 * t3) / 10.0
                if slp != 0.0:
                    xr = x + 0.5 - 0.25 * (t0 + t1 + t2 + t3) / slp
            if not (x <= xr <= x + 1):
                t1 = np.arcsin(s1)
                t2 = np.arcsin(s2)
                xr = x + t1 / (t1 - t2) if t1 != t2 else x + a / (a - b)
                if not (x <= xr <= x + 1):
                    xr = x + a / (a - b)
            sl = (-3.0 * d0 - a + b + 3.0 * d3) / 10.0 if mono else b - a
            if abs(sl) < min_slope_frac * m:
                continue
            if xr - last < 1.0:
                # two change-overs closer than a pixel are noise on a flat zero: drop both
                if n > row_start[y]:
                    n -= 1
                last = -10.0
                continue
            xs[n] = xr
            pol[n] = 1 if b > a else -1
            slope[n] = abs(sl)
            last = xr
            n += 1
    row_start[h] = n
    return xs[:n].copy(), pol[:n].copy(), row_start, slope[:n].copy()


def find_crossings(fm: FringeMaps, mask: np.ndarray | None = None, min_modulation: float = 4.0,
                   min_slope_frac: float = 0.08) -> Crossings:
    """Sub-pixel zero crossings of ``pos - neg`` along every row, with polarity.

    fm : fringe maps of one rectified view.
    mask : optional (H, W) bool, where to look (region of interest, valid rectified pixels).
    min_modulation : grey levels of ``Ia`` below which a crossing is noise (dark or unlit pixels).
    min_slope_frac : minimum |slope| as a fraction of ``Ia`` (a period of P px gives 4 pi / P),
        so flat noise around zero in low-contrast areas is not taken for a fringe edge; the default
        admits periods up to about 150 px.
    """
    h, w = fm.diff.shape
    if mask is None:
        mask = np.ones((h, w), bool)
    if mask.shape != (h, w):
        raise ValueError(f"mask must have shape {(h, w)}, got {mask.shape}")
    xs, pol, rs, sl = _crossings_kernel(fm.diff, fm.sine, fm.modulation, mask.astype(np.bool_),
                                        float(min_modulation), float(min_slope_frac))
    return Crossings(x=xs, polarity=pol, row_start=rs, slope=sl)
