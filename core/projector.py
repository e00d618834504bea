"""The projector as a pencil of fringe planes, and depth from one camera and the projector.

With vertical fringes every change-over lies on a plane through the projector's vertical axis
(section 3 of the paper).  Once the axis is known, the angle of a point about it says which projector
column lit it; a pinhole projector makes the fringe order a 1-D projective function of that angle,
so the matched change-overs pin down the whole pencil (METHOD.md: "the fringe planes also pin down
the projector's horizontal geometry").  Then a pixel that only one camera sees still has a depth: its
fringe order (counted along its row from a matched change-over, or carried along its fringe curve)
plus its phase give a plane, and its camera ray meets that plane (section 4, per camera).

Orders ``q`` count half-periods: integer on the change-overs, even on rising ones, growing with
the image column.
All geometry here is in the caller's frame (the reconstruction uses the rectified left frame).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .dense import HalfPeriodPhase
from .fringes import Crossings


@dataclass(frozen=True, eq=False)
class ProjectorModel:
    """The fringe planes of a projector with vertical fringes, one frame, mm.

    direction, point : the projector's vertical axis.  e1, e2 : unit vectors orthogonal to it; a
        point's angle about the axis is ``atan2((X - point) . e2, (X - point) . e1)`` (e1 points to
        the subject, so the angles are small).
    coeffs : (4,) the fringe order of an angle, ``q = (c0 cos + c1 sin) / (c2 cos + c3 sin)``.
    order_rms : RMS of the matched change-overs' orders about their integers (half-periods).
    n_fringes : distinct fringe planes the fit rests on.
    separation : how far off its planes (half-periods, median) a stereo pair slipped by one fringe
        period lands (:func:`slip_separation`); NaN until measured.  A projector near the line through
        the two cameras, or a pencil fitted on a flat scene, cannot tell such a slip (small values):
        then it must not be used to match.
    """

    direction: np.ndarray
    point: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    coeffs: np.ndarray
    order_rms: float
    n_fringes: int
    separation: float = float("nan")

    def angles(self, points: np.ndarray) -> np.ndarray:
        """(N,) angle about the axis of (N, 3) points, rad (NaN rows give NaN)."""
        v = np.asarray(points, np.float64) - self.point
        return np.arctan2(v @ self.e2, v @ self.e1)

    def order(self, points: np.ndarray) -> np.ndarray:
        """(N,) fractional fringe order of (N, 3) points (half-periods)."""
        return _order_of_angle(self.angles(points), self.coeffs)


def _order_of_angle(theta, c):
    co, si = np.cos(theta), np.sin(theta)
    return (c[0] * co + c[1] * si) / (c[2] * co + c[3] * si)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _plane_normal(q, c, d, e1, e2):
    # q (c2 cos + c3 sin) = c0 cos + c1 sin  ->  cos (q c2 - c0) + sin (q c3 - c1) = 0
    a, b = q * c[2] - c[0], q * c[3] - c[1]
    t = np.arctan2(-a, b)  # one of the two solutions; the small one is wanted
    if t > 0.5 * np.pi:
        t -= np.pi
    elif t < -0.5 * np.pi:
        t += np.pi
    r = np.cos(t) * e1 + np.sin(t) * e2
    n = np.empty(3)
    n[0] = d[1] * r[2] - d[2] * r[1]
    n[1] = d[2] * r[0] - d[0] * r[2]
    n[2] = d[0] * r[1] - d[1] * r[0]
    return n / np.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)


def _evenly(idx: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` of ``idx``, evenly spread over it."""
    return idx if idx.size <= n else idx[np.linspace(0, idx.size - 1, n).astype(np.int64)]


def _fit_map(theta: np.ndarray, q: np.ndarray, w: np.ndarray) -> np.ndarray:
    # q (c2 cos + c3 sin) - c0 cos - c1 sin = 0 in the least-squares sense, |c| = 1
    co, si = np.cos(theta), np.sin(theta)
    A = np.stack([-co, -si, q * co, q * si], axis=1) * np.sqrt(w)[:, None]
    return np.linalg.svd(A, full_matrices=False)[2][-1]


def _local_units(g: np.ndarray, reach: int = 3) -> np.ndarray:
    """Gaps ``g`` (in median fringe steps) in units of the local step: the median of the single-step gaps
    (0.7-1.4) within ``reach`` gaps (the spacing drifts across the field)."""
    one = (g >= 0.7) & (g <= 1.4)
    out = g.astype(np.float64).copy()
    for i in range(g.size):
        sl = slice(max(0, i - reach), i + reach + 1)
        near = g[sl][one[sl]]
        if near.size:
            out[i] = g[i] / np.median(near)
    return out


def _between_planes(c: np.ndarray, count: np.ndarray, tol: float = 0.2) -> np.ndarray:
    """(M,) bool: the clusters to keep, of angles ``c`` (in fringe steps, ascending) holding ``count`` points.

    Planes are whole half-periods apart.  A patch of pairs slipped by whole periods lands between two
    (its fringes at another depth): a cluster a fraction of a step from both neighbours, whose two gaps
    add up to a whole step.  The smallest such (or a cluster at an end a fraction from its neighbour) is
    dropped, until none is left."""
    keep = np.ones(c.size, bool)
    while keep.sum() > 2:
        idx = np.flatnonzero(keep)
        g = _local_units(np.diff(c[idx]))
        frac = (np.abs(g - np.rint(g)) > tol) | (g < 0.5)
        cand = [0] if frac[0] else []
        if frac[-1]:
            cand.append(idx.size - 1)
        s = g[:-1] + g[1:]
        both = frac[:-1] & frac[1:] & (np.abs(s - np.rint(s)) <= tol) & (s >= 0.5)
        cand.extend((np.flatnonzero(both) + 1).tolist())
        if not cand:
            break
        keep[idx[min(cand, key=lambda t: count[idx[t]])]] = False
    return keep


