"""The projector's vertical axis from the sparse cloud (paper, section 3).

Vertical fringes make every change-over a plane through the projector's centre, and all those
planes share one line: the projector's vertical axis.  The sparse points are linked across rows
into fringe curves, a plane is fitted to each curve, and the line common to all planes is found by
least squares.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np


@dataclass(frozen=True, eq=False)
class ProjectorAxis:
    """Estimated projector axis, world (left camera) frame.

    direction : (3,) float64 unit vector (sign: pointing to +y, down in the images).
    point : (3,) float64 mm, the point of the axis closest to the left camera centre.
    plane_normals : (P, 3) float64 unit normals of the fringe planes used; plane_offsets : (P,) mm
        (plane: ``n . X = offset``).  plane_rms_mm : (P,) RMS distance of each curve to its plane.
    axis_rms_mm : RMS distance, over the planes, from the axis to each plane (0 when all meet it).
    """

    direction: np.ndarray
    point: np.ndarray
    plane_normals: np.ndarray
    plane_offsets: np.ndarray
    plane_rms_mm: np.ndarray
    axis_rms_mm: float

    @property
    def n_planes(self) -> int:
        return int(self.plane_normals.shape[0])

    def angle_to(self, direction: np.ndarray) -> float:
        """Angle in radians between this axis and a direction (sign ignored)."""
        d = np.asarray(direction, np.float64)
        c = abs(float(self.direction @ d)) / float(np.linalg.norm(d))
        return float(np.arccos(min(1.0, c)))

    def source_point(self, normal: np.ndarray, offset: float) -> np.ndarray:
        """Where a plane ``normal . X = offset`` (e.g. an epipolar plane) meets the axis, (3,) mm."""
        n = np.asarray(normal, np.float64)
        den = float(n @ self.direction)
        if abs(den) < 1e-12:
            raise ValueError("the plane is parallel to the projector axis")
        t = (offset - float(n @ self.point)) / den
        return self.point + t * self.direction


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _link_kernel(x, pol, rs, max_dx, label):
    # union-find over "same fringe in the next row": nearest crossing of the same polarity
    n = x.size
    parent = np.arange(n)
    h = rs.size - 1
    for y in range(h - 1):
        b0, b1 = rs[y + 1], rs[y + 2]
        j = b0
        for a in range(rs[y], rs[y + 1]):
            while j < b1 and x[j] < x[a] - max_dx:
                j += 1
            best = -1
            bd = max_dx
            for k in range(j, b1):
                if x[k] > x[a] + max_dx:
                    break
                if pol[k] == pol[a] and abs(x[k] - x[a]) < bd:
                    bd = abs(x[k] - x[a])
                    best = k
            if best >= 0:
                ra = a
                while parent[ra] != ra:
                    ra = parent[ra]
                rb = best
                while parent[rb] != rb:
                    rb = parent[rb]
                if ra != rb:
                    parent[rb] = ra
    for i in range(n):
        r = i
        while parent[r] != r:
            r = parent[r]
        label[i] = r
    return label


def link_fringe_curves(x: np.ndarray, polarity: np.ndarray, row_start: np.ndarray,
                       max_dx_px: float = 1.5) -> np.ndarray:
    """Label each crossing with the fringe curve it belongs to (crossings linked row to row).

    x, polarity, row_start : CSR crossings (see :class:`fringescan.core.fringes.Crossings`).
    Returns (N,) int64 labels (equal labels: same curve).
    """
    label = np.empty(x.size, np.int64)
    return _link_kernel(np.asarray(x, np.float64), np.asarray(polarity, np.int8),
                        np.asarray(row_start, np.int64), float(max_dx_px), label)


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane of (N, 3) points: (unit normal, offset, RMS distance)."""
    c = points.mean(axis=0)
    _, sv, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[-1]
    return n, float(n @ c), float(sv[-1] / np.sqrt(len(points)))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _curve_moments(pts, ids, n_ids, keep):
    # per curve: count, mean, extent and centred scatter of its kept, finite points (two passes);
    # points with a negative id belong to no curve
    cnt = np.zeros(n_ids, np.int64)
    c = np.zeros((n_ids, 3))
    lo = np.full((n_ids, 3), np.inf)
    hi = np.full((n_ids, 3), -np.inf)
    for i in range(pts.shape[0]):
        j = ids[i]
        if j < 0 or not keep[i] or not (np.isfinite(pts[i, 0]) and np.isfinite(pts[i, 1]) and np.isfinite(pts[i, 2])):
            continue
        cnt[j] += 1
        for k in range(3):
            v = pts[i, k]
            c[j, k] += v
            lo[j, k] = min(lo[j, k], v)
            hi[j, k] = max(hi[j, k], v)
    for j in range(n_ids):
        for k in range(3):
            c[j, k] /= max(cnt[j], 1)
    S = np.zeros((n_ids, 3, 3))
    for i in range(pts.shape[0]):
        j = ids[i]
        if j < 0 or not keep[i] or not (np.isfinite(pts[i, 0]) and np.isfinite(pts[i, 1]) and np.isfinite(pts[i, 2])):
            continue
        q0, q1, q2 = pts[i, 0] - c[j, 0], pts[i, 1] - c[j, 1], pts[i, 2] - c[j, 2]
        S[j, 0, 0] += q0 * q0
        S[j, 0, 1] += q0 * q1
        S[j, 0, 2] += q0 * q2
        S[j, 1, 1] += q1 * q1
        S[j, 1, 2] += q1 * q2
        S[j, 2, 2] += q2 * q2
    for j in range(n_ids):
        S[j, 1, 0] = S[j, 0, 1]
        S[j, 2, 0] = S[j, 0, 2]
        S[j, 2, 1] = S[j, 1, 2]
    return cnt, c, hi - lo, S


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _finite_counts(pts, ids, n_ids):
    cnt = np.zeros(n_ids, np.int64)
    for i in range(pts.shape[0]):
        if np.isfinite(pts[i, 0]) and np.isfinite(pts[i, 1]) and np.isfinite(pts[i, 2]):
            cnt[ids[i]] += 1
    return cnt


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _near_plane(pts, ids, nrm, ofs, thr):
    # points within thr[curve] of their curve's plane (NaN points and points of no curve: False)
    keep = np.zeros(pts.shape[0], np.bool_)
    for i in range(pts.shape[0]):
        j = ids[i]
        if j >= 0:
            r = abs(pts[i, 0] * nrm[j, 0] + pts[i, 1] * nrm[j, 1] + pts[i, 2] * nrm[j, 2] - ofs[j])
            keep[i] = r < thr[j]
    return keep


