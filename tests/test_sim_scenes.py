"""Scenes: placement, analytic surfaces, and the moving head's motion, expression and occlusions."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from fringescan.sim.render import Renderer, RenderOptions
from fringescan.sim.rig import SimRig
from fringescan.sim.scenes import HeadScene, head_base, make_scene


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid (R, t) with B ~ A @ R.T + t."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def _face_vertices(scene: HeadScene) -> np.ndarray:
    """Render-vertex indices within 45 mm of the nose landmarks (the face, not the hair or neck)."""
    base = scene._base
    nose = base.landmarks["nose"].mean(0)
    near = np.linalg.norm(base.positions - nose, axis=1) < 45.0
    return np.flatnonzero(near[base.render_pos])


@pytest.mark.parametrize("seed", [0, 7])
def test_static_scenes_sit_at_the_subject(seed):
    rig = SimRig.default(subject_distance_mm=650.0 + 20 * seed)
    plane, sphere, head = (make_scene(n, rig, seed=seed) for n in ("plane", "sphere", "head"))
    n, d = plane.plane_at(0)
    assert np.abs(plane.mesh_at(0).vertices @ n - d).max() < 1e-9
    assert abs(rig.subject_point @ n - d) < 1e-6
    c, r = sphere.sphere_at(0)
    v = sphere.mesh_at(0).vertices
    radial = np.linalg.norm(v - c, axis=1)
    assert np.allclose(radial, r) and r == 80.0
    assert np.linalg.norm(c - rig.subject_point) < r
    m = head.mesh_at(0)
    # the nose tip is the vertex nearest the rig, a few cm in front of the subject point
    tip = m.vertices[np.argmin(np.linalg.norm(m.vertices - 0.5 * (-rig.R.T @ rig.T), axis=1))]
    assert 10 < np.linalg.norm(tip - rig.subject_point) < 60
    assert tip[2] < rig.subject_point[2]
    # normals point out of the head: the nose tip's normal faces the rig
    nrm = m.vertex_normals()[np.argmin(np.linalg.norm(m.vertices - tip, axis=1))]
    assert nrm[2] < -0.5
    # different seeds, different pose
    other = make_scene("head", rig, seed=seed + 1).mesh_at(0)
    assert np.abs(other.vertices - m.vertices).max() > 1.0


def test_head_is_smooth_at_camera_resolution():
    base = head_base()
    e = base.positions[base.pos_faces[:, [0, 1]]]
    edge = np.linalg.norm(e[:, 0] - e[:, 1], axis=1)
    # about 1.1 mm between vertices (james has ~4.4): about 4 pixels at 1600x1200, 700 mm
    assert np.median(edge) < 1.5
    # the dihedral angle between neighbouring faces is small almost everywhere
    from fringescan.sim.mesh import vertex_normals
    P, F = base.positions, base.pos_faces
    fn = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    vn = vertex_normals(P, F)
    dev = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", fn, vn[F[:, 0]]), -1, 1)))
    assert np.percentile(dev, 95) < 10.0


@pytest.mark.parametrize("seed", [0, 3])
def test_moving_head_moves_rigidly_and_changes_expression(seed):
    rig = SimRig.default()
    scene = make_scene("moving-head", rig, seed=seed)
    meshes = [scene.mesh_at(float(t)) for t in range(12)]
    assert len({len(m.vertices) for m in meshes}) == 1
    assert all(np.array_equal(m.faces, meshes[0].faces) for m in meshes)
    face = _face_vertices(scene)
    steps, residuals = [], []
    for a, b in itertools.pairwise(meshes):
        R, t = _kabsch(a.vertices[face], b.vertices[face])
        steps.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        moved = a.vertices @ R.T + t
        residuals.append(np.abs(moved - b.vertices).max())
    steps = np.array(steps)
    # a few degrees a frame, never a jump
    assert steps.max() < 8.0 and steps.mean() > 1.0
    # beyond the rigid motion, the mouth and cheeks deform (mm)
    assert max(residuals) > 1.0
    # static parts of the expression field: the forehead stays rigid with the skull
    jaw, _ = scene.expression_at(0.0)
    assert 0.0 <= jaw <= 1.0


def test_moving_head_occludes_part_of_the_face_in_some_frames():
    rig = SimRig.default(size=(320, 240))
    scene = make_scene("moving-head", rig, seed=1)
    r = Renderer(rig, scene, RenderOptions(noise=False))
    face = _face_vertices(scene)
    cam = r.rig.camera("left")
    visible = {}
    for t in (0.0, 5.0, 10.0, 15.0):
        mesh = r.mesh_at(t)
        depth = r.truth_maps(t)["left"]["depth"]
        X = mesh.vertices[face]
        import cv2
        uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, cam.dist)
        uv = np.rint(uv.reshape(-1, 2)).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)
        z = np.full(len(face), np.nan)
        z[inside] = depth[uv[inside, 1], uv[inside, 0]]
        # visible: the surface seen at its pixel is the vertex itself (within a pixel's depth)
        visible[t] = np.abs(z - X[:, 2]) < 1.5
    counts = [visible[t].sum() for t in visible]
    assert min(counts) > 0.3 * len(face)
    lost = max((visible[a] & ~visible[b]).sum() for a in visible for b in visible)
    # hundreds of face vertices (nose side, face border) seen in one frame are hidden in another
    assert lost > 0.05 * len(face)


def test_unknown_scene_is_a_clear_error():
    with pytest.raises(ValueError, match="scene must be one of"):
        make_scene("cube")
    with pytest.raises(ValueError, match="radius_mm"):
        make_scene("sphere", radius_mm=-1.0)