def fit_projector_model(direction: np.ndarray, point: np.ndarray, points: np.ndarray, crossings: Crossings,
                        min_cluster: int = 8, max_refine_points: int = 3000,
                        max_order_rms: float = 0.06, min_inliers: float = 0.9) -> ProjectorModel | None:
    """The pencil of fringe planes from the axis and the triangulated change-overs.

    direction, point : the projector axis (same frame as ``points``).
    points : (N, 3) one 3-D point per crossing of ``crossings`` (NaN where unmatched).
    A fringe plane is a cluster of angles about the axis (its points lie within a fraction of a
    milliradian, the fringes several apart); clusters are ranked by their spacing and polarity, and
    the projective map from angle to order fitted to them; then the axis and the map are refined
    together on (up to ``max_refine_points``) points.  None when fewer than 5 planes cluster, or when
    the points' orders scatter about their integers by more than ``max_order_rms`` half-periods RMS
    or fewer than ``min_inliers`` of them lie within 0.3 of one.
    """
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    P = np.asarray(point, np.float64)
    pts = np.asarray(points, np.float64)
    if pts.shape != (len(crossings), 3):
        raise ValueError(f"points must be ({len(crossings)}, 3), one per crossing, got {pts.shape}")
    fin = np.isfinite(pts).all(axis=1)
    if fin.sum() < 5 * min_cluster:
        return None
    c = pts[fin].mean(axis=0) - P
    e1 = c - (c @ d) * d
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    v = pts - P
    with np.errstate(invalid="ignore"):
        theta = np.arctan2(v @ e2, v @ e1)
    # the fringe spacing and its direction along the rows, from row neighbours of opposite polarity
    rows = crossings.rows
    nb = fin[:-1] & fin[1:] & (rows[:-1] == rows[1:]) & (crossings.polarity[:-1] != crossings.polarity[1:])
    dth = np.diff(theta)[nb]
    if dth.size < 20:
        return None
    step = float(np.median(np.abs(dth)))
    grows = 1.0 if np.median(dth) > 0 else -1.0  # the angle grows with the column (orders always do)
    if not step > 0:
        return None
    # clusters of angle: one per fringe plane
    idx = np.flatnonzero(fin)
    order = idx[np.argsort(theta[idx], kind="stable")]
    th = theta[order]
    cut = np.flatnonzero(np.diff(th) > 0.35 * step) + 1
    bounds = np.r_[0, cut, th.size]
    pol = crossings.polarity[order].astype(np.float64)
    start = bounds[:-1]
    n_in = np.diff(bounds).astype(np.float64)
    pol_sum = np.add.reduceat(pol, start)
    mean = np.add.reduceat(th, start) / n_in
    # a fringe plane: enough points, all of one polarity (else two fringes or strays)
    good = (n_in >= min_cluster) & (np.abs(pol_sum) >= 0.8 * n_in)
    if good.sum() < 5:
        return None
    centre, count, parity = mean[good], n_in[good], np.where(pol_sum[good] > 0, 0, 1)
    # a patch of slipped pairs makes clusters between the planes: they would throw the ranks off
    keep = _between_planes(centre / step, count)
    centre, count, parity = centre[keep], count[keep], parity[keep]
    # ranks: successive clusters are a whole number of half-periods apart, of the right parity
    q = np.zeros(len(centre))
    q[0] = parity[0]
    for k in range(1, len(centre)):
        gap = (centre[k] - centre[k - 1]) / step
        n = max(1, int(round(gap)))
        if (n + parity[k] - parity[k - 1]) % 2:
            n = n + 1 if gap > n else max(1, n - 1)
            if (n + parity[k] - parity[k - 1]) % 2:
                n += 1
        q[k] = q[k - 1] + grows * n
    # the map, then ranks again from it (the spacing changes across the field), then the map again
    coeffs = _fit_map(centre, q, count)
    for _ in range(2):
        pred = _order_of_angle(centre, coeffs)
        ref = int(np.argmax(count))
        rel = np.rint(pred - pred[ref])
        q_new = q[ref] + rel
        bad = (np.abs((q_new - parity) % 2) > 0.5)  # parity contradicts the polarity: a spurious cluster
        keep = ~bad & (np.abs(pred - pred[ref] - rel) < 0.3)
        if keep.sum() < 5:
            return None
        centre, count, parity, q = centre[keep], count[keep], parity[keep], q_new[keep]
        coeffs = _fit_map(centre, q, count)
    # the pencil on the points themselves: axis and map refined together, every point on its plane
    pred = _order_of_angle(theta[fin], coeffs)
    q_int = np.rint(pred)
    near = np.abs(pred - q_int) < 0.25
    sel = np.flatnonzero(near)
    sel = _evenly(sel, max_refine_points)
    d, P, e1, e2, coeffs = _refine(d, P, coeffs, e1, pts[fin][sel], q_int[sel])
    v = pts[fin] - P
    pred = _order_of_angle(np.arctan2(v @ e2, v @ e1), coeffs)
    res = pred - np.rint(pred)
    ok = np.abs(res) < 0.3
    rms = float(np.sqrt(np.mean(res[ok] ** 2))) if ok.any() else 1.0
    # a pencil that does not hold the matched change-overs on their planes is not the projector (an
    # axis from curves that are nearly straight lines, a scene of two surfaces): none rather than wrong
    if rms > max_order_rms or ok.mean() < min_inliers:
        return None
    return ProjectorModel(direction=d, point=P, e1=e1, e2=e2, coeffs=coeffs, order_rms=rms,
                          n_fringes=int(len(centre)))


def refit_projector_model(model: ProjectorModel, points: np.ndarray, max_refine_points: int = 3000,
                          max_order_rms: float = 0.06, min_points: int = 200) -> ProjectorModel:
    """The pencil refined on a new frame's triangulated change-overs (each on the integer order the
    pencil gives it): it follows the subject's depths and any drift of the rig.  The old pencil comes
    back when there are fewer than ``min_points`` points near a plane or the refit holds them worse
    than ``max_order_rms``."""
    pts = np.asarray(points, np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)] if pts.ndim == 2 and pts.shape[1:] == (3,) else np.zeros((0, 3))
    if len(pts) < min_points:
        return model
    pred = model.order(pts)
    q_int = np.rint(pred)
    near = np.flatnonzero(np.abs(pred - q_int) < 0.25)
    if near.size < min_points:
        return model
    sel = _evenly(near, max_refine_points)
    d, P, e1, e2, coeffs = _refine(model.direction, model.point, model.coeffs, model.e1, pts[sel], q_int[sel])
    v = pts[near] - P
    res = _order_of_angle(np.arctan2(v @ e2, v @ e1), coeffs) - q_int[near]
    rms = float(np.sqrt(np.mean(res ** 2)))
    if not rms <= max_order_rms:
        return model
    return ProjectorModel(direction=d, point=P, e1=e1, e2=e2, coeffs=coeffs, order_rms=rms,
                          n_fringes=int(np.count_nonzero(np.bincount((q_int[near] - q_int[near].min()).astype(np.int64)))))


