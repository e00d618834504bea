"""Scenes the simulated rig scans: a plane, a sphere, the james head, a moving head.

``make_scene(name, rig=None, seed=0, **kw)`` returns a scene; ``scene.mesh_at(t)`` gives its
`Mesh` at time t (frames, float allowed) in the left camera frame, mm.  A moving scene keeps the
same topology at every t (vertex i is the same material point).  Scenes are placed around the
rig's ``subject_point`` (default rig: 700 mm ahead of the baseline's midpoint) and face the
midpoint between the two cameras; ``seed`` varies the pose (and the plane/sphere texture).
Plane and sphere carry their analytic surface (`PlaneScene.plane_at`, `SphereScene.sphere_at`).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from fringescan.sim.mesh import (
    Mesh,
    load_obj,
    midpoint_subdivide,
    taubin_smooth,
    vertex_normals,
)
from fringescan.sim.rig import SimRig, apply_rows, rotation_xyz

SCENES = ("plane", "sphere", "head", "moving-head")
ASSETS = Path(__file__).resolve().parent / "assets"
JAMES = ASSETS / "james"


def smooth_texture(rng: np.random.Generator, size: int = 512, low: float = 0.45, high: float = 0.9,
                   tint: tuple[float, float, float] = (1.0, 0.97, 0.92)) -> np.ndarray:
    """(size, size, 3) uint8 albedo: smooth random blobs between ``low`` and ``high`` (no sharp edges,
    so albedo changes stay below the fringe frequency like a matte printed surface)."""
    a = rng.random((size // 16, size // 16))
    a = cv2.resize(a, (size, size), interpolation=cv2.INTER_CUBIC)
    a = cv2.GaussianBlur(a, (0, 0), size / 48)
    a = (a - a.min()) / max(a.max() - a.min(), 1e-9)
    g = low + (high - low) * a
    rgb = np.clip(g[..., None] * np.asarray(tint)[None, None, :], 0, 1)
    return np.round(rgb * 255).astype(np.uint8)


def _facing_rotation(rig: SimRig) -> np.ndarray:
    """Rotation taking a subject's forward direction (0, 0, -1) (towards a camera on its z axis) to
    the direction from the subject point to the midpoint between the cameras, keeping y down."""
    mid = 0.5 * (np.zeros(3) + rig.to_rig().right_centre)
    fwd = mid - rig.subject_point
    fwd /= np.linalg.norm(fwd)
    z = -fwd  # the subject's +z axis points away from the rig
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)  # columns: subject axes in the left frame


@dataclass(frozen=True, eq=False)
class PlaneScene:
    """A textured rectangle ``width_mm`` x ``height_mm`` through the subject point, tilted by
    ``tilt_deg`` (about x, about y) from facing the rig.  Static."""

    rig: SimRig
    seed: int = 0
    width_mm: float = 600.0
    height_mm: float = 480.0
    tilt_deg: tuple[float, float] | None = None
    _mesh: Mesh = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng([self.seed, 11])
        tilt = self.tilt_deg if self.tilt_deg is not None else (8.0 + rng.uniform(-4, 4), -12.0 + rng.uniform(-5, 5))
        R = _facing_rotation(self.rig) @ rotation_xyz(math.radians(tilt[0]), math.radians(tilt[1]), 0.0)
        # fine enough (5 mm cells, ~20 px at 1600x1200) for the renderer's per-vertex lens distortion
        n = int(np.ceil(max(self.width_mm, self.height_mm) / 5.0))
        s, t = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
        local = np.stack([(s - 0.5) * self.width_mm, (t - 0.5) * self.height_mm, np.zeros_like(s)], -1).reshape(-1, 3)
        verts = local @ R.T + self.rig.subject_point
        idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]).astype(np.int32)
        uv = np.stack([s.ravel(), 1.0 - t.ravel()], 1)
        normal = R[:, 2]
        normals = np.broadcast_to(normal.astype(np.float32), verts.shape).copy()
        object.__setattr__(self, "_mesh", Mesh(verts, faces, uv, smooth_texture(rng), normals))
        object.__setattr__(self, "tilt_deg", tuple(float(v) for v in tilt))

    static = True

    def mesh_at(self, t: float = 0.0) -> Mesh:
        return self._mesh

    def plane_at(self, t: float = 0.0) -> tuple[np.ndarray, float]:
        """(unit normal n (3,), offset d mm) with ``n . X = d`` for points X on the plane (left frame)."""
        v = self._mesh.vertices
        n = np.cross(v[1] - v[0], v[-1] - v[0])
        n /= np.linalg.norm(n)
        return n, float(n @ v[0])


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: (V, 3) float64 vertices, (F, 3) int32 faces (outward winding)."""
    p = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p],
                  [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int32)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        v, f = midpoint_subdivide(v, f)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v, f


