"""The projector as a third view: stereo pairs off the fringe planes of the frame's own pencil are dropped."""
from __future__ import annotations

import dataclasses

import fringescan.reconstruction as recon
import numpy as np
import pytest
from fringescan.core.projector import _between_planes, off_pencil_matches, slip_separation
from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
from test_recon_scenes import Sphere, make_rig, render


def _scene(seed: int):
    ar = make_rig(size=(640, 480), period_cam_px=8.0 + 4 * seed, toe_in_deg=7.0 + 3 * seed,
                  proj_centre=(60.0 - 20 * seed, -110.0 - 30 * seed, 10.0))
    sph = Sphere(np.array([20.0 - 10 * seed, 5.0, 700.0]), 75.0)
    return ar, sph, render(ar, sph, seed=seed)


def _slip_patch(left, right, match, rows, cols, periods=1):
    """``match`` with the pairs of left change-overs in the row and column box moved ``periods`` fringe
    periods (two right change-overs a period) along the right row: a slipped region."""
    m = match.copy()
    j = match + 2 * periods
    inside = ((left.rows >= rows[0]) & (left.rows < rows[1]) & (left.x >= cols[0]) & (left.x < cols[1])
              & (match >= 0) & (j >= 0) & (j < len(right)))
    inside[inside] &= right.rows[j[inside]] == left.rows[inside]
    m[inside] = j[inside]
    return m, inside


def _sphere_error(points, sph):
    return np.abs(np.linalg.norm(points - sph.centre, axis=1) - sph.radius)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_slipped_patch_sits_off_the_pencil_and_nothing_else_does(seed, monkeypatch):
    ar, sph, frame = _scene(seed)
    got = {}
    orig = recon.match_crossings

    def capture(left, right, *a, **k):
        out = orig(left, right, *a, **k)
        got.update(left=left, right=right, match=out[0])
        return out

    monkeypatch.setattr(recon, "match_crossings", capture)
    res = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False, pencil_check=False))
    P, rect = res.projector, res.rectification
    assert P is not None
    left, right, match = got["left"], got["right"], got["match"]
    ok = match >= 0
    ys = left.rows[ok]
    xs = left.x[ok]
    rows = (int(np.percentile(ys, 35)), int(np.percentile(ys, 65)))
    cols = (float(np.percentile(xs, 35)), float(np.percentile(xs, 60)))
    slipped, inside = _slip_patch(left, right, match, rows, cols)
    assert inside.sum() > 150

    def points(m):
        pts = rect.triangulate(left.x, right.x[np.maximum(m, 0)], left.rows)
        pts[m < 0] = np.nan
        return rect.to_rect(pts)

    view = recon.ViewGeometry(0.0, rect.baseline_mm, rect.focal_px, rect.cx_left, rect.cy, rect.cx_left - rect.cx_right)
    assert slip_separation(P, left, right, match, view) > 0.2  # this pencil can tell a one-period slip
    flagged = off_pencil_matches(P, points(slipped), slipped, left)
    assert flagged[inside].mean() > 0.8
    assert flagged[ok & ~inside].mean() < 0.005
    # the true matches alone: almost nothing is flagged
    assert off_pencil_matches(P, points(match), match, left)[ok].mean() < 0.002


@pytest.mark.parametrize("seed", [0, 1])
def test_the_pipeline_drops_a_slipped_patch(seed, monkeypatch):
    # seed 1: the slipped pairs' clusters of angle fall between the planes (they threw the pencil's
    # ranks off, and no pencil was fitted, before _between_planes)
    ar, sph, frame = _scene(seed)
    orig = recon.match_crossings

    def slipping(left, right, *a, **k):
        match, row_match = orig(left, right, *a, **k)
        ok = match >= 0
        rows = (int(np.percentile(left.rows[ok], 40)), int(np.percentile(left.rows[ok], 60)))
        cols = (float(np.percentile(left.x[ok], 35)), float(np.percentile(left.x[ok], 60)))
        return _slip_patch(left, right, match, rows, cols)[0], _slip_patch(left, right, row_match, rows, cols)[0]

    monkeypatch.setattr(recon, "match_crossings", slipping)
    o = ReconstructionOptions(use_face=False)
    off = _sphere_error(reconstruct_frame(ar.rig, frame, dataclasses.replace(o, pencil_check=False)).cloud.points, sph)
    res = reconstruct_frame(ar.rig, frame, o)
    on = _sphere_error(res.cloud.points, sph)
    assert np.mean(off > 2.0) > 0.01  # the slipped patch is in the cloud without the check
    assert np.mean(on > 2.0) < 0.001
    # the patch is not lost: its change-overs get their orders from the projector (one camera each)
    assert len(on) > 0.97 * len(off)
    assert np.mean(on) < 0.1


def test_a_pencil_that_does_not_fit_is_reported_and_the_stereo_cloud_stays(monkeypatch):
    ar, sph, frame = _scene(0)
    monkeypatch.setattr(recon, "fit_projector_model", lambda *a, **k: None)
    res = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False))
    assert res.projector is None and res.single_view_points == 0
    assert any("fringe planes do not fit" in w and "frame 0" in w for w in res.warnings)
    err = _sphere_error(res.cloud.points, sph)
    assert len(err) > 10000 and np.mean(err > 2.0) < 0.001


def _plane_angles(seed: int, n: int = 40):
    rng = np.random.default_rng(seed)
    # the planes' spacing drifts across the field (0.75 to 1.3 of the median step), with jitter
    sp = np.linspace(0.75, 1.3, n - 1)[:: 1 if seed % 2 == 0 else -1] * (1 + 0.02 * rng.standard_normal(n - 1))
    return np.r_[0, np.cumsum(sp)], sp, rng.integers(60, 160, n).astype(float)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clusters_between_planes_are_dropped_and_planes_kept(seed):
    c, sp, cnt = _plane_angles(seed)
    assert _between_planes(c, cnt).all()  # a drifting spacing is not a stray
    # a slipped patch: small clusters a fraction of a step past planes 10-12, and one before the first
    ins = np.array([c[10] + 0.43 * sp[10], c[11] + 0.45 * sp[11], c[12] + 0.57 * sp[12], c[0] - 0.4])
    cc, nn = np.r_[c, ins], np.r_[cnt, [26, 26, 30, 20]]
    o = np.argsort(cc)
    keep = _between_planes(cc[o], nn[o])
    stray = np.r_[np.zeros(c.size, bool), np.ones(ins.size, bool)][o]
    assert not keep[stray].any() and keep[~stray].all()
    # planes missing (gaps of two and three steps) leave the others alone
    gone = [5, 6, 20]
    assert _between_planes(np.delete(c, gone), np.delete(cnt, gone)).all()
