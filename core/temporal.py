"""Pure helpers of the space-time stage, and a synthetic moving face with exact truth.

* :func:`fit_ray_homography` / :func:`project_rays`: how a camera's (rectified) grid sees the world,
  recovered from one organised map itself (every dense point lies on its pixel's ray through the camera
  centre), so the space-time stage does not depend on how reconstruction rectified the images.
* :class:`SyntheticFace`: a face-like height field that turns, translates and changes expression over
  time, ray-cast exactly onto pinhole camera grids (organised XYZ maps as reconstruction gives them),
  with per-pixel material coordinates: the true correspondences across frames.  Tests and benchmarks use
  it where the simulator's full pipeline is not needed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from .records import DenseMaps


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


# ----------------------------------------------------------------------------------------------------
# synthetic moving face
# ----------------------------------------------------------------------------------------------------

def _rot(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


@dataclass(frozen=True)
class SyntheticCamera:
    """Pinhole camera: ``x ~ K @ R @ (X - centre)``; size (width, height) px; centre (3,) mm world."""

    K: np.ndarray
    R: np.ndarray
    centre: np.ndarray
    size: tuple[int, int]

    @staticmethod
    def pair(size=(320, 240), focal_px=480.0, baseline_mm=180.0, toe_deg=7.0,
             distance_mm=700.0) -> dict[str, "SyntheticCamera"]:
        """Left camera at the origin and a right one ``baseline_mm`` along +x, both turned towards a point
        ``distance_mm`` ahead by ``toe_deg`` degrees in total (split between them)."""
        w, h = size
        K = np.array([[focal_px, 0, (w - 1) / 2], [0, focal_px, (h - 1) / 2], [0, 0, 1.0]])
        half = np.deg2rad(toe_deg) / 2
        # world -> camera rotations: left turns right (+yaw) towards the subject, right turns left
        left = SyntheticCamera(K, _rot(half, 0).T, np.zeros(3), size)
        right = SyntheticCamera(K, _rot(-half, 0).T, np.array([baseline_mm, 0, 0.0]), size)
        return {"left": left, "right": right}

    def rays(self) -> np.ndarray:
        """(H, W, 3) float64 unit rays in the world frame for every pixel centre."""
        w, h = self.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pix = np.stack([u, v, np.ones_like(u)], -1)
        d = pix @ np.linalg.inv(self.K).T @ self.R      # R^T K^-1 x, written row-wise
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixel coordinates and (N,) depth along the optical axis of world points (N, 3)."""
        c = (points - self.centre) @ self.R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (c @ self.K.T)[:, :2] / c[:, 2:3]
        return uv, c[:, 2]


