"""A synthetic moving face with exact truth, for the space-time stage's tests and benchmarks.

:class:`SyntheticFace` is a face-like height field that turns, translates and changes expression over
time, ray-cast exactly onto pinhole camera grids (organised XYZ maps as reconstruction gives them), with
per-pixel material coordinates: the true correspondences across frames.  Tests and benchmarks use it
where the simulator's full pipeline is not needed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fringescan.core.records import DenseMaps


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

    def material_grid(self, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """Material coordinates (a, b) of a square grid of spacing ``step_mm`` over the face, (N,) each."""
        ga = np.arange(-self.width_mm / 2, self.width_mm / 2, step_mm)
        gb = np.arange(-self.height_mm / 2, self.height_mm / 2, step_mm)
        A, B = np.meshgrid(ga, gb)
        keep = self.domain(A, B)
        return A[keep], B[keep]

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
        A, B = self.material_grid(step)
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

    A, B = face.material_grid(step_mm)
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


def subsample_with_normals(frame: SyntheticFrame, count: int, seed: int = 0
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """About ``count`` points of both cameras' maps of ``frame``, one per voxel, with their normals and
    material coordinates (the true correspondences): (points, normals, ab), float64."""
    from fringescan.core.cpd import voxel_subsample
    from fringescan.core.temporal import normal_map

    pts, nrm, ab = [], [], []
    for cam, m in frame.maps.items():
        n = normal_map(m.xyz, m.valid)
        ok = m.valid & np.all(np.isfinite(n), axis=2)
        pts.append(m.xyz[ok]), nrm.append(n[ok]), ab.append(frame.truth_ab[cam][ok])
    pts, nrm, ab = (np.concatenate(a).astype(np.float64) for a in (pts, nrm, ab))
    sel = voxel_subsample(pts, count, seed=seed)
    return pts[sel], nrm[sel], ab[sel]