@lru_cache(maxsize=4)
def _unit_sphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    return icosphere(level)


@dataclass(frozen=True, eq=False)
class SphereScene:
    """A textured sphere of ``radius_mm`` centred near the subject point (seeded offset of a few
    mm).  Tessellated finely enough (icosphere level 6, 82k triangles) that the mesh lies within
    0.005 mm of the true sphere at r = 80 mm.  Static."""

    rig: SimRig
    seed: int = 0
    radius_mm: float = 80.0
    level: int = 6
    _mesh: Mesh = field(init=False, repr=False)
    centre: np.ndarray = field(init=False)

    static = True

    def __post_init__(self) -> None:
        if self.radius_mm <= 0:
            raise ValueError(f"radius_mm must be > 0, got {self.radius_mm}")
        rng = np.random.default_rng([self.seed, 12])
        unit, faces = _unit_sphere(self.level)
        R = _facing_rotation(self.rig)
        centre = self.rig.subject_point + R @ np.array([rng.uniform(-10, 10), rng.uniform(-10, 10), self.radius_mm * 0.3])
        # texture seam at the back (subject +z, away from the rig), poles along the subject's y axis
        local = unit
        u = (np.arctan2(local[:, 0], -local[:, 2]) / (2 * np.pi) + 0.5) % 1.0
        v = np.arccos(np.clip(-local[:, 1], -1, 1)) / np.pi
        verts = (local * self.radius_mm) @ R.T + centre
        normals = (local @ R.T).astype(np.float32)
        tex = smooth_texture(rng, 512, 0.5, 0.85, (0.95, 1.0, 0.93))
        object.__setattr__(self, "_mesh", Mesh(verts, faces, np.stack([u, v], 1), tex, normals))
        object.__setattr__(self, "centre", centre)

    def mesh_at(self, t: float = 0.0) -> Mesh:
        return self._mesh

    def sphere_at(self, t: float = 0.0) -> tuple[np.ndarray, float]:
        """(centre (3,) mm in the left frame, radius mm) of the true sphere."""
        return self.centre.copy(), float(self.radius_mm)


@dataclass(frozen=True)
class _HeadBase:
    """james, subdivided and smoothed, in the OBJ frame (y up, face towards +z), mm."""

    positions: np.ndarray      # (P, 3) float64
    pos_faces: np.ndarray      # (F, 3) int32
    render_pos: np.ndarray     # (V,) int: position index of each render vertex
    render_uv: np.ndarray      # (V, 2) float32
    render_faces: np.ndarray   # (F, 3) int32 into render vertices
    landmarks: dict            # label -> (n, 3) float64
    texture: np.ndarray        # (h, w, 3) uint8 RGB


