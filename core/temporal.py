"""Pure helpers of the space-time stage.

* :func:`fit_ray_homography` / :func:`project_rays`: how a camera's (rectified) grid sees the world,
  recovered from one organised map itself (every dense point lies on its pixel's ray through the camera
  centre), so the space-time stage does not depend on how reconstruction rectified the images.
* robust local statistics on organised maps, normals, and texture flow between frames.
  (The synthetic moving face used by the tests lives in :mod:`fringescan.sim.synthetic_face`.)
"""
from __future__ import annotations


import cv2
import numpy as np
from numba import njit, prange

from .selection import small_median


# ----------------------------------------------------------------------------------------------------
# camera grid geometry from an organised map
# ----------------------------------------------------------------------------------------------------

def fit_ray_homography(xyz: np.ndarray, valid: np.ndarray, centre: np.ndarray,
                       max_points: int = 20000, seed: int = 0) -> tuple[np.ndarray, float]:
    """Fit the 3x3 ``H`` with ``[u, v, 1] ~ H @ (X - centre)`` from an organised map.

    Parameters
    ----------
    xyz : (H, W, 3) float ndarray, mm, world frame; NaN where invalid.
    valid : (H, W) bool ndarray.
    centre : (3,) camera centre in the world frame, mm.

    Returns
    -------
    H : (3, 3) float64, normalised so that ``H[2] @ (X - centre) > 0`` in front of the camera.
    residual_px : median reprojection error of the fitted pixels, pixels.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or valid.shape != xyz.shape[:2]:
        raise ValueError(f"xyz must be (H, W, 3) and valid (H, W), got {xyz.shape} and {valid.shape}")
    ok = valid & np.all(np.isfinite(xyz), axis=2)
    vs, us = np.nonzero(ok)
    if len(us) < 8:
        raise ValueError(f"need at least 8 valid pixels to fit the camera grid, got {len(us)}")
    if len(us) > max_points:
        pick = np.random.default_rng(seed).choice(len(us), max_points, replace=False)
        vs, us = vs[pick], us[pick]
    rays = xyz[vs, us].astype(np.float64) - np.asarray(centre, np.float64)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    uv = np.stack([us, vs], 1).astype(np.float64)
    # Hartley normalisation of the pixel side
    m = uv.mean(0)
    s = np.sqrt(2) / max(np.sqrt(np.mean(np.sum((uv - m) ** 2, 1))), 1e-9)
    Tn = np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1]])
    un = (uv - m) * s
    n = len(un)
    A = np.zeros((2 * n, 9))
    A[0::2, 0:3] = rays
    A[0::2, 6:9] = -un[:, :1] * rays
    A[1::2, 3:6] = rays
    A[1::2, 6:9] = -un[:, 1:2] * rays
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    H = np.linalg.inv(Tn) @ Vt[-1].reshape(3, 3)
    if np.median(rays @ H[2]) < 0:
        H = -H
    H /= np.linalg.norm(H[2])
    proj = project_rays(H, xyz[vs, us], centre)
    residual = float(np.median(np.linalg.norm(proj - uv, axis=1)))
    return H, residual


def project_rays(H: np.ndarray, points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Grid coordinates (u, v) of ``points`` ((N, 3) mm) under ``H``; (N, 2) float64, NaN behind."""
    d = np.asarray(points, np.float64) - np.asarray(centre, np.float64)
    h = d @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[:, :2] / h[:, 2:3]
    uv[h[:, 2] <= 0] = np.nan
    return uv


