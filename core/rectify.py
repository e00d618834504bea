"""Stereo rectification: undistort both cameras onto a common, row-aligned image plane.

After rectification a surface point lies on the same row ``y`` in both images and its left and right
columns give the depth through the disparity.  The rectified left frame is the left camera frame
rotated by ``R1``; everything leaving this module is converted back to the world (left camera) frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from .rig import Rig


@dataclass(frozen=True, eq=False)
class Rectification:
    """Rectifying transforms of one rig (what a user needs to go from and to the raw images).

    R1, R2 : (3, 3) float64, rotations from each camera's frame to its rectified frame.
    P1, P2 : (3, 4) float64, projection matrices of the rectified cameras, in the rectified left frame.
    size : (width, height) of both rectified images, pixels.
    map_left, map_right : pair of (H, W) float32 maps for ``cv2.remap`` (rectified pixel -> raw pixel).
    fast_left, fast_right : the same maps in OpenCV's fixed-point form (twice as fast to remap).
    valid_left, valid_right : (H, W) bool, rectified pixels whose source lies inside the raw image.
    focal_px, baseline_mm : rectified focal length and stereo baseline.
    cx_left, cx_right, cy : rectified principal points, pixels.
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    size: tuple[int, int]
    map_left: tuple[np.ndarray, np.ndarray]
    map_right: tuple[np.ndarray, np.ndarray]
    fast_left: tuple[np.ndarray, np.ndarray] | None = None
    fast_right: tuple[np.ndarray, np.ndarray] | None = None
    valid_left: np.ndarray | None = None
    valid_right: np.ndarray | None = None

    @property
    def focal_px(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline_mm(self) -> float:
        return float(-self.P2[0, 3] / self.P2[0, 0])

    @property
    def cx_left(self) -> float:
        return float(self.P1[0, 2])

    @property
    def cx_right(self) -> float:
        return float(self.P2[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P1[1, 2])

    def maps(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        if camera not in ("left", "right"):
            raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
        return self.map_left if camera == "left" else self.map_right

    def camera_centre_rect(self, camera: str) -> np.ndarray:
        """Centre of a rectified camera in the rectified left frame, (3,) float64 mm."""
        return np.zeros(3) if camera == "left" else np.array([self.baseline_mm, 0.0, 0.0])

    def to_world(self, xyz_rect: np.ndarray) -> np.ndarray:
        """Points from the rectified left frame to the world (left camera) frame; (..., 3) -> (..., 3)."""
        return _rotate_rows(np.asarray(xyz_rect, np.float64), self.R1.T)

    def to_rect(self, xyz_world: np.ndarray) -> np.ndarray:
        """Points from the world frame to the rectified left frame; (..., 3) -> (..., 3)."""
        return _rotate_rows(np.asarray(xyz_world, np.float64), self.R1)

    def project(self, xyz_world: np.ndarray, camera: str) -> np.ndarray:
        """Rectified pixel coordinates (x, y) of world points, (..., 3) -> (..., 2) float64."""
        X = self.to_rect(np.asarray(xyz_world, np.float64))
        P = self.P1 if camera == "left" else self.P2
        h = X @ P[:, :3].T + P[:, 3]
        return h[..., :2] / h[..., 2:3]

    def triangulate(self, x_left: np.ndarray, x_right: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Points from matched rectified columns on row(s) ``y``, in the world frame.

        x_left, x_right, y : broadcastable float arrays, rectified pixels.
        Returns (..., 3) float64 mm; NaN where the disparity is not positive.
        """
        xl, xr, yy = np.broadcast_arrays(np.asarray(x_left, np.float64), np.asarray(x_right, np.float64),
                                         np.asarray(y, np.float64))
        out = np.empty(xl.shape + (3,))
        _triangulate_kernel(np.ascontiguousarray(xl).reshape(-1), np.ascontiguousarray(xr).reshape(-1),
                            np.ascontiguousarray(yy).reshape(-1), self.focal_px, self.baseline_mm, self.cx_left,
                            self.cx_right, self.cy, np.ascontiguousarray(self.R1, np.float64), out.reshape(-1, 3))
        return out

    def unrectify_points(self, xy_rect: np.ndarray, camera: str) -> np.ndarray:
        """Raw (distorted) pixel coordinates of rectified pixel coordinates, (N, 2) -> (N, 2) float64."""
        mx, my = self.maps(camera)
        pts = np.asarray(xy_rect, np.float32).reshape(-1, 1, 2)
        u = cv2.remap(mx, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR, borderValue=np.nan)
        v = cv2.remap(my, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR, borderValue=np.nan)
        return np.concatenate([u, v], axis=1).astype(np.float64).reshape(-1, 2)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _triangulate_kernel(xl, xr, y, f, B, cxl, cxr, cy, R, out):
    # the numpy formulation's operations in its order, per point (4x faster than its temporaries)
    fB = f * B
    for i in range(xl.size):
        a0 = xl[i] - cxl
        d = a0 - (xr[i] - cxr)
        z = fB / d if d > 0 else np.nan
        s = z / f
        a = a0 * s
        b = (y[i] - cy) * s
        for k in range(3):  # world = R1^T (a, b, z)
            out[i, k] = R[0, k] * a + R[1, k] * b + R[2, k] * z


def _rotate_rows(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``X @ M.T`` for (..., 3) points, written out (small products through BLAS are slow here)."""
    out = np.empty(X.shape)
    for k in range(3):
        out[..., k] = M[k, 0] * X[..., 0] + M[k, 1] * X[..., 1] + M[k, 2] * X[..., 2]
    return out


def compute_rectification(rig: Rig, size: tuple[int, int] | None = None) -> Rectification:
    """Rectify the rig's two cameras onto a common image plane.

    Each rectified principal point is chosen separately (no ``CALIB_ZERO_DISPARITY``) so that a
    toed-in rig keeps what each camera sees in the middle of its rectified image; the focal length
    keeps the cameras' own scale (no zoom), so no resolution is lost.

    size : (width, height) of the rectified images; defaults to the left camera's size.
    """
    if not isinstance(rig, Rig):
        raise TypeError(f"rig must be a fringescan.core.rig.Rig, got {type(rig).__name__}")
    size = tuple(int(v) for v in (size or rig.left.size))
    if len(size) != 2 or min(size) <= 0:
        raise ValueError(f"size must be (width, height) > 0, got {size}")
    R1, R2, P1, P2, _Q, _r1, _r2 = cv2.stereoRectify(
        rig.left.K, rig.left.dist, rig.right.K, rig.right.dist, rig.left.size, rig.R, rig.T.reshape(3, 1),
        flags=0, alpha=-1, newImageSize=size)
    if P2[0, 3] >= 0:
        raise ValueError("the right camera must sit to the right of the left one (T mostly along -x "
                         "of X_right = R X_left + T); swap the cameras in rig.json")
    # stereoRectify with alpha < 0 may still shift the principal points off the image: keep each
    # camera's own image centre where it lands, so the subject stays in frame on toed-in rigs.
    P1, P2 = P1.copy(), P2.copy()
    for P, cam, Rr in ((P1, rig.left, R1), (P2, rig.right, R2)):
        c = np.array([[[cam.width / 2.0 - 0.5, cam.height / 2.0 - 0.5]]])
        n = cv2.undistortPoints(c, cam.K, cam.dist, R=Rr).reshape(2)
        P[0, 2] = (size[0] / 2.0 - 0.5) - P[0, 0] * n[0]
    cy = 0.5 * ((size[1] / 2.0 - 0.5) - P1[1, 1] * _centre_ny(rig.left, R1)
                + (size[1] / 2.0 - 0.5) - P2[1, 1] * _centre_ny(rig.right, R2))
    P1[1, 2] = P2[1, 2] = cy
    maps, fast, valid = [], [], []
    for cam, Rr, P in ((rig.left, R1, P1), (rig.right, R2, P2)):
        mx, my = cv2.initUndistortRectifyMap(cam.K, cam.dist, Rr, P[:, :3], size, cv2.CV_32FC1)
        maps.append((mx, my))
        fast.append(cv2.convertMaps(mx, my, cv2.CV_16SC2))
        w, h = cam.size
        valid.append((mx >= 1) & (mx <= w - 2) & (my >= 1) & (my <= h - 2))
    return Rectification(R1=R1, R2=R2, P1=P1, P2=P2, size=size, map_left=maps[0], map_right=maps[1],
                         fast_left=fast[0], fast_right=fast[1], valid_left=valid[0], valid_right=valid[1])


def _centre_ny(cam, Rr) -> float:
    c = np.array([[[cam.width / 2.0 - 0.5, cam.height / 2.0 - 0.5]]])
    return float(cv2.undistortPoints(c, cam.K, cam.dist, R=Rr).reshape(2)[1])


def rectify_image(rect: Rectification, camera: str, image: np.ndarray,
                  interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Remap one raw image of ``camera`` onto its rectified grid; pixels outside the view are 0.

    image : (H, W) or (H, W, 3) array (any dtype cv2.remap takes); returns the same dtype,
    shape (rect.size[1], rect.size[0], ...).
    """
    fast = rect.fast_left if camera == "left" else rect.fast_right
    mx, my = fast if (fast is not None and interpolation == cv2.INTER_LINEAR) else rect.maps(camera)
    return cv2.remap(image, mx, my, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def rectified_valid(rect: Rectification, camera: str, raw_size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: rectified pixels whose source lies inside the raw image (with 1 px margin)."""
    cached = rect.valid_left if camera == "left" else rect.valid_right
    if cached is not None:  # computed for the rig's own camera size
        return cached
    mx, my = rect.maps(camera)
    w, h = raw_size
    return (mx >= 1) & (mx <= w - 2) & (my >= 1) & (my <= h - 2)


def rectify_images(rect: Rectification, camera: str, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Remap several raw images of ``camera`` (e.g. a triplet) onto its rectified grid at once.

    images : {name: (H, W) or (H, W, 3) array}.  Up to four single-channel images of one shape and
    dtype are stacked as the channels of one image and remapped in one call (the source
    coordinates are interpolated once for all of them: about half the time of separate calls);
    the results are then that image's channels, bit-identical to :func:`rectify_image`.
    Anything else is remapped image by image.  Returns {name: rectified image}.
    """
    names = list(images)
    arrs = [np.asarray(images[k]) for k in names]
    if (2 <= len(arrs) <= 4 and all(a.ndim == 2 for a in arrs)
            and len({(a.shape, a.dtype) for a in arrs}) == 1):
        # padded to 4 channels: cv2's 4-channel remap is its fastest (measured 7% under 3 channels)
        stack = arrs + [arrs[-1]] * (4 - len(arrs))
        out = rectify_image(rect, camera, cv2.merge(stack))
        # contiguous planes: the consumers' loops are several times faster on them than on channel views
        return {k: cv2.extractChannel(out, i) for i, k in enumerate(names)}
    return {k: rectify_image(rect, camera, a) for k, a in zip(names, arrs)}