@lru_cache(maxsize=2)
def head_base(subdivisions: int = 2, smooth_iterations: int = 8) -> _HeadBase:
    """Load james (sim/assets/james), subdivide ``subdivisions`` times and Taubin-smooth it so the
    surface is smooth at camera resolution (~1.1 mm between vertices after two levels)."""
    pos, uvs, fp, ft = load_obj(JAMES / "james.obj")
    for _ in range(subdivisions):
        pos, fp_new = midpoint_subdivide(pos, fp)
        uvs, ft = midpoint_subdivide(uvs, ft)
        fp = fp_new
    pos = taubin_smooth(pos, fp, iterations=smooth_iterations)
    pairs, inv = np.unique(np.stack([fp.ravel(), ft.ravel()], 1), axis=0, return_inverse=True)
    tex = cv2.imread(str(JAMES / "james.jpg"), cv2.IMREAD_COLOR)
    if tex is None:
        raise OSError(f"{JAMES / 'james.jpg'}: cannot read the head texture")
    doc = json.loads((JAMES / "james.ljson").read_text())
    pts = np.asarray(doc["groups"]["LJSON"]["landmarks"]["points"], np.float64)
    marks = {lab["label"]: pts[lab["mask"]] for lab in doc["groups"]["LJSON"]["labels"]}
    marks["all"] = pts
    return _HeadBase(pos, fp, pairs[:, 0], uvs[pairs[:, 1]].astype(np.float32),
                     inv.reshape(-1, 3).astype(np.int32), marks, cv2.cvtColor(tex, cv2.COLOR_BGR2RGB))


