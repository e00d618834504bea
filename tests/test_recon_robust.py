"""Fringe-order slips and completeness on the simulator (RECON-ROBUST, issue 3).

A slip (a whole region matched one or two fringes away) is the worst failure of a two-fringe
scanner: every point there is off by a fringe period in depth.  These tests render real sessions
(small sizes, two rigs, several seeds), then check against the truth that no region slips and that
an injected slip of +-1 or +-2 fringes is found and undone.
"""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.axis import link_fringe_curves
from fringescan.core.fringes import find_crossings, fringe_maps
from fringescan.core.localize import region_of_interest
from fringescan.core.matching import correct_fringe_order, match_crossings, match_regions
from fringescan.core.rectify import rectify_image
from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame, rectification_for

# two rigs: the default one, and a shorter, more toed-in pair with finer fringes
RIGS = {
    "default": {},
    "narrow": {"baseline_mm": 140.0, "toe_in_deg": 11.0, "period_camera_px": 9.0, "subject_distance_mm": 620.0},
}


def _session(tmp_path, scene, size, seed, rig_kw):
    from fringescan.session import SessionReader
    from fringescan.sim import simulate
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.truth import Truth

    out = tmp_path / f"{scene}-{seed}"
    simulate(scene, out, frames=1, seed=seed, rig=SimRig.default(size=size, **rig_kw),
             options=RenderOptions(seed=seed), progress=False)
    reader = SessionReader(out / "session")
    return reader, Truth(out / "truth")


def _sparse_stage(reader):
    """Rectified fringe maps, crossings and the row matches of frame 0, as reconstruct_frame does them."""
    rig = reader.rig
    frame = reader.read_frame(reader.indices[0])
    rect = rectification_for(rig)
    fms, masks = {}, {}
    for cam in ("left", "right"):
        tri = getattr(frame, cam)
        r = {k: rectify_image(rect, cam, v) for k, v in tri.items()}
        fms[cam] = fringe_maps(r["pos"], r["neg"], r["white"])
        masks[cam] = region_of_interest(fms[cam].white, fms[cam].modulation, use_face=False).mask
    cross = {c: find_crossings(fms[c], masks[c]) for c in fms}
    o = ReconstructionOptions()
    f, B, off = rect.focal_px, rect.baseline_mm, rect.cx_left - rect.cx_right
    drange = (f * B / o.depth_range_mm[1] + off, f * B / o.depth_range_mm[0] + off)
    from dataclasses import replace

    mo = replace(o.match, disparity_range_px=drange)
    match = match_crossings(cross["left"], cross["right"], fms["left"].white, fms["right"].white, mo,
                            masks=(masks["left"], masks["right"]))
    return rect, fms, cross, match, drange


def _distances(rect, cross, match, truth):
    """(N_left,) distance of each matched crossing's triangulated point to the true surface, mm (inf if unmatched)."""
    from fringescan.sim.metrics import MeshDistance, plane_distances

    ok = match >= 0
    pts = rect.triangulate(cross["left"].x[ok], cross["right"].x[match[ok]], cross["left"].rows[ok])
    out = np.full(len(cross["left"]), np.inf)
    if "plane" in truth.scene:
        d = np.abs(plane_distances(pts, truth.scene["plane"]["normal"], truth.scene["plane"]["offset_mm"]))
    else:
        fin = np.all(np.isfinite(pts), axis=1)
        d = np.full(len(pts), np.inf)
        if not hasattr(truth, "_mesh_distance"):
            truth._mesh_distance = MeshDistance(*truth.mesh(0), spacing_mm=1.0)  # built once per test
        d[fin] = truth._mesh_distance(pts[fin])
    out[ok] = np.nan_to_num(d, nan=np.inf)
    return out


