"""Coherent Point Drift (Myronenko & Song 2010): rigid, then non-rigid, registration of 3D point sets.

The source set ``Y`` (M points) holds the centroids of a Gaussian mixture that moves coherently towards the
data set ``X`` (N points); EM alternates soft correspondences (E-step) and the motion (M-step).

Two approximations make it fit a live scanner's budget, both chosen so that the result is a smooth
displacement field defined everywhere in space (so it can be applied to every point of a 150k-point
cloud after fitting on a few thousand):

* E-step on a k-d tree: each data point only sees its ``k`` nearest moved centroids (the Gaussian of a
  farther centroid is negligible once sigma has shrunk to the scale of the motion).
* Low-rank kernel: the displacement is spanned by Gaussian kernels centred on ``L`` landmarks chosen by
  farthest-point sampling (a Nystrom restriction of CPD's ``G W``), so the M-step is an ``L x L`` solve.

Units are millimetres throughout (no normalisation of the point sets), so ``beta_mm`` is the width of the
motion field's kernel in mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class CPDOptions:
    """Parameters of :func:`register`.

    beta_mm : width of the Gaussian kernel of the displacement field (smoothness scale of the motion), mm.
    lam : coherence weight (CPD's lambda); larger is stiffer.
    outlier_weight : CPD's ``w`` in [0, 1), the share of data points explained by a uniform outlier term.
    rigid_iterations, nonrigid_iterations : EM iteration caps of the two stages.
    tol_mm : stop when no centroid moved more than this in one iteration, mm.
    neighbours : centroids per data point in the k-d tree E-step.
    landmarks : rank of the displacement field (number of kernel centres).
    max_motion_mm : cap on the initial sigma (the largest motion the registration is expected to absorb).
    min_sigma_mm : floor on sigma, so identical sets do not collapse the mixture.
    tangential_weight : with target normals, weight of the in-plane part of a residual relative to the
        part along the normal (point-to-plane M-step; 1 = CPD's isotropic M-step).
    workers : threads for k-d tree queries (-1: all cores).
    """

    beta_mm: float = 50.0
    lam: float = 1.0
    outlier_weight: float = 0.1
    rigid_iterations: int = 25
    nonrigid_iterations: int = 30
    tol_mm: float = 3e-3
    neighbours: int = 10
    landmarks: int = 60
    max_motion_mm: float = 8.0
    min_sigma_mm: float = 0.05
    tangential_weight: float = 0.05
    workers: int = -1

    def __post_init__(self) -> None:
        for name in ("beta_mm", "max_motion_mm", "min_sigma_mm", "tol_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CPDOptions.{name} must be > 0, got {getattr(self, name)}")
        if self.lam < 0:
            raise ValueError(f"CPDOptions.lam must be >= 0, got {self.lam}")
        if not 0 <= self.outlier_weight < 1:
            raise ValueError(f"CPDOptions.outlier_weight must be in [0, 1), got {self.outlier_weight}")
        for name in ("neighbours", "landmarks"):
            if getattr(self, name) < 1:
                raise ValueError(f"CPDOptions.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.tangential_weight <= 1:
            raise ValueError(f"CPDOptions.tangential_weight must be in (0, 1], got {self.tangential_weight}")
        if self.rigid_iterations < 0 or self.nonrigid_iterations < 0:
            raise ValueError("CPDOptions iteration counts must be >= 0")


@dataclass(frozen=True, eq=False)
class DisplacementField:
    """Smooth motion ``f(p) = q + G(q, centres) @ coeffs`` with ``q = R @ p + t``.

    R : (3, 3) float64 rotation; t : (3,) float64 mm; centres : (L, 3) float64 mm (in the rigidly moved
    frame); coeffs : (L, 3) float64 mm; beta_mm : kernel width.
    """

    R: np.ndarray
    t: np.ndarray
    centres: np.ndarray
    coeffs: np.ndarray
    beta_mm: float

    @staticmethod
    def identity() -> "DisplacementField":
        return DisplacementField(np.eye(3), np.zeros(3), np.zeros((0, 3)), np.zeros((0, 3)), 1.0)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Move ``points`` ((N, 3) float, mm); returns (N, 3) float32 mm."""
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {points.shape}")
        out = np.empty(points.shape, np.float32)
        return _field_kernel(np.ascontiguousarray(points, np.float32), self.R.astype(np.float32),
                             self.t.astype(np.float32), np.ascontiguousarray(self.centres, np.float32),
                             np.ascontiguousarray(self.coeffs, np.float32), np.float32(-0.5 / self.beta_mm**2), out)

    def on_grid(self, xyz: np.ndarray, valid: np.ndarray, stride: int = 4, tol_mm: float = 0.5) -> np.ndarray:
        """Move the points of an organised map ((H, W, 3) mm, ``valid`` (H, W) bool); (H, W, 3) float32,
        NaN where not valid.

        The kernel part of the motion is evaluated exactly only on every ``stride``-th pixel (each axis) and
        interpolated bilinearly in between, where the pixel lies within ``tol_mm`` of the bilinear blend
        of its cell's corner points (a smooth patch: the interpolation error is at most about
        ``tol_mm`` times the field's gradient, which is small on the kernel's scale); elsewhere (depth
        steps, borders, a corner without data) it is evaluated exactly.  The rigid part is always exact.
        """
        xyz = np.asarray(xyz)
        if xyz.ndim != 3 or xyz.shape[2] != 3 or valid.shape != xyz.shape[:2]:
            raise ValueError(f"xyz must be (H, W, 3) and valid (H, W), got {xyz.shape} and {valid.shape}")
        if int(stride) != stride or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride}")
        out = np.full(xyz.shape, np.nan, np.float32)
        ok = np.ascontiguousarray(valid & np.all(np.isfinite(xyz), axis=2))
        _field_grid_kernel(np.ascontiguousarray(xyz, np.float32), ok, int(stride), np.float32(tol_mm),
                           self.R.astype(np.float32), self.t.astype(np.float32),
                           np.ascontiguousarray(self.centres, np.float32), np.ascontiguousarray(self.coeffs, np.float32),
                           np.float32(-0.5 / self.beta_mm**2), out)
        return out


@numba.njit(cache=True, fastmath=True, nogil=True, inline="always")
def _rigid(R, t, x0, x1, x2):
    return (R[0, 0] * x0 + R[0, 1] * x1 + R[0, 2] * x2 + t[0], R[1, 0] * x0 + R[1, 1] * x1 + R[1, 2] * x2 + t[1],
            R[2, 0] * x0 + R[2, 1] * x1 + R[2, 2] * x2 + t[2])


@numba.njit(cache=True, fastmath=True, nogil=True, inline="always")
def _kernel_sum(c, k, inv, q0, q1, q2):
    a0 = np.float32(0.0)
    a1 = np.float32(0.0)
    a2 = np.float32(0.0)
    for m in range(c.shape[0]):
        d0 = q0 - c[m, 0]
        d1 = q1 - c[m, 1]
        d2 = q2 - c[m, 2]
        g = np.exp((d0 * d0 + d1 * d1 + d2 * d2) * inv)
        a0 += g * k[m, 0]
        a1 += g * k[m, 1]
        a2 += g * k[m, 2]
    return a0, a1, a2


@numba.njit(cache=True, parallel=True, fastmath=True, nogil=True)
def _field_kernel(p, R, t, c, k, inv, out):
    # q = R p + t, then q + sum_l exp(-|q - c_l|^2 / 2 beta^2) k_l, one pass per point (no (N, L) matrix)
    n = p.shape[0]
    for i in numba.prange(n):
        q0, q1, q2 = _rigid(R, t, p[i, 0], p[i, 1], p[i, 2])
        a0, a1, a2 = _kernel_sum(c, k, inv, q0, q1, q2)
        out[i, 0] = q0 + a0
        out[i, 1] = q1 + a1
        out[i, 2] = q2 + a2
    return out


@numba.njit(cache=True, parallel=True, fastmath=True, nogil=True)
def _field_grid_kernel(p, ok, s, tol, R, t, c, k, inv, out):
    H, W = ok.shape
    hn, wn = (H - 1) // s + 1, (W - 1) // s + 1
    # exact kernel part on the lattice of every s-th pixel
    node = np.zeros((hn, wn, 3), np.float32)
    for a in numba.prange(hn):
        for b in range(wn):
            i, j = a * s, b * s
            if ok[i, j]:
                q0, q1, q2 = _rigid(R, t, p[i, j, 0], p[i, j, 1], p[i, j, 2])
                g0, g1, g2 = _kernel_sum(c, k, inv, q0, q1, q2)
                node[a, b, 0] = g0
                node[a, b, 1] = g1
                node[a, b, 2] = g2
    tol2 = tol * tol
    for i in numba.prange(H):
        a = i // s
        fi = np.float32(i - a * s) / s
        a1 = min(a + 1, hn - 1)
        for j in range(W):
            if not ok[i, j]:
                continue
            b = j // s
            fj = np.float32(j - b * s) / s
            b1 = min(b + 1, wn - 1)
            q0, q1, q2 = _rigid(R, t, p[i, j, 0], p[i, j, 1], p[i, j, 2])
            # corners the blend needs (a weight-0 corner may be missing); beyond the last lattice line: exact
            need_a1 = fi > 0
            need_b1 = fj > 0
            blend = not ((need_a1 and a1 * s <= i) or (need_b1 and b1 * s <= j))
            if blend:
                blend = ok[a * s, b * s] and (not need_b1 or ok[a * s, b1 * s]) and (not need_a1 or ok[a1 * s, b * s]) \
                    and (not (need_a1 and need_b1) or ok[a1 * s, b1 * s])
            g0 = np.float32(0.0)
            g1 = np.float32(0.0)
            g2 = np.float32(0.0)
            if blend:
                w00 = (1 - fi) * (1 - fj)
                w01 = (1 - fi) * fj
                w10 = fi * (1 - fj)
                w11 = fi * fj
                e2 = np.float32(0.0)
                for d in range(3):
                    x = w00 * p[a * s, b * s, d]
                    if need_b1:
                        x += w01 * p[a * s, b1 * s, d]
                    if need_a1:
                        x += w10 * p[a1 * s, b * s, d]
                    if need_a1 and need_b1:
                        x += w11 * p[a1 * s, b1 * s, d]
                    e = x - p[i, j, d]
                    e2 += e * e
                blend = e2 <= tol2
            if blend:
                for d in range(3):
                    x = w00 * node[a, b, d]
                    if need_b1:
                        x += w01 * node[a, b1, d]
                    if need_a1:
                        x += w10 * node[a1, b, d]
                    if need_a1 and need_b1:
                        x += w11 * node[a1, b1, d]
                    if d == 0:
                        g0 = x
                    elif d == 1:
                        g1 = x
                    else:
                        g2 = x
            else:
                g0, g1, g2 = _kernel_sum(c, k, inv, q0, q1, q2)
            out[i, j, 0] = q0 + g0
            out[i, j, 1] = q1 + g1
            out[i, j, 2] = q2 + g2


@dataclass(frozen=True, eq=False)
class CPDResult:
    """Outcome of :func:`register`.

    field : the fitted motion, applicable to any point near the source.
    moved : (M, 3) float64, source points after the motion, mm.
    sigma_mm : final mixture standard deviation, mm.
    iterations : EM iterations run (both stages).
    inlier_fraction : share of moved source points whose nearest data point is within ``gate_mm``.
    median_residual_mm : median distance from a moved source point to its nearest data point, mm.
    """

    field: DisplacementField
    moved: np.ndarray
    sigma_mm: float
    iterations: int
    inlier_fraction: float
    median_residual_mm: float


def _check_points(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got shape {a.shape}")
    if len(a) < 4:
        raise ValueError(f"{name} needs at least 4 points, got {len(a)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} holds NaN or infinite values")
    return a


def farthest_point_sample(points: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """Indices of ``count`` points spread evenly over ``points`` ((N, 3)); greedy farthest-point order."""
    n = len(points)
    count = min(count, n)
    rng = np.random.default_rng(seed)
    idx = np.empty(count, np.int64)
    idx[0] = rng.integers(n)
    d2 = np.sum((points - points[idx[0]]) ** 2, axis=1)
    for k in range(1, count):
        idx[k] = int(np.argmax(d2))
        np.minimum(d2, np.sum((points - points[idx[k]]) ** 2, axis=1), out=d2)
    return idx


class _EStep:
    """Truncated E-step: posterior of each data point over its k nearest moved centroids.

    With target normals it also gathers, per centroid, the point-to-plane moments
    ``A_m = sum_n P_mn Q_n`` and ``b_m = sum_n P_mn Q_n x_n`` with ``Q_n = n n^T + mu I``.
    """

    def __init__(self, X: np.ndarray, M: int, options: CPDOptions, normals: np.ndarray | None):
        self.X = X
        self.N = len(X)
        self.M = M
        self.k = min(options.neighbours, M)
        self.w = options.outlier_weight
        self.workers = options.workers
        self.x2 = np.einsum("ij,ij->i", X, X)
        self.Q = None
        if normals is not None:
            mu = options.tangential_weight
            Q = normals[:, :, None] * normals[:, None, :] + mu * np.eye(3)[None]
            self.Q = Q.reshape(self.N, 9)
            self.Qx = np.einsum("nij,nj->ni", Q, X)

    def __call__(self, T: np.ndarray, sigma2: float):
        d, idx = cKDTree(T).query(self.X, k=self.k, workers=self.workers)
        if self.k == 1:
            d, idx = d[:, None], idx[:, None]
        g = np.exp(-(d * d) / (2.0 * sigma2))
        c = (2.0 * np.pi * sigma2) ** 1.5 * self.w / (1.0 - self.w) * self.M / self.N
        P = g / (g.sum(axis=1, keepdims=True) + c)                 # (N, k)
        flat = idx.ravel()
        Pf = P.ravel()
        M = self.M

        def gather(values):                                         # (N, C) -> (M, C): sum_n P_mn v_n
            return np.stack([np.bincount(flat, (P * values[:, j:j + 1]).ravel(), minlength=M)
                             for j in range(values.shape[1])], axis=1)

        P1 = np.bincount(flat, Pf, minlength=M)                     # (M,) sum over data
        Pt1 = P.sum(axis=1)                                         # (N,) sum over centroids
        PX = gather(self.X)                                         # (M, 3)
        if self.Q is None:
            return P1, Pt1, PX, None, None
        A = gather(self.Q).reshape(M, 3, 3)
        b = gather(self.Qx)
        return P1, Pt1, PX, A, b


def _initial_sigma2(X: np.ndarray, Y: np.ndarray, options: CPDOptions) -> float:
    # CPD's usual start (mean squared distance over all pairs), capped: frames of a live scan are close.
    full = (len(Y) * np.sum(X * X) + len(X) * np.sum(Y * Y) - 2 * np.sum(X.sum(0) * Y.sum(0))) / (
        3.0 * len(X) * len(Y))
    return float(min(max(full, options.min_sigma_mm**2), options.max_motion_mm**2))


def _sigma2(estep: _EStep, Pt1, P1, PX, T) -> float:
    Np = max(float(P1.sum()), 1e-12)
    val = (float(Pt1 @ estep.x2) - 2.0 * float(np.sum(PX * T)) + float(P1 @ np.einsum("ij,ij->i", T, T)))
    return val / (3.0 * Np)


def _skew(v: np.ndarray) -> np.ndarray:
    """(M, 3) -> (M, 3, 3) cross-product matrices."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def _rotation(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    if theta < 1e-15:
        return np.eye(3)
    K = _skew(w / theta)
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def register(source: np.ndarray, target: np.ndarray, options: CPDOptions | None = None,
             gate_mm: float = 1.0, target_normals: np.ndarray | None = None,
             initial: tuple[np.ndarray, np.ndarray] | None = None) -> CPDResult:
    """Register ``source`` onto ``target``: rigid CPD, then non-rigid CPD with a low-rank kernel.

    Parameters
    ----------
    source : (M, 3) float ndarray, mm — the point set that moves (mixture centroids).
    target : (N, 3) float ndarray, mm — the data.
    options : CPDOptions, optional.
    gate_mm : distance under which a moved source point counts as an inlier in the returned statistics.
    target_normals : optional (N, 3) unit normals of the target surface.  With them the M-steps weigh the
        in-plane part of each residual by ``options.tangential_weight`` (point-to-plane), which removes
        the pull of the camera-fixed sampling density (two frames sampled by the same cameras otherwise
        register with a motion biased towards zero).  The E-step is CPD's.
    initial : optional rigid start (R (3, 3), t (3,) mm), e.g. from texture feature matches, for motions
        beyond the mixture's reach (``options.max_motion_mm``).

    Returns
    -------
    CPDResult; ``result.field`` applies the motion to any (P, 3) points (e.g. the full cloud).
    """
    options = options or CPDOptions()
    Y = _check_points("source", source)
    X = _check_points("target", target)
    if not gate_mm > 0:
        raise ValueError(f"gate_mm must be > 0, got {gate_mm}")
    normals = None
    if target_normals is not None:
        normals = np.asarray(target_normals, np.float64)
        if normals.shape != X.shape:
            raise ValueError(f"target_normals must be (N, 3) like target, got {normals.shape}")
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        if not np.all(np.isfinite(normals)) or np.any(norm < 1e-6):
            raise ValueError("target_normals holds NaN, infinite or zero vectors")
        normals = normals / norm
    M = len(Y)
    estep = _EStep(X, M, options, normals)
    floor2 = options.min_sigma_mm**2
    R, t = np.eye(3), np.zeros(3)
    if initial is not None:
        R, t = np.asarray(initial[0], np.float64), np.asarray(initial[1], np.float64).reshape(3)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
            raise ValueError("initial must be a finite (3, 3) rotation and (3,) translation")
    T = Y @ R.T + t
    sigma2 = _initial_sigma2(X, T, options)
    iterations = 0

    # Rigid stage (Myronenko & Song 2010, Fig. 2, without scaling: both sets are in mm).
    for _ in range(options.rigid_iterations):
        P1, Pt1, PX, A, b = estep(T, sigma2)
        Np = float(P1.sum())
        if Np < 1e-9:
            break
        if A is None:
            mu_x = (Pt1 @ X) / Np
            mu_y = (P1 @ Y) / Np
            Am = (PX - np.outer(P1, mu_x)).T @ (Y - mu_y)           # X^ T P^T Y^
            U, _, Vt = np.linalg.svd(Am)
            R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
            t = mu_x - R @ mu_y
        else:
            # one Gauss-Newton step of sum_m T_m^T A_m T_m - 2 T_m^T b_m in (rotation w, translation)
            J = np.concatenate([-_skew(T), np.broadcast_to(np.eye(3), (M, 3, 3))], axis=2)   # (M, 3, 6)
            r = b - np.einsum("mij,mj->mi", A, T)
            JtA = np.einsum("mki,mkj->mij", J, A)                                              # (M, 6, 3)
            H = np.einsum("mij,mjk->ik", JtA, J) + 1e-9 * np.eye(6)
            g = np.einsum("mij,mj->i", JtA, r)
            delta = np.linalg.solve(H, g)
            dR = _rotation(delta[:3])
            R = dR @ R
            t = dR @ t + delta[3:]
        T_new = Y @ R.T + t
        step = float(np.max(np.abs(T_new - T)))
        T = T_new
        old2, sigma2 = sigma2, max(_sigma2(estep, Pt1, P1, PX, T), floor2)
        iterations += 1
        # with a wide mixture the first steps are small: stop only once sigma has settled too
        if step < options.tol_mm and abs(old2 - sigma2) < 0.01 * old2:
            break

    # Non-rigid stage around the rigid pose: T = Y0 + C a, C = G(Y0, landmarks).
    Y0 = T.copy()
    centres = Y0[farthest_point_sample(Y0, options.landmarks)]
    inv2b = -0.5 / options.beta_mm**2

    def kernel(a, b):
        d2 = np.sum(a * a, 1)[:, None] + np.sum(b * b, 1)[None, :] - 2.0 * (a @ b.T)
        return np.exp(np.maximum(d2, 0.0) * inv2b)

    Cm = kernel(Y0, centres)                                        # (M, L)
    L = len(centres)
    Gll = kernel(centres, centres) + 1e-8 * np.eye(L)
    coeffs = np.zeros((L, 3))
    for _ in range(options.nonrigid_iterations):
        P1, Pt1, PX, A, b = estep(T, sigma2)
        if A is None:
            target_m = PX
        else:
            # point-to-plane: each centroid is asked to move by (A_m / P1_m)(xbar_m - T_m), xbar = A^-1 b,
            # i.e. fully along its data's normals and by mu / (1 + mu) in their plane; the isotropic
            # L x L system below then finds the coherent field closest to those moves (instead of a
            # 3L x 3L solve per iteration).
            target_m = P1[:, None] * T + (b - np.einsum("mij,mj->mi", A, T)) / (1.0 + options.tangential_weight)
        lhs = (Cm * P1[:, None]).T @ Cm + options.lam * sigma2 * Gll
        rhs = Cm.T @ (target_m - P1[:, None] * Y0)
        try:
            coeffs = np.linalg.solve(lhs, rhs)
        except np.linalg.LinAlgError:
            coeffs = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        T_new = Y0 + Cm @ coeffs
        step = float(np.max(np.abs(T_new - T)))
        T = T_new
        old2, sigma2 = sigma2, max(_sigma2(estep, Pt1, P1, PX, T), floor2)
        iterations += 1
        if step < options.tol_mm and abs(old2 - sigma2) < 0.01 * old2:
            break

    field = DisplacementField(R, t, centres, coeffs, options.beta_mm)
    nn, _ = cKDTree(X).query(T, k=1, workers=options.workers)
    return CPDResult(field=field, moved=T, sigma_mm=float(np.sqrt(sigma2)), iterations=iterations,
                     inlier_fraction=float(np.mean(nn < gate_mm)),
                     median_residual_mm=float(np.median(nn)))


def voxel_subsample(points: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """Indices of about ``count`` points, one random point per cell of a cubic grid.

    A camera samples a surface with a density that is fixed to the camera, not to the surface; CPD matches
    densities as well as shapes, so registering two frames sampled that way pulls the motion towards zero.
    One point per voxel makes the density uniform on the surface.  The cell size is searched so that the
    number of occupied cells is close to ``count``.

    points : (N, 3) float ndarray, mm.  Returns (K,) int64 indices, K <= count.
    """
    points = np.asarray(points)
    n = len(points)
    if n <= count:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    # random representative: first of each cell in this order; 30 candidates a cell on average are
    # plenty (a cell left without one has odds of about e^-30) and keep the cell search cheap
    order = rng.permutation(n)[:30 * count]
    p = points[order]
    span = np.ptp(p, axis=0)
    area = max(float(np.sort(span)[1:].prod()), 1e-9)     # a surface: two largest extents
    cell = np.sqrt(area / count)
    for _ in range(8):
        key = np.floor((p - p.min(0)) / cell).astype(np.int64)
        key = (key[:, 0] * 1_000_003 + key[:, 1]) * 1_000_033 + key[:, 2]
        _, first = np.unique(key, return_index=True)
        if 0.85 * count <= len(first) <= count:
            break
        cell *= np.sqrt(len(first) / count)
    if len(first) > count:
        first = rng.choice(first, count, replace=False)
    return np.sort(order[first])


def refit_field(field: DisplacementField, source: np.ndarray, target: np.ndarray,
                weights: np.ndarray | None = None, prior: float = 1e-3, robust_passes: int = 2) -> DisplacementField:
    """Refit the kernel coefficients of ``field`` to known correspondences ``source -> target``.

    Minimises ``sum_i w_i |f(s_i) - t_i|^2 + prior * W (c - c0)^T G (c - c0)`` over the coefficients c
    (same rigid part, centres and width; ``c0`` the field's, ``W = sum_i w_i``): where correspondences
    are dense the field follows them, far from them it stays the one it was.  Huber reweighting
    (``robust_passes`` times, scale from the residuals' MAD) keeps a few wrong correspondences from
    bending it.

    source, target : (N, 3) float ndarray, mm.  weights : (N,) float >= 0 (default 1).
    Returns a new DisplacementField.
    """
    source = _check_points("source", source)
    target = _check_points("target", target)
    if source.shape != target.shape:
        raise ValueError(f"source and target must have the same shape, got {source.shape} and {target.shape}")
    w = np.ones(len(source)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(source),) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be (N,) finite and >= 0")
    if not prior > 0:
        raise ValueError(f"prior must be > 0, got {prior}")
    L = len(field.centres)
    if L == 0:
        return field
    q = source @ field.R.T + field.t
    inv2b = -0.5 / field.beta_mm**2

    def kernel(a, b):
        d2 = np.sum(a * a, 1)[:, None] + np.sum(b * b, 1)[None, :] - 2.0 * (a @ b.T)
        return np.exp(np.maximum(d2, 0.0) * inv2b)

    G = kernel(q, field.centres)                                 # (N, L)
    Gll = kernel(field.centres, field.centres) + 1e-8 * np.eye(L)
    c0 = field.coeffs
    d = target - q
    wk = w.copy()
    coeffs = c0
    for p in range(robust_passes + 1):
        lam = prior * max(float(wk.sum()), 1e-9)
        lhs = (G * wk[:, None]).T @ G + lam * Gll
        rhs = G.T @ (wk[:, None] * d) + lam * (Gll @ c0)
        try:
            coeffs = np.linalg.solve(lhs, rhs)
        except np.linalg.LinAlgError:
            coeffs = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        if p == robust_passes:
            break
        r = np.linalg.norm(G @ coeffs - d, axis=1)
        k = max(1.345 * 1.4826 * float(np.median(r[w > 0])), 1e-6)
        wk = w * np.minimum(1.0, k / np.maximum(r, 1e-12))
    return DisplacementField(field.R, field.t, field.centres, coeffs, field.beta_mm)


def rigid_fit(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with ``target ~ source @ R.T + t`` (Kabsch), (N, 3) mm."""
    ms, mt = source.mean(0), target.mean(0)
    U, _, Vt = np.linalg.svd((target - mt).T @ (source - ms))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return R, mt - R @ ms


def ransac_rigid(source: np.ndarray, target: np.ndarray, inlier_mm: float = 1.5, trials: int = 200,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Rigid motion of putative matches ``source[i] -> target[i]`` ((N, 3) mm) by RANSAC on 3-point samples,
    refitted on the inliers; returns (R, t, inlier mask) or None with fewer than 3 matches."""
    source = np.asarray(source, np.float64)
    target = np.asarray(target, np.float64)
    n = len(source)
    if n < 3 or target.shape != source.shape:
        return None
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(trials):
        pick = rng.choice(n, 3, replace=False)
        R, t = rigid_fit(source[pick], target[pick])
        inl = np.linalg.norm(source @ R.T + t - target, axis=1) < inlier_mm
        if best is None or inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return None
    for _ in range(2):
        R, t = rigid_fit(source[best], target[best])
        best = np.linalg.norm(source @ R.T + t - target, axis=1) < inlier_mm
        if best.sum() < 3:
            return None
    return R, t, best
