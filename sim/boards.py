"""Calibration views for the simulated rig: a printed board at random poses, and the grey ramp.

An analytic per-pixel renderer, independent of the GL renderer: each camera pixel is turned into
its exact ray with the camera's distortion model (``cv2.undistortPoints`` iterated to 1e-10 px),
the ray meets the board plane, and the board's print is sampled there. Pixels that straddle an
edge of the print are supersampled (``supersample`` x ``supersample`` sub-pixels, placed through
the local Jacobian of the pixel-to-board mapping, exact to ~1e-5 px). The board is lit by the
projector showing white (a point source at its centre, Lambertian, inverse-square fall-off) plus
ambient light; optional Gaussian blur (defocus), then read noise and 8-bit quantisation.

The grey ramp: a matte wall facing the rig, lit by the projector showing one uniform command
level at a time through its true response (``ProjectorModel.response``: black level + gamma),
only inside the projector's frustum, seen by both cameras.

For the live loop, ``open_sim_devices`` wires a `CalibrationScene` (the board holding random
poses in turn, or the ramp wall) into the simulated projector and cameras of
``fringescan.sim.devices``.

``python -m fringescan.sim.boards OUT [--views N] [--seed S] [--size W H] [--ramp]`` writes
``OUT/left_NNN.png``, ``OUT/right_NNN.png`` (and ``OUT/ramp/ramp_LLL_{left,right}.png``) and
``OUT/sim_rig.json`` (the truth), ready for ``fringescan calibrate --from OUT``.
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from fringescan.core.calibration import Board, CharucoSpec, Checkerboard
from fringescan.core.rig import CameraModel
from fringescan.sim.rig import SimRig

CAMERAS = ("left", "right")


@dataclass(frozen=True)
class BoardPose:
    """Board pose in the left camera frame: ``X_left = R @ [u, v, 0] + t`` (mm)."""

    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class ViewOptions:
    """How the board views look.

    noise_sigma : read noise, grey levels (8-bit).  blur_sigma_px : Gaussian defocus, px (0: sharp).
    ambient : ambient light relative to the projector's white at its reference distance.
    exposure : grey level fraction of full scale for white paper facing the projector at its
        reference distance.  white, black : reflectance of the print's paper and ink.
    background : reflectance of whatever lies behind the board.  supersample : sub-pixels per
    axis at print edges.
    """

    noise_sigma: float = 1.5
    blur_sigma_px: float = 0.0
    ambient: float = 0.15
    exposure: float = 0.8
    white: float = 0.85
    black: float = 0.06
    background: float = 0.2
    supersample: int = 8


def _rodrigues(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(axis, np.float64).reshape(3) / np.linalg.norm(axis) * angle_rad)
    return R


class CameraRays:
    """Pixel-centre rays of one camera.

    xn, yn : (H, W) float64 normalised image coordinates (ray ``(xn, yn, 1)``) of each pixel centre.
    jac : (H, W, 2, 2) float32, d(xn, yn) / d(pixel x, pixel y), for sub-pixel placement.
    """

    def __init__(self, camera: CameraModel):
        w, h = camera.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        n = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), camera.K, camera.dist, None, None, None,
                                crit).reshape(h, w, 2)
        self.camera = camera
        self.xn = np.ascontiguousarray(n[..., 0])
        self.yn = np.ascontiguousarray(n[..., 1])
        jac = np.empty((h, w, 2, 2), np.float32)
        jac[..., 0, 0] = np.gradient(self.xn, axis=1)
        jac[..., 0, 1] = np.gradient(self.xn, axis=0)
        jac[..., 1, 0] = np.gradient(self.yn, axis=1)
        jac[..., 1, 1] = np.gradient(self.yn, axis=0)
        self.jac = jac
        # Field of view in normalised coordinates, to reject points that lie outside the image
        # (where a polynomial distortion model may fold back into it).
        border = np.concatenate([n[0], n[-1], n[:, 0], n[:, -1]])
        self.fov = (border[:, 0].min(), border[:, 0].max(), border[:, 1].min(), border[:, 1].max())

    @property
    def rays(self) -> np.ndarray:
        """(H, W, 3) float64 rays with z = 1."""
        return np.stack([self.xn, self.yn, np.ones_like(self.xn)], axis=2)

    def project(self, X_cam: np.ndarray, margin_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) of camera-frame points X_cam (N, 3) and whether each is in view."""
        X = np.asarray(X_cam, np.float64).reshape(-1, 3)
        z = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn, yn = X[:, 0] / z, X[:, 1] / z
        x0, x1, y0, y1 = self.fov
        ok = (z > 0) & (xn > x0) & (xn < x1) & (yn > y0) & (yn < y1)
        px, _ = cv2.projectPoints(np.where(ok[:, None], X, [[0, 0, 1.0]]), np.zeros(3), np.zeros(3),
                                  self.camera.K, self.camera.dist)
        px = px.reshape(-1, 2)
        w, h = self.camera.size
        ok &= (px[:, 0] >= margin_px) & (px[:, 0] <= w - 1 - margin_px)
        ok &= (px[:, 1] >= margin_px) & (px[:, 1] <= h - 1 - margin_px)
        return px, ok