def between_samples(uv: np.ndarray, box: tuple[int, int, int, int], gu: np.ndarray, gv: np.ndarray,
                    reach_px: float = 0.0) -> np.ndarray:
    """(N,) bool: each point (gu, gv) lies among samples: the camera pixels at the floor and the ceiling of
    ``gu + reach_px`` and ``gu - reach_px`` (and of ``gv`` likewise) all hold one.

    uv : (M, 2) finite sample positions, camera pixels (each marks its nearest pixel); box : (u0, v0, w, h)
    containing them.  reach_px in [0, 0.5]: how far a point may lie beyond the outermost samples.  A point on
    a pixel row or column needs only that row's or column's pixels.
    """
    u0, v0, w, h = box
    held = np.zeros((h + 1, w + 1), bool)
    iu = np.clip(np.rint(uv[:, 0]).astype(np.int64) - u0, 0, w)
    iv = np.clip(np.rint(uv[:, 1]).astype(np.int64) - v0, 0, h)
    held[iv, iu] = True
    # a gap of up to 4 pixels between held ones (two samples rounded to one pixel, a hole the prior bridges) is
    # interpolated over, not extrapolated: a closing, padded so that it cannot grow into the box's margin
    held = cv2.morphologyEx(np.pad(held, 2).view(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))[2:-2, 2:-2].view(bool)
    t = max(float(reach_px), 1e-4)
    a0 = np.floor(gu - u0 + t).astype(np.int64)
    a1 = np.ceil(gu - u0 - t).astype(np.int64)
    b0 = np.floor(gv - v0 + t).astype(np.int64)
    b1 = np.ceil(gv - v0 - t).astype(np.int64)
    inside = (a1 >= 0) & (b1 >= 0) & (a0 <= w) & (b0 <= h)
    a0, a1, b0, b1 = (np.clip(x, 0, n) for x, n in ((a0, w), (a1, w), (b0, h), (b1, h)))
    return inside & held[b0, a0] & held[b0, a1] & held[b1, a0] & held[b1, a1]


# ----------------------------------------------------------------------------------------------------
# robust local statistics on organised maps
# ----------------------------------------------------------------------------------------------------


@njit(cache=True, parallel=True)
def _nanmedian_filter(img, radius, min_count, out):
    H, W = img.shape
    n = (2 * radius + 1) ** 2
    for i in prange(H):
        buf = np.empty(n, np.float32)
        for j in range(W):
            if not np.isfinite(img[i, j]):
                out[i, j] = np.nan
                continue
            k = 0
            for ii in range(max(0, i - radius), min(H, i + radius + 1)):
                for jj in range(max(0, j - radius), min(W, j + radius + 1)):
                    v = img[ii, jj]
                    if np.isfinite(v):
                        buf[k] = v
                        k += 1
            if k < min_count:
                out[i, j] = np.nan
                continue
            # in place: a window holds at most (2 radius + 1)^2 values, and np.sort would copy per pixel
            out[i, j] = small_median(buf, k)


def nanmedian_filter(img: np.ndarray, radius: int = 2, min_count: int = 5) -> np.ndarray:
    """Median of the finite values in each ``(2 radius + 1)^2`` window of a finite pixel.

    img : (H, W) float ndarray, NaN where invalid.  Returns (H, W) float32; NaN where ``img`` is NaN or the
    window holds fewer than ``min_count`` finite values (too little support to call anything an outlier).
    """
    img = np.ascontiguousarray(img, np.float32)
    if img.ndim != 2:
        raise ValueError(f"img must be (H, W), got {img.shape}")
    if radius < 1:
        raise ValueError(f"radius must be >= 1, got {radius}")
    out = np.empty_like(img)
    _nanmedian_filter(img, int(radius), int(min_count), out)
    return out


