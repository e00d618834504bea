"""TemporalFuser's carried points: earlier surface the newest frame has no sample of, against the synthetic truth."""
from __future__ import annotations

import numpy as np
import pytest

from fringescan.core.records import DenseMaps
from fringescan.sim.synthetic_face import SyntheticFace, surface_distance, synthetic_frame
from fringescan.spacetime import TemporalFuser, TemporalOptions

from test_spacetime_helpers import pair, result_of, rig_for, static_face


def drop(frame, lost):
    """The frame with the pixels where ``lost(camera, frame)`` is True removed from its maps (a hole)."""
    for c, m in list(frame.maps.items()):
        valid = m.valid & ~lost(c, frame)
        frame.maps[c] = DenseMaps(np.where(valid[..., None], m.xyz, np.nan).astype(np.float32), m.texture, valid)
    return frame


def band(lo, hi):
    return lambda c, fr: (fr.truth_ab[c][..., 0] > lo) & (fr.truth_ab[c][..., 0] < hi)


def covered(face, points, t, ab, within_mm=1.0):
    """Share of the material points ``ab`` whose surface point at time t has a point of ``points`` within 1 mm."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(face.surface(ab[:, 0], ab[:, 1], t), distance_upper_bound=within_mm)
    return float(np.isfinite(d).mean())


@pytest.mark.parametrize("seed,lo,hi", [(11, 14.0, 40.0), (12, -40.0, -14.0)])
def test_region_only_earlier_frames_saw_is_carried_within_1mm(seed, lo, hi):
    # both cameras lose a 26 mm band of one cheek in the newest frame: wider than the range correction
    # reaches from the newest data, so the HR maps cannot hold its middle; the carried points must
    cams = pair()
    face = SyntheticFace(yaw_deg_per_frame=1.0, expression_mm=0.5)
    outs = {}
    for carry in (True, False):
        fuser = TemporalFuser(rig_for(cams), window=3, options=TemporalOptions(carry=carry))
        seen = []
        for i in range(3):
            fr = synthetic_frame(face, cams, i, noise_mm=0.15, seed=seed)
            if i < 2:
                seen += [fr.truth_ab[c][fr.maps[c].valid & band(lo, hi)(c, fr)] for c in cams]
            else:
                drop(fr, band(lo, hi))
            out = fuser.push(result_of(fr))
        outs[carry] = (out, fuser.last)
    ab = np.concatenate(seen)
    ab = ab[(ab[:, 0] > lo + 4) & (ab[:, 0] < hi - 4)]     # the band's middle, far from the newest data
    assert len(ab) > 500
    out, rep = outs[True]
    assert rep.carried > 100
    with_carry = covered(face, out.points, fr.t, ab)
    without = covered(face, outs[False][0].points, fr.t, ab)
    assert with_carry > 0.9 and with_carry > without + 0.3, (with_carry, without)
    carried = out.points[len(out) - rep.carried:]
    d = surface_distance(face, carried, fr.t)
    assert np.mean(d > 1.0) < 0.01 and np.max(d) < 2.0 and np.sqrt(np.mean(d**2)) < 0.3, (np.mean(d > 1), np.max(d))
    assert set(np.unique(out.source[len(out) - rep.carried:])) <= {0, 1}


def _pushed_forward(frame, cams, patch, mm):
    """The frame with the ``patch`` pixels moved ``mm`` towards their camera along the pixel rays (as an
    object in front of the face that has gone in the newest frame)."""
    for c, m in list(frame.maps.items()):
        sel = patch(c, frame) & m.valid
        xyz = m.xyz.copy()
        ray = xyz[sel] - np.asarray(cams[c].centre, np.float32)
        xyz[sel] -= mm * ray / np.linalg.norm(ray, axis=1, keepdims=True)
        frame.maps[c] = DenseMaps(xyz.astype(np.float32), m.texture, m.valid)
    return frame


@pytest.mark.parametrize("seed", [21, 22])
def test_point_the_newest_camera_sees_through_is_not_carried(seed):
    # earlier frames saw a 24 x 24 mm patch 6 mm in front of the face; the newest cameras see the face
    # behind it (the patch's place is free space): nothing of it may come back.  Control: where the newest
    # frame has a hole instead (no observation), the same stored samples are carried
    cams = pair()
    face = static_face()
    patch = lambda c, fr: (np.abs(fr.truth_ab[c][..., 0] - 8) < 12) & (np.abs(fr.truth_ab[c][..., 1]) < 12)  # noqa: E731
    res = {}
    for newest_hole in (False, True):
        fuser = TemporalFuser(rig_for(cams), window=3)
        for i in range(3):
            fr = synthetic_frame(face, cams, i, noise_mm=0.15, seed=seed)
            if i < 2:
                _pushed_forward(fr, cams, patch, 6.0)
            elif newest_hole:
                drop(fr, patch)
            out = fuser.push(result_of(fr))
        res[newest_hole] = (out, fuser.last)
    out, rep = res[False]
    d = surface_distance(face, out.points, fr.t)
    assert np.sum(d > 2.0) == 0, np.sort(d)[-5:]
    carried = out.points[len(out) - rep.carried:]
    assert rep.carried == 0 or np.max(surface_distance(face, carried, fr.t)) < 1.5
    # control: with no newest observation there, the forward samples are carried (the test can fail)
    out_h, rep_h = res[True]
    d_h = surface_distance(face, out_h.points[len(out_h) - rep_h.carried:], fr.t)
    assert rep_h.carried > 50 and np.mean(d_h > 1.5) > 0.5, (rep_h.carried, np.median(d_h))


@pytest.mark.parametrize("seed", [31, 32])
def test_blank_and_outlier_frames_bring_no_flying_points(seed):
    cams = pair()
    face = SyntheticFace(yaw_deg_per_frame=1.0, expression_mm=0.5)
    fuser = TemporalFuser(rig_for(cams), window=3)
    total = 0
    for i in range(6):
        fr = synthetic_frame(face, cams, i, noise_mm=0.15, seed=seed,
                             outlier_fraction=0.2 if i in (1, 4) else 0.0, blank=(i == 2))
        out = fuser.push(result_of(fr))
        rep = fuser.last
        if i == 2:
            assert len(out) == 0
            continue
        d = surface_distance(face, out.points, fr.t)
        if i not in (1, 4):
            assert np.mean(d > 2.0) < 1e-3, (i, np.mean(d > 2.0))
        else:   # the newest frame's own outliers are its spatial input; what comes from the window must be clean
            assert np.percentile(d, 99) < 1.0
        carried = d[len(out) - rep.carried:]
        assert rep.carried == 0 or np.max(carried) < 1.0, (i, np.max(carried))
        total += rep.carried
    assert total > 0       # the window did carry something (the face turns), and it was clean