def _albedo_fn(board: Board):
    """Reflectance function of the print: (u_mm, v_mm) arrays -> 0..1, NaN off the sheet."""
    if isinstance(board, Checkerboard):
        return lambda u, v: board.albedo(u, v), board.sheet_extent_mm()
    if isinstance(board, CharucoSpec):
        ppm = max(8.0, 8 * 7 / board.marker_mm)  # >= 8 print pixels per marker bit
        img = board.image(ppm).astype(np.float64) / 255.0
        h, w = img.shape
        margin = 0.5 * board.square_mm
        W, H = board.squares_x * board.square_mm, board.squares_y * board.square_mm

        def albedo(u, v):
            iu = np.floor(u * w / W).astype(np.int64)
            iv = np.floor(v * h / H).astype(np.int64)
            inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
            out = np.where(inside, img[np.clip(iv, 0, h - 1), np.clip(iu, 0, w - 1)], 1.0)
            sheet = (u >= -margin) & (u < W + margin) & (v >= -margin) & (v < H + margin)
            return np.where(sheet, out, np.nan)
        return albedo, (-margin, W + margin, -margin, H + margin)
    raise TypeError(f"board must be a Checkerboard or CharucoSpec, got {type(board).__name__}")


def _feature_points(board: Board) -> np.ndarray:
    """Board points (N, 3) that must be in view: the outer corners of the pattern."""
    if isinstance(board, Checkerboard):
        s = board.square_mm
        u0, u1, v0, v1 = -s, board.cols * s, -s, board.rows * s
    else:
        u0, u1, v0, v1 = 0.0, board.squares_x * board.square_mm, 0.0, board.squares_y * board.square_mm
    uu, vv = np.meshgrid(np.linspace(u0, u1, 7), np.linspace(v0, v1, 7))
    return np.stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)], axis=1)


def _board_centre(board: Board) -> np.ndarray:
    u0, u1, v0, v1 = _albedo_fn(board)[1] if isinstance(board, CharucoSpec) else board.sheet_extent_mm()
    return np.array([(u0 + u1) / 2, (v0 + v1) / 2, 0.0])


