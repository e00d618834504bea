"""Calibrated stereo rig: two pinhole cameras with OpenCV distortion, right pose relative to left."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VALID_DIST_LENGTHS = (4, 5, 8, 12, 14)


def _finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} holds NaN or infinite values")


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One pinhole camera.

    K : (3, 3) float64, pixels.  dist : (n,) float64, OpenCV order, n in 4, 5, 8, 12, 14.
    size : (width, height) in pixels.
    """

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {K.shape}")
        _finite("K", K)
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise ValueError("K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        if dist.size not in VALID_DIST_LENGTHS:
            raise ValueError(f"dist must have 4, 5, 8, 12 or 14 coefficients, got {dist.size}")
        _finite("dist", dist)
        size = tuple(int(v) for v in self.size)
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"size must be [width, height] > 0, got {self.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "size", size)

    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]


@dataclass(frozen=True, eq=False)
class Rig:
    """Stereo rig in millimetres; world frame = left camera frame.

    R : (3, 3) rotation, T : (3,) mm, with ``X_right = R @ X_left + T`` (cv2.stereoCalibrate).
    response_lut : optional (256,) float64 in 0..1, the projector's measured response.
    """

    left: CameraModel
    right: CameraModel
    R: np.ndarray
    T: np.ndarray
    response_lut: np.ndarray | None = None

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64)
        T = np.asarray(self.T, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3):
            raise ValueError(f"R must be 3x3, got shape {R.shape}")
        _finite("R", R)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.999999:
            raise ValueError("R is not a rotation (R @ R.T != I or det(R) != 1)")
        if T.shape != (3,):
            raise ValueError(f"T must have 3 values, got shape {T.shape}")
        _finite("T", T)
        if np.linalg.norm(T) <= 0:
            raise ValueError("T is zero: the cameras must not share a centre")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "T", T)
        if self.response_lut is not None:
            lut = np.asarray(self.response_lut, dtype=np.float64).reshape(-1)
            if lut.shape != (256,):
                raise ValueError(f"projector.response_lut must have 256 entries, got {lut.size}")
            _finite("projector.response_lut", lut)
            if lut.min() < 0 or lut.max() > 1 or np.any(np.diff(lut) < 0):
                raise ValueError("projector.response_lut must be non-decreasing values in 0..1")
            object.__setattr__(self, "response_lut", lut)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def right_centre(self) -> np.ndarray:
        """Centre of the right camera in the world (left) frame, mm."""
        return -self.R.T @ self.T
