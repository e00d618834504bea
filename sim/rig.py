"""The simulated rig: two distorted pinhole cameras and a pinhole projector, in the left camera's frame.

World frame = the left camera's frame (OpenCV: x right, y down, z forward), millimetres.  Every pose
follows ``X_device = R @ X_left + T``.  `SimRig.to_rig()` gives what a calibration would put in
rig.json: the cameras only (the projector stays unknown to the reconstruction).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from fringescan.core.rig import CameraModel, Rig


def rotation_xyz(rx_rad: float, ry_rad: float, rz_rad: float) -> np.ndarray:
    """(3, 3) float64 rotation ``Rz @ Ry @ Rx`` (angles in radians)."""
    cx, sx = math.cos(rx_rad), math.sin(rx_rad)
    cy, sy = math.cos(ry_rad), math.sin(ry_rad)
    cz, sz = math.cos(rz_rad), math.sin(rz_rad)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def look_at(centre: np.ndarray, target: np.ndarray, roll_rad: float = 0.0,
            down: np.ndarray | None = None) -> np.ndarray:
    """World-to-device rotation (3, 3) for a device at ``centre`` whose z axis points at ``target``.

    The device's y axis is as close as possible to ``down`` (image rows go down), then rolled by
    ``roll_rad`` about the optical axis.
    """
    down = np.array([0.0, 1.0, 0.0]) if down is None else np.asarray(down, float)
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: device axes in world coordinates
    return rotation_xyz(0.0, 0.0, roll_rad) @ R


def apply_rows(X: np.ndarray, M: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """``X @ M.T + t`` for tall (..., 3) arrays without BLAS (a (N, 3) x (3, 3) product is slower
    through a multi-threaded BLAS on a loaded machine than this plain loop)."""
    X = np.asarray(X, np.float64)
    out = np.einsum("...j,kj->...k", X, np.asarray(M, np.float64))
    if t is not None:
        out += np.asarray(t, np.float64)
    return out


def _rotation(name: str, R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"{name} must be a finite 3x3 matrix, got shape {R.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.999999:
        raise ValueError(f"{name} is not a rotation (R @ R.T != I or det(R) != 1)")
    return R


@dataclass(frozen=True, eq=False)
class ProjectorModel:
    """A pinhole projector (no distortion) showing vertical fringes.

    K : (3, 3) float64, projector pixels.  size : (width, height) projector pixels.
    R, T : pose, ``X_proj = R @ X_left + T`` (mm).
    period_px : fringe period in projector pixels; the phase of projector column x (pixel centres
        at 0..width-1) is ``2 pi x / period_px + phase0_rad``.
    gamma : emitted = command ** gamma (1 = linear).  precompensated : the patterns were passed
        through the inverse response before display, so the emitted light is sinusoidal again
        (up to 8-bit quantisation of the commands).
    black_level : emitted light for command 0, as a fraction of white (LCD leakage).
    defocus_px : Gaussian blur sigma of the projected image, projector pixels.
    pixelated : show the pattern as square projector pixels (True) or as a continuous sinusoid
        sampled at any x (False, the default: the phase then follows the geometry exactly).
    levels : command quantisation levels (256 = 8-bit projector; 0 = continuous).
    reference_distance_mm : distance at which white on a frontal albedo-1 surface gives the
        camera's exposure level (inverse-square fall-off around it).
    """

    K: np.ndarray
    size: tuple[int, int]
    R: np.ndarray
    T: np.ndarray
    period_px: float = 10.0
    phase0_rad: float = 0.0
    gamma: float = 1.0
    precompensated: bool = False
    black_level: float = 0.002
    defocus_px: float = 0.5
    pixelated: bool = False
    levels: int = 256
    reference_distance_mm: float = 700.0

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"projector K must be a finite 3x3 matrix with fx, fy > 0, got {K}")
        size = tuple(int(v) for v in self.size)
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"projector size must be (width, height) > 0, got {self.size}")
        T = np.asarray(self.T, dtype=np.float64).reshape(-1)
        if T.shape != (3,) or not np.all(np.isfinite(T)):
            raise ValueError(f"projector T must hold 3 finite values, got {self.T}")
        if not (self.period_px > 0 and math.isfinite(self.period_px)):
            raise ValueError(f"period_px must be > 0, got {self.period_px}")
        if not (self.gamma > 0 and math.isfinite(self.gamma)):
            raise ValueError(f"gamma must be > 0, got {self.gamma}")
        if not 0 <= self.black_level < 1:
            raise ValueError(f"black_level must be in [0, 1), got {self.black_level}")
        if self.defocus_px < 0:
            raise ValueError(f"defocus_px must be >= 0, got {self.defocus_px}")
        if self.levels < 0 or self.levels == 1:
            raise ValueError(f"levels must be 0 (continuous) or >= 2, got {self.levels}")
        if self.reference_distance_mm <= 0:
            raise ValueError(f"reference_distance_mm must be > 0, got {self.reference_distance_mm}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "R", _rotation("projector R", self.R))
        object.__setattr__(self, "T", T)

    @property
    def centre(self) -> np.ndarray:
        """Projector centre in the left camera frame, (3,) mm."""
        return -self.R.T @ self.T

    @property
    def axis_direction(self) -> np.ndarray:
        """Unit direction of the projector's y axis in the left camera frame: with vertical fringes,
        every fringe plane contains the line through `centre` along it."""
        return self.R.T @ np.array([0.0, 1.0, 0.0])

    def project(self, X: np.ndarray) -> np.ndarray:
        """Projector pixel coordinates (..., 2) float64 of points X (..., 3) mm in the left frame."""
        uvw = apply_rows(apply_rows(X, self.R, self.T), self.K)
        with np.errstate(divide="ignore", invalid="ignore"):
            return uvw[..., :2] / uvw[..., 2:3]

    def phase_of_column(self, x_px: np.ndarray) -> np.ndarray:
        """Fringe phase (radians, unwrapped) of projector column coordinate x_px."""
        return 2.0 * np.pi * np.asarray(x_px, np.float64) / self.period_px + self.phase0_rad

    def response(self, command: np.ndarray) -> np.ndarray:
        """Emitted light (0..1) for a command level (0..1): black level + gamma curve."""
        c = np.clip(np.asarray(command, np.float64), 0.0, 1.0)
        return self.black_level + (1.0 - self.black_level) * c ** self.gamma

    def response_lut(self) -> np.ndarray:
        """(256,) float64: the true response, entry i for command i/255 (what a calibration measures)."""
        return self.response(np.arange(256) / 255.0)

    def to_json(self) -> dict:
        return {"K": self.K.tolist(), "size": list(self.size), "R": self.R.tolist(), "T": self.T.tolist(),
                "period_px": self.period_px, "phase0_rad": self.phase0_rad, "gamma": self.gamma,
                "precompensated": self.precompensated, "black_level": self.black_level,
                "defocus_px": self.defocus_px, "pixelated": self.pixelated, "levels": self.levels,
                "reference_distance_mm": self.reference_distance_mm,
                "axis": {"point": self.centre.tolist(), "direction": self.axis_direction.tolist()}}

    @staticmethod
    def from_json(d: dict) -> ProjectorModel:
        keys = ("K", "size", "R", "T", "period_px", "phase0_rad", "gamma", "precompensated",
                "black_level", "defocus_px", "pixelated", "levels", "reference_distance_mm")
        return ProjectorModel(**{k: d[k] for k in keys if k in d})


def _camera_json(c: CameraModel) -> dict:
    return {"K": c.K.tolist(), "dist": c.dist.tolist(), "size": list(c.size)}


@dataclass(frozen=True, eq=False)
class SimRig:
    """Two cameras and a projector.  R, T: right camera pose, ``X_right = R @ X_left + T`` (mm).

    subject_distance_mm : where scenes place their subject, along the rig's mid line (the point
    ``subject_point`` in the left frame).
    """

    left: CameraModel
    right: CameraModel
    R: np.ndarray
    T: np.ndarray
    projector: ProjectorModel
    subject_point: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 700.0]))

    def __post_init__(self) -> None:
        # Rig validates the stereo pair (rotation, non-zero baseline) with its own messages.
        rig = Rig(self.left, self.right, self.R, self.T)
        object.__setattr__(self, "R", rig.R)
        object.__setattr__(self, "T", rig.T)
        sp = np.asarray(self.subject_point, np.float64).reshape(-1)
        if sp.shape != (3,) or not np.all(np.isfinite(sp)):
            raise ValueError(f"subject_point must hold 3 finite values, got {self.subject_point}")
        object.__setattr__(self, "subject_point", sp)

    def camera(self, name: str) -> CameraModel:
        if name not in ("left", "right"):
            raise ValueError(f"camera must be 'left' or 'right', got {name!r}")
        return self.left if name == "left" else self.right

    def pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(R, T) of camera ``name``: ``X_cam = R @ X_left + T``."""
        if name == "left":
            return np.eye(3), np.zeros(3)
        if name == "right":
            return self.R, self.T
        raise ValueError(f"camera must be 'left' or 'right', got {name!r}")

    def to_rig(self, measured_response: bool = False) -> Rig:
        """The calibrated rig as rig.json holds it; with ``measured_response`` the projector's true
        response LUT is included (as a ramp calibration would measure it)."""
        lut = self.projector.response_lut() if measured_response else None
        return Rig(self.left, self.right, self.R, self.T, response_lut=lut)

    def camera_period_px(self, name: str = "left") -> float:
        """Approximate fringe period in camera ``name``'s pixels on a frontal surface at the subject."""
        Rc, Tc = self.pose(name)
        P = self.subject_point
        d = self.projector.R.T @ np.array([1.0, 0.0, 0.0])  # projector x direction in world
        Xp = P @ self.projector.R.T + self.projector.T
        # world step for one projector pixel at the subject's depth from the projector
        step_mm = Xp[2] / self.projector.K[0, 0]
        cam = self.camera(name)
        z_cam = (Rc @ P + Tc)[2]
        # only the component across the camera's rows matters (fringes are near vertical)
        step_cam_px = step_mm * cam.K[0, 0] / z_cam * np.linalg.norm((Rc @ d)[:2])
        return float(self.projector.period_px * step_cam_px)

    def with_projector(self, **changes) -> SimRig:
        return replace(self, projector=replace(self.projector, **changes))

    def to_json(self) -> dict:
        return {"format": "fringescan-simrig/1", "units": "mm",
                "cameras": {"left": _camera_json(self.left), "right": _camera_json(self.right)},
                "R": self.R.tolist(), "T": self.T.tolist(), "projector": self.projector.to_json(),
                "subject_point": self.subject_point.tolist()}

    @staticmethod
    def from_json(d: dict) -> SimRig:
        cams = {k: CameraModel(np.array(v["K"]), np.array(v["dist"]), tuple(v["size"]))
                for k, v in d["cameras"].items()}
        return SimRig(cams["left"], cams["right"], np.array(d["R"]), np.array(d["T"]),
                      ProjectorModel.from_json(d["projector"]), np.array(d["subject_point"]))

    @staticmethod
    def default(size: tuple[int, int] = (1600, 1200), focal_px: float | None = None,
                baseline_mm: float = 180.0, toe_in_deg: float = 7.0, subject_distance_mm: float = 700.0,
                distortion: tuple[float, ...] | None = (-0.08, 0.12, 0.0004, -0.0003, 0.0),
                projector_size: tuple[int, int] = (1280, 800), projector_focal_px: float = 2200.0,
                projector_offset_mm: tuple[float, float, float] = (0.0, -80.0, 10.0),
                projector_roll_deg: float = 1.5, period_px: float | None = None,
                period_camera_px: float | None = None, **projector_kw) -> SimRig:
        """A rig like the paper's: 1600x1200 cameras (16 mm lens, 5.86 um pixels: f = 2730 px at that
        size, scaled with the width), ``baseline_mm`` apart along the left camera's x, each turned
        towards the subject by ``toe_in_deg`` (0 = parallel; the optical axes meet at the subject for
        atan(baseline / 2 / distance), 7.3 degrees by default; more turns it off-centre), the subject ``subject_distance_mm``
        ahead of the baseline's midpoint, the projector above the midpoint (``projector_offset_mm``
        in the rig frame, x right, y down, z forward) looking at the subject, rolled slightly.

        The fringe period is ``period_px`` projector pixels, or chosen so a fringe is about
        ``period_camera_px`` left-camera pixels on the subject (default 12).  Other keywords go to
        `ProjectorModel` (gamma, precompensated, defocus_px, phase0_rad, ...).
        """
        w, h = int(size[0]), int(size[1])
        if min(w, h) <= 0:
            raise ValueError(f"size must be (width, height) > 0, got {size}")
        if baseline_mm <= 0:
            raise ValueError(f"baseline_mm must be > 0, got {baseline_mm}")
        if not 0 <= abs(toe_in_deg) < 45:
            raise ValueError(f"toe_in_deg must be in (-45, 45), got {toe_in_deg}")
        if subject_distance_mm <= 0:
            raise ValueError(f"subject_distance_mm must be > 0, got {subject_distance_mm}")
        if period_px is not None and period_camera_px is not None:
            raise ValueError("give period_px or period_camera_px, not both")
        f = float(focal_px) if focal_px is not None else 2730.0 * w / 1600.0
        dist = np.zeros(5) if distortion is None else np.asarray(distortion, np.float64)
        # slightly different lenses and principal points, as real cameras have
        K_l = np.array([[f, 0, (w - 1) / 2 + 0.012 * w], [0, f * 1.0003, (h - 1) / 2 - 0.008 * h], [0, 0, 1]])
        K_r = np.array([[f * 1.002, 0, (w - 1) / 2 - 0.01 * w], [0, f * 1.0025, (h - 1) / 2 + 0.006 * h],
                        [0, 0, 1]])
        dist_r = dist * np.array([1.06, 0.93, 1.0, 1.0, 1.0])[: dist.size] if dist.size >= 2 else dist
        left = CameraModel(K_l, dist, (w, h))
        right = CameraModel(K_r, dist_r, (w, h))

        # Rig frame B: origin at the left centre, x along the baseline, z forward.
        toe = math.radians(toe_in_deg)
        R_lB = rotation_xyz(0.0, -toe, 0.0)        # left turned towards +x (the subject)
        R_rB = rotation_xyz(0.004, toe, -0.003)    # right turned towards -x, slight mounting error
        C_r = np.array([baseline_mm, 0.0015 * baseline_mm, -0.004 * baseline_mm])
        subject_B = np.array([baseline_mm / 2, 0.0, subject_distance_mm])
        # left frame from B: X_left = R_lB @ X_B
        R = R_rB @ R_lB.T
        T = -R_rB @ C_r
        C_p_B = np.array([baseline_mm / 2, 0.0, 0.0]) + np.asarray(projector_offset_mm, np.float64)
        R_pB = look_at(C_p_B, subject_B + np.array([6.0, 0.0, 0.0]), math.radians(projector_roll_deg))
        R_p = R_pB @ R_lB.T
        C_p = R_lB @ C_p_B
        T_p = -R_p @ C_p
        pw, ph = int(projector_size[0]), int(projector_size[1])
        # projector lenses throw upwards: principal point below the image centre
        K_p = np.array([[projector_focal_px, 0, (pw - 1) / 2], [0, projector_focal_px, (ph - 1) / 2 + 0.08 * ph],
                        [0, 0, 1]])
        subject = R_lB @ subject_B
        if period_px is None:
            proj = ProjectorModel(K_p, (pw, ph), R_p, T_p, period_px=10.0, reference_distance_mm=
                                  float(np.linalg.norm(subject - C_p)), **projector_kw)
            rig = SimRig(left, right, R, T, proj, subject)
            want = 12.0 if period_camera_px is None else float(period_camera_px)
            if want <= 0:
                raise ValueError(f"period_camera_px must be > 0, got {period_camera_px}")
            return rig.with_projector(period_px=10.0 * want / rig.camera_period_px("left"))
        proj = ProjectorModel(K_p, (pw, ph), R_p, T_p, period_px=float(period_px),
                              reference_distance_mm=float(np.linalg.norm(subject - C_p)), **projector_kw)
        return SimRig(left, right, R, T, proj, subject)