class BoardSimulator:
    """Renders a board at random poses in both cameras of a simulated rig.

    sim_rig : a `SimRig` (the projector lights the board).  board : `Checkerboard` or `CharucoSpec`.
    distance_mm : (near, far) range of the board centre's depth in the left camera, default the
    rig's subject distance -250 .. +200 mm.  max_tilt_deg : largest tilt away from facing the rig.
    max_roll_deg : largest turn about the board's normal.
    """

    def __init__(self, sim_rig: SimRig, board: Board, options: ViewOptions | None = None, *,
                 distance_mm: tuple[float, float] | None = None, max_tilt_deg: float = 40.0,
                 max_roll_deg: float = 180.0):
        if not isinstance(sim_rig, SimRig):
            raise TypeError(f"sim_rig must be a SimRig, got {type(sim_rig).__name__}")
        self.sim_rig = sim_rig
        self.board = board
        self.options = options or ViewOptions()
        if self.options.supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {self.options.supersample}")
        z = float(sim_rig.subject_point[2])
        if distance_mm is None:
            # nearest: where the pattern's diagonal still fits the image's shorter side
            f = min(sim_rig.left.K[0, 0], sim_rig.right.K[0, 0])
            feats = _feature_points(board)
            diag = float(np.linalg.norm(feats.max(0) - feats.min(0)))
            near = max(z - 250.0, 0.9 * diag * f / min(min(sim_rig.left.size), min(sim_rig.right.size)))
            distance_mm = (near, max(z + 200.0, near + 200.0))
        self.distance_mm = tuple(float(d) for d in distance_mm)
        if not 0 < self.distance_mm[0] < self.distance_mm[1]:
            raise ValueError(f"distance_mm must be (near, far) with 0 < near < far, got {distance_mm}")
        self.max_tilt_rad = math.radians(max_tilt_deg)
        self.max_roll_rad = math.radians(max_roll_deg)
        self._rays = {c: CameraRays(sim_rig.camera(c)) for c in CAMERAS}
        self._albedo, self._extent = _albedo_fn(board)

    # ------------------------------------------------------------------ poses
    def random_poses(self, n: int, rng: np.random.Generator | int | None = None,
                     max_tries: int = 20000) -> list[BoardPose]:
        """``n`` poses at which both cameras see the whole pattern, 8 px clear of the image border."""
        rng = np.random.default_rng(rng)
        poses: list[BoardPose] = []
        left = self.sim_rig.left
        mid = 0.5 * (np.zeros(3) + (-self.sim_rig.R.T @ self.sim_rig.T))
        feats = _feature_points(self.board)
        centre = _board_centre(self.board)
        for _ in range(max_tries):
            if len(poses) == n:
                return poses
            w, h = left.size
            px = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
            cam = self._rays["left"]
            ray = np.array([cam.xn[int(px[1]), int(px[0])], cam.yn[int(px[1]), int(px[0])], 1.0])
            P = ray * rng.uniform(*self.distance_mm)
            z_axis = (P - mid) / np.linalg.norm(P - mid)   # facing the rig: board z away from it
            x_axis = np.cross([0.0, 1.0, 0.0], z_axis)
            x_axis /= np.linalg.norm(x_axis)
            R0 = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=1)  # columns: board axes
            tilt_axis_angle = rng.uniform(0, 2 * np.pi)
            tilt = self.max_tilt_rad * math.sqrt(rng.uniform())
            axis = R0 @ np.array([math.cos(tilt_axis_angle), math.sin(tilt_axis_angle), 0.0])
            roll = rng.uniform(-self.max_roll_rad, self.max_roll_rad)
            R = _rodrigues(axis, tilt) @ R0 @ _rodrigues(np.array([0, 0, 1.0]), roll)
            t = P - R @ centre
            if self._visible(R, t, feats):
                poses.append(BoardPose(R, t))
        raise ValueError(f"found only {len(poses)} of {n} board poses that both cameras see; "
                         f"is the board ({self.board}) too large for the field of view?")

    def _visible(self, R: np.ndarray, t: np.ndarray, feats: np.ndarray) -> bool:
        for cam in CAMERAS:
            Rc, Tc = self.sim_rig.pose(cam)
            Rcb = Rc @ R
            p = Rc @ t + Tc
            n = Rcb[:, 2]
            if n @ p <= 0 or (n @ p) / np.linalg.norm(p) < math.cos(math.radians(70)):
                return False  # seen from behind or too grazing
            X = feats @ Rcb.T + p
            _, ok = self._rays[cam].project(X, margin_px=8.0)
            if not ok.all():
                return False
        return True

    def project_points(self, camera: str, pose: BoardPose, board_points: np.ndarray) -> np.ndarray:
        """True pixels (N, 2) of board points (N, 3) mm in camera ``camera``."""
        Rc, Tc = self.sim_rig.pose(camera)
        X = np.asarray(board_points, np.float64) @ (Rc @ pose.R).T + (Rc @ pose.t + Tc)
        px, _ = self._rays[camera].project(X)
        return px

    # ------------------------------------------------------------------ rendering
    def render(self, camera: str, pose: BoardPose, rng: np.random.Generator | int | None = None,
               command: float = 1.0) -> np.ndarray:
        """(H, W) uint8 image of the board at ``pose`` seen by ``camera``.

        command : the uniform level the projector shows, 0..1 (1: white).
        """
        return self.add_noise(self.render_clean(camera, pose, command), np.random.default_rng(rng))

    def render_clean(self, camera: str, pose: BoardPose, command: float = 1.0) -> np.ndarray:
        """(H, W) float32 noiseless image, grey levels (what ``render`` adds noise to)."""
        o = self.options
        cam = self._rays[camera]
        Rc, Tc = self.sim_rig.pose(camera)
        Rcb = Rc @ pose.R
        p = Rc @ pose.t + Tc
        n = Rcb[:, 2]
        # Board plane -> normalised image is the homography [r1 r2 p]; its inverse maps each pixel's
        # ray to board coordinates (the poses keep the plane's horizon out of the image).
        G = np.linalg.inv(np.stack([Rcb[:, 0], Rcb[:, 1], p], axis=1))
        xn, yn = cam.xn, cam.yn
        w_ = G[2, 0] * xn + G[2, 1] * yn + G[2, 2]
        u = (G[0, 0] * xn + G[0, 1] * yn + G[0, 2]) / w_
        v = (G[1, 0] * xn + G[1, 1] * yn + G[1, 2]) / w_
        # The print only where the sheet can be (a margin covers the pixels straddling its edge).
        u0, u1, v0, v1 = self._extent
        pad = 0.05 * (u1 - u0)
        on = (u > u0 - pad) & (u < u1 + pad) & (v > v0 - pad) & (v < v1 + pad)
        refl = np.full(u.shape, self.options.background)
        refl[on] = self._reflectance(u[on], v[on])

        # Supersample pixels where the print changes within the 3x3 neighbourhood.
        k = np.ones((3, 3), np.uint8)
        code = refl.astype(np.float32)
        edge = cv2.dilate(code, k) != cv2.erode(code, k)
        if o.supersample > 1 and edge.any():
            ys, xs = np.nonzero(edge)
            ue, ve, we = u[ys, xs], v[ys, xs], w_[ys, xs]
            # d(u, v)/d(xn, yn) of the homography, chained with d(xn, yn)/d(pixel)
            a = np.stack([(G[0, 0] - ue * G[2, 0]) / we, (G[0, 1] - ue * G[2, 1]) / we], axis=1)
            b = np.stack([(G[1, 0] - ve * G[2, 0]) / we, (G[1, 1] - ve * G[2, 1]) / we], axis=1)
            J = cam.jac[ys, xs].astype(np.float64)  # (N, 2, 2)
            du = np.einsum("nk,nkj->nj", a, J)      # (N, 2): du/dpx, du/dpy
            dv = np.einsum("nk,nkj->nj", b, J)
            m = o.supersample
            off = (np.arange(m) + 0.5) / m - 0.5
            ox, oy = [c.ravel() for c in np.meshgrid(off, off)]
            uu = ue[:, None] + du[:, :1] * ox + du[:, 1:] * oy
            vv = ve[:, None] + dv[:, :1] * ox + dv[:, 1:] * oy
            refl[ys, xs] = self._reflectance(uu, vv).mean(axis=1)

        # White projection from the projector's centre: Lambertian, inverse-square fall-off. The
        # light varies slowly: evaluate it on a 4x coarser grid and interpolate.
        proj = self.sim_rig.projector
        L = Rc @ proj.centre + Tc
        xs_c, ys_c = xn[::4, ::4], yn[::4, ::4]
        s_c = (n @ p) / (n[0] * xs_c + n[1] * ys_c + n[2])
        X = np.stack([xs_c * s_c, ys_c * s_c, s_c], axis=2)
        to_l = L - X
        r = np.linalg.norm(to_l, axis=2)
        cos = np.clip(-(to_l @ n) / r, 0.0, 1.0)  # light on the printed side (-n faces the rig)
        irr_c = (proj.response(command) * cos * (proj.reference_distance_mm / r) ** 2).astype(np.float32)
        h, w = u.shape
        irr = cv2.resize(irr_c, (w, h), interpolation=cv2.INTER_LINEAR)
        sheet = refl != o.background
        light = np.where(sheet, o.ambient + irr, o.ambient + 0.3)  # the background is lit dimly
        img = (o.exposure * 255.0) * refl.astype(np.float32) * light
        if o.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), o.blur_sigma_px)
        return img

    def add_noise(self, clean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Read noise and 8-bit quantisation of a noiseless float image: (H, W) uint8."""
        img = clean + rng.standard_normal(clean.shape, dtype=np.float32) * np.float32(self.options.noise_sigma)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    def _reflectance(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        a = self._albedo(u, v)
        o = self.options
        return np.where(np.isnan(a), o.background, o.black + (o.white - o.black) * a)

    def render_views(self, n: int, seed: int = 0) -> tuple[list[BoardPose], list[dict[str, np.ndarray]]]:
        """``n`` random poses and, for each, ``{"left": image, "right": image}`` (seeded)."""
        rng = np.random.default_rng(seed)
        poses = self.random_poses(n, rng)
        return poses, [{c: self.render(c, pose, rng) for c in CAMERAS} for pose in poses]


# ------------------------------------------------------------------------------------ grey ramp
def ramp_levels(n: int = 17) -> np.ndarray:
    """``n`` command levels from 0 to 255, evenly spaced (int)."""
    if n < 4:
        raise ValueError(f"a ramp needs at least 4 levels, got {n}")
    return np.unique(np.round(np.linspace(0, 255, n)).astype(int))


class RampWall:
    """A matte wall facing the rig, lit by the projector: what the grey ramp is measured on.

    The wall (albedo 0.6-0.9, smoothly varying, fixed to the wall) passes through the subject point
    (or lies ``wall_distance_mm`` from the baseline's middle along that direction). The projector
    lights it through its true response, only inside its frustum; ambient light adds ``ambient``
    of the projector's white; ``blur_sigma_px`` softens the frustum's edge (defocus).
    """

    def __init__(self, sim_rig: SimRig, *, ambient: float = 0.1, exposure: float = 0.75,
                 blur_sigma_px: float = 1.0, noise_sigma: float = 1.5, wall_distance_mm: float | None = None):
        if not isinstance(sim_rig, SimRig):
            raise TypeError(f"sim_rig must be a SimRig, got {type(sim_rig).__name__}")
        self.sim_rig = sim_rig
        self.ambient, self.exposure, self.noise_sigma = ambient, exposure, noise_sigma
        proj = sim_rig.projector
        mid = 0.5 * (-sim_rig.R.T @ sim_rig.T)
        P0 = np.asarray(sim_rig.subject_point, np.float64)
        if wall_distance_mm is not None:
            if wall_distance_mm <= 0:
                raise ValueError(f"wall_distance_mm must be > 0, got {wall_distance_mm}")
            P0 = mid + (P0 - mid) / np.linalg.norm(P0 - mid) * wall_distance_mm
        n_w = (P0 - mid) / np.linalg.norm(P0 - mid)  # wall normal, pointing away from the rig
        self._geom: dict[str, np.ndarray] = {}
        self._albedo: dict[str, np.ndarray] = {}
        for cam in CAMERAS:
            rays = CameraRays(sim_rig.camera(cam)).rays
            Rc, Tc = sim_rig.pose(cam)
            n = Rc @ n_w
            p = Rc @ P0 + Tc
            X_c = rays * ((n @ p) / (rays @ n))[..., None]
            X_w = (X_c - Tc) @ Rc  # back to the left frame
            pp = proj.project(X_w)
            pw, ph = proj.size
            lit = (pp[..., 0] > -0.5) & (pp[..., 0] < pw - 0.5) & (pp[..., 1] > -0.5) & (pp[..., 1] < ph - 0.5)
            to_l = proj.centre - X_w
            r = np.linalg.norm(to_l, axis=2)
            cos = np.clip(-(to_l @ n_w) / r, 0, 1)
            geom = lit * cos * (proj.reference_distance_mm / r) ** 2
            if blur_sigma_px > 0:
                geom = cv2.GaussianBlur(geom.astype(np.float64), (0, 0), blur_sigma_px)
            e1 = np.cross([0.0, 1.0, 0.0], n_w)
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(n_w, e1)
            a, b = (X_w - P0) @ e1, (X_w - P0) @ e2
            self._albedo[cam] = 0.75 + 0.08 * np.sin(a / 37.0) * np.cos(b / 53.0) + 0.05 * np.sin((a + b) / 91.0)
            self._geom[cam] = geom

    def render(self, camera: str, command: float, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """(H, W) uint8 image of the wall while the projector shows the uniform level ``command`` (0..1)."""
        rng = np.random.default_rng(rng)
        emitted = self.sim_rig.projector.response(command)
        img = self.exposure * self._albedo[camera] * (self.ambient + emitted * self._geom[camera]) * 255.0
        img = img + rng.normal(0.0, self.noise_sigma, img.shape)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)


def render_ramp(sim_rig: SimRig, levels: np.ndarray | None = None, *, seed: int = 0,
                **wall_kw) -> dict[int, dict[str, np.ndarray]]:
    """The grey ramp as both cameras see it on a `RampWall`: level -> {"left": img, "right": img}."""
    levels = ramp_levels() if levels is None else np.asarray(levels, int)
    if levels.min() < 0 or levels.max() > 255:
        raise ValueError("ramp levels must be in 0..255")
    wall = RampWall(sim_rig, **wall_kw)
    rng = np.random.default_rng(seed)
    return {int(lv): {cam: wall.render(cam, lv / 255.0, rng) for cam in CAMERAS} for lv in levels}


# ----------------------------------------------------------------------------- live (sim devices)
def _command_of(shown) -> float:
    """The uniform command level (0..1) of what the projector shows: a pattern name or an image."""
    if isinstance(shown, str):
        return {"white": 1.0, "black": 0.0}.get(shown, 0.5)
    return float(np.mean(shown)) / 255.0


class CalibrationScene:
    """A renderer for ``fringescan.sim.devices.SimCameraPair``: an operator's calibration session.

    ``render_images(t_frames, shown) -> {"left": img, "right": img}``. In ``mode == "board"`` the
    board holds each of ``n_poses`` random poses for ``hold_frames`` scene frames, then moves to
    the next over ``move_frames`` (a view grabbed then is blurred by motion in a real camera and
    here simply shows an intermediate pose); after the last pose it starts over. In
    ``mode == "ramp"`` the cameras see the `RampWall`. Lighting follows what the projector shows.
    """

    def __init__(self, sim_rig: SimRig, board: Board, *, n_poses: int = 20, seed: int = 0,
                 hold_frames: float = 1.5, move_frames: float = 0.5, options: ViewOptions | None = None):
        if hold_frames <= 0 or move_frames < 0:
            raise ValueError("hold_frames must be > 0 and move_frames >= 0")
        self.sim = BoardSimulator(sim_rig, board, options)
        self.poses = self.sim.random_poses(n_poses, seed)
        self.hold, self.move = float(hold_frames), float(move_frames)
        self.seed = seed
        self.mode = "board"
        self._wall: RampWall | None = None
        self._renders = 0
        self._clean: dict = {}

    def pose_at(self, t_frames: float) -> BoardPose:
        cycle = self.hold + self.move
        k, f = divmod(float(t_frames), cycle)
        i = int(k) % len(self.poses)
        a = self.poses[i]
        if f <= self.hold:
            return a
        b = self.poses[(i + 1) % len(self.poses)]
        w = (f - self.hold) / self.move
        rvec, _ = cv2.Rodrigues(b.R @ a.R.T)
        R = cv2.Rodrigues(rvec * w)[0] @ a.R
        return BoardPose(R, (1 - w) * a.t + w * b.t)

    def render_images(self, t_frames: float, shown) -> dict[str, np.ndarray]:
        rng = np.random.default_rng((self.seed, self._renders))
        self._renders += 1
        command = _command_of(shown)
        if self.mode == "ramp":
            if self._wall is None:
                self._wall = RampWall(self.sim.sim_rig, noise_sigma=self.sim.options.noise_sigma)
            return {c: self._wall.render(c, command, rng) for c in CAMERAS}
        pose, key = self.pose_at(t_frames), None
        cycle = self.hold + self.move
        if float(t_frames) % cycle <= self.hold:  # a held pose: reuse its noiseless render
            key = (int(float(t_frames) // cycle) % len(self.poses), round(command, 4))
        if key is None or key not in self._clean:
            clean = {c: self.sim.render_clean(c, pose, command) for c in CAMERAS}
            if key is not None:
                self._clean = {key: clean}
        else:
            clean = self._clean[key]
        return {c: self.sim.add_noise(clean[c], rng) for c in CAMERAS}


def open_sim_devices(sim_rig: SimRig, board: Board, *, seed: int = 0, n_poses: int = 20, **scene_kw):
    """Simulated projector and cameras watching a `CalibrationScene`.

    Returns (projector, {"left": camera, "right": camera}, scene); the devices are not started.
    """
    from fringescan.sim.devices import SimCameraPair, SimClock, SimProjector, SimTiming

    scene = CalibrationScene(sim_rig, board, n_poses=n_poses, seed=seed, **scene_kw)
    clock = SimClock()
    timing = SimTiming()
    projector = SimProjector(sim_rig.projector, clock, timing)
    pair = SimCameraPair(scene, projector, clock, timing, seed=seed,
                         sizes={"left": sim_rig.left.size, "right": sim_rig.right.size})
    return projector, dict(pair.cameras), scene


# --------------------------------------------------------------------------------- writing files
def write_views(out_dir: str | Path, views: list[dict[str, np.ndarray]]) -> list[Path]:
    """Write ``left_NNN.png`` / ``right_NNN.png`` pairs; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, view in enumerate(views):
        for cam in CAMERAS:
            path = out / f"{cam}_{i:03d}.png"
            if not cv2.imwrite(str(path), view[cam]):
                raise OSError(f"{path}: could not write the image")
            paths.append(path)
    return paths


def write_ramp(out_dir: str | Path, ramp: dict[int, dict[str, np.ndarray]]) -> list[Path]:
    """Write ``ramp_LLL_left.png`` / ``ramp_LLL_right.png`` for each level; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for lv, imgs in sorted(ramp.items()):
        for cam, img in imgs.items():
            path = out / f"ramp_{lv:03d}_{cam}.png"
            if not cv2.imwrite(str(path), img):
                raise OSError(f"{path}: could not write the image")
            paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fringescan.sim.boards", description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="folder to write the views into")
    p.add_argument("--views", type=int, default=15)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", nargs=2, type=int, default=(1600, 1200), metavar=("W", "H"))
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--charuco", metavar="SQUARESxSQUARES", help="a ChArUco board instead (needs --marker-mm)")
    p.add_argument("--square-mm", type=float, default=20.0)
    p.add_argument("--marker-mm", type=float, default=None)
    p.add_argument("--dict", default="DICT_5X5_100")
    p.add_argument("--noise", type=float, default=1.5, help="read noise, grey levels")
    p.add_argument("--ramp", action="store_true", help="also write the grey ramp into OUT/ramp")
    p.add_argument("--gamma", type=float, default=2.2, help="projector gamma for the ramp")
    args = p.parse_args(argv)
    from fringescan.core.calibration import parse_board

    board = parse_board(args.charuco or args.board, args.square_mm, charuco=bool(args.charuco),
                        marker_mm=args.marker_mm, dictionary=args.dict)
    rig = SimRig.default(size=tuple(args.size), gamma=args.gamma)
    sim = BoardSimulator(rig, board, ViewOptions(noise_sigma=args.noise))
    _, views = sim.render_views(args.views, args.seed)
    write_views(args.out, views)
    if args.ramp:
        write_ramp(Path(args.out) / "ramp", render_ramp(rig, seed=args.seed, noise_sigma=args.noise))
    (Path(args.out) / "sim_rig.json").write_text(json.dumps(rig.to_json(), indent=1))
    print(f"wrote {args.views} view pairs to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