@pytest.mark.parametrize("scene, rig_name, seed, shift", [
    ("plane", "default", 0, 1), ("plane", "narrow", 1, -1), ("plane", "default", 2, 2),
    ("head", "default", 3, -2), ("head", "narrow", 4, 1),
])
def test_injected_fringe_slip_is_undone(tmp_path, scene, rig_name, seed, shift):
    reader, truth = _session(tmp_path, scene, (640, 480), seed, RIGS[rig_name])
    rect, fms, cross, match, drange = _sparse_stage(reader)
    L, R = cross["left"], cross["right"]
    ok = match >= 0
    dist = _distances(rect, cross, match, truth)
    # matches the row matcher gets right (the rest, out of the other view, the dense stage drops)
    good = ok & (dist < 2.0)
    assert good.sum() > 0.9 * ok.sum() and good.sum() > 5000
    # slip a block of rows over the left part of the object by `shift` fringes (2 crossings each)
    rows = L.rows
    y0, y1 = np.percentile(rows[good], [30, 70])
    xm = np.median(L.x[good])
    blk = good & (rows >= y0) & (rows < y1) & (L.x < xm)
    slipped = match.copy()
    new = match[blk] + 2 * shift
    inrow = (new >= R.row_start[rows[blk]]) & (new < R.row_start[rows[blk] + 1])
    slipped[np.flatnonzero(blk)] = np.where(inrow, new, -1)
    d_bad = _distances(rect, cross, slipped, truth)
    assert np.mean(d_bad[blk & (slipped >= 0)] > 2.0) > 0.95  # the injected slip is real: a period off
    labels = link_fringe_curves(L.x, L.polarity, L.row_start)
    fixed, info = correct_fringe_order(L, R, slipped, fms["left"].white, fms["right"].white, labels,
                                       disparity_range_px=drange)
    assert info["shifted"] >= 1 and info["moved"] > 0.5 * np.count_nonzero(slipped[blk] >= 0), info
    # the slipped block was put back (not just dropped) and nothing that was right moved away
    inj = blk & (slipped >= 0)  # (a slip that left the row cannot be put back: it was unmatched)
    assert np.mean(fixed[inj] == match[inj]) > 0.9
    d_fix = _distances(rect, cross, fixed, truth)
    kept = good & (fixed >= 0)
    assert kept.sum() > 0.9 * good.sum()
    assert np.mean(d_fix[kept] > 2.0) < 0.002
    # and the correction leaves a clean match alone
    same, _ = correct_fringe_order(L, R, match, fms["left"].white, fms["right"].white, labels,
                                   disparity_range_px=drange)
    assert np.mean(same[good] == match[good]) > 0.99


def test_match_regions_split_at_a_fringe_jump(tmp_path):
    reader, truth = _session(tmp_path, "plane", (480, 360), 5, RIGS["default"])
    rect, fms, cross, match, _ = _sparse_stage(reader)
    L, R = cross["left"], cross["right"]
    labels = link_fringe_curves(L.x, L.polarity, L.row_start)
    ok = match >= 0
    reg = match_regions(L, R, match, labels)
    assert np.all((reg >= 0) == ok)
    # a clean plane is (nearly) one region
    assert np.bincount(reg[ok]).max() > 0.9 * ok.sum()
    # shift the right half of every row by one fringe: the halves fall into different regions
    xm = np.median(L.x[ok])
    half = ok & (L.x > xm)
    m2 = match.copy()
    m2[half] += 2
    m2[half & (m2 >= len(R))] = -1
    m2[half] = np.where(np.isin(m2[half], np.arange(len(R))), m2[half], -1)
    reg2 = match_regions(L, R, m2, labels)
    left_big = np.bincount(reg2[ok & ~half]).argmax()
    on_right = reg2[half & (m2 >= 0)]
    assert np.mean(on_right == left_big) < 0.05


@pytest.mark.parametrize("scene, rig_name, seed", [
    ("plane", "narrow", 0), ("plane", "default", 1), ("head", "default", 1), ("head", "narrow", 2),
])
def test_no_fringe_slip_end_to_end(tmp_path, scene, rig_name, seed):
    from fringescan.sim.metrics import completeness, score_against_truth, visible_lit_truth_points

    reader, truth = _session(tmp_path, scene, (640, 480), seed, RIGS[rig_name])
    res = reconstruct_frame(reader.rig, reader.read_frame(0), session_meta=reader.meta)
    score, _ = score_against_truth(res.cloud.points, truth, 0)
    sparse, _ = score_against_truth(res.sparse, truth, 0)
    assert score.n > 20000
    # a slipped region puts a whole patch a period (several mm) off: none may survive
    assert score.frac_over_2mm < 0.0005, score.line()
    assert sparse.frac_over_2mm < 0.0005, sparse.line()
    assert score.mean < 0.12, score.line()
    comp = completeness(res.cloud.points, visible_lit_truth_points(truth, 0))
    assert comp > {"plane": 0.93, "head": 0.62}[scene], comp


def test_no_false_face_on_a_textured_plane_and_faces_still_found(tmp_path):
    # a blotchy plane once gave a weak face detection that cut the plane to a false head box
    from fringescan.core.fringes import gray
    from fringescan.core.localize import detect_face

    reader, _ = _session(tmp_path, "plane", (1600, 1200), 1, {})
    assert detect_face(gray(reader.read_frame(0).left.white)) is None
    for seed, kw in ((0, {}), (3, RIGS["narrow"])):
        reader, _ = _session(tmp_path, "head", (640, 480), seed, kw)
        assert detect_face(gray(reader.read_frame(0).left.white)) is not None
