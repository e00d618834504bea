"""Triangle meshes for the simulator: the record, OBJ loading, subdivision, smoothing, normals."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True, eq=False)
class Mesh:
    """A textured triangle mesh.

    vertices : (V, 3) float64 mm (left camera frame once placed by a scene).
    faces : (F, 3) int32 vertex indices.  uv : (V, 2) float32 texture coordinates in 0..1, v up
    (OBJ convention: v = 0 is the bottom row of the texture).  texture : (h, w, 3) uint8 RGB albedo.
    normals : (V, 3) float32 unit vertex normals or None (then computed by `vertex_normals`).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, np.float64)
        f = np.asarray(self.faces, np.int32)
        uv = np.asarray(self.uv, np.float32)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"vertices must be (V, 3) with V > 0, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"faces must be (F, 3) with F > 0, got {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"faces index vertices outside 0..{len(v) - 1}")
        if uv.shape != (len(v), 2):
            raise ValueError(f"uv must be (V, 2) = ({len(v)}, 2), got {uv.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("vertices hold NaN or infinite values")
        tex = np.asarray(self.texture)
        if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
            raise ValueError(f"texture must be (h, w, 3) uint8, got {tex.shape} {tex.dtype}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "uv", uv)
        if self.normals is not None:
            object.__setattr__(self, "normals", np.asarray(self.normals, np.float32).reshape(len(v), 3))

    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float32 unit normals: given ones, else area-weighted face normals."""
        if self.normals is not None:
            return self.normals
        return vertex_normals(self.vertices, self.faces)

    def transformed(self, R: np.ndarray, t: np.ndarray) -> Mesh:
        """The mesh moved rigidly: ``X' = R @ X + t`` (normals rotated)."""
        n = None if self.normals is None else (self.normals @ np.asarray(R, np.float64).T).astype(np.float32)
        return Mesh(self.vertices @ np.asarray(R).T + np.asarray(t), self.faces, self.uv, self.texture, n)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 area-weighted vertex normals of a triangle mesh (right-hand winding)."""
    v = np.asarray(vertices, np.float64)
    tri = v[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    idx = np.asarray(faces, np.int64).T.reshape(-1)          # corners, grouped by corner slot
    w = np.tile(fn, (3, 1))
    n = np.stack([np.bincount(idx, weights=w[:, c], minlength=len(v)) for c in range(3)], 1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.maximum(norm, 1e-12)).astype(np.float32)


def load_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read a triangle OBJ with texture coordinates.

    Returns positions (P, 3) float64, uvs (U, 2) float64, position faces (F, 3) int32 and uv
    faces (F, 3) int32 (separate index spaces, as OBJ stores them).
    """
    path = Path(path)
    pos, uvs, fp, ft = [], [], [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            if line.startswith("v "):
                pos.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("vt "):
                uvs.append([float(x) for x in line.split()[1:3]])
            elif line.startswith("f "):
                corners = line.split()[1:]
                if len(corners) != 3:
                    raise ValueError(f"{path}:{lineno}: only triangles are supported, got {len(corners)} corners")
                parts = [c.split("/") for c in corners]
                if any(len(p) < 2 or not p[1] for p in parts):
                    raise ValueError(f"{path}:{lineno}: face without texture coordinates")
                fp.append([int(p[0]) - 1 for p in parts])
                ft.append([int(p[1]) - 1 for p in parts])
    if not pos or not fp:
        raise ValueError(f"{path}: no vertices or faces")
    return (np.array(pos), np.array(uvs), np.array(fp, np.int32), np.array(ft, np.int32))


def midpoint_subdivide(values: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into four at its edge midpoints.

    values : (N, D) per-vertex data (positions or uvs); faces : (F, 3) int32.
    Returns (values (N + E, D), faces (4F, 3)); the new vertex of an edge is shared by both faces.
    The new faces' order depends only on ``faces``, so two index spaces (positions and uvs)
    subdivided with faces of the same shape stay corner-for-corner consistent.
    """
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e_sorted = np.sort(e, axis=1)
    uniq, inv = np.unique(e_sorted, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n = len(values)
    mids = 0.5 * (values[uniq[:, 0]] + values[uniq[:, 1]])
    F = len(f)
    m01, m12, m20 = (n + inv[:F], n + inv[F:2 * F], n + inv[2 * F:])
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    new = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                          np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])
    return np.concatenate([values, mids]), new.astype(np.int32)


def taubin_smooth(vertices: np.ndarray, faces: np.ndarray, iterations: int = 10,
                  lam: float = 0.5, mu: float = -0.53) -> np.ndarray:
    """Taubin lambda/mu smoothing (low-pass without shrinking); boundary vertices stay fixed."""
    v = np.asarray(vertices, np.float64).copy()
    f = np.asarray(faces, np.int64)
    n = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    # an edge used by one face only is a boundary edge
    und = A + A.T
    boundary_edges = (und == 1).tocoo()
    boundary = np.zeros(n, bool)
    boundary[boundary_edges.row] = True
    adj = (und > 0).astype(np.float64)
    deg = np.asarray(adj.sum(axis=1)).reshape(-1)
    W = sp.diags(1.0 / np.maximum(deg, 1)) @ adj
    move = (~boundary).astype(np.float64)[:, None]
    for _ in range(iterations):
        for step in (lam, mu):
            v += step * move * (W @ v - v)
    return v
