"""Robust multi-frame super-resolution (Farsiu, Robinson, Elad & Milanfar 2004) of organised maps.

Unknown: a high-resolution (HR) image ``x`` with C channels (X, Y, Z in mm and texture R, G, B) on a grid
``scale`` times finer than the camera's.  Data: samples ``z_i`` (one per valid low-resolution pixel of
every registered frame) at sub-pixel HR positions ``p_i``; the forward model ``A`` is bilinear
interpolation of ``x`` at ``p_i`` (decimation and motion in one; a point sample has no blur).  Energy

    E(x) = sum_i w_i rho(A_i x - z_i) + lam * sum_{l,m} alpha^(|l|+|m|) sum_p rho(x_p - x_{p+(l,m)})

with ``rho`` the L1 norm smoothed over ``eps`` (Charbonnier, ``sqrt(r^2 + eps^2)``): L1 for residuals far
above the noise (outliers, edges), quadratic below it (so inliers average instead of taking a median).
The second term is Farsiu's bilateral total variation.  It is minimised by Jacobi-preconditioned
gradient descent (Farsiu's steepest descent with a per-pixel step), started from the normalised
shift-and-add image.  Only HR pixels supported by data are solved and returned; the prior never couples a
supported pixel to an unsupported one, so holes and depth discontinuities stay what they are.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange


@dataclass(frozen=True)
class SuperResOptions:
    """Parameters of :func:`super_resolve`.

    scale : HR pixels per camera pixel along each axis (> 0; 1 keeps the camera's grid).
    iterations : gradient-descent iterations.
    lam : weight of the bilateral-TV prior per HR pixel, relative to one sample's data term.
    alpha : BTV decay per pixel of shift, in (0, 1).
    radius : BTV window radius P (shifts -P..P in each axis).
    support : minimum normalised sample density (fraction of one full frame) for an HR pixel to be solved.
    trend_px : width (camera pixels) of the low-pass trend the prior leaves alone (0: Farsiu's plain BTV).
    robust_passes : Cauchy reweightings of the shift-and-add start (0: plain weighted mean).
    """

    scale: float = 1.5
    iterations: int = 8
    lam: float = 0.3
    alpha: float = 0.7
    radius: int = 1
    support: float = 0.5
    trend_px: float = 2.0
    robust_passes: int = 2

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ValueError(f"SuperResOptions.scale must be > 0, got {self.scale}")
        if self.iterations < 0:
            raise ValueError(f"SuperResOptions.iterations must be >= 0, got {self.iterations}")
        if self.lam < 0:
            raise ValueError(f"SuperResOptions.lam must be >= 0, got {self.lam}")
        if not 0 < self.alpha < 1:
            raise ValueError(f"SuperResOptions.alpha must be in (0, 1), got {self.alpha}")
        if self.radius < 1:
            raise ValueError(f"SuperResOptions.radius must be >= 1, got {self.radius}")
        if not 0 < self.support <= 4:
            raise ValueError(f"SuperResOptions.support must be in (0, 4], got {self.support}")


@dataclass(frozen=True, eq=False)
class SuperResResult:
    """image : (C, Hh, Wh) float32 HR channels; valid : (Hh, Wh) bool; origin : (u0, v0) camera pixel of
    HR pixel (0, 0)'s reference; scale : HR pixels per camera pixel.  HR pixel (i, j) sits at camera
    coordinates ``u = u0 + (j + 0.5) / scale - 0.5``, ``v = v0 + (i + 0.5) / scale - 0.5``.
    shift_add : (Cs, Hh, Wh) float32, the weighted shift-and-add of the ``shift_add`` channels (NaN where not
    valid), or None."""

    image: np.ndarray
    valid: np.ndarray
    origin: tuple[float, float]
    scale: float
    shift_add: np.ndarray | None = None

    def camera_coords(self) -> tuple[np.ndarray, np.ndarray]:
        """(Hh, Wh) float64 camera-grid u and v of every HR pixel centre."""
        h, w = self.valid.shape
        u = self.origin[0] + (np.arange(w) + 0.5) / self.scale - 0.5
        v = self.origin[1] + (np.arange(h) + 0.5) / self.scale - 0.5
        return np.meshgrid(u, v)


@njit(cache=True, parallel=True, fastmath=True)
def _data_grad(x, i0, j0, fi, fj, z, w, eps, grad):
    # gradient of sum_i w_i rho(A_i x - z_i); channels in parallel so that the scatter has no race
    C = x.shape[0]
    n = i0.shape[0]
    for c in prange(C):
        e2 = eps[c] * eps[c]
        for k in range(n):
            a = i0[k]
            b = j0[k]
            v = fi[k]
            u = fj[k]
            w00 = (1 - v) * (1 - u)
            w01 = (1 - v) * u
            w10 = v * (1 - u)
            w11 = v * u
            p = w00 * x[c, a, b] + w01 * x[c, a, b + 1] + w10 * x[c, a + 1, b] + w11 * x[c, a + 1, b + 1]
            r = p - z[c, k]
            g = w[k] * r / np.sqrt(r * r + e2)
            grad[c, a, b] += g * w00
            grad[c, a, b + 1] += g * w01
            grad[c, a + 1, b] += g * w10
            grad[c, a + 1, b + 1] += g * w11


@njit(cache=True, parallel=True, fastmath=True)
def _btv_grad(x, trend, mask, shifts, coef, eps, lam, grad):
    # gradient of lam * sum_p sum_s coef_s rho(y_p - y_{p+s}), y = x - trend, over pairs of supported pixels;
    # shifts holds one of each (s, -s) pair; each pixel gathers the derivative of its pairs with p + s and
    # p - s itself (twice the square roots of a scatter, but one pass and no buffer per shift)
    C, H, W = x.shape
    S = shifts.shape[0]
    for i in prange(H):
        for j in range(W):
            if not mask[i, j]:
                continue
            for s in range(S):
                k = np.float32(2.0) * lam * coef[s]
                for sign in (1, -1):
                    ii = i + sign * shifts[s, 0]
                    jj = j + sign * shifts[s, 1]
                    if ii < 0 or ii >= H or jj < 0 or jj >= W or not mask[ii, jj]:
                        continue
                    for c in range(C):
                        d = (x[c, i, j] - trend[c, i, j]) - (x[c, ii, jj] - trend[c, ii, jj])
                        grad[c, i, j] += k * d / np.sqrt(d * d + eps[c] * eps[c])


@njit(cache=True, parallel=True)
def _btv_diag(mask, shifts, coef, lam, out):
    H, W = mask.shape
    S = shifts.shape[0]
    for i in prange(H):
        for j in range(W):
            acc = 0.0
            if mask[i, j]:
                for s in range(S):
                    for sign in (1, -1):
                        ii = i + sign * shifts[s, 0]
                        jj = j + sign * shifts[s, 1]
                        if 0 <= ii < H and 0 <= jj < W and mask[ii, jj]:
                            acc += coef[s]
            out[i, j] = 4.0 * lam * acc


@njit(cache=True)
def _scatter(H, W, i0, j0, fi, fj, values, weights):
    # A^T (weights * values) for every channel, and A^T weights: (C, H, W) and (H, W) float32
    C = values.shape[0]
    num = np.zeros((C, H, W), np.float32)
    den = np.zeros((H, W), np.float32)
    for k in range(i0.shape[0]):
        a = i0[k]
        b = j0[k]
        v = fi[k]
        u = fj[k]
        wk = weights[k]
        w00 = wk * (1 - v) * (1 - u)
        w01 = wk * (1 - v) * u
        w10 = wk * v * (1 - u)
        w11 = wk * v * u
        den[a, b] += w00
        den[a, b + 1] += w01
        den[a + 1, b] += w10
        den[a + 1, b + 1] += w11
        for c in range(C):
            z = values[c, k]
            num[c, a, b] += w00 * z
            num[c, a, b + 1] += w01 * z
            num[c, a + 1, b] += w10 * z
            num[c, a + 1, b + 1] += w11 * z
    return num, den


def _predict(x, i0, j0, fi, fj):
    """A x: bilinear read of every channel of x (C, H, W) at the samples; (C, N)."""
    a = x[:, i0, j0] * ((1 - fi) * (1 - fj)) + x[:, i0, j0 + 1] * ((1 - fi) * fj)
    return a + x[:, i0 + 1, j0] * (fi * (1 - fj)) + x[:, i0 + 1, j0 + 1] * (fi * fj)


def _masked_blur(x: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian low-pass of each channel of x over the mask only (normalised convolution)."""
    k = int(2 * np.ceil(3 * sigma) + 1)
    m = mask.astype(np.float32)
    dm = cv2.GaussianBlur(m, (k, k), sigma)
    out = np.empty_like(x)
    for c in range(x.shape[0]):
        out[c] = cv2.GaussianBlur(np.where(mask, x[c], 0).astype(np.float32), (k, k), sigma) / np.maximum(dm, 1e-6)
    return out


def super_resolve(uv: np.ndarray, values: np.ndarray, weights: np.ndarray, box: tuple[int, int, int, int],
                  eps: np.ndarray, options: SuperResOptions | None = None,
                  shift_add: np.ndarray | None = None) -> SuperResResult:
    """Fuse scattered samples of C channels into one HR image over a camera-grid box.

    Parameters
    ----------
    uv : (N, 2) float ndarray, camera-grid coordinates (u = column, v = row, pixels) of each sample.
    values : (N, C) float ndarray, the samples (e.g. X, Y, Z in mm, then R, G, B in grey levels).
    weights : (N,) float ndarray >= 0, robust per-sample weights (0 drops a sample).
    box : (u0, v0, width, height) camera pixels covered by the HR image.
    eps : (C,) float ndarray > 0, per-channel noise scale (same unit as the channel) where the data and
        prior penalties turn from quadratic to L1.
    options : SuperResOptions.
    shift_add : optional (N, Cs) float ndarray, more channels of the same samples (e.g. texture) that only get
        the weighted shift-and-add (with ``weights``; no reweighting, no prior), in one scatter with the
        start of ``values``.

    Returns
    -------
    SuperResResult with ``image`` (C, Hh, Wh) float32, ``valid`` (Hh, Wh) bool and ``shift_add``.
    """
    options = options or SuperResOptions()
    uv = np.asarray(uv, np.float64)
    values = np.asarray(values, np.float32)
    weights = np.asarray(weights, np.float32)
    eps = np.asarray(eps, np.float32).reshape(-1)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got {uv.shape}")
    if values.ndim != 2 or values.shape[0] != uv.shape[0]:
        raise ValueError(f"values must be (N, C) with N = {uv.shape[0]}, got {values.shape}")
    if weights.shape != (uv.shape[0],):
        raise ValueError(f"weights must be (N,) with N = {uv.shape[0]}, got {weights.shape}")
    if eps.shape != (values.shape[1],) or not np.all(eps > 0):
        raise ValueError(f"eps must be {values.shape[1]} positive values, got {eps}")
    Cs = 0
    if shift_add is not None:
        shift_add = np.asarray(shift_add, np.float32)
        if shift_add.ndim != 2 or shift_add.shape[0] != uv.shape[0]:
            raise ValueError(f"shift_add must be (N, Cs) with N = {uv.shape[0]}, got {shift_add.shape}")
        Cs = shift_add.shape[1]
        values = np.concatenate([values, shift_add], axis=1)
    u0, v0, bw, bh = (int(b) for b in box)
    if bw <= 0 or bh <= 0:
        raise ValueError(f"box must have a positive width and height, got {box}")
    s = float(options.scale)
    W, H = max(int(round(bw * s)), 2), max(int(round(bh * s)), 2)
    C = values.shape[1] - Cs

    # HR coordinates; keep samples whose 2x2 bilinear footprint lies inside the grid
    jj = (uv[:, 0] - u0 + 0.5) * s - 0.5
    ii = (uv[:, 1] - v0 + 0.5) * s - 0.5
    keep = (np.isfinite(jj) & np.isfinite(ii) & (jj >= 0) & (jj < W - 1) & (ii >= 0) & (ii < H - 1)
            & (weights > 0) & np.all(np.isfinite(values), axis=1))
    jj, ii, z_all, w = jj[keep], ii[keep], values[keep].T.copy(), weights[keep]
    z = z_all[:C]
    j0 = np.floor(jj).astype(np.int64)
    i0 = np.floor(ii).astype(np.int64)
    fj = (jj - j0).astype(np.float32)
    fi = (ii - i0).astype(np.float32)

    if len(w) == 0:
        return SuperResResult(np.full((C, H, W), np.nan, np.float32), np.zeros((H, W), bool), (u0, v0), s,
                              np.full((Cs, H, W), np.nan, np.float32) if Cs else None)

    _, den = _scatter(H, W, i0, j0, fi, fj, z[:0], w)
    sigma = max(0.5 * s, 0.5)
    ksize = int(2 * np.ceil(2.5 * sigma) + 1)
    den_b = cv2.GaussianBlur(den, (ksize, ksize), sigma)
    one_frame = 1.0 / (s * s)          # mean density of one frame covering every camera pixel
    valid = den_b > options.support * one_frame
    # solve every pixel a sample touches (predictions must not read unsolved pixels), return the supported
    mask = valid | (den > 0)

    def shift_and_add(wk, z=z):
        # normalised convolution of the samples z (C', N) with weights wk (N,); unblurred where dense enough
        n, d = _scatter(H, W, i0, j0, fi, fj, z, wk)
        db = cv2.GaussianBlur(d, (ksize, ksize), sigma)
        hit = d > 0.5 * one_frame
        out = np.empty((len(z), H, W), np.float32)
        for c in range(len(z)):
            out[c] = cv2.GaussianBlur(n[c], (ksize, ksize), sigma) / np.maximum(db, 1e-12)
            out[c][hit] = n[c][hit] / d[hit]
        return out

    # robust start: shift-and-add, then a few Cauchy reweightings (an outlier's weight falls as 1/r^2), so
    # that the descent starts near the inliers' solution instead of having to travel out of an outlier
    x = shift_and_add(w, z_all)
    plain = None
    if Cs:
        x, plain = x[:C].copy(), x[C:]
        plain[:, ~valid] = np.nan
    for _ in range(options.robust_passes):
        r = (_predict(x, i0, j0, fi, fj) - z) / (2.0 * eps[:, None])
        x = shift_and_add((w / (1.0 + np.sum(r * r, axis=0))).astype(np.float32))
    x[:, ~mask] = 0.0

    P = options.radius
    shifts, coef = [], []
    for dy in range(0, P + 1):
        for dx in range(-P, P + 1):
            if dy > 0 or dx > 0:          # one shift of each (s, -s) pair
                shifts.append((dy, dx))
                coef.append(options.alpha ** (abs(dy) + abs(dx)))
    shifts = np.asarray(shifts, np.int64)
    coef = np.asarray(coef, np.float32)
    diag_btv = np.zeros((H, W), np.float32)
    lam = np.float32(options.lam)
    _btv_diag(mask, shifts, coef, lam, diag_btv)
    # Jacobi step: 1 / (Gershgorin bound of the Hessian), per pixel and channel
    inv_diag = 1.0 / np.maximum(den + diag_btv, 1e-6)
    # the prior acts on the detail above a low-pass trend of the start: on the steep ramps of X, Y, Z maps
    # the plain differences are far above the noise, so an L1 prior would only see their sign, never the
    # noise; subtracting the trend's differences leaves noise and detail (and still the full step at edges)
    trend = _masked_blur(x, mask, options.trend_px * s) if options.trend_px > 0 else np.zeros_like(x)
    grad = np.zeros_like(x)
    for _ in range(options.iterations):
        grad.fill(0.0)
        _data_grad(x, i0, j0, fi, fj, z, w, eps, grad)
        if lam > 0:
            _btv_grad(x, trend, mask, shifts, coef, eps, lam, grad)
        x -= grad * inv_diag[None] * eps[:, None, None]
        x[:, ~mask] = 0.0
    x[:, ~valid] = np.nan
    return SuperResResult(x, valid, (u0, v0), s, plain)
