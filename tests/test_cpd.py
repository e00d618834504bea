"""Coherent Point Drift against known motions (mm): rigid and non-rigid, with and without normals."""
from __future__ import annotations

import numpy as np
import pytest

from fringescan.core.cpd import CPDOptions, DisplacementField, farthest_point_sample, register, voxel_subsample
from fringescan.sim.synthetic_face import SyntheticFace, subsample_with_normals, synthetic_frame

from test_spacetime_helpers import pair


def rms(d):
    return float(np.sqrt(np.mean(np.square(d))))


def _sampled(face, cams, index, count, seed):
    """Voxel subsample of both cameras' maps of one frame: points, normals, material coordinates."""
    return subsample_with_normals(synthetic_frame(face, cams, index, noise_mm=0.1, seed=seed), count, seed)


@pytest.mark.parametrize("yaw,shift,seed", [(1.5, (0.8, -0.3, 0.5), 0), (-2.5, (-1.0, 0.6, -1.5), 3)])
def test_rigid_head_motion_recovered_with_normals(yaw, shift, seed):
    cams = pair()
    face = SyntheticFace(yaw_deg_per_frame=yaw, pitch_deg_per_frame=0.4, shift_mm_per_frame=shift,
                         expression_mm=0)
    src, _, ab = _sampled(face, cams, 0, 1500, seed)
    dst, nrm, _ = _sampled(face, cams, 1, 1500, seed + 1)
    res = register(src, dst, CPDOptions(workers=1), target_normals=nrm)
    true0, true1 = face.surface(ab[:, 0], ab[:, 1], 0.0), face.surface(ab[:, 0], ab[:, 1], 1.0)
    motion = rms(np.linalg.norm(true1 - true0, axis=1))
    err = rms(np.linalg.norm(res.field(true0) - true1, axis=1))
    assert motion > 1.5
    assert err < 0.2, (err, motion)


def test_nonrigid_cpd_recovers_smooth_deformation_of_the_same_points():
    # CPD's own setting (no normals): the target is the source moved by a smooth field plus noise
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-60, 60, (2, 1200))
    src = np.stack([a, b, 0.004 * (a**2 + b**2)], 1)

    def warp(p):
        bump = np.exp(-((p[:, 0] - 10) ** 2 + (p[:, 1] + 15) ** 2) / (2 * 30.0**2))
        return p + np.stack([1.5 * bump, -1.0 * bump, 2.5 * bump], 1) + [0.5, 0.2, -0.3]

    dst = warp(src) + rng.normal(0, 0.05, src.shape)
    rigid = register(src, dst, CPDOptions(nonrigid_iterations=0, workers=1))
    full = register(src, dst, CPDOptions(lam=1.0, beta_mm=25.0, workers=1))
    e_rigid = rms(np.linalg.norm(rigid.field(src) - warp(src), axis=1))
    e_full = rms(np.linalg.norm(full.field(src) - warp(src), axis=1))
    assert e_full < 0.2 and e_full < 0.3 * e_rigid, (e_full, e_rigid)
    # the field is smooth: it moves points between the samples as well
    mid = src[:50] + 0.5
    assert rms(np.linalg.norm(full.field(mid) - warp(mid), axis=1)) < 0.3


def test_identity_field_subsamplers_and_errors():
    pts = np.random.default_rng(0).normal(size=(500, 3)) * [50, 50, 5]
    assert np.allclose(DisplacementField.identity()(pts), pts, atol=1e-4)
    idx = farthest_point_sample(pts, 40)
    assert len(np.unique(idx)) == 40
    sel = voxel_subsample(pts, 200)
    assert 150 <= len(sel) <= 200 and len(np.unique(sel)) == len(sel)
    with pytest.raises(ValueError, match="source"):
        register(np.zeros((3, 3)), pts)
    with pytest.raises(ValueError, match="target"):
        register(pts, np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="target_normals"):
        register(pts, pts, target_normals=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="outlier_weight"):
        CPDOptions(outlier_weight=1.0)
