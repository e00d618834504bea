"""Fringe primitives: the sine of the local phase, sub-pixel change-overs with polarity, intra-fringe phase.

Image model per pixel (METHOD.md): ``pos = Ib + Ia sin(phi)``, ``neg = Ib - Ia sin(phi)``,
``white = Ib + Ia``.  The change-overs are the zeros of ``pos - neg`` along a rectified row; a
*rising* one (polarity +1) has ``pos - neg`` going from negative to positive with increasing x.
"""
from __future__ import annotations

from dataclasses import dataclass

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
    """

    diff: np.ndarray
    sine: np.ndarray
    modulation: np.ndarray
    white: np.ndarray


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _maps_kernel(p, n, w, g_tab, s_tab, use_lut, diff, sine, mod, white):
    # p, n, w contiguous, of any real dtype: raw uint8 / uint16 images need no float copy first
    h, wd = p.shape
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
            if two <= 0:
                sine[y, x] = 0.0
                continue
            if use_lut:
                # tables resampled on a uniform grid of g in [0, 1]: an index, not a search (float32,
                # clamped without branches: the loop stays cheap)
                g = min(max((c - a) / two * np.float32(g_tab.size - 1), np.float32(0.0)), np.float32(g_tab.size - 1.001))
                i = int(g)
                f = g - np.float32(i)
                v = s_tab[i] + f * (s_tab[i + 1] - s_tab[i])
            else:
                v = d / two
            sine[y, x] = min(max(v, -1.0), 1.0)


def fringe_maps(pos: np.ndarray, neg: np.ndarray, white: np.ndarray,
                sine_lut: tuple[np.ndarray, np.ndarray] | None = None) -> FringeMaps:
    """Compute the fringe signals of one view from its three (rectified) images.

    pos, neg, white : (H, W) or (H, W, 3) arrays of one dtype, grey levels.
    sine_lut : optional tables from :func:`sine_lut_from_response` (gamma linearisation).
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
    if sine_lut is not None:
        grid = np.linspace(0.0, 1.0, 8193)
        g_tab, s_tab = grid, np.interp(grid, np.asarray(sine_lut[0], np.float64), np.asarray(sine_lut[1], np.float64))
    else:
        g_tab, s_tab = np.zeros(2), np.zeros(2)
    _maps_kernel(p, n, w, np.asarray(g_tab, np.float32), np.asarray(s_tab, np.float32), sine_lut is not None,
                 diff, sine, mod, wf)
    return FringeMaps(diff=diff, sine=sine, modulation=mod, white=wf)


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