def _pencil(params, d0, u, w, P0, c1_ref):
    d = d0 + params[0] * u + params[1] * w
    d /= np.linalg.norm(d)
    P = P0 + params[2] * u + params[3] * w
    e1 = c1_ref - (c1_ref @ d) * d
    e1 /= np.linalg.norm(e1)
    return d, P, e1, np.cross(d, e1), np.array([params[4], params[5], 1.0, params[6]])


def _refine(d0, P0, coeffs, e1_0, pts, q, iterations=8):
    """Gauss-Newton on (axis direction 2, axis point 2, map 3): each point's order about its integer.
    The axis from the plane fits alone is off by a milliradian on a flat subject (its fringe planes
    span a narrow fan); fitted jointly, the planes beyond the matched region come out right too."""
    u = np.cross(d0, e1_0)
    w = np.cross(d0, u)
    c = coeffs / coeffs[2]  # the map's denominator is about c2 (e1 points at the subject)
    params = np.array([0.0, 0.0, 0.0, 0.0, c[0], c[1], c[3]])
    scale = np.array([1e-4, 1e-4, 0.05, 0.05, 1e-3 * max(1.0, abs(c[0])), 1e-3 * max(1.0, abs(c[1])), 1e-4])

    def residual(p):
        d, P, e1, e2, cc = _pencil(p, d0, u, w, P0, e1_0)
        v = pts - P
        return _order_of_angle(np.arctan2(v @ e2, v @ e1), cc) - q

    r = residual(params)
    cost = float(r @ r)
    for _ in range(iterations):
        J = np.empty((r.size, params.size))
        for k in range(params.size):
            dp = np.zeros(params.size)
            dp[k] = scale[k]
            J[:, k] = (residual(params + dp) - r) / scale[k]
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        trial = params + step
        r_new = residual(trial)
        c_new = float(r_new @ r_new)
        if not np.isfinite(c_new) or c_new >= cost:
            break
        params, r, done = trial, r_new, cost - c_new < 1e-9 * cost
        cost = c_new
        if done:
            break
    return _pencil(params, d0, u, w, P0, e1_0)


@dataclass(frozen=True)
class ViewGeometry:
    """A rectified camera of the stereo pair, in the rectified left frame (mm, px).

    camera_x_mm : its centre is (camera_x_mm, 0, 0) (0 for the left camera, the baseline for the right).
    baseline_mm, focal_px : of the rectified pair.  cx, cy : its principal point.
    cx_offset : ``cx_left - cx_right`` (a disparity ``x_left - x_right`` is ``f B / z + cx_offset``).
    """

    camera_x_mm: float
    baseline_mm: float
    focal_px: float
    cx: float
    cy: float
    cx_offset: float

    def args(self) -> tuple[float, ...]:
        return (float(self.camera_x_mm), float(self.baseline_mm), float(self.focal_px), float(self.cx),
                float(self.cy), float(self.cx_offset))


def _normal_table(model: ProjectorModel, q_lo: int, q_hi: int) -> np.ndarray:
    """(q_hi - q_lo + 1, 3) unit normals of the integer orders q_lo..q_hi (a few hundred)."""
    return np.array([_plane_normal(float(k), model.coeffs, model.direction, model.e1, model.e2)
                     for k in range(q_lo, q_hi + 1)])


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _plane_disparity(n0, n1, n2, x, y, P, cam_x, B, f, cx, cy, off):
    # the camera ray (cam_x, 0, 0) + z ((x - cx) / f, (y - cy) / f, 1) meets n . X = n . P at depth z
    den = n0 * (x - cx) / f + n1 * (y - cy) / f + n2
    if abs(den) < 1e-12:
        return np.nan
    z = (n0 * (P[0] - cam_x) + n1 * P[1] + n2 * P[2]) / den
    if not z > 0:
        return np.nan
    return f * B / z + off


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _order_disparity(q, x, y, normals, q_lo, P, cam_x, B, f, cx, cy, off):
    k = int(q) - q_lo
    if k < 0 or k >= normals.shape[0]:
        return np.nan
    return _plane_disparity(normals[k, 0], normals[k, 1], normals[k, 2], x, y, P, cam_x, B, f, cx, cy, off)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _next_ok(x, pol, a, b, prev_gap, gap_factor, med, ratio, mod, y, dip):
    # crossings a -> b (neighbours on a row) close one half-period: opposite polarity, a gap like the
    # row's and like the step before (a fringe compressed on a steep side skips crossings, and a gap
    # of three half-periods there is still shorter than the row's median)
    g = abs(x[b] - x[a])
    if pol[a] == pol[b] or g < 1.0 or g > gap_factor * med:
        return False
    if prev_gap > 0 and (g > ratio * prev_gap or g * ratio < prev_gap):
        return False
    # no dip of the modulation between them: an edge in the projector's view (a shadow, a jump in
    # depth) blurs the fringes there, and fringes hidden behind it would make the count wrong
    lo, hi = np.inf, 0.0
    w = mod.shape[1]
    for p in range(max(0, int(np.floor(min(x[a], x[b])))), min(w, int(np.ceil(max(x[a], x[b]))) + 1)):
        m = mod[y, p]
        lo = min(lo, m)
        hi = max(hi, m)
    return not lo < dip * hi


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _count_pass(q, out, x, pol, a0, n, step, y, med, gap_factor, ratio, max_steps, mod, dip, max_bend, curve_q,
                normals, q_lo, P, cam_x, B, f, cx, cy, off):
    # one direction along a row (step +1: rising columns, -1: falling).  A crossing of unknown order
    # takes the next order when it closes a half-period with the last one and the depth it implies
    # continues the last two crossings' slope (a wrong count bends it by a fringe or more)
    k = 0 if step > 0 else n - 1
    chain = 0  # crossings in the current run (known or counted), up to the last one
    steps = 0
    kp = -1
    kpp = -1
    for _ in range(n):
        a = a0 + k
        if np.isfinite(q[a]):
            if chain > 0 and kp >= 0 and abs(k - kp) == 1:
                chain += 1
            else:
                chain = 1
            steps = 0
            out[k] = q[a]
            kpp, kp = kp, k
        elif chain >= 2 and steps < max_steps and abs(k - kp) == 1:
            ap, app = a0 + kp, a0 + kpp
            prev_gap = abs(x[ap] - x[app])
            ok = _next_ok(x, pol, ap, a, prev_gap, gap_factor, med, ratio, mod, y, dip)
            qn = out[kp] + step
            # the matched members of its fringe curve name another order: the count ran across a jump
            if ok and np.isfinite(curve_q[a]) and curve_q[a] != qn:
                ok = False
            if ok:
                dn = _order_disparity(qn, x[a], y, normals, q_lo, P, cam_x, B, f, cx, cy, off)
                dp = _order_disparity(out[kp], x[ap], y, normals, q_lo, P, cam_x, B, f, cx, cy, off)
                dpp = _order_disparity(out[kpp], x[app], y, normals, q_lo, P, cam_x, B, f, cx, cy, off)
                pred = dp + (dp - dpp) * (x[a] - x[ap]) / (x[ap] - x[app])
                ok = abs(dn - pred) <= max_bend * abs(x[a] - x[ap])  # NaN fails
            if ok:
                out[k] = qn
                steps += 1
                chain += 1
                kpp, kp = kp, k
            else:
                chain = 0
        else:
            chain = 0
        k += step


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _propagate_kernel(q, x, pol, rs, gap_factor, ratio, max_steps, mod, dip, max_bend, curve_q, normals, q_lo, P,
                      cam_x, B, f, cx, cy, off):
    # both directions must agree where both count
    h = rs.size - 1
    for y in range(h):
        a0, a1 = rs[y], rs[y + 1]
        n = a1 - a0
        if n < 3:
            continue
        gaps = np.empty(n - 1)
        for a in range(a0, a1 - 1):
            gaps[a - a0] = x[a + 1] - x[a]
        med = np.median(gaps)
        fwd = np.full(n, np.nan)
        bwd = np.full(n, np.nan)
        _count_pass(q, fwd, x, pol, a0, n, 1, y, med, gap_factor, ratio, max_steps, mod, dip, max_bend, curve_q,
                    normals, q_lo, P, cam_x, B, f, cx, cy, off)
        _count_pass(q, bwd, x, pol, a0, n, -1, y, med, gap_factor, ratio, max_steps, mod, dip, max_bend, curve_q,
                    normals, q_lo, P, cam_x, B, f, cx, cy, off)
        for k in range(n):
            a = a0 + k
            if np.isfinite(q[a]):
                continue
            fv, bv = fwd[k], bwd[k]
            if np.isfinite(fv) and np.isfinite(bv):
                q[a] = fv if fv == bv else np.nan
            elif np.isfinite(fv):
                q[a] = fv
            elif np.isfinite(bv):
                q[a] = bv
    return q