def _head_frame(base: _HeadBase) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and origin taking the OBJ frame to a subject frame (x right, y down, z away from
    the viewer) centred between the eyes and the nose, eye line level."""
    m = base.landmarks
    eye = m["reye"].mean(0) - m["leye"].mean(0)
    yaw = math.atan2(eye[2], eye[0])
    R_level = rotation_xyz(0.0, yaw, 0.0)
    flip = np.diag([1.0, -1.0, -1.0])  # y up -> y down, face +z -> face -z (towards the rig)
    centre = np.concatenate([m["leye"], m["reye"], m["nose"]]).mean(0)
    return flip @ R_level, centre


@dataclass(frozen=True, eq=False)
class HeadScene:
    """The james head facing the rig, its eyes-nose centre at the subject point.

    Static unless ``moving``: then a small rigid motion (yaw up to ``yaw_amplitude_deg`` about the
    neck, a few degrees a frame; pitch, roll, sway) and a smooth non-rigid expression change
    (jaw drop opening the mouth, cheeks puffing) driven by the james landmarks.
    """

    rig: SimRig
    seed: int = 0
    moving: bool = False
    yaw_amplitude_deg: float = 20.0
    jaw_drop_mm: float = 9.0
    cheek_puff_mm: float = 4.0
    subdivisions: int = 2

    def __post_init__(self) -> None:
        rng = np.random.default_rng([self.seed, 13])
        base = head_base(self.subdivisions)
        R_obj, c_obj = _head_frame(base)
        object.__setattr__(self, "_base", base)
        object.__setattr__(self, "_R_obj", R_obj)
        object.__setattr__(self, "_c_obj", c_obj)
        object.__setattr__(self, "_R_face", _facing_rotation(self.rig))
        # seeded pose: a few degrees of yaw/pitch, a few mm of offset
        object.__setattr__(self, "_pose0", (rng.uniform(-6, 6), rng.uniform(-4, 4), rng.uniform(-2, 2),
                                            rng.uniform(-8, 8, 3)))
        object.__setattr__(self, "_phases", rng.uniform(0, 2 * np.pi, 6))
        # deformation weights on the base positions (OBJ frame)
        P = base.positions
        m = base.landmarks
        mouth = m["mouth"]
        mc = mouth.mean(0)
        below = 1.0 / (1.0 + np.exp(-(mc[1] + 2.0 - P[:, 1]) / 4.0))       # below the mouth line
        lateral = np.exp(-((P[:, 0] - mc[0]) ** 2) / (2 * 38.0 ** 2))
        front = 1.0 / (1.0 + np.exp(-(P[:, 2] - (mc[2] - 70.0)) / 10.0))   # not the back of the neck
        jaw_w = below * lateral * front
        n = vertex_normals(P, base.pos_faces).astype(np.float64)
        corners = mouth[[np.argmin(mouth[:, 0]), np.argmax(mouth[:, 0])]]
        eyes = [m["leye"].mean(0), m["reye"].mean(0)]
        cheek_w = np.zeros(len(P))
        for corner, eye in zip(corners, eyes if eyes[0][0] < eyes[1][0] else eyes[::-1]):
            c = 0.5 * (corner + eye) + np.array([np.sign(corner[0] - mc[0]) * 8.0, 0.0, -6.0])
            cheek_w += np.exp(-np.sum((P - c) ** 2, 1) / (2 * 16.0 ** 2))
        object.__setattr__(self, "_jaw_w", jaw_w)
        object.__setattr__(self, "_cheek_dir", n * cheek_w[:, None])
        pivot = c_obj + np.array([0.0, -70.0, -90.0])  # neck, behind and below the face centre
        object.__setattr__(self, "_pivot", (R_obj @ (pivot - c_obj)))

    @property
    def static(self) -> bool:
        return not self.moving

    def expression_at(self, t: float) -> tuple[float, float]:
        """(mouth opening 0..1, cheek puff 0..1) at time t."""
        if not self.moving:
            return 0.0, 0.0
        ph = self._phases
        return (0.5 - 0.5 * math.cos(2 * math.pi * t / 16.0 + ph[4]),
                0.5 - 0.5 * math.cos(2 * math.pi * t / 22.0 + ph[5]))

    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) taking the subject frame (centre at the origin) to the left camera frame."""
        yaw0, pitch0, roll0, off = self._pose0
        yaw, pitch, roll, sway = yaw0, pitch0, roll0, np.zeros(3)
        if self.moving:
            ph = self._phases
            yaw += self.yaw_amplitude_deg * math.sin(2 * math.pi * t / 20.0 + ph[0])
            pitch += 6.0 * math.sin(2 * math.pi * t / 27.0 + ph[1])
            roll += 3.0 * math.sin(2 * math.pi * t / 33.0 + ph[2])
            sway = np.array([8.0 * math.sin(2 * math.pi * t / 30.0 + ph[3]), 3.0 * math.sin(2 * math.pi * t / 25.0), 0.0])
        R_head = rotation_xyz(math.radians(pitch), math.radians(yaw), math.radians(roll))
        # rotate about the neck pivot, then place at the subject point facing the rig
        R = self._R_face @ R_head
        tvec = self.rig.subject_point + self._R_face @ (self._pivot - R_head @ self._pivot + off + sway)
        return R, tvec

    def mesh_at(self, t: float = 0.0) -> Mesh:
        base = self._base
        P = base.positions
        if self.moving:
            jaw, cheek = self.expression_at(t)
            P = P + np.outer(self._jaw_w, [0.0, -self.jaw_drop_mm * jaw, 1.5 * jaw]) + \
                self._cheek_dir * (self.cheek_puff_mm * cheek)
        R, tvec = self.pose_at(t)
        world = apply_rows(P - self._c_obj, R @ self._R_obj, tvec)
        normals = vertex_normals(world, base.pos_faces)
        return Mesh(world[base.render_pos], base.render_faces, base.render_uv, base.texture,
                    normals[base.render_pos])


def make_scene(name: str, rig: SimRig | None = None, seed: int = 0, **kw):
    """Build scene ``name`` (one of `SCENES`) for ``rig`` (default `SimRig.default()`)."""
    rig = rig if rig is not None else SimRig.default()
    if name == "plane":
        return PlaneScene(rig, seed, **kw)
    if name == "sphere":
        return SphereScene(rig, seed, **kw)
    if name == "head":
        return HeadScene(rig, seed, moving=False, **kw)
    if name == "moving-head":
        return HeadScene(rig, seed, moving=True, **kw)
    raise ValueError(f"scene must be one of {', '.join(SCENES)}, got {name!r}")
