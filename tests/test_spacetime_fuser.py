"""TemporalFuser on synthetic organised maps with exact truth (mm): denoising, robustness, filling."""
from __future__ import annotations

import numpy as np
import pytest

from fringescan.core.records import PointCloud
from fringescan.sim.synthetic_face import SyntheticFace, surface_distance, synthetic_frame
from fringescan.spacetime import TemporalFuser, TemporalOptions

from test_spacetime_helpers import frames, pair, result_of, rig_for, static_face


def rms(d):
    return float(np.sqrt(np.mean(np.square(d))))


@pytest.mark.parametrize("toe_deg,seed,noise_mm", [(14.7, 0, 0.2), (12.0, 7, 0.12)])
def test_static_scene_k3_noise_below_07_of_spatial(toe_deg, seed, noise_mm):
    cams = pair(toe_deg)
    face = static_face()
    fuser = TemporalFuser(rig_for(cams), window=3)
    for fr in frames(face, cams, 3, noise_mm=noise_mm, seed=seed):
        res = result_of(fr)
        out = fuser.push(res)
    assert fuser.last.fused and fuser.last.frames_used == 3
    spatial = rms(surface_distance(face, res.cloud.points, fr.t))
    fused = rms(surface_distance(face, out.points, fr.t))
    assert fused <= 0.7 * spatial, (fused, spatial)
    # both cameras present, on a grid twice as fine
    assert set(fuser.last.maps) == {"left", "right"}
    assert fuser.last.maps["left"].valid.shape[0] > fr.maps["left"].valid[30:90].shape[0]
    assert set(np.unique(out.source)) == {0, 1}


def test_outlier_frame_and_blank_frame_do_not_spoil_later_frames():
    cams = pair()
    face = SyntheticFace(yaw_deg_per_frame=1.0, expression_mm=0.5)
    fuser = TemporalFuser(rig_for(cams), window=3)
    reports = []
    for i in range(5):
        fr = synthetic_frame(face, cams, i, noise_mm=0.15, seed=3,
                             outlier_fraction=0.2 if i == 1 else 0.0, blank=(i == 2))
        res = result_of(fr)
        out = fuser.push(res)
        reports.append(fuser.last)
        if i == 1:   # 20% outliers 3..25 mm: the spatial cloud is ruined, the fused one is not
            assert rms(surface_distance(face, res.cloud.points, fr.t)) > 2.0
            assert np.percentile(surface_distance(face, out.points, fr.t), 99) < 1.0
        elif i == 2:  # blank: passed through, flagged, window kept
            assert len(out) == 0 and not reports[-1].fused
            assert any("no valid dense point" in w for w in reports[-1].warnings)
            assert len(fuser) == 2
        else:
            spatial = rms(surface_distance(face, res.cloud.points, fr.t))
            fused = rms(surface_distance(face, out.points, fr.t))
            assert fused <= spatial, (i, fused, spatial)
    assert reports[3].frames_used == 3       # frames 1 and 0 still in the window after the blank


def test_large_motion_drops_history_and_stays_at_spatial_quality():
    cams = pair()
    face = static_face()
    fuser = TemporalFuser(rig_for(cams), window=3)
    for fr in frames(face, cams, 2, noise_mm=0.15, seed=2):
        fuser.push(result_of(fr))
    jumped = SyntheticFace(yaw_deg_per_frame=0, pitch_deg_per_frame=0, shift_mm_per_frame=(0, 0, 0),
                           expression_mm=0, offset_mm=(90.0 + 25.0, 12.0))
    fr = synthetic_frame(jumped, cams, 2, noise_mm=0.15, seed=2)
    res = result_of(fr)
    out = fuser.push(res)
    assert any("dropped" in w for w in fuser.last.warnings), fuser.last.warnings
    assert fuser.last.frames_used == 1
    assert rms(surface_distance(jumped, out.points, fr.t)) <= rms(surface_distance(jumped, res.cloud.points, fr.t))