@dataclass(frozen=True)
class SyntheticFace:
    """A face-like surface ``S_t(a, b)`` over material coordinates (a, b) in mm, moving over time t.

    The rest shape is a half-ellipsoid (semi-axes ``width_mm/2``, ``height_mm/2``, ``depth_mm``) with a
    nose, brows, eye sockets, cheeks and lips, facing the cameras at ``distance_mm``.  Motion at time t
    (frames): yaw ``yaw_deg_per_frame * t`` and pitch ``pitch_deg_per_frame * t`` about the head centre,
    translation ``shift_mm_per_frame * t``, and an expression (mouth opening, cheeks raising) whose
    amplitude ``expression_mm * sin(t * expression_rate)`` is smooth in space.
    """

    distance_mm: float = 700.0
    width_mm: float = 150.0
    height_mm: float = 200.0
    depth_mm: float = 90.0
    yaw_deg_per_frame: float = 1.5
    pitch_deg_per_frame: float = 0.5
    shift_mm_per_frame: tuple[float, float, float] = (0.8, -0.3, 0.5)
    expression_mm: float = 2.0
    expression_rate: float = 0.7
    nose_mm: float = 28.0
    offset_mm: tuple[float, float] = (90.0, 0.0)   # face centre (x, y): between the cameras

    # -- shape ---------------------------------------------------------------------------------------
    def _height(self, a, b):
        ra, rb = self.width_mm / 2, self.height_mm / 2
        q = np.clip(1.0 - (a / ra) ** 2 - (b / rb) ** 2, 0.0, None)
        h = self.depth_mm * np.sqrt(q)
        g = lambda x0, y0, sx, sy: np.exp(-((a - x0) / sx) ** 2 - ((b - y0) / sy) ** 2)
        h = h + self.nose_mm * g(0, 5, 11, 26) + 0.35 * self.nose_mm * g(0, 26, 14, 9)   # bridge, tip
        h = h - 9.0 * (g(-32, -22, 16, 10) + g(32, -22, 16, 10))                        # eye sockets
        h = h + 5.0 * (g(-32, -38, 22, 6) + g(32, -38, 22, 6))                          # brows
        h = h + 6.0 * (g(-40, 20, 20, 20) + g(40, 20, 20, 20))                          # cheeks
        h = h + 4.0 * g(0, 55, 24, 6)                                                   # lips
        return h

    def domain(self, a, b) -> np.ndarray:
        return (a / (self.width_mm / 2)) ** 2 + (b / (self.height_mm / 2)) ** 2 < 0.92

    def _expression(self, a, b, t):
        amp = self.expression_mm * np.sin(t * self.expression_rate)
        g = lambda x0, y0, sx, sy: np.exp(-((a - x0) / sx) ** 2 - ((b - y0) / sy) ** 2)
        jaw = g(0, 75, 40, 25)            # chin drops (+y) and lips pull back
        cheeks = g(-40, 25, 22, 22) + g(40, 25, 22, 22)
        dx = 0.3 * amp * (g(-40, 25, 22, 22) - g(40, 25, 22, 22))
        dy = amp * (1.5 * jaw - 0.6 * cheeks)
        dz = amp * (0.8 * cheeks - 0.5 * jaw)   # cheeks come forward (towards the cameras: -z)
        return dx, dy, -dz

    def rest(self, a, b) -> np.ndarray:
        """(..., 3) rest positions, mm, world frame."""
        x0, y0 = self.offset_mm
        return np.stack([a + x0, b + y0, self.distance_mm - self._height(a, b)], -1)

    def motion(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rigid part at time t: rotation R, head centre c, translation s (``R (p - c) + c + s``)."""
        R = _rot(np.deg2rad(self.yaw_deg_per_frame * t), np.deg2rad(self.pitch_deg_per_frame * t))
        c = np.array([self.offset_mm[0], self.offset_mm[1], self.distance_mm + 60.0])
        return R, c, np.asarray(self.shift_mm_per_frame, np.float64) * t

    def surface(self, a, b, t: float) -> np.ndarray:
        """(..., 3) positions of material points (a, b) at time t, mm, world frame."""
        p = self.rest(a, b)
        dx, dy, dz = self._expression(a, b, t)
        p = p + np.stack([dx, dy, dz], -1)
        R, c, s = self.motion(t)
        return (p - c) @ R.T + c + s

    def texture(self, a, b) -> np.ndarray:
        """(..., 3) float RGB in 0..255 of material points: skin tone with freckles and stripes."""
        base = np.stack([200 + 0 * a, 150 + 0 * a, 120 + 0 * a], -1)
        pattern = 25 * np.sin(a / 6.0) * np.cos(b / 9.0) + 20 * np.sin((a + 2 * b) / 3.0)
        return np.clip(base + pattern[..., None] * np.array([1.0, 0.8, 0.6]), 0, 255)

    # -- rendering ----------------------------------------------------------------------------------
    def render(self, camera: SyntheticCamera, t: float, oversample: float = 2.5):
        """Ray-cast the surface at time t onto ``camera``'s grid.

        Returns
        -------
        xyz : (H, W, 3) float64 exact surface points, mm (NaN where the face is not seen).
        ab : (H, W, 2) float64 material coordinates of each pixel's point (NaN where not seen).
        """
        w, h = camera.size
        # forward z-buffer of a dense material grid gives the visible material point per pixel
        footprint = self.distance_mm / camera.K[0, 0]
        step = footprint / oversample
        ga = np.arange(-self.width_mm / 2, self.width_mm / 2, step)
        gb = np.arange(-self.height_mm / 2, self.height_mm / 2, step)
        A, B = np.meshgrid(ga, gb)
        keep = self.domain(A, B)
        A, B = A[keep], B[keep]
        P = self.surface(A, B, t)
        uv, z = camera.project(P)
        iu, iv = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h) & (z > 0)
        pix = iv[inside] * w + iu[inside]
        order = np.lexsort((z[inside], pix))
        pix_sorted = pix[order]
        first = np.ones(len(order), bool)
        first[1:] = pix_sorted[1:] != pix_sorted[:-1]
        sel = np.nonzero(inside)[0][order[first]]
        ab = np.full((h * w, 2), np.nan)
        ab[pix_sorted[first]] = np.stack([A[sel], B[sel]], 1)
        ab = ab.reshape(h, w, 2)
        xyz = self._refine(camera, ab, t)
        return xyz, ab

    def _refine(self, camera: SyntheticCamera, ab: np.ndarray, t: float) -> np.ndarray:
        """Newton-solve S_t(a, b) = C + lam * ray for every pixel that has a starting (a, b)."""
        h, w = ab.shape[:2]
        rays = camera.rays().reshape(-1, 3)
        ab = ab.reshape(-1, 2)
        idx = np.nonzero(np.isfinite(ab[:, 0]))[0]
        a, b = ab[idx, 0].copy(), ab[idx, 1].copy()
        r = rays[idx]
        C = camera.centre
        lam = np.einsum("ij,ij->i", self.surface(a, b, t) - C, r)
        e = 1e-4
        for _ in range(6):
            S = self.surface(a, b, t)
            F = S - C - lam[:, None] * r
            Ja = (self.surface(a + e, b, t) - S) / e
            Jb = (self.surface(a, b + e, t) - S) / e
            J = np.stack([Ja, Jb, -r], -1)                          # (n, 3, 3)
            try:
                delta = np.linalg.solve(J, -F[..., None])[..., 0]
            except np.linalg.LinAlgError:
                break
            delta = np.clip(delta, -5, 5)
            a, b, lam = a + delta[:, 0], b + delta[:, 1], lam + delta[:, 2]
        S = self.surface(a, b, t)
        res = np.linalg.norm(S - C - lam[:, None] * r, axis=1)
        ok = (res < 1e-4) & self.domain(a, b) & (lam > 0)
        xyz = np.full((h * w, 3), np.nan)
        out_ab = np.full((h * w, 2), np.nan)
        xyz[idx[ok]] = C + lam[ok, None] * r[ok]
        out_ab[idx[ok], 0], out_ab[idx[ok], 1] = a[ok], b[ok]
        ab[:] = out_ab
        return xyz.reshape(h, w, 3)


def surface_distance(face: SyntheticFace, points: np.ndarray, t: float, step_mm: float = 0.4) -> np.ndarray:
    """Unsigned point-to-surface distance (mm) of ``points`` ((N, 3)) to ``face`` at time ``t``.

    The surface is sampled every ``step_mm`` in material coordinates; each point is measured against the
    tangent plane of its nearest sample (exact to O(step^2 / curvature radius)).
    """
    from scipy.spatial import cKDTree

    ga = np.arange(-face.width_mm / 2, face.width_mm / 2, step_mm)
    gb = np.arange(-face.height_mm / 2, face.height_mm / 2, step_mm)
    A, B = np.meshgrid(ga, gb)
    keep = face.domain(A, B)
    A, B = A[keep], B[keep]
    S = face.surface(A, B, t)
    e = 1e-3
    n = np.cross(face.surface(A + e, B, t) - S, face.surface(A, B + e, t) - S)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d, j = cKDTree(S).query(np.asarray(points, np.float64), k=1)
    plane = np.abs(np.einsum("ij,ij->i", np.asarray(points, np.float64) - S[j], n[j]))
    # beyond the sampled border the tangent plane lies: fall back to the distance to the sample
    return np.where(d < 2 * step_mm, plane, d)


def completeness(face: SyntheticFace, points: np.ndarray, t: float, seen_ab: np.ndarray,
                 cell_mm: float = 1.0, within_mm: float = 1.0) -> float:
    """Share of the surface seen (material coordinates ``seen_ab`` (M, 2) of any camera/frame) that has a
    point of ``points`` within ``within_mm`` at time ``t``; the surface is binned in ``cell_mm`` cells."""
    from scipy.spatial import cKDTree

    ab = seen_ab[np.all(np.isfinite(seen_ab), axis=1)]
    cells = np.unique(np.floor(ab / cell_mm).astype(np.int64), axis=0)
    centres = (cells + 0.5) * cell_mm
    centres = centres[face.domain(centres[:, 0], centres[:, 1])]
    S = face.surface(centres[:, 0], centres[:, 1], t)
    if len(points) == 0:
        return 0.0
    d, _ = cKDTree(np.asarray(points, np.float64)).query(S, k=1, distance_upper_bound=within_mm)
    return float(np.mean(np.isfinite(d)))


@dataclass
class SyntheticFrame:
    """One synthetic frame: per camera the noisy maps, the exact points and the material coordinates."""

    index: int
    t: float
    maps: dict[str, DenseMaps]
    truth_xyz: dict[str, np.ndarray]
    truth_ab: dict[str, np.ndarray]
    outlier_mask: dict[str, np.ndarray] = field(default_factory=dict)


def synthetic_frame(face: SyntheticFace, cameras: dict[str, SyntheticCamera], index: int, t: float | None = None,
                    noise_mm: float = 0.15, outlier_fraction: float = 0.0, hole_count: int = 0,
                    blank: bool = False, seed: int = 0) -> SyntheticFrame:
    """Organised noisy maps of ``face`` at time ``t`` (default: ``index``) as reconstruction would give.

    noise_mm : standard deviation of the error along each pixel's ray, mm.
    outlier_fraction : share of valid pixels moved 3..25 mm along their ray (either way).
    hole_count : number of random elliptic holes (invalid pixels) per camera.
    blank : no valid pixel at all (a frame the spatial stage could not reconstruct).
    """
    t = float(index if t is None else t)
    rng = np.random.default_rng([seed, index])
    maps, truth_xyz, truth_ab, outl = {}, {}, {}, {}
    for name, cam in cameras.items():
        xyz, ab = face.render(cam, t)
        h, w = xyz.shape[:2]
        valid = np.isfinite(xyz[..., 0]) & (not blank)
        C = cam.centre
        ray = xyz - C
        rng_mm = np.linalg.norm(ray, axis=-1, keepdims=True)
        unit = ray / np.where(rng_mm > 0, rng_mm, 1)
        noisy = xyz + unit * rng.normal(0, noise_mm, (h, w, 1))
        om = np.zeros((h, w), bool)
        if outlier_fraction > 0:
            om = valid & (rng.random((h, w)) < outlier_fraction)
            mag = rng.uniform(3, 25, (h, w)) * rng.choice([-1.0, 1.0], (h, w))
            noisy = noisy + unit * (mag * om)[..., None]
        for _ in range(hole_count):
            cu, cv = rng.uniform(0.25 * w, 0.75 * w), rng.uniform(0.25 * h, 0.75 * h)
            ru, rv = rng.uniform(0.03, 0.08) * w, rng.uniform(0.03, 0.08) * h
            uu, vv = np.meshgrid(np.arange(w), np.arange(h))
            valid &= ((uu - cu) / ru) ** 2 + ((vv - cv) / rv) ** 2 > 1
        tex = face.texture(ab[..., 0], ab[..., 1]) + rng.normal(0, 2.0, (h, w, 3))
        tex = np.where(valid[..., None], np.clip(tex, 0, 255), 0).astype(np.uint8)
        noisy = np.where(valid[..., None], noisy, np.nan).astype(np.float32)
        maps[name] = DenseMaps(xyz=noisy, texture=tex, valid=valid)
        truth_xyz[name] = xyz
        truth_ab[name] = ab
        outl[name] = om
    return SyntheticFrame(index, t, maps, truth_xyz, truth_ab, outl)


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
            s = np.sort(buf[:k])
            out[i, j] = s[k // 2] if k % 2 else 0.5 * (s[k // 2 - 1] + s[k // 2])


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
    removes shading and exposure changes, keeps the texture."""
    import cv2

    k = int(2 * np.ceil(3 * sigma) + 1)
    m = mask.astype(np.float32)
    num = cv2.GaussianBlur(np.where(mask, img, 0).astype(np.float32), (k, k), sigma)
    den = cv2.GaussianBlur(m, (k, k), sigma)
    out = img.astype(np.float32) - num / np.maximum(den, 1e-6)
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
