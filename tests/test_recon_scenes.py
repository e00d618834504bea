"""Analytic ray-cast scenes (plane, sphere) for the reconstruction tests: exact truth, no renderer.

Owned by the RECON engineer; independent of ``fringescan.sim`` so the reconstruction can be checked
against closed-form surfaces (and the simulator against it).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from fringescan.core.records import StereoFrame, Triplet
from fringescan.core.rig import CameraModel, Rig


def look_at(centre: np.ndarray, target: np.ndarray, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """Rotation world -> camera for a camera at ``centre`` looking at ``target`` (y down in image)."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


@dataclass
class AnalyticRig:
    rig: Rig
    proj_R: np.ndarray   # X_proj = proj_R @ X_left + proj_T
    proj_T: np.ndarray
    proj_K: np.ndarray
    proj_size: tuple[int, int]
    period_proj_px: float
    phase0_rad: float

    @property
    def proj_centre(self) -> np.ndarray:
        return -self.proj_R.T @ self.proj_T

    @property
    def axis_direction(self) -> np.ndarray:
        return self.proj_R.T @ np.array([0.0, 1.0, 0.0])


def make_rig(size=(400, 300), baseline_mm=180.0, toe_in_deg=7.0, period_cam_px=12.0, z_mm=700.0,
             proj_centre=(70.0, -90.0, 10.0), dist=(-0.08, 0.05, 0.0, 0.0, 0.0), phase0_rad=0.3,
             response_lut=None) -> AnalyticRig:
    w, h = size
    f = 1.22 * w
    K = np.array([[f, 0, w / 2 - 0.5 + 3.0], [0, f * 1.001, h / 2 - 0.5 - 2.0], [0, 0, 1]])
    target = np.array([baseline_mm / 2, 0.0, z_mm])
    tan = np.tan(np.radians(toe_in_deg))
    Rl = look_at(np.zeros(3), np.array([z_mm * tan, 0.0, z_mm]))
    # world frame = left camera frame: express everything relative to the left camera
    Cr = np.array([baseline_mm, 0.0, 0.0])
    Rr_world = look_at(Cr, np.array([baseline_mm - z_mm * tan, 0.0, z_mm]))
    Rr = Rr_world @ Rl.T  # right relative to left, left frame rotated by Rl from the "rig" frame
    Cr_left = Rl @ Cr
    T = -Rr @ Cr_left
    cam = CameraModel(K, np.array(dist), (w, h))
    Kr = K.copy()
    Kr[0, 0] *= 1.002
    camr = CameraModel(Kr, np.array(dist) * 0.9, (w, h))
    rig = Rig(cam, camr, Rr, T, response_lut=response_lut)
    Cp_rig = np.asarray(proj_centre, float)
    Rp_rig = look_at(Cp_rig, target)
    Rp = Rp_rig @ Rl.T
    Cp = Rl @ Cp_rig
    pw, ph = 1024, 768
    fp = 1.9 * pw
    Kp = np.array([[fp, 0, pw / 2 - 0.5], [0, fp, ph / 2 - 0.5], [0, 0, 1]])
    period_proj = period_cam_px * fp / f
    return AnalyticRig(rig, Rp, -Rp @ Cp, Kp, (pw, ph), period_proj, phase0_rad)


@dataclass
class Plane:
    point: np.ndarray
    normal: np.ndarray

    def intersect(self, o, d):
        n = self.normal / np.linalg.norm(self.normal)
        t = ((self.point - o) @ n) / (d @ n)
        X = o + t[..., None] * d
        return np.where(t[..., None] > 0, X, np.nan), np.broadcast_to(n, X.shape)

    def distance(self, X):
        n = self.normal / np.linalg.norm(self.normal)
        return (X - self.point) @ n


@dataclass
class Sphere:
    centre: np.ndarray
    radius: float

    def intersect(self, o, d):
        oc = o - self.centre
        b = d @ oc if oc.ndim == 1 else np.sum(d * oc, -1)
        c = np.sum(oc * oc, -1) - self.radius ** 2
        disc = b * b - c
        t = -b - np.sqrt(np.where(disc > 0, disc, np.nan))
        X = o + t[..., None] * d
        X = np.where(t[..., None] > 0, X, np.nan)
        n = (X - self.centre) / self.radius
        return X, n

    def distance(self, X):
        return np.linalg.norm(X - self.centre, axis=-1) - self.radius


