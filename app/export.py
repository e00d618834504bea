"""Point cloud and mesh files: binary little-endian PLY (read and write), OBJ + MTL + texture PNG."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .core.mesh import GridMesh
from .core.records import PointCloud

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}


def _atomic_write(path: Path, chunks: list[bytes]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.writelines(chunks)
    os.replace(tmp, path)


def write_ply(path: str | os.PathLike, cloud: PointCloud) -> None:
    """Write a cloud as binary little-endian PLY: float x y z (mm), uchar red green blue
    (and uchar source when the cloud has one).  The file appears whole or not at all."""
    path = Path(path)
    n = len(cloud)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if cloud.source is not None:
        fields.append(("source", "u1"))
    rec = np.empty(n, dtype=fields)
    pts = np.asarray(cloud.points, np.float32)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    col = np.asarray(cloud.colors, np.uint8)
    rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    props = "".join(f"property {'float' if t == '<f4' else 'uchar'} {name}\n" for name, t in fields)
    if cloud.source is not None:
        rec["source"] = np.asarray(cloud.source, np.uint8)
    header = (f"ply\nformat binary_little_endian 1.0\ncomment fringescan point cloud, mm, left camera frame\n"
              f"element vertex {n}\n{props}end_header\n").encode("ascii")
    _atomic_write(path, [header, rec.tobytes()])


def read_ply(path: str | os.PathLike) -> PointCloud:
    """Read the vertices of a PLY file (binary little-endian or ASCII) as a PointCloud.

    Needs x, y, z; red, green, blue default to 255; a ``source`` property is kept when present.
    Raises ValueError naming the file when it is not a PLY this reader understands.
    """
    path = Path(path)
    with open(path, "rb") as f:
        data = f.read()
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: PLY header has no end_header")
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements, current = None, [], None
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            current = (tok[1], int(tok[2]), [])
            elements.append(current)
        elif tok[0] == "property":
            if current is None:
                raise ValueError(f"{path}: PLY property before any element")
            if tok[1] == "list":
                current[2].append((tok[-1], None))
            else:
                if tok[1] not in _PLY_TYPES:
                    raise ValueError(f"{path}: unknown PLY property type {tok[1]!r}")
                current[2].append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt not in ("binary_little_endian", "ascii"):
        raise ValueError(f"{path}: PLY format {fmt!r} not supported (binary_little_endian or ascii)")
    if not elements or elements[0][0] != "vertex":
        raise ValueError(f"{path}: PLY file has no vertex element first")
    _, count, props = elements[0]
    if any(t is None for _, t in props):
        raise ValueError(f"{path}: list properties on vertices are not supported")
    dtype = np.dtype([(n, t) for n, t in props])
    if fmt == "ascii":
        rows = data[body_start:].decode("ascii").split("\n")[:count]
        arr = np.loadtxt(rows, ndmin=2) if count else np.zeros((0, len(props)))
        rec = np.empty(count, dtype)
        for i, (n, _) in enumerate(props):
            rec[n] = arr[:, i]
    else:
        need = dtype.itemsize * count
        if len(data) - body_start < need:
            raise ValueError(f"{path}: PLY file truncated ({len(data) - body_start} of {need} vertex bytes)")
        rec = np.frombuffer(data, dtype, count=count, offset=body_start)
    names = rec.dtype.names
    for k in ("x", "y", "z"):
        if k not in names:
            raise ValueError(f"{path}: PLY vertices lack property {k!r}")
    pts = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float32)
    if all(k in names for k in ("red", "green", "blue")):
        col = np.stack([rec["red"], rec["green"], rec["blue"]], 1).astype(np.uint8)
    else:
        col = np.full((count, 3), 255, np.uint8)
    src = np.asarray(rec["source"], np.uint8) if "source" in names else None
    return PointCloud(pts, col, src)


def write_mesh_ply(path: str | os.PathLike, mesh: GridMesh) -> None:
    """Binary little-endian PLY mesh: float x y z, uchar red green blue per vertex; int faces."""
    path = Path(path)
    v = np.empty(len(mesh.vertices), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                            ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    v["x"], v["y"], v["z"] = mesh.vertices[:, 0], mesh.vertices[:, 1], mesh.vertices[:, 2]
    v["red"], v["green"], v["blue"] = mesh.colors[:, 0], mesh.colors[:, 1], mesh.colors[:, 2]
    f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = mesh.faces
    header = (f"ply\nformat binary_little_endian 1.0\ncomment fringescan mesh, mm, left camera frame\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n").encode("ascii")
    _atomic_write(path, [header, v.tobytes(), f.tobytes()])


def write_obj(path: str | os.PathLike, mesh: GridMesh, texture: np.ndarray) -> None:
    """OBJ with an MTL and a PNG texture beside it (``NAME.obj``, ``NAME.mtl``, ``NAME.png``).

    texture : (H, W, 3) uint8 RGB image the mesh's uv coordinates refer to.
    """
    import cv2

    path = Path(path)
    stem = path.with_suffix("")
    png, mtl = stem.with_suffix(".png"), stem.with_suffix(".mtl")
    tex = np.asarray(texture)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
        raise ValueError(f"texture must be (H, W, 3) uint8, got {tex.shape} {tex.dtype}")
    if not cv2.imwrite(str(png), np.ascontiguousarray(tex[..., ::-1])):
        raise OSError(f"{png}: could not write the texture image")
    _atomic_write(mtl, [f"newmtl fringescan\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {png.name}\n".encode()])
    vs = "".join(f"v {a:.4f} {b:.4f} {c:.4f}\n" for a, b, c in mesh.vertices.tolist())
    vts = "".join(f"vt {a:.6f} {b:.6f}\n" for a, b in mesh.uv.tolist())
    fs = "".join(f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in (mesh.faces + 1).tolist())
    _atomic_write(path, [f"mtllib {mtl.name}\nusemtl fringescan\n".encode(), vs.encode(), vts.encode(), fs.encode()])