def crossing_orders(model: ProjectorModel, points: np.ndarray, crossings: Crossings, modulation: np.ndarray,
                    view: ViewGeometry, labels: np.ndarray | None = None, max_gap_factor: float = 2.5,
                    max_residual: float = 0.1, max_gap_ratio: float = 1.6, max_steps: int = 16,
                    min_dip: float = 0.5, max_bend: float = 0.5) -> np.ndarray:
    """The fringe order of every change-over of one view, NaN where it cannot be told.

    points : (N, 3) triangulated change-overs (NaN where unmatched), the model's frame.
    modulation : (H, W) the view's fringe modulation (rectified grid of the crossings).
    view : the view's rectified camera (the depth a count implies is checked).
    A matched change-over takes the integer nearest its order when it is within ``max_residual``, of
    its polarity's parity, and a row neighbour's order is one off it (else it may be a wrong match,
    and is known no better than an unmatched one).
    The others count half-periods along their row from two known ones (at most ``max_steps``; each gap
    within ``max_gap_ratio`` of the one before; the modulation between them nowhere under ``min_dip``
    of its highest there; the disparity's slope along the row changing by at most ``max_bend`` px per
    px), then take the order their fringe curve (``labels``, optional) agrees on, then count again.
    A count that runs across a jump in depth (onto a surface only this camera sees) is caught two ways:
    it stops at a crossing whose curve's matched members agree on another order, and a curve gives none
    of its members an order when one of them would lie below its row's known order before it or above
    the one after (along a rectified row the orders only grow).
    """
    pts = np.asarray(points, np.float64)
    if pts.shape != (len(crossings), 3):
        raise ValueError(f"points must be ({len(crossings)}, 3), one per crossing, got {pts.shape}")
    with np.errstate(invalid="ignore"):
        pred = model.order(pts)
        qi = np.rint(pred)
        parity = np.where(crossings.polarity > 0, 0, 1)
        ok = (np.abs(pred - qi) <= max_residual) & (np.abs(qi - parity) % 2 == 0)
    q = np.where(ok, qi, np.nan)
    # and one of its row neighbours agrees (a stray match rarely lands on an order by chance twice)
    same_row = crossings.rows
    nb = np.zeros(len(q), bool)
    with np.errstate(invalid="ignore"):
        step = (q[1:] - q[:-1] == 1) & (same_row[1:] == same_row[:-1])
    nb[1:] |= step
    nb[:-1] |= step
    q[~nb] = np.nan
    fin = q[np.isfinite(q)]
    if fin.size == 0:
        return q
    q_lo = int(fin.min()) - max_steps - 1
    normals = _normal_table(model, q_lo, int(fin.max()) + max_steps + 1)
    lab = None
    if labels is not None and len(labels) == len(q):
        lab = np.asarray(labels, np.int64)
        if lab.size and (lab.min() < 0 or lab.max() >= 4 * lab.size + 64):
            lab = np.unique(lab, return_inverse=True)[1].reshape(-1)
    n_lab = int(lab.max()) + 1 if lab is not None and lab.size else 0
    # the order each crossing's curve names where its matched members agree (NaN elsewhere)
    curve_q = _curve_seed_orders(q, lab, n_lab) if lab is not None else np.full(len(q), np.nan)
    args = (np.asarray(crossings.x, np.float64), np.asarray(crossings.polarity, np.int8),
            np.asarray(crossings.row_start, np.int64), float(max_gap_factor), float(max_gap_ratio),
            int(max_steps), np.ascontiguousarray(modulation, np.float32), float(min_dip), float(max_bend), curve_q,
            normals, q_lo, np.asarray(model.point, np.float64), *view.args())
    q = _propagate_kernel(q, *args)
    if lab is not None:
        if _curve_orders_kernel(q, lab, n_lab, np.asarray(crossings.row_start, np.int64)):
            q = _propagate_kernel(q, *args)
    return q


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _curve_order_range(q, lab, n_lab):
    # per curve, the lowest and highest order of its known members (inf, -inf where none)
    lo = np.full(n_lab, np.inf)
    hi = np.full(n_lab, -np.inf)
    for i in range(q.size):
        if np.isfinite(q[i]):
            lo[lab[i]] = min(lo[lab[i]], q[i])
            hi[lab[i]] = max(hi[lab[i]], q[i])
    return lo, hi


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _curve_seed_orders(q, lab, n_lab):
    # per crossing, the order its curve's known members agree on, NaN where none or they differ
    lo, hi = _curve_order_range(q, lab, n_lab)
    out = np.full(q.size, np.nan)
    for i in range(q.size):
        if lo[lab[i]] == hi[lab[i]]:
            out[i] = lo[lab[i]]
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _curve_orders_kernel(q, lab, n_lab, rs):
    # a curve gives its order to its unknown members where all its known members agree, and none of
    # them would break the order of its row (a known order above it before it, or below it after it):
    # such a curve, or a count it rests on, ran across a jump in depth.  An equal order is let be (a
    # fringe's change-over found twice)
    lo, hi = _curve_order_range(q, lab, n_lab)
    veto = np.zeros(n_lab, np.bool_)
    for y in range(rs.size - 1):
        prev = np.nan
        for i in range(rs[y], rs[y + 1]):
            if np.isfinite(q[i]):
                prev = q[i]
            elif lo[lab[i]] == hi[lab[i]] and lo[lab[i]] < prev:
                veto[lab[i]] = True
        nxt = np.nan
        for i in range(rs[y + 1] - 1, rs[y] - 1, -1):
            if np.isfinite(q[i]):
                nxt = q[i]
            elif lo[lab[i]] == hi[lab[i]] and lo[lab[i]] > nxt:
                veto[lab[i]] = True
    filled = False
    for i in range(q.size):
        c = lab[i]
        if not np.isfinite(q[i]) and np.isfinite(lo[c]) and lo[c] == hi[c] and not veto[c]:
            q[i] = lo[c]
            filled = True
    return filled


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _bends_less(qa, xa, xb, xc, y, max_bend, normals, q_lo, P, cam_x, B, f, cx, cy, off):
    # crossings at xa, xb (known orders qa, qa + s) and xc (order qa + 2 s, assumed; s the sign of max_bend):
    # the disparity at xc continues the slope of xa -> xb within |max_bend| px per px (a wrong order bends it
    # by a fringe or more)
    s = 1.0 if max_bend > 0 else -1.0
    if xb == xa:
        return False
    da = _order_disparity(qa, xa, y, normals, q_lo, P, cam_x, B, f, cx, cy, off)
    db = _order_disparity(qa + s, xb, y, normals, q_lo, P, cam_x, B, f, cx, cy, off)
    dc = _order_disparity(qa + 2 * s, xc, y, normals, q_lo, P, cam_x, B, f, cx, cy, off)
    pred = db + (db - da) * (xc - xb) / (xb - xa)
    return abs(dc - pred) <= abs(max_bend) * abs(xc - xb)  # NaN fails


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _disparity_kernel(psi, seg, side, q_cross, mod, min_mod, q_lo, normals, P, cam_x, B, f, cx, cy, off, z_lo, z_hi,
                      xc, pol, rs, one_end_ratio, one_end_bend, out):
    h, w = psi.shape
    nq = normals.shape[0]
    n = q_cross.size
    one_end = one_end_ratio > 0 and xc.size == n
    d_lo = f * B / z_hi + off
    d_hi = f * B / z_lo + off
    for y in range(h):
        for x in range(w):
            a = seg[y, x]
            # closed half-periods only: an open flank's phase (a quarter fringe guessed from the arcsin
            # alone) errs by tenths of a millimetre against the projector's short baseline
            if a < 0 or mod[y, x] < min_mod or side[y, x] != 0:
                continue
            p = psi[y, x]
            if not np.isfinite(p) or a + 1 >= n:
                continue
            q0, q1 = q_cross[a], q_cross[a + 1]
            if np.isfinite(q0) and q1 == q0 + 1.0:
                pass
            elif one_end and np.isfinite(q0) and not np.isfinite(q1):
                # one known end (the count stopped at the other, in the hair most often for noise): the
                # half-period before it is closed between known orders, this one is as wide (a wider one
                # hides a crossing, a narrower one ends on a stray), of the other polarity, and the depth
                # at its far end continues their slope
                if a - 1 < rs[y] or q_cross[a - 1] != q0 - 1.0 or pol[a + 1] == pol[a]:
                    continue
                r = (xc[a + 1] - xc[a]) / (xc[a] - xc[a - 1])
                if not (r <= one_end_ratio and r * one_end_ratio >= 1.0):
                    continue
                if not _bends_less(q0 - 1.0, xc[a - 1], xc[a], xc[a + 1], float(y), one_end_bend,
                                   normals, q_lo, P, cam_x, B, f, cx, cy, off):
                    continue
            elif one_end and not np.isfinite(q0) and np.isfinite(q1):
                # the same, mirrored: its known end closes it, and the half-period after that is closed
                if a + 2 >= rs[y + 1] or q_cross[a + 2] != q1 + 1.0 or pol[a + 1] == pol[a]:
                    continue
                r = (xc[a + 1] - xc[a]) / (xc[a + 2] - xc[a + 1])
                if not (r <= one_end_ratio and r * one_end_ratio >= 1.0):
                    continue
                if not _bends_less(q1 + 1.0, xc[a + 2], xc[a + 1], xc[a], float(y), -one_end_bend,
                                   normals, q_lo, P, cam_x, B, f, cx, cy, off):
                    continue
                q0 = q1 - 1.0
            else:
                # it must end on the next order (else it spans an edge or a dark gap)
                continue
            k = int(q0) - q_lo
            if k < 0 or k + 1 >= nq:
                continue
            # the plane between two fringe planes: their normals blended (the angle between them is
            # milliradians, so this is the plane at that fraction of the angle to 1e-8 rad)
            t = p / np.pi
            d = _plane_disparity(normals[k, 0] + t * (normals[k + 1, 0] - normals[k, 0]),
                                 normals[k, 1] + t * (normals[k + 1, 1] - normals[k, 1]),
                                 normals[k, 2] + t * (normals[k + 1, 2] - normals[k, 2]),
                                 float(x), float(y), P, cam_x, B, f, cx, cy, off)
            if d_lo < d < d_hi:
                out[y, x] = d
        # the outermost pixel of a run (its phase mixes in what lies beyond) is left out
        prev = False
        for x in range(w):
            cur = np.isfinite(out[y, x])
            if cur and (not prev or x + 1 >= w or not np.isfinite(out[y, x + 1])):
                out[y, x] = np.nan
            prev = cur
    return out


