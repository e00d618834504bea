"""Texture flow, feature start and flow-refined registration against the synthetic face's true
correspondences (mm, px)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from fringescan.core.cpd import DisplacementField, ransac_rigid, refit_field
from fringescan.core.records import PointCloud
from fringescan.core.rig import CameraModel, Rig
from fringescan.core.temporal import texture_flow
from fringescan.sim.synthetic_face import SyntheticCamera, SyntheticFace, synthetic_frame
from fringescan.spacetime import TemporalFuser, TemporalOptions


def rms(d):
    return float(np.sqrt(np.mean(np.square(d))))


def _grey(m):
    return m.texture.astype(np.float32).mean(axis=2)


@pytest.mark.parametrize("seed,offset", [(0, (0.6, -0.4)), (5, (-1.2, 0.8))])
def test_texture_flow_finds_where_the_face_moved(seed, offset):
    # frame 0's pixels predicted in frame 1 with an error of about a pixel; the flow must remove it
    cams = {"left": SyntheticCamera.pair(size=(400, 300), focal_px=330.0)["left"]}
    face = SyntheticFace()
    f0, f1 = (synthetic_frame(face, cams, i, noise_mm=0.15, seed=seed) for i in (0, 1))
    m0, m1 = f0.maps["left"], f1.maps["left"]
    vs, us = np.nonzero(m0.valid)
    ab = f0.truth_ab["left"][vs, us]
    true_uv = cams["left"].project(face.surface(ab[:, 0], ab[:, 1], 1.0))[0]
    pred = np.full(m0.valid.shape + (2,), np.nan, np.float32)
    pred[vs, us] = true_uv + np.asarray(offset, np.float32)
    out, ok = texture_flow(_grey(m0), m0.valid, _grey(m1), m1.valid, pred, window_px=4.0)
    err = np.linalg.norm(out[vs, us][ok[vs, us]] - true_uv[ok[vs, us]], axis=1)
    assert ok[vs, us].mean() > 0.8
    assert np.median(err) < 0.25 and np.linalg.norm(offset) > 0.7, np.median(err)
    with pytest.raises(ValueError, match="stride"):
        texture_flow(_grey(m0), m0.valid, _grey(m1), m1.valid, pred, stride=0)


def test_ransac_rigid_and_refit_field_recover_known_motions():
    rng = np.random.default_rng(2)
    src = rng.uniform(-60, 60, (400, 3)) * [1, 1, 0.3]
    ang = np.deg2rad(6.0)
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([4.0, -2.0, 3.0])
    dst = src @ R.T + t + rng.normal(0, 0.1, src.shape)
    dst[:120] += rng.uniform(-30, 30, (120, 3))             # 30% wrong matches
    R_est, t_est, inl = ransac_rigid(src, dst, inlier_mm=1.0)
    assert np.abs(R_est - R).max() < 5e-3 and np.abs(t_est - t).max() < 0.2
    assert inl[120:].mean() > 0.95 and inl[:120].mean() < 0.1
    # refit: a field with the right rigid part but no deformation learns a smooth bump from matches
    centres = src[:40] @ R.T + t
    field = DisplacementField(R, t, centres, np.zeros((40, 3)), 40.0)

    def bump(p):
        return np.exp(-np.sum((p - [10, 0, 0]) ** 2, 1) / (2 * 35.0**2))[:, None] * [0.0, 0.0, 1.5]

    truth = src @ R.T + t
    target = truth + bump(truth) + rng.normal(0, 0.05, src.shape)
    target[:20] += 20.0                                       # a few gross errors: Huber keeps them small
    refined = refit_field(field, src, target)
    e0 = rms(np.linalg.norm(field(src[20:]) - (truth + bump(truth))[20:], axis=1))
    e1 = rms(np.linalg.norm(refined(src[20:]) - (truth + bump(truth))[20:], axis=1))
    assert e1 < 0.15 and e1 < 0.3 * e0, (e1, e0)
    with pytest.raises(ValueError, match="same shape"):
        refit_field(field, src, target[:10])


@pytest.mark.parametrize("seed,yaw", [(0, 1.5), (3, -2.5)])
def test_flow_refined_registration_meets_02_mm_against_true_correspondences(seed, yaw):
    size, focal = (640, 480), 520.0
    cams = SyntheticCamera.pair(size=size, focal_px=focal, toe_deg=14.7)
    k = cams["left"].K
    rig = Rig(CameraModel(k, np.zeros(5), size), CameraModel(k, np.zeros(5), size), np.eye(3),
              -cams["right"].centre)
    face = SyntheticFace(yaw_deg_per_frame=yaw)
    errors = {}
    for refine in (False, True):
        fuser = TemporalFuser(rig, window=2, options=TemporalOptions(flow_refine=refine, feature_init=refine))
        frames = [synthetic_frame(face, cams, i, noise_mm=0.15, seed=seed) for i in range(2)]
        for fr in frames:
            pts = np.concatenate([m.xyz[m.valid] for m in fr.maps.values()])
            fuser.push(SimpleNamespace(index=fr.index, cloud=PointCloud(pts, np.zeros(pts.shape, np.uint8)),
                                       maps=fr.maps))
        assert fuser.last.fused and fuser.last.registration is not None, fuser.last.warnings
        ab = np.concatenate([frames[0].truth_ab[c][frames[0].maps[c].valid] for c in cams])
        p0, p1 = face.surface(ab[:, 0], ab[:, 1], 0.0), face.surface(ab[:, 0], ab[:, 1], 1.0)
        errors[refine] = rms(np.linalg.norm(fuser.last.registration.field(p0) - p1, axis=1))
        motion = rms(np.linalg.norm(p1 - p0, axis=1))
    assert motion > 2.0
    assert errors[True] <= 0.2 and errors[True] < errors[False], errors
