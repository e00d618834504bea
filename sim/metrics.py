"""Scoring a reconstruction against the simulator's truth: point-to-surface distances, completeness."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Score:
    """Distances of reconstructed points to the true surface, mm.

    n : points scored.  mean, rms, median, p99, max : of |distance|.  signed_mean : bias along the
    surface normal (analytic surfaces only, else NaN).  frac_over_2mm : fraction beyond 2 mm.
    """

    n: int
    mean: float
    rms: float
    median: float
    p99: float
    max: float
    frac_over_2mm: float
    signed_mean: float = float("nan")

    def line(self) -> str:
        return (f"n={self.n} mean={self.mean:.4f} rms={self.rms:.4f} median={self.median:.4f} "
                f"p99={self.p99:.3f} max={self.max:.2f} mm, >2mm {100 * self.frac_over_2mm:.3f}%")


def score_distances(d: np.ndarray, signed: bool = False) -> Score:
    """Summary of (N,) distances (signed or not), mm."""
    d = np.asarray(d, np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        nan = float("nan")
        return Score(0, nan, nan, nan, nan, nan, nan)
    a = np.abs(d)
    return Score(int(d.size), float(a.mean()), float(np.sqrt(np.mean(d * d))), float(np.median(a)),
                 float(np.percentile(a, 99)), float(a.max()), float(np.mean(a > 2.0)),
                 float(d.mean()) if signed else float("nan"))


def plane_distances(points: np.ndarray, normal: np.ndarray, offset_mm: float) -> np.ndarray:
    """Signed distances of (N, 3) points to the plane ``normal . X = offset``, mm."""
    n = np.asarray(normal, np.float64)
    nn = np.linalg.norm(n)
    return (np.asarray(points, np.float64) @ n - offset_mm) / nn


def sphere_distances(points: np.ndarray, centre: np.ndarray, radius_mm: float) -> np.ndarray:
    """Signed distances of (N, 3) points to a sphere (positive outside), mm."""
    return np.linalg.norm(np.asarray(points, np.float64) - np.asarray(centre, np.float64), axis=1) - radius_mm


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares sphere of (N, 3) points: (centre (3,), radius mm, RMS residual mm)."""
    P = np.asarray(points, np.float64)
    A = np.c_[2 * P, np.ones(len(P))]
    b = np.sum(P * P, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r = float(np.sqrt(sol[3] + c @ c))
    for _ in range(5):  # Gauss-Newton on the geometric distance (the algebraic fit is biased)
        v = P - c
        dist = np.linalg.norm(v, axis=1)
        res = dist - r
        J = np.c_[-v / dist[:, None], -np.ones(len(P))]
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c, r = c + step[:3], r + step[3]
    res = np.linalg.norm(P - c, axis=1) - r
    return c, float(r), float(np.sqrt(np.mean(res ** 2)))


def _point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact distances from points p to triangles (a, b, c), all (N, 3); Ericson's region tests."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v = vb / den
        w = vc / den
        q = a + ab * v[:, None] + ac * w[:, None]  # interior
        # edges
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    m = (d1 <= 0) & (d2 <= 0)
    q[m] = a[m]
    m2 = ~m & (d3 >= 0) & (d4 <= d3)
    q[m2] = b[m2]
    m3 = ~m & ~m2 & (d6 >= 0) & (d5 <= d6)
    q[m3] = c[m3]
    done = m | m2 | m3
    e = ~done & (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    q[e] = a[e] + ab[e] * t_ab[e, None]
    done |= e
    e = ~done & (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    q[e] = a[e] + ac[e] * t_ac[e, None]
    done |= e
    e = ~done & (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    q[e] = b[e] + (c[e] - b[e]) * t_bc[e, None]
    return np.linalg.norm(p - q, axis=1)


class MeshDistance:
    """Point-to-surface distance to a triangle mesh (exact to the nearest candidate triangles).

    The mesh surface is sampled densely (spacing ``spacing_mm``), each sample remembering its
    triangle; a query point's ``k`` nearest samples name the candidate triangles, whose exact
    distances are taken.  Exact whenever the true nearest triangle is among the candidates, which
    holds for points within a few sample spacings of the surface.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, spacing_mm: float = 0.5, k: int = 6):
        self.v = np.asarray(vertices, np.float64)
        self.f = np.asarray(faces, np.int64)
        if self.v.ndim != 2 or self.v.shape[1] != 3 or self.f.ndim != 2 or self.f.shape[1] != 3:
            raise ValueError(f"mesh must be vertices (V, 3) and faces (F, 3), got {self.v.shape} {self.f.shape}")
        a, b, c = self.v[self.f[:, 0]], self.v[self.f[:, 1]], self.v[self.f[:, 2]]
        longest = np.maximum.reduce([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                                     np.linalg.norm(a - c, axis=1)])
        per = np.clip(np.ceil(longest / spacing_mm).astype(np.int64), 1, 200)
        samples, owner = [], []
        for n in np.unique(per):
            idx = np.flatnonzero(per == n)
            # barycentric grid of n subdivisions
            i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
            keep = i + j <= n
            u, w = (i[keep] / n), (j[keep] / n)
            pa, pb, pc = a[idx], b[idx], c[idx]
            pts = (pa[:, None, :] * (1 - u - w)[None, :, None] + pb[:, None, :] * u[None, :, None]
                   + pc[:, None, :] * w[None, :, None])
            samples.append(pts.reshape(-1, 3))
            owner.append(np.repeat(idx, u.size))
        self.samples = np.concatenate(samples)
        self.owner = np.concatenate(owner)
        self.tree = cKDTree(self.samples)
        self.k = k

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(N,) unsigned distance of (N, 3) points to the mesh, mm."""
        p = np.asarray(points, np.float64)
        if len(p) == 0:
            return np.zeros(0)
        _, nn = self.tree.query(p, k=self.k)
        best = np.full(len(p), np.inf)
        for col in range(self.k):
            tri = self.f[self.owner[nn[:, col]]]
            d = _point_triangle_distance(p, self.v[tri[:, 0]], self.v[tri[:, 1]], self.v[tri[:, 2]])
            best = np.minimum(best, d)
        return best


def visible_lit_truth_points(truth, index: int, depth_tol_mm: float = 1.0, step: int = 2) -> np.ndarray:
    """Surface points (M, 3), left frame, that both cameras see and the projector lights.

    Taken from the left camera's truth grid (every ``step`` pixels): lit where the truth phase is
    defined, seen by the right camera where its truth depth agrees with the point's depth there.
    """
    pts = truth.points(index, "left")[::step, ::step].reshape(-1, 3)
    lit = np.isfinite(truth.phase(index, "left")[::step, ::step].reshape(-1))
    ok = np.all(np.isfinite(pts), axis=1) & lit
    pts = pts[ok]
    sim_rig = truth.sim_rig
    cam = sim_rig.camera("right")
    R, T = sim_rig.pose("right")
    Xr = pts @ R.T + T
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], T.astype(np.float64), cam.K, cam.dist)
    uv = uv.reshape(-1, 2)
    w, h = cam.size
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1) & (Xr[:, 2] > 0)
    depth_r = truth.depth(index, "right")
    zr = np.full(len(pts), np.nan)
    ui = np.clip(np.rint(uv[inside, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.rint(uv[inside, 1]).astype(int), 0, h - 1)
    zr[inside] = depth_r[vi, ui]
    seen = inside & (np.abs(zr - Xr[:, 2]) < depth_tol_mm)
    return pts[seen]


def completeness(cloud_points: np.ndarray, surface_points: np.ndarray, radius_mm: float = 1.0) -> float:
    """Fraction of ``surface_points`` with a reconstructed point within ``radius_mm``."""
    if len(surface_points) == 0:
        return float("nan")
    if len(cloud_points) == 0:
        return 0.0
    tree = cKDTree(np.asarray(cloud_points, np.float64))
    d, _ = tree.query(np.asarray(surface_points, np.float64), k=1, distance_upper_bound=radius_mm)
    return float(np.mean(np.isfinite(d)))


def score_against_truth(points: np.ndarray, truth, index: int) -> tuple[Score, dict]:
    """Score a cloud of frame ``index`` against its truth: analytic surface if the scene has one,
    else the truth mesh.  Returns (Score, extras) with extras holding e.g. the fitted sphere."""
    pts = np.asarray(points, np.float64)
    scene = truth.scene if hasattr(truth, "scene") else {}
    extras: dict = {}
    if "plane" in scene:
        d = plane_distances(pts, scene["plane"]["normal"], scene["plane"]["offset_mm"])
        return score_distances(d, signed=True), extras
    if "sphere" in scene:
        c, r = scene["sphere"]["centre"], scene["sphere"]["radius_mm"]
        d = sphere_distances(pts, c, r)
        if len(pts) > 10:
            _, fr, frms = fit_sphere(pts)
            extras.update(fitted_radius_mm=fr, radius_error_mm=fr - r, fit_rms_mm=frms)
        return score_distances(d, signed=True), extras
    v, f = truth.mesh(index)
    return score_distances(MeshDistance(v, f)(pts)), extras


def _project(points: np.ndarray, cam, R: np.ndarray, T: np.ndarray) -> np.ndarray:
    uv, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 1, 3), cv2.Rodrigues(R)[0],
                              np.asarray(T, np.float64), cam.K, cam.dist)
    return uv.reshape(-1, 2)


def modulation_at(points: np.ndarray, frame, sim_rig, camera: str) -> np.ndarray:
    """(M,) fringe modulation ``Ia = white - (pos + neg) / 2`` (grey levels, 8-bit scale) that ``camera``
    measured where it sees each of the (M, 3) surface points (left frame, mm); NaN outside its image."""
    from fringescan.core.fringes import gray

    tri = getattr(frame, camera)
    scale = 1.0 / 256.0 if np.asarray(tri.white).dtype == np.uint16 else 1.0
    mod = (gray(tri.white) - 0.5 * (gray(tri.pos) + gray(tri.neg))) * np.float32(scale)
    R, T = sim_rig.pose(camera)
    uv = _project(points, sim_rig.camera(camera), R, T)
    w, h = sim_rig.camera(camera).size
    ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    out = np.full(len(uv), np.nan)
    out[inside] = mod[vi[inside], ui[inside]]
    return out


def usable_truth_points(truth, index: int, frame, min_modulation_dn: float = 4.0, **kw) -> np.ndarray:
    """The surface of :func:`visible_lit_truth_points` where both cameras measured a fringe modulation of
    at least ``min_modulation_dn`` grey levels: what a two-fringe decoder can possibly reconstruct
    (dark hair lit at the read-noise level is left out).  A second denominator for completeness,
    reported beside the full one, never instead of it."""
    pts = visible_lit_truth_points(truth, index, **kw)
    sim_rig = truth.sim_rig
    keep = np.ones(len(pts), bool)
    for cam in ("left", "right"):
        with np.errstate(invalid="ignore"):
            keep &= modulation_at(pts, frame, sim_rig, cam) >= min_modulation_dn
    return pts[keep]


def seen_vertices(truth, index: int, depth_tol_mm: float = 1.0) -> np.ndarray:
    """(V,) bool: truth-mesh vertices of frame ``index`` that at least one camera sees and the
    projector lights in that frame (depth test against the camera's truth depth, lit where its truth
    phase is defined)."""
    v, _ = truth.mesh(index)
    sim_rig = truth.sim_rig
    seen = np.zeros(len(v), bool)
    for cam_name in ("left", "right"):
        cam = sim_rig.camera(cam_name)
        R, T = sim_rig.pose(cam_name)
        Xc = v @ R.T + T
        uv = _project(v, cam, R, T)
        w, h = cam.size
        ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & (Xc[:, 2] > 0)
        z = truth.depth(index, cam_name)
        ph = truth.phase(index, cam_name)
        ok = np.zeros(len(v), bool)
        zi = z[vi[inside], ui[inside]]
        ok[inside] = (np.abs(zi - Xc[inside, 2]) < depth_tol_mm) & np.isfinite(ph[vi[inside], ui[inside]])
        seen |= ok
    return seen


def window_seen_truth_points(truth, index: int, window: int, depth_tol_mm: float = 1.0) -> np.ndarray:
    """Surface points of frame ``index`` (its truth-mesh vertices, about 1 mm apart on the head) that
    at least one camera saw, lit, in any of the last ``window`` frames: what a space-time fusion over
    that window can complete (a region one view lost this frame was seen before).  The mesh's vertices
    are the true correspondences between frames."""
    v, _, win = _window_seen(truth, index, window, depth_tol_mm)
    return v[win]


def _window_seen(truth, index: int, window: int, depth_tol_mm: float):
    """(frame ``index``'s vertices, seen by a camera in that frame, seen in any frame of the window)."""
    v, _ = truth.mesh(index)
    now = seen_vertices(truth, index, depth_tol_mm)
    win = now.copy()
    for j in range(max(0, index - window + 1), index):
        vj, _ = truth.mesh(j)
        if vj.shape != v.shape:
            raise ValueError(f"truth meshes of frames {j} and {index} differ in vertex count: no correspondences")
        win |= seen_vertices(truth, j, depth_tol_mm)
    return v, now, win


def window_hidden_share(truth, index: int, window: int, depth_tol_mm: float = 1.0) -> float:
    """Share of the window's seen surface (see :func:`window_seen_truth_points`) that neither camera
    sees in frame ``index``: what only the earlier frames of the window can give."""
    _, now, win = _window_seen(truth, index, window, depth_tol_mm)
    return float(np.count_nonzero(win & ~now)) / max(int(np.count_nonzero(win)), 1)


def moved_by_true_motion(truth, points: np.ndarray, source: int, index: int) -> np.ndarray:
    """``points`` reconstructed in frame ``source``, moved into frame ``index`` by the true motion
    (each point by the displacement of its nearest truth-mesh vertex: the vertices correspond)."""
    vs, _ = truth.mesh(source)
    vi, _ = truth.mesh(index)
    if vs.shape != vi.shape:
        raise ValueError(f"truth meshes of frames {source} and {index} differ in vertex count: no correspondences")
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return p.reshape(0, 3)
    _, nearest = cKDTree(vs).query(p)
    return p + (vi[nearest] - vs[nearest])


def window_completeness_bound(truth, clouds: dict[int, np.ndarray], index: int, window: int,
                              radius_mm: float = 1.0, seen: np.ndarray | None = None) -> float:
    """Completeness of the window's seen surface that the window's spatial clouds reach when each
    is moved by the *true* motion: the most a space-time fusion of those clouds can cover.

    clouds : {frame: (N, 3) spatial cloud of that frame}, the frames ``index - window + 1 .. index``
    that exist among them.  seen : :func:`window_seen_truth_points` of this frame and window, if the
    caller has it.
    """
    frames = [j for j in range(max(0, index - window + 1), index + 1) if j in clouds]
    moved = [moved_by_true_motion(truth, clouds[j], j, index) for j in frames]
    pts = np.concatenate(moved) if moved else np.zeros((0, 3))
    return completeness(pts, window_seen_truth_points(truth, index, window) if seen is None else seen, radius_mm)