def normal_map(xyz: np.ndarray, valid: np.ndarray, radius: int = 2) -> np.ndarray:
    """Unit surface normals of an organised map from box-smoothed central differences ``radius`` px apart.

    xyz : (H, W, 3) float mm (NaN where invalid); valid : (H, W) bool.
    Returns (H, W, 3) float32, NaN where a difference leaves the valid region.
    """
    import cv2

    v = valid & np.all(np.isfinite(xyz), axis=2)
    k = 2 * radius + 1
    w = cv2.boxFilter(v.astype(np.float32), -1, (k, k), normalize=False)
    s = cv2.boxFilter(np.where(v[..., None], xyz, 0).astype(np.float32), -1, (k, k), normalize=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        sm = s / w[..., None]
    sm[~v] = np.nan
    r = radius
    du = np.full_like(sm, np.nan)
    dv = np.full_like(sm, np.nan)
    du[:, r:-r] = sm[:, 2 * r:] - sm[:, :-2 * r]
    dv[r:-r] = sm[2 * r:] - sm[:-2 * r]
    n = np.cross(du, dv)
    with np.errstate(divide="ignore", invalid="ignore"):
        n /= np.linalg.norm(n, axis=2, keepdims=True)
    return n.astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# texture flow: what a smooth point-set registration cannot see (sliding along a smooth surface)
# ----------------------------------------------------------------------------------------------------

def _masked_blur(img: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of ``img`` over ``mask`` only (normalised convolution); 0 outside the mask."""
    import cv2

    k = int(2 * np.ceil(3 * sigma) + 1)
    num = cv2.GaussianBlur(np.where(mask, img, 0).astype(np.float32), (k, k), sigma)
    den = cv2.GaussianBlur(mask.astype(np.float32), (k, k), sigma)
    out = num / np.maximum(den, 1e-6)
    out[~mask] = 0.0
    return out


def _masked_highpass(img: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """``img`` minus its Gaussian low-pass over ``mask`` (normalised convolution), 0 outside the mask:
    removes shading and exposure changes, keeps the texture.  A wide low-pass is computed on a grid
    ``f`` times coarser (area means, then a Gaussian of sigma / f, then bilinear back up): the variance
    the area means add, f^2 / 12 px^2, is small against sigma^2, and the kernel is f^2 times cheaper."""
    import cv2

    m = mask.astype(np.float32)
    num = np.where(mask, img, 0).astype(np.float32)
    h, w = mask.shape
    f = int(sigma // 5)
    if f >= 2 and h >= 4 * f and w >= 4 * f:
        hs, ws = -(-h // f), -(-w // f)
        # pad to a multiple of f so that the coarse grid's pixels are exact f x f blocks
        pad = ((0, hs * f - h), (0, ws * f - w))
        num = cv2.resize(np.pad(num, pad), (ws, hs), interpolation=cv2.INTER_AREA)
        m = cv2.resize(np.pad(m, pad), (ws, hs), interpolation=cv2.INTER_AREA)
        sig = sigma / f
        k = int(2 * np.ceil(3 * sig) + 1)
        low = cv2.GaussianBlur(num, (k, k), sig) / np.maximum(cv2.GaussianBlur(m, (k, k), sig), 1e-6)
        # coarse pixel c covers fine pixels c f .. c f + f - 1: its centre is at fine (c + 0.5) f - 0.5
        mx = ((np.arange(w, dtype=np.float32) + 0.5) / f - 0.5)[None, :].repeat(h, 0)
        my = ((np.arange(h, dtype=np.float32) + 0.5) / f - 0.5)[:, None].repeat(w, 1)
        low = cv2.remap(low, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    else:
        k = int(2 * np.ceil(3 * sigma) + 1)
        low = cv2.GaussianBlur(num, (k, k), sigma) / np.maximum(cv2.GaussianBlur(m, (k, k), sigma), 1e-6)
    out = img.astype(np.float32) - low
    out[~mask] = 0.0
    return out


def texture_flow(template: np.ndarray, template_mask: np.ndarray, image: np.ndarray, image_mask: np.ndarray,
                 uv: np.ndarray, window_px: float = 5.0, max_flow_px: float = 4.0,
                 scales: tuple[float, ...] = (2.0, 0.8), iterations: int = 3,
                 stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Correct predicted positions ``uv`` of a template's pixels in another image by Lucas-Kanade flow.

    Each template pixel (i, j) is predicted to appear at ``uv[i, j]`` (pixel coordinates of ``image``);
    the returned ``uv + g`` minimise ``sum_window (image(uv + g) - template)^2`` per pixel, a Gaussian
    window of ``window_px``, both images high-passed (texture, not shading), coarse to fine over the
    pre-blur ``scales``.  With ``stride`` > 1 only every ``stride``-th template pixel (each axis) is solved
    (the images are still filtered at full resolution).

    Parameters
    ----------
    template : (h, w) float ndarray, grey levels.  template_mask : (h, w) bool, pixels with data.
    image : (H, W) float ndarray, grey levels.  image_mask : (H, W) bool.
    uv : (h, w, 2) float ndarray, predicted (u, v) in ``image`` of every template pixel; NaN: none.

    Returns
    -------
    uv_out : (h', w', 2) float32, corrected positions of template pixels ``[::stride, ::stride]`` (NaN where
        ``ok`` is False).
    ok : (h', w') bool, pixels with a well-conditioned, converged flow inside both masks.
    """
    import cv2

    template = np.asarray(template, np.float32)
    image = np.asarray(image, np.float32)
    uv = np.asarray(uv, np.float32)
    if template.ndim != 2 or template_mask.shape != template.shape or uv.shape != template.shape + (2,):
        raise ValueError(f"template (h, w), template_mask (h, w) and uv (h, w, 2) must agree, got "
                         f"{template.shape}, {template_mask.shape}, {uv.shape}")
    if image.ndim != 2 or image_mask.shape != image.shape:
        raise ValueError(f"image and image_mask must be (H, W), got {image.shape} and {image_mask.shape}")
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride}")
    st = int(stride)
    have = (template_mask & np.all(np.isfinite(uv), axis=2))[::st, ::st]
    sw = window_px / st                                                   # the window on the strided grid
    kw = int(2 * np.ceil(3 * sw) + 1)
    win = lambda a: cv2.GaussianBlur(a, (kw, kw), sw)                     # noqa: E731
    # the image's validity, eroded so that a sample never reads across its border
    inner = cv2.erode(image_mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(np.float32)
    base = np.where(have[..., None], uv[::st, ::st], -1e4).astype(np.float32)
    g = np.zeros(base.shape, np.float32)
    ok = have.copy()
    for scale in scales:
        k = int(2 * np.ceil(3 * scale) + 1)
        # blurred within the masks: the background beyond a silhouette must not enter (the silhouette
        # does not move with the surface's texture)
        T = _masked_highpass(_masked_blur(template, template_mask, scale), template_mask, 4.0 * window_px)[::st, ::st]
        img = _masked_highpass(_masked_blur(image, image_mask, scale), image_mask, 4.0 * window_px)
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
        for _ in range(iterations):
            mu, mv = base[..., 0] + g[..., 0], base[..., 1] + g[..., 1]

            def rd(a, mu=mu, mv=mv):
                return cv2.remap(a, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

            w = (ok & (rd(inner) > 0.999)).astype(np.float32)
            e = rd(img) - T
            ix, iy = rd(gx), rd(gy)
            sxx, sxy, syy = win(w * ix * ix), win(w * ix * iy), win(w * iy * iy)
            bx, by = win(w * ix * e), win(w * iy * e)
            det = sxx * syy - sxy * sxy
            # aperture problem: both eigenvalues of the structure tensor must carry texture
            tr = sxx + syy
            lam_min = 0.5 * (tr - np.sqrt(np.maximum(tr * tr - 4 * det, 0)))
            good = (lam_min > 1e-3 * max(float(np.percentile(tr[have], 90)), 1e-12)) & (win(w) > 0.5)
            with np.errstate(divide="ignore", invalid="ignore"):
                du = np.where(good, -(syy * bx - sxy * by) / det, 0.0)
                dv = np.where(good, -(sxx * by - sxy * bx) / det, 0.0)
            # one Gauss-Newton step is only trusted within about a pixel (the linearisation's reach); the
            # flow is then smoothed over the window, as Lucas-Kanade assumes it constant there (without it
            # the per-pixel updates feed each other's noise and the flow's fine scales grow)
            wg = win(w)
            for k, d in ((0, du), (1, dv)):
                g[..., k] = win(w * (g[..., k] + np.clip(d, -1.0, 1.0))) / np.maximum(wg, 1e-6)
        ok &= good & (np.hypot(g[..., 0], g[..., 1]) < max_flow_px)
    out = (base + g).astype(np.float32)
    out[~ok] = np.nan
    return out, ok


# ----------------------------------------------------------------------------------------------------
# sampling organised maps at scattered positions
# ----------------------------------------------------------------------------------------------------

@njit(cache=True, parallel=True, fastmath=False)
def _sample_maps(imgs, u, v, out, slope):
    K, h, w = imgs.shape
    for n in prange(u.shape[0]):
        un = u[n]
        vn = v[n]
        if not (un > -0.5 and un < w - 0.5 and vn > -0.5 and vn < h - 0.5):   # also False for NaN
            for k in range(K):
                out[k, n] = np.nan
            slope[n] = 0.0
            continue
        uu = min(max(un, 0.0), w - 1.000001)
        vv = min(max(vn, 0.0), h - 1.000001)
        j0 = min(int(np.floor(uu)), w - 2) if w > 1 else 0
        i0 = min(int(np.floor(vv)), h - 2) if h > 1 else 0
        j1 = min(j0 + 1, w - 1)
        i1 = min(i0 + 1, h - 1)
        fu = uu - j0
        fv = vv - i0
        jn = int(np.rint(uu))
        inn = int(np.rint(vv))
        for k in range(K):
            c00 = imgs[k, i0, j0]
            c01 = imgs[k, i0, j1]
            c10 = imgs[k, i1, j0]
            c11 = imgs[k, i1, j1]
            bil = (1 - fv) * ((1 - fu) * c00 + fu * c01) + fv * ((1 - fu) * c10 + fu * c11)
            out[k, n] = bil if np.isfinite(bil) else imgs[k, inn, jn]
            if k == 0:
                hi = -np.inf
                lo = np.inf
                for cv in (c00, c01, c10, c11):
                    if np.isfinite(cv):
                        hi = max(hi, cv)
                        lo = min(lo, cv)
                slope[n] = hi - lo if hi >= lo else 0.0


def sample_maps(imgs: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of organised maps at scattered (u, v) (pixel coordinates, (N,) each).

    imgs : (K, h, w) (or (h, w)) float, NaN where a map has no value.  Where a corner of the bilinear cell is
    NaN the nearest pixel's value is used instead; outside the maps the result is NaN.
    Returns (K, N) (or (N,)) float32 values, and (N,) float32 the largest step between the four corners
    of the first map (how much a sub-pixel error in (u, v) can change it; 0 outside or without a corner).
    """
    single = np.ndim(imgs) == 2
    imgs = np.ascontiguousarray(np.asarray(imgs, np.float32).reshape((-1,) + np.shape(imgs)[-2:]))
    u = np.ascontiguousarray(u, np.float64).ravel()
    v = np.ascontiguousarray(v, np.float64).ravel()
    if u.shape != v.shape:
        raise ValueError(f"u and v must have the same size, got {u.shape} and {v.shape}")
    out = np.empty((imgs.shape[0], len(u)), np.float32)
    slope = np.empty(len(u), np.float32)
    _sample_maps(imgs, u, v, out, slope)
    return (out[0] if single else out), slope


@njit(cache=True, parallel=True)
def _nearest_gap(img, u, v, value, out):
    h, w = img.shape
    for n in prange(u.shape[0]):
        out[n] = np.nan
        if not (np.isfinite(u[n]) and np.isfinite(v[n])):
            continue
        j0 = int(np.floor(u[n]))
        i0 = int(np.floor(v[n]))
        gap = np.inf
        for di in range(2):
            for dj in range(2):
                ii = i0 + di
                jj = j0 + dj
                if 0 <= ii < h and 0 <= jj < w:
                    d = abs(value[n] - img[ii, jj])
                    if np.isfinite(d):
                        gap = min(gap, d)
        if np.isfinite(gap):
            out[n] = gap


def nearest_corner_gap(img: np.ndarray, u: np.ndarray, v: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Smallest |value - corner| over the finite of the four ``img`` pixels around each (u, v) (pixel
    coordinates, (N,) each); NaN where none is finite or (u, v) is outside.  (N,) float32."""
    img = np.ascontiguousarray(img, np.float32)
    u = np.ascontiguousarray(u, np.float64).ravel()
    v = np.ascontiguousarray(v, np.float64).ravel()
    value = np.ascontiguousarray(value, np.float32).ravel()
    if not (u.shape == v.shape == value.shape):
        raise ValueError(f"u, v and value must have the same size, got {u.shape}, {v.shape}, {value.shape}")
    out = np.empty(len(u), np.float32)
    _nearest_gap(img, u, v, value, out)
    return out
