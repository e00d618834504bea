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


@numba.njit(cache=True)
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


def estimate_axis(points: np.ndarray, labels: np.ndarray, min_points: int = 30,
                  max_plane_rms_mm: float = 0.5, min_extent_mm: float = 20.0) -> ProjectorAxis | None:
    """Fit a plane to every fringe curve and intersect them all in one line.

    points : (N, 3) sparse points, mm (NaN rows ignored).  labels : (N,) curve label of each point.
    A curve is used when it has ``min_points`` points spanning ``min_extent_mm`` and its plane fits
    within ``max_plane_rms_mm``.  Returns None when fewer than 3 planes qualify.
    """
    pts = np.asarray(points, np.float64)
    ok = np.all(np.isfinite(pts), axis=1)
    pts, lab = pts[ok], np.asarray(labels)[ok]
    if pts.shape[0] < min_points * 3:
        return None
    order = np.argsort(lab, kind="stable")
    lab, pts = lab[order], pts[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    ends = np.r_[starts[1:], lab.size]
    normals, offsets, rmss, weights = [], [], [], []
    for s, e in zip(starts, ends):
        if e - s < min_points:
            continue
        p = pts[s:e]
        if np.ptp(p, axis=0).max() < min_extent_mm:
            continue
        n, off, rms = fit_plane(p)
        # one robust pass: drop points far off the plane (a stray match), refit
        r = np.abs(p @ n - off)
        keep = r < max(3.0 * rms, 0.05)
        if keep.sum() >= min_points and not keep.all():
            n, off, rms = fit_plane(p[keep])
        if rms > max_plane_rms_mm:
            continue
        normals.append(n)
        offsets.append(off)
        rmss.append(rms)
        weights.append(np.sqrt(e - s))
    if len(normals) < 3:
        return None
    N = np.array(normals)
    off = np.array(offsets)
    wts = np.array(weights)
    for _ in range(2):
        # direction: orthogonal to every plane normal; point: least squares of n_i . X = off_i
        _, _, vt = np.linalg.svd(N * wts[:, None], full_matrices=False)
        d = vt[-1]
        A = np.vstack([N * wts[:, None], d[None, :] * wts.sum()])
        b = np.r_[off * wts, 0.0]
        X, *_ = np.linalg.lstsq(A, b, rcond=None)
        res = N @ X - off
        # planes whose normal is not orthogonal to the common direction are stray fits
        ang = np.abs(N @ d)
        keep = (ang < max(3.0 * np.median(ang), 1e-3)) & (np.abs(res) < max(3.0 * np.median(np.abs(res)), 0.05))
        if keep.sum() < 3 or keep.all():
            break
        N, off, wts = N[keep], off[keep], wts[keep]
        rmss = [r for r, k in zip(rmss, keep) if k]
    if d[1] < 0:
        d = -d
    point = X - (X @ d) * d
    res = N @ point - off
    return ProjectorAxis(direction=d, point=point, plane_normals=N, plane_offsets=off,
                         plane_rms_mm=np.array(rmss), axis_rms_mm=float(np.sqrt(np.mean(res ** 2))))