def test_hole_of_the_newest_frame_is_filled_from_earlier_frames():
    cams = pair()
    face = static_face()
    fuser = TemporalFuser(rig_for(cams), window=3)
    for i in range(3):
        fr = synthetic_frame(face, cams, i, noise_mm=0.15, seed=4, hole_count=5 if i == 2 else 0)
        fuser.push(result_of(fr))
    full = synthetic_frame(face, cams, 2, noise_mm=0.15, seed=4).maps["left"].valid
    hole = full & ~fr.maps["left"].valid
    assert hole.sum() > 200
    hr = fuser.last.maps["left"]
    # HR pixel of each hole pixel: the fused map's grid is `scale` times finer, offset by the crop box
    (u0, v0), s = fuser.last.grids["left"]
    hv, hu = np.nonzero(hole)
    i = np.clip(np.rint((hv - v0 + 0.5) * s - 0.5).astype(int), 0, hr.valid.shape[0] - 1)
    j = np.clip(np.rint((hu - u0 + 0.5) * s - 0.5).astype(int), 0, hr.valid.shape[1] - 1)
    assert hr.valid[i, j].mean() > 0.95
    d = surface_distance(face, hr.xyz[i, j][hr.valid[i, j]], fr.t)
    assert rms(d) < 0.2


def test_push_never_raises_on_bad_results_and_validates_construction():
    cams = pair()
    fuser = TemporalFuser(rig_for(cams), window=2)
    empty = PointCloud.empty()

    class NoMaps:
        index, cloud, maps = 5, empty, None

    assert len(fuser.push(NoMaps())) == 0
    assert "no maps" in fuser.last.warnings[0]
    with pytest.raises(ValueError, match="window"):
        TemporalFuser(rig_for(cams), window=0)
    with pytest.raises(ValueError, match="rig"):
        TemporalFuser("rig.json", window=3)
    with pytest.raises(ValueError, match="min_agreement"):
        TemporalOptions(min_agreement=2.0)


@pytest.mark.parametrize("seed,side", [(5, 1.0), (6, -1.0)])
def test_region_occluded_in_the_newest_frame_is_completed_while_the_face_moves(seed, side):
    from fringescan.core.records import DenseMaps
    from fringescan.sim.synthetic_face import completeness

    cams = pair()
    face = SyntheticFace(yaw_deg_per_frame=1.0, expression_mm=0.5)
    fuser = TemporalFuser(rig_for(cams), window=3)
    seen = []
    for i in range(3):
        fr = synthetic_frame(face, cams, i, noise_mm=0.15, seed=seed)
        seen += [fr.truth_ab[c][fr.maps[c].valid] for c in cams]
        if i == 2:   # both cameras lose a 12 mm band of one cheek (as behind an occluder) in the newest frame
            maps = {}
            for c, m in fr.maps.items():
                a = side * fr.truth_ab[c][..., 0]
                lost = (a > 12.0) & (a < 24.0)
                valid = m.valid & ~lost
                maps[c] = DenseMaps(np.where(valid[..., None], m.xyz, np.nan), m.texture, valid)
            fr.maps.update(maps)
        res = result_of(fr)
        out = fuser.push(res)
    ab = np.concatenate(seen)
    c_spatial = completeness(face, res.cloud.points, fr.t, ab)
    c_fused = completeness(face, out.points, fr.t, ab)
    assert c_fused >= c_spatial + 0.05, (c_fused, c_spatial)
    filled = out.points[surface_distance(face, out.points, fr.t) < 10]
    assert rms(surface_distance(face, filled, fr.t)) < 0.2
    assert np.percentile(surface_distance(face, out.points, fr.t), 99.5) < 1.0


@pytest.mark.parametrize("seed", [2, 9])
def test_the_two_views_are_averaged_where_both_hold_the_surface(seed):
    # one frame (K=1): what the merge of the left and right HR maps alone does; the two maps' noise is independent
    cams = pair()
    face = static_face()
    fr = synthetic_frame(face, cams, 0, noise_mm=0.15, seed=seed)
    got = {}
    for merge in (False, True):
        fuser = TemporalFuser(rig_for(cams), window=1, options=TemporalOptions(merge_views=merge))
        got[merge] = fuser.push(result_of(fr))
    alone, merged = got[False], got[True]
    assert len(merged) == len(alone) and np.array_equal(merged.source, alone.source)
    d_alone = surface_distance(face, alone.points, fr.t)
    d_merged = surface_distance(face, merged.points, fr.t)
    assert rms(d_merged) < 0.9 * rms(d_alone), (rms(d_merged), rms(d_alone))
    # a point only moves half-way to its partner, and only when the two agree within the gate
    gate = max(TemporalOptions().temporal_gate_mm, TemporalOptions().gate_sigmas * min(fuser.last.noise_mm.values()))
    moved = np.linalg.norm(merged.points - alone.points, axis=1)
    assert moved.max() <= 0.5 * gate + 1e-4
    assert np.mean(moved > 0) > 0.5
    # the fused maps (what a mesh is made of) hold the merged points too
    hr = fuser.last.maps
    assert np.array_equal(np.concatenate([hr[c].xyz[hr[c].valid] for c in ("left", "right")]), merged.points)