def _planes(cnt: np.ndarray, c: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares planes from curve moments (what :func:`fit_plane` gives): normals, offsets, RMS."""
    # the scatter matrix's least eigenvector is the SVD's last right singular vector, its eigenvalue
    # the squared singular value
    ev, vec = np.linalg.eigh(S)
    n = vec[:, :, 0]
    return n, np.einsum("ij,ij->i", n, c), np.sqrt(np.maximum(ev[:, 0], 0.0) / np.maximum(cnt, 1))


def _compact_ids(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Labels as ids 0..n-1 in increasing label order (labels are often indices already)."""
    lab = np.asarray(labels)
    if lab.size and np.issubdtype(lab.dtype, np.integer):
        lo, hi = int(lab.min()), int(lab.max())
        if hi - lo < 4 * lab.size + 64:  # a dense range: use it as it is (empty ids are skipped)
            return (lab - lo).astype(np.int64), hi - lo + 1
    uniq, inv = np.unique(lab, return_inverse=True)
    return inv.reshape(-1).astype(np.int64), int(uniq.size)


def flat_scene(points: np.ndarray, min_relief: float = 0.02, max_points: int = 20000) -> bool:
    """Whether the points lie on one plane: 90% of them within ``min_relief`` times the scene's
    extent (RMS, its second largest direction) of a plane fitted robustly (a few stray matches
    tens of mm off do not make a wall curved).  points : (N, 3), NaN rows ignored."""
    pts = np.asarray(points)
    pts = pts[:: max(1, len(pts) // max_points)].astype(np.float64)  # a subsample is plenty
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 10:
        return False
    keep = np.ones(len(pts), bool)
    for _ in range(4):  # refit on the points near the last plane
        q = pts[keep]
        c = q.mean(axis=0)
        ev, vec = np.linalg.eigh((q - c).T @ (q - c) / len(q))
        dist = np.abs((pts - c) @ vec[:, 0])
        keep = dist <= 3.0 * np.median(dist[keep]) + 1e-9
        if keep.sum() < 10:
            return False
    return bool(np.percentile(dist, 90) < min_relief * np.sqrt(max(ev[1], 0.0)))


def estimate_axis(points: np.ndarray, labels: np.ndarray, min_points: int = 30,
                  max_plane_rms_mm: float = 0.5, min_extent_mm: float = 20.0,
                  min_relief: float = 0.02) -> ProjectorAxis | None:
    """Fit a plane to every fringe curve and intersect them all in one line.

    points : (N, 3) sparse points, mm (NaN rows ignored).  labels : (N,) curve label of each point.
    A curve is used when it has ``min_points`` points spanning ``min_extent_mm`` and its plane fits
    within ``max_plane_rms_mm``.  Returns None when fewer than 3 planes qualify, or when the scene is
    flat (:func:`flat_scene` with ``min_relief``), which does not fix the axis.
    """
    pts = np.ascontiguousarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or np.shape(labels) != (pts.shape[0],):
        raise ValueError(f"points must be (N, 3) and labels (N,), got {pts.shape} and {np.shape(labels)}")
    ids, n_ids = _compact_ids(labels)
    n_finite = _finite_counts(pts, ids, n_ids)
    if n_finite.sum() < min_points * 3:
        return None
    if flat_scene(pts, min_relief):
        # every fringe curve on a flat scene is a line on it, and a fan of planes holds each line:
        # their intersection is the noise's
        return None
    # only the curves with enough points get moments (there are hundreds among tens of thousands)
    big = n_finite >= min_points
    if big.sum() < 3:
        return None
    ids = np.where(big, np.cumsum(big) - 1, -1)[ids]
    n_ids = int(big.sum())
    cnt, c, extent, S = _curve_moments(pts, ids, n_ids, np.ones(len(pts), np.bool_))
    # curves in increasing label order
    use = np.flatnonzero(extent.max(axis=1) >= min_extent_mm)
    if use.size < 3:
        return None
    n, off, rms = _planes(cnt[use], c[use], S[use])
    # one robust pass: drop points far off the plane (a stray match), refit
    nrm = np.zeros((n_ids, 3))
    nrm[use] = n
    ofs = np.zeros(n_ids)
    ofs[use] = off
    thr = np.full(n_ids, -1.0)
    thr[use] = np.maximum(3.0 * rms, 0.05)
    keep = _near_plane(pts, ids, nrm, ofs, thr)
    cnt2, c2, _, S2 = _curve_moments(pts, ids, n_ids, keep)
    refit = (cnt2[use] >= min_points) & (cnt2[use] < cnt[use])
    if refit.any():
        n2, off2, rms2 = _planes(cnt2[use], c2[use], S2[use])
        n, off, rms = (np.where(refit[:, None], n2, n), np.where(refit, off2, off), np.where(refit, rms2, rms))
    good = rms <= max_plane_rms_mm
    normals, offsets, rmss, weights = n[good], off[good], list(rms[good]), np.sqrt(cnt[use][good])
    if len(normals) < 3:
        return None
    N = np.array(normals)
    off = np.array(offsets)
    wts = np.array(weights)
    d = _common_direction(N, wts)
    # point: weighted least squares of n_i . X = off_i (and X . d = 0), the planes the direction fit
    # trusted weighing most
    r = N @ d
    s = 1.4826 * np.median(np.abs(r)) + 1e-12
    w = wts / (1.0 + (r / (2.0 * s)) ** 2)
    A = np.vstack([N * w[:, None], d[None, :] * w.sum()])
    b = np.r_[off * w, 0.0]
    X, *_ = np.linalg.lstsq(A, b, rcond=None)
    # the planes that agree with the common line (a stray fit neither points along it nor passes by it)
    res = N @ X - off
    keep = (np.abs(r) < 3.0 * s) & (np.abs(res) < max(3.0 * 1.4826 * np.median(np.abs(res)), 0.05))
    if keep.sum() >= 3:
        N, off = N[keep], off[keep]
        rmss = [q for q, k in zip(rmss, keep) if k]
    if d[1] < 0:
        d = -d
    point = X - (X @ d) * d
    res = N @ point - off
    return ProjectorAxis(direction=d, point=point, plane_normals=N, plane_offsets=off,
                         plane_rms_mm=np.array(rmss), axis_rms_mm=float(np.sqrt(np.mean(res ** 2))))


def _common_direction(normals: np.ndarray, weights: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Unit direction orthogonal to all plane normals, robustly: iteratively reweighted least squares
    with Cauchy weights on ``n_i . d``.  The fringe planes span a narrow fan (the subject covers a
    small angle of the projector), so the direction within the fan is ill-conditioned and a few stray
    planes (a curve linked across two fringes) would tilt a plain least-squares fit by several mrad."""
    w0 = np.asarray(weights, np.float64)
    _, _, vt = np.linalg.svd(normals * w0[:, None], full_matrices=False)
    d = vt[-1]
    for _ in range(iterations):
        r = normals @ d
        s = 1.4826 * np.median(np.abs(r)) + 1e-12
        w = w0 / (1.0 + (r / (2.0 * s)) ** 2)
        _, _, vt = np.linalg.svd(normals * np.sqrt(w)[:, None], full_matrices=False)
        new = vt[-1] * np.sign(vt[-1] @ d)
        if np.linalg.norm(new - d) < 1e-10:
            break
        d = new
    return d