def projector_disparity(model: ProjectorModel, phase: HalfPeriodPhase, orders: np.ndarray, modulation: np.ndarray,
                        min_modulation: float, view: ViewGeometry, depth_range_mm: tuple[float, float],
                        crossings: Crossings | None = None, one_end_ratio: float = 1.3,
                        one_end_bend: float = 0.15) -> np.ndarray:
    """Depth from one rectified camera and the projector, as the stereo disparity it stands for.

    model : the projector in the rectified left frame.  phase : the view's half-period phase, on its
    rectified grid.  orders : (N,) its crossings' orders (:func:`crossing_orders`).  modulation : (H, W)
    the view's fringe modulation; pixels under ``min_modulation`` are not triangulated.
    view : the view's rectified camera.
    crossings : the view's change-overs (those ``orders`` belong to).  Given, a half-period with one
    known end (its other crossing has no order) is triangulated too when the half-period beside its
    known end is closed between known orders, the two widths are within ``one_end_ratio`` of each
    other, its crossings alternate in polarity, and the depth at its far end continues their slope
    within ``one_end_bend`` px per px.  Without them (or ``one_end_ratio=0``) both ends must be known.
    Returns (H, W) float64 ``x_left - x_right`` px, NaN where the pixel has no such half-period, or a
    depth outside ``depth_range_mm``.
    """
    psi = phase.psi
    side = phase.side if phase.side is not None else np.zeros(psi.shape, np.int8)
    q = np.asarray(orders, np.float64)
    out = np.full(psi.shape, np.nan)
    mod = np.ascontiguousarray(modulation, np.float32)
    if mod.shape != psi.shape:
        raise ValueError(f"modulation is {mod.shape}, the phase {psi.shape}")
    fin = q[np.isfinite(q)]
    if fin.size == 0:
        return out
    if crossings is not None:
        if len(crossings) != q.size or crossings.row_start.size != psi.shape[0] + 1:
            raise ValueError(f"crossings must be the {q.size} change-overs of the phase's {psi.shape[0]} rows, "
                             f"got {len(crossings)} on {crossings.row_start.size - 1}")
        # contiguous, as the empty stand-ins below: one compiled kernel for both
        xc = np.ascontiguousarray(crossings.x, np.float64)
        pol = np.ascontiguousarray(crossings.polarity, np.int8)
        rs = np.ascontiguousarray(crossings.row_start, np.int64)
    else:
        xc, pol, rs = np.zeros(0), np.zeros(0, np.int8), np.zeros(psi.shape[0] + 1, np.int64)
    q_lo = int(fin.min()) - 1  # a half-period closed by a known order opens on the one below
    normals = _normal_table(model, q_lo, int(fin.max()) + 1)
    near, far = depth_range_mm
    out = _disparity_kernel(psi, phase.segment, side, q, mod, float(min_modulation), q_lo, normals,
                            np.asarray(model.point, np.float64), *view.args(), float(near), float(far),
                            xc, pol, rs, float(one_end_ratio), float(one_end_bend), out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _unoccluded_kernel(d_a, only, d_b, sign, tol, ok):
    h, w = d_a.shape
    front = np.empty(w)
    for y in range(h):
        # what view b's points would hide in view a: the nearest disparity landing on each column
        front[:] = -np.inf
        for xb in range(w):
            db = d_b[y, xb]
            if np.isfinite(db):
                xa = xb - sign * db
                for c in (int(np.floor(xa)), int(np.floor(xa)) + 1):
                    if 0 <= c < w and db > front[c]:
                        front[c] = db
        for x in range(w):
            ok[y, x] = False
            da = d_a[y, x]
            if not only[y, x] or not np.isfinite(da):
                continue
            # a surface that b sees in front of this point along this camera's ray hides it from
            # this camera: the point cannot be what it saw
            if front[x] > da + tol:
                continue
            xb = int(np.rint(x + sign * da))
            if xb < 0 or xb >= w:
                ok[y, x] = True
                continue
            db = d_b[y, xb]
            # b sees nothing there (it may not decode it), the same surface, or a nearer one hiding
            # it; a farther one there means this point would stand in its way
            ok[y, x] = not np.isfinite(db) or db > da - tol
    return ok


def unoccluded(disp_a: np.ndarray, single: np.ndarray, disp_b: np.ndarray, sign: float, tol_px: float) -> np.ndarray:
    """Which single-view pixels of view a the other view b does not contradict.

    disp_a, disp_b : (H, W) ``x_left - x_right`` on each view's grid, NaN where none.  single : (H, W)
    bool, the pixels of a that only the projector triangulated.  sign : -1 from left to right
    (``x_right = x_left - d``), +1 from right to left.  A pixel stays when no point of b lies in front
    of it on its own camera ray (b's points projected into a, nearer by ``tol_px``), and b has at its
    partner column no disparity, the same one within ``tol_px``, or a larger one (a nearer surface
    occludes it from b).
    """
    da = np.ascontiguousarray(disp_a, np.float64)
    db = np.ascontiguousarray(disp_b, np.float64)
    if da.shape != db.shape or np.shape(single) != da.shape:
        raise ValueError(f"disp_a, single and disp_b must share one (H, W) shape, got {da.shape}, "
                         f"{np.shape(single)}, {db.shape}")
    return _unoccluded_kernel(da, np.ascontiguousarray(single, np.bool_), db, float(sign), float(tol_px),
                              np.empty(da.shape, np.bool_))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _right_only_kernel(valid_r, disp_r, valid_l, out):
    h, w = valid_r.shape
    n = 0
    for y in range(h):
        for x in range(w):
            if not valid_r[y, x]:
                continue
            xl = x + disp_r[y, x]
            x0 = int(np.floor(xl))
            seen = False
            for k in (x0, x0 + 1):
                if 0 <= k < w and valid_l[y, k]:
                    seen = True
            if not seen:
                out[n] = y * w + x
                n += 1
    return out[:n]


def right_only_pixels(valid_right: np.ndarray, disp_right: np.ndarray, valid_left: np.ndarray) -> np.ndarray:
    """Flat indices of the right map's valid pixels whose left partner column has no point (seen by
    the right camera only): the left grid's cloud misses them.  (H, W) inputs, disparity in px."""
    vr = np.ascontiguousarray(valid_right, np.bool_)
    if np.shape(disp_right) != vr.shape or np.shape(valid_left) != vr.shape:
        raise ValueError("valid_right, disp_right and valid_left must share one (H, W) shape")
    return _right_only_kernel(vr, np.ascontiguousarray(disp_right, np.float64),
                              np.ascontiguousarray(valid_left, np.bool_), np.empty(vr.size, np.int64))


def off_pencil_matches(model: ProjectorModel, points_rect: np.ndarray, match: np.ndarray, left: Crossings,
                       min_off: float = 0.2, rows: int = 4) -> np.ndarray:
    """(N_left,) bool: the matched change-overs in patches of pairs that sit off the projector's fringe planes.

    A right pair lies on the plane of its fringe's order (within ``model.order_rms``); a pair slipped by
    whole fringe periods triangulates elsewhere on its ray, and (on a pencil that can tell slips, see
    :func:`slip_separation`) lands between planes.  One pair can land off by noise: a change-over is
    flagged where it and most of the matched ones about it (``rows`` rows up and down, a half-period
    along the row) land more than ``min_off`` half-periods (and 4 ``order_rms``) off.
    points_rect : (N_left, 3) the matches' points in the rectified left frame, NaN where unmatched.
    """
    matched = np.asarray(match) >= 0
    out = np.zeros(len(left), bool)
    ok = np.flatnonzero(matched)
    if ok.size == 0:
        return out
    # the order of the angle about the axis from its cosine and sine, whose common norm cancels
    v = points_rect[ok] - model.point
    a, b = v @ model.e1, v @ model.e2
    c = model.coeffs
    with np.errstate(invalid="ignore", divide="ignore"):
        q = (c[0] * a + c[1] * b) / (c[2] * a + c[3] * b)
    far_ok = np.abs(q - np.rint(q)) > max(min_off, 4.0 * model.order_rms)
    if not far_ok.any():
        return out
    far = np.zeros(len(left), bool)
    far[ok[far_ok]] = True
    gap = np.diff(left.x[::7])  # a sample of the row gaps: the half-period
    gap = gap[(np.diff(left.rows[::7]) == 0) & (gap > 0)] / 7.0
    half = float(np.median(gap)) if gap.size else 4.0
    _off_votes(left.x, left.row_start, left.rows, matched, far, np.flatnonzero(far), half, rows, out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _off_votes(x, rs, rows_of, matched, far, cand, reach, rows, out):
    # out[i] for the far change-overs i: most of the matched ones within ``rows`` rows and ``reach`` px
    # along the row (rows sorted by x) are far too
    nrows = rs.size - 1
    for t in range(cand.size):
        i = cand[t]
        y = rows_of[i]
        n_m = 0
        n_f = 0
        for r in range(max(0, y - rows), min(nrows, y + rows + 1)):
            a, b = rs[r], rs[r + 1]
            lo = np.searchsorted(x[a:b], x[i] - reach)
            for k in range(a + lo, b):
                if x[k] > x[i] + reach:
                    break
                if matched[k]:
                    n_m += 1
                    if far[k]:
                        n_f += 1
        out[i] = 2 * n_f > n_m


def slip_separation(model: ProjectorModel, left: Crossings, right: Crossings, match: np.ndarray,
                    left_view: ViewGeometry, samples: int = 4000) -> float:
    """Median distance, in half-periods, from the nearest fringe plane of the points that matched
    pairs would give if their right partner slipped one fringe period (two crossings) either way.
    Right pairs lie within a few hundredths of a plane; a pencil that lets slipped pairs land as
    close cannot check the matching."""
    ok = np.flatnonzero(np.asarray(match) >= 0)
    if ok.size == 0:
        return float("nan")
    ok = _evenly(ok, samples)
    rows_l = left.rows
    rows_r = right.rows
    g = left_view
    res = []
    for shift in (-2, 2):
        j = match[ok] + shift
        keep = (j >= 0) & (j < len(right))
        a, j = ok[keep], j[keep]
        keep = rows_r[j] == rows_l[a]
        a, j = a[keep], j[keep]
        d = left.x[a] - right.x[j] - g.cx_offset
        with np.errstate(divide="ignore", invalid="ignore"):
            z = g.focal_px * g.baseline_mm / d
            pts = np.stack([(left.x[a] - g.cx) / g.focal_px * z, (rows_l[a] - g.cy) / g.focal_px * z, z], axis=1)
            q = model.order(pts)
        res.append(np.abs(q - np.rint(q))[(z > 0) & np.isfinite(q)])
    r = np.concatenate(res)
    return float(np.median(r)) if r.size else float("nan")


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _linked(xl, pl, start, stop, a, max_dx):
    # the crossing of a's polarity nearest it among xl[start:stop] (sorted, from the first one
    # within max_dx on), or -1
    best, bd = -1, max_dx
    for b in range(start, stop):
        dx = xl[b] - xl[a]
        if dx > max_dx:
            break
        if abs(dx) < bd and pl[b] == pl[a]:
            best, bd = b, abs(dx)
    return best


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _trinocular_kernel(xl, pl, rsl, xr, pr, rsr, d_lo, d_hi, P, e1, e2, c, f, B, cxl, cy, off, tol, reach,
                       min_support, miss_cost, vertical_cost, y0, y1, match):
    # rows y0..y1-1 are decided; their neighbour rows are scored too (the vertical check needs them),
    # so two calls on halves of the image can run side by side
    h = rsl.size - 1
    ya, yb = max(0, y0 - 1), min(h, y1 + 1)
    base = rsl[ya]
    nl = rsl[yb] - base
    K = 8
    # candidates: right crossings of the same polarity in the disparity range whose triangulated point
    # lies on a fringe plane of the right parity (at most K per left crossing)
    cj = np.full((nl, K), -1, np.int64)
    cq = np.zeros((nl, K), np.int64)
    cr = np.zeros((nl, K))
    cc = np.full((nl, K), np.inf)
    cn = np.zeros(nl, np.int64)
    for y in range(ya, yb):
        b0, b1 = rsr[y], rsr[y + 1]
        ry = (y - cy) / f
        lo = b0
        for a in range(rsl[y], rsl[y + 1]):
            while lo < b1 and xl[a] - xr[lo] > d_hi:
                lo += 1
            for b in range(lo, b1):
                d = xl[a] - xr[b]
                if d < d_lo:
                    break
                if pr[b] != pl[a]:
                    continue
                z = f * B / (d - off)
                v0 = (xl[a] - cxl) / f * z - P[0]
                v1 = ry * z - P[1]
                v2 = z - P[2]
                s1 = v0 * e1[0] + v1 * e1[1] + v2 * e1[2]
                s2 = v0 * e2[0] + v1 * e2[1] + v2 * e2[2]
                q = (c[0] * s1 + c[1] * s2) / (c[2] * s1 + c[3] * s2)
                qi = np.rint(q)
                r = abs(q - qi)
                if r > tol or (int(qi) % 2 == 0) != (pl[a] > 0):
                    continue
                i = a - base
                k = cn[i]
                if k == K:
                    # full: the candidate furthest off its plane makes room (a pencil fitted on a flat
                    # scene holds many wrong pairs loosely, the right one tightly)
                    k = 0
                    for t in range(1, K):
                        if cr[i, t] > cr[i, k]:
                            k = t
                    if cr[i, k] <= r:
                        continue
                else:
                    cn[i] = k + 1
                cj[i, k] = b
                cq[i, k] = int(qi)
                cr[i, k] = r
    # along the row: neighbour i + m should have a candidate of order q + m (one fringe per crossing
    # along a surface).  A labelling shifted by whole periods can agree too (its points may land near
    # other fringe planes): its larger residuals tell it, so the cost is the run's mean residual plus
    # a penalty for each neighbour that does not agree
    q_sel = np.full(nl, -(1 << 40), np.int64)
    for y in range(ya, yb):
        a0, a1 = rsl[y] - base, rsl[y + 1] - base
        for a in range(a0, a1):
            best = np.inf
            for k in range(cn[a]):
                q = cq[a, k]
                s = 0
                rs = cr[a, k]
                for m in range(max(a0, a - reach), min(a1, a + reach + 1)):
                    if m == a:
                        continue
                    for t in range(cn[m]):
                        if cq[m, t] == q + (m - a):
                            s += 1
                            rs += cr[m, t]
                            break
                if s < min_support:
                    continue
                cc[a, k] = rs / (s + 1) + miss_cost * (2 * reach - s)
                if cc[a, k] < best:
                    best = cc[a, k]
                    q_sel[a] = q
    # across rows: the same fringe in the rows above and below keeps its order; a shifted labelling
    # of one row disagrees with both
    for y in range(y0, y1):
        a0, a1 = rsl[y], rsl[y + 1]
        best_k = np.full(a1 - a0, -1, np.int64)
        best_c = np.full(a1 - a0, np.inf)
        pu = rsl[y - 1] if y > ya else 0
        pd = rsl[y + 1] if y + 1 < yb else 0
        for a in range(a0, a1):
            # the same fringe in the rows above and below: pointers that only move right
            up, dn = -1, -1
            if y > ya:
                while pu < rsl[y] and xl[pu] < xl[a] - 1.5:
                    pu += 1
                up = _linked(xl, pl, pu, rsl[y], a, 1.5)
            if y + 1 < yb:
                while pd < rsl[y + 2] and xl[pd] < xl[a] - 1.5:
                    pd += 1
                dn = _linked(xl, pl, pd, rsl[y + 2], a, 1.5)
            i = a - base
            for k in range(cn[i]):
                cost = cc[i, k]
                if not np.isfinite(cost):
                    continue
                for nb in (up, dn):
                    if nb >= 0 and q_sel[nb - base] > -(1 << 40):
                        cost += -vertical_cost if q_sel[nb - base] == cq[i, k] else vertical_cost
                if cost < best_c[a - a0]:
                    best_c[a - a0] = cost
                    best_k[a - a0] = k
        # one left crossing per right crossing: the cheaper keeps it
        for i in range(a1 - a0):
            if best_k[i] < 0:
                continue
            j = cj[a0 + i - base, best_k[i]]
            for m in range(i + 1, a1 - a0):
                if best_k[m] >= 0 and cj[a0 + m - base, best_k[m]] == j:
                    if best_c[m] < best_c[i]:
                        best_k[i] = -1
                        break
                    best_k[m] = -1
            if best_k[i] >= 0:
                match[a0 + i] = j
    return match


def match_with_projector(model: ProjectorModel, left: Crossings, right: Crossings, left_view: ViewGeometry,
                         disparity_range_px: tuple[float, float], max_residual: float = 0.08, reach: int = 3,
                         min_support: int = 2, miss_cost: float = 0.01, vertical_cost: float = 0.03,
                         rows: tuple[int, int] | None = None) -> np.ndarray:
    """Stereo matches of the change-overs, checked against the projector (three views): a left and a
    right change-over are partners when their triangulated point lies on a fringe plane of their
    polarity's parity, and their row neighbours' partners continue the count of orders.

    model : the rig's projector pencil (rectified left frame), e.g. from an earlier frame.
    left_view : the left rectified camera (the pair's focal length, baseline and principal points).
    disparity_range_px : (min, max) ``x_left - x_right``.  max_residual : half-periods off an integer
    order a pair may lie.  reach, min_support : a pair needs ``min_support`` of the ``reach``
    crossings each side to agree with its order; the rows above and below vote too.
    rows : (first, stop) rows to match (default all; two halves can run on two threads).
    Returns (N_left,) int64 partner index in ``right`` or -1 (-1 too outside ``rows``).
    """
    d_lo, d_hi = disparity_range_px
    match = np.full(len(left), -1, np.int64)
    if len(left) == 0 or len(right) == 0:
        return match
    h = left.row_start.size - 1
    y0, y1 = rows if rows is not None else (0, h)
    g = left_view
    return _trinocular_kernel(np.asarray(left.x, np.float64), np.asarray(left.polarity, np.int8),
                              np.asarray(left.row_start, np.int64), np.asarray(right.x, np.float64),
                              np.asarray(right.polarity, np.int8), np.asarray(right.row_start, np.int64),
                              float(d_lo), float(d_hi), np.asarray(model.point, np.float64), model.e1, model.e2,
                              model.coeffs, float(g.focal_px), float(g.baseline_mm), float(g.cx), float(g.cy),
                              float(g.cx_offset), float(max_residual), int(reach), int(min_support), float(miss_cost),
                              float(vertical_cost), int(max(0, y0)), int(min(h, y1)), match)
