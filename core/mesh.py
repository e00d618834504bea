"""Triangle mesh of an organised point map: neighbouring pixels connected, broken at depth jumps."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class GridMesh:
    """vertices : (V, 3) float32 mm; faces : (F, 3) int32; colors : (V, 3) uint8;
    uv : (V, 2) float32 texture coordinates in [0, 1] (origin bottom-left, OBJ convention)
    of the vertex's pixel in the map's image."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    uv: np.ndarray


def grid_mesh(xyz: np.ndarray, valid: np.ndarray, colors: np.ndarray | None = None,
              max_edge_factor: float = 4.0) -> GridMesh:
    """Two triangles per 2x2 block of valid pixels whose edges are not depth jumps.

    xyz : (H, W, 3) float mm (NaN allowed where invalid).  valid : (H, W) bool.
    colors : optional (H, W, 3) uint8.
    max_edge_factor : an edge longer than this many times the median edge of the map is a jump.
    """
    xyz = np.asarray(xyz)
    h, w = valid.shape
    if xyz.shape != (h, w, 3):
        raise ValueError(f"xyz must be (H, W, 3) matching valid {valid.shape}, got {xyz.shape}")
    valid = valid & np.all(np.isfinite(xyz), axis=2)
    index = np.full((h, w), -1, np.int64)
    index[valid] = np.arange(int(valid.sum()))
    verts = xyz[valid].astype(np.float32)
    cols = (colors[valid] if colors is not None else np.full((verts.shape[0], 3), 200, np.uint8)).astype(np.uint8)
    ys, xs = np.nonzero(valid)
    uv = np.stack([(xs + 0.5) / w, 1.0 - (ys + 0.5) / h], 1).astype(np.float32)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    P = xyz.astype(np.float64)

    def elen(p, q):
        return np.linalg.norm(p - q, axis=2)

    pa, pb, pc, pd = P[:-1, :-1], P[:-1, 1:], P[1:, :-1], P[1:, 1:]
    e_ab, e_ac, e_bc = elen(pa, pb), elen(pa, pc), elen(pb, pc)
    e_bd, e_cd = elen(pb, pd), elen(pc, pd)
    both = (a >= 0) & (b >= 0)
    med = np.nanmedian(e_ab[both]) if both.any() else np.nan
    if not np.isfinite(med) or med <= 0:
        return GridMesh(verts, np.zeros((0, 3), np.int32), cols, uv)
    lim = max_edge_factor * med * np.sqrt(2.0)
    with np.errstate(invalid="ignore"):
        t1 = (a >= 0) & (b >= 0) & (c >= 0) & (e_ab < lim) & (e_ac < lim) & (e_bc < lim)
        t2 = (b >= 0) & (d >= 0) & (c >= 0) & (e_bd < lim) & (e_cd < lim) & (e_bc < lim)
    f1 = np.stack([a[t1], c[t1], b[t1]], 1)
    f2 = np.stack([b[t2], c[t2], d[t2]], 1)
    faces = np.concatenate([f1, f2]).astype(np.int32)
    return GridMesh(verts, faces, cols, uv)


def stereo_mesh(left_xyz: np.ndarray, left_valid: np.ndarray, left_texture: np.ndarray,
                right_xyz: np.ndarray | None = None, right_only: np.ndarray | None = None,
                right_texture: np.ndarray | None = None, max_edge_factor: float = 4.0) -> tuple[GridMesh, np.ndarray]:
    """The left map's grid mesh, plus the surface only the right camera saw, from the right map.

    left_xyz, left_valid, left_texture : the left camera's (H, W, 3) points, (H, W) validity and
    (H, W, 3) uint8 texture; right_xyz, right_texture : the right camera's, on a grid of the same size.
    right_only : (H, W) bool, the right map's pixels no left pixel holds: meshed grown by one pixel
    into the right map's points, so that the two parts meet without a gap.
    Returns the mesh and its texture, the two images side by side (the left one's uv in the left half).
    """
    mesh = grid_mesh(left_xyz, left_valid, left_texture, max_edge_factor)
    if right_xyz is None or right_only is None or right_texture is None or not np.any(right_only):
        return mesh, np.asarray(left_texture)
    if right_xyz.shape != left_xyz.shape or right_only.shape != left_valid.shape:
        raise ValueError(f"the right map {right_xyz.shape} must match the left one {left_xyz.shape}")
    import cv2

    grown = cv2.dilate(right_only.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    right = grid_mesh(right_xyz, grown & np.all(np.isfinite(right_xyz), axis=2), right_texture, max_edge_factor)
    uv_l = mesh.uv * np.array([0.5, 1.0], np.float32)
    uv_r = right.uv * np.array([0.5, 1.0], np.float32) + np.array([0.5, 0.0], np.float32)
    merged = GridMesh(np.concatenate([mesh.vertices, right.vertices]),
                      np.concatenate([mesh.faces, right.faces + len(mesh.vertices)]).astype(np.int32),
                      np.concatenate([mesh.colors, right.colors]), np.concatenate([uv_l, uv_r]))
    return merged, np.concatenate([np.asarray(left_texture), np.asarray(right_texture)], axis=1)