def _camera_rays(cam: CameraModel, R_cw: np.ndarray, C: np.ndarray, ss: int):
    w, h = cam.size
    g = (np.arange(ss) + 0.5) / ss - 0.5
    xs = (np.arange(w)[:, None] + g[None, :]).reshape(-1)
    ys = (np.arange(h)[:, None] + g[None, :]).reshape(-1)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X, Y], -1).reshape(-1, 1, 2)
    n = cv2.undistortPoints(pts, cam.K, cam.dist).reshape(h * ss, w * ss, 2)
    d = np.concatenate([n, np.ones((h * ss, w * ss, 1))], -1)
    d = d @ R_cw  # camera -> world: R_cw^T applied to row vectors (R_cw maps world to camera)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.broadcast_to(C, d.shape), d


def render(ar: AnalyticRig, surface, seed=0, noise=1.5, ss=2, gain=190.0, ambient=12.0, gamma=None,
           blur_px=0.0, albedo=None) -> StereoFrame:
    """Render one stereo frame of an analytic surface lit by the fringe projector.

    A surface with a ``shadowed(X, centre)`` method casts shadows: points it returns True for are not lit.
    """
    rng = np.random.default_rng(seed)
    rig = ar.rig
    out = {}
    Cp = ar.proj_centre
    for name, cam, Rcw, C in (("left", rig.left, np.eye(3), np.zeros(3)),
                              ("right", rig.right, rig.R, rig.right_centre)):
        o, d = _camera_rays(cam, Rcw, C, ss)
        X, nrm = surface.intersect(o, d)
        Xp = X @ ar.proj_R.T + ar.proj_T
        u = ar.proj_K[0, 0] * Xp[..., 0] / Xp[..., 2] + ar.proj_K[0, 2]
        v = ar.proj_K[1, 1] * Xp[..., 1] / Xp[..., 2] + ar.proj_K[1, 2]
        lvec = Cp - X
        dist = np.linalg.norm(lvec, axis=-1)
        cosl = np.sum(nrm * lvec, -1) / dist
        cosv = np.sum(nrm * (o - X), -1)
        lit = (Xp[..., 2] > 0) & (u >= -0.5) & (u < ar.proj_size[0] - 0.5) & (v >= -0.5) \
            & (v < ar.proj_size[1] - 0.5) & (cosl > 0) & (cosv > 0)
        lit = np.nan_to_num(lit, nan=0).astype(bool)
        if hasattr(surface, "shadowed"):
            lit &= ~surface.shadowed(X, Cp)
        A = np.where(lit, gain * np.clip(cosl, 0, 1) * (700.0 / np.nan_to_num(dist, nan=1e9)) ** 2, 0.0)
        if albedo is not None:
            A = A * albedo(X)
        A = np.nan_to_num(A)
        phi = 2 * np.pi * np.nan_to_num(u) / ar.period_proj_px + ar.phase0_rad
        cpos = 0.5 + 0.5 * np.sin(phi)
        cneg = 0.5 - 0.5 * np.sin(phi)
        resp = (lambda c: c) if gamma is None else (lambda c: c ** gamma)
        amb = np.where(np.isfinite(X[..., 0]), ambient, 0.0)
        imgs = {}
        for pat, cmd in (("pos", cpos), ("neg", cneg), ("white", np.ones_like(cpos))):
            img = amb + A * resp(cmd)
            hh, ww = cam.size[1], cam.size[0]
            img = img.reshape(hh, ss, ww, ss).mean(axis=(1, 3))
            if blur_px > 0:
                img = cv2.GaussianBlur(img, (0, 0), blur_px)
            img = img + rng.normal(0, noise, img.shape)
            imgs[pat] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        out[name] = Triplet(imgs["pos"], imgs["neg"], imgs["white"])
    return StereoFrame(0, out["left"], out["right"], {})


def gamma_lut(gamma: float) -> np.ndarray:
    return (np.arange(256) / 255.0) ** gamma
