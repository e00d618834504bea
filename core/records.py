"""Records shared by every layer: a camera's image triplet, a stereo frame, a point cloud."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

IMAGE_DTYPES = (np.uint8, np.uint16)


@dataclass(frozen=True, eq=False)
class Triplet:
    """One camera's three images of one capture instant, as captured (distorted, not rectified).

    pos, neg, white : (H, W) or (H, W, 3) uint8 or uint16 ndarrays, all the same shape and dtype.
    """

    pos: np.ndarray
    neg: np.ndarray
    white: np.ndarray

    def __post_init__(self) -> None:
        shapes = {a.shape for a in (self.pos, self.neg, self.white)}
        dtypes = {a.dtype for a in (self.pos, self.neg, self.white)}
        if len(shapes) != 1 or len(dtypes) != 1:
            raise ValueError(f"triplet images differ in shape or dtype: {shapes} {dtypes}")
        if self.pos.dtype not in IMAGE_DTYPES:
            raise ValueError(f"triplet images must be uint8 or uint16, got {self.pos.dtype}")
        if self.pos.ndim not in (2, 3) or (self.pos.ndim == 3 and self.pos.shape[2] != 3):
            raise ValueError(f"triplet images must be (H, W) or (H, W, 3), got {self.pos.shape}")

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.pos.shape[1], self.pos.shape[0]

    def items(self):
        return (("pos", self.pos), ("neg", self.neg), ("white", self.white))


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """Both cameras' triplets of capture instant ``index``; meta is free JSON-able data (t, ...)."""

    index: int
    left: Triplet
    right: Triplet
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """points : (N, 3) float32 mm, world (left camera) frame; colors : (N, 3) uint8 RGB.

    source : optional (N,) uint8, 0 = left camera, 1 = right, 2 = sparse/stereo.
    """

    points: np.ndarray
    colors: np.ndarray
    source: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {self.points.shape}")
        if self.colors.shape != self.points.shape:
            raise ValueError(f"colors must be (N, 3) like points, got {self.colors.shape}")

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @staticmethod
    def empty() -> "PointCloud":
        return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))


@dataclass(frozen=True, eq=False)
class DenseMaps:
    """One camera's dense reconstruction, organised on that camera's rectified image grid.

    xyz : (H, W, 3) float32 mm in the world (left camera) frame, NaN where invalid.
    texture : (H, W, 3) uint8 RGB from the white image.  valid : (H, W) bool.
    """

    xyz: np.ndarray
    texture: np.ndarray
    valid: np.ndarray
