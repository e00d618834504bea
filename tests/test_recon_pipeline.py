"""End-to-end spatial reconstruction against known truth: analytic scenes and the simulator."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.records import StereoFrame, Triplet
from fringescan.core.rectify import compute_rectification
from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
from fringescan.sim.metrics import fit_sphere
from test_recon_scenes import Plane, Sphere, gamma_lut, make_rig, render


@pytest.mark.parametrize("period, toe, seed", [(9.0, 7.0, 0), (14.0, 0.0, 1), (22.0, 12.0, 2)])
def test_plane_analytic(period, toe, seed):
    ar = make_rig(size=(400, 300), period_cam_px=period, toe_in_deg=toe)
    n = np.array([0.12 * (seed - 1), 0.06, -1.0])
    plane = Plane(np.array([20.0 * seed, 0.0, 680.0 + 20 * seed]), n)
    res = reconstruct_frame(ar.rig, render(ar, plane, seed=seed), ReconstructionOptions(use_face=False))
    assert not res.warnings
    d = plane.distance(res.cloud.points.astype(np.float64))
    # 400x300: one pixel of disparity is ~5.6 mm of depth here; the phase noise in pixels grows
    # with the period, so the bound is ~0.002 px of disparity per pixel of period
    assert len(d) > 30000
    assert np.sqrt(np.mean(d ** 2)) < 0.011 * period
    assert np.mean(np.abs(d) > 2.0) < 0.001
    ds = plane.distance(res.sparse.astype(np.float64))
    assert np.median(np.abs(ds)) < 0.2
    # the dense maps are organised on the rectified grids, NaN where invalid
    for cam in ("left", "right"):
        m = res.maps[cam]
        assert m.xyz.shape == (300, 400, 3) and m.valid.shape == (300, 400)
        assert np.all(np.isfinite(m.xyz[m.valid])) and np.all(np.isnan(m.xyz[~m.valid]))
    assert set(res.timings_ms) >= {"rectify", "matching", "dense_smooth", "total"}


@pytest.mark.parametrize("radius, seed", [(80.0, 0), (60.0, 3)])
def test_sphere_analytic_radius_and_axis(radius, seed):
    ar = make_rig(size=(480, 360), period_cam_px=11.0)
    sph = Sphere(np.array([40.0 - 10 * seed, 5.0, 700.0]), radius)
    res = reconstruct_frame(ar.rig, render(ar, sph, seed=seed), ReconstructionOptions(use_face=False))
    P = res.cloud.points.astype(np.float64)
    d = sph.distance(P)
    assert np.sqrt(np.mean(d ** 2)) < 0.12
    _, r, _ = fit_sphere(P)
    assert abs(r - radius) < 0.15
    # fringe planes of a curved object pin down the projector's vertical axis
    assert res.axis is not None
    assert res.axis.angle_to(ar.axis_direction) < 0.01
    # the source point of an epipolar plane lies on the true axis
    pt = res.axis.point
    v = pt - ar.proj_centre
    assert np.linalg.norm(v - (v @ ar.axis_direction) * ar.axis_direction) < 10.0  # mm, at 700 mm


def _albedo(X):
    # a smooth texture (real surfaces have some; two fringes alone cannot tell a fringe from the
    # next one on a textureless surface larger than both views)
    return 0.75 + 0.25 * np.sin(X[..., 0] / 9.0) * np.cos(X[..., 1] / 13.0)


def test_gamma_hard_case_uses_measured_response():
    lut = gamma_lut(2.2)
    ar = make_rig(size=(400, 300), period_cam_px=14.0, response_lut=lut)
    plane = Plane(np.array([0.0, 0.0, 700.0]), np.array([0.1, 0.0, -1.0]))
    frame = render(ar, plane, seed=4, gamma=2.2, ambient=60.0, noise=3.0, gain=150.0,
                   albedo=lambda X: np.nan_to_num(_albedo(X)))
    res = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False))
    d = plane.distance(res.cloud.points.astype(np.float64))
    assert np.sqrt(np.mean(d ** 2)) < 0.25
    assert np.mean(np.abs(d) > 2.0) < 0.001


@pytest.mark.parametrize("kind", ["black", "saturated", "flat"])
def test_unreconstructable_frame_gives_empty_cloud_and_warning(kind):
    ar = make_rig(size=(200, 150))
    shape = (150, 200)
    val = {"black": 0, "saturated": 255, "flat": 128}[kind]
    img = np.full(shape, val, np.uint8)
    tri = Triplet(img, img.copy(), img.copy())
    res = reconstruct_frame(ar.rig, StereoFrame(7, tri, tri))
    assert len(res.cloud) == 0
    assert res.warnings and "frame 7" in res.warnings[0]
    assert res.maps["left"].valid.shape == shape and not res.maps["left"].valid.any()


def test_bad_input_errors_name_the_fault():
    ar = make_rig(size=(200, 150))
    img = np.zeros((100, 100), np.uint8)
    tri = Triplet(img, img, img)
    with pytest.raises(ValueError, match="left images are 100x100"):
        reconstruct_frame(ar.rig, StereoFrame(0, tri, tri))
    with pytest.raises(ValueError, match="depth_range_mm"):
        ReconstructionOptions(depth_range_mm=(500, 100))


@pytest.mark.parametrize("toe", [0.0, 10.0, 20.0])
def test_toed_in_rectification_keeps_subject_in_frame(toe):
    ar = make_rig(size=(320, 240), toe_in_deg=toe)
    rig = ar.rig
    rect = compute_rectification(rig)
    # what each camera looks at, 700 mm ahead, stays well inside its rectified image
    ahead = {"left": np.array([[0.0, 0.0, 700.0]]),
             "right": (rig.right_centre + 700.0 * rig.R.T @ np.array([0.0, 0.0, 1.0]))[None, :]}
    for cam, X in ahead.items():
        p = rect.project(X, cam)[0]
        assert 0.2 * 320 < p[0] < 0.8 * 320 and 0.2 * 240 < p[1] < 0.8 * 240, (cam, p)
    # rows are aligned and the rectified geometry triangulates exactly
    X = np.array([[30.0, -20.0, 650.0]])
    pl, pr = rect.project(X, "left")[0], rect.project(X, "right")[0]
    assert abs(pl[1] - pr[1]) < 1e-6
    assert np.allclose(rect.triangulate(pl[0], pr[0], pl[1]), X[0], atol=1e-6)


sim = pytest.importorskip("fringescan.sim")


def _sim_session(tmp_path, scene, size, seed, **kw):
    from fringescan.sim import simulate
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig

    rig = SimRig.default(size=size, **{k: v for k, v in kw.items() if k in ("gamma", "period_camera_px")})
    opts = RenderOptions(seed=seed, **{k: v for k, v in kw.items() if k in ("ambient", "read_noise_dn")})
    out = tmp_path / scene
    session = simulate(scene, out, frames=kw.get("frames", 1), seed=seed, rig=rig, options=opts,
                       measured_response=kw.get("measured_response", False), progress=False)
    return session, out / "truth"


@pytest.mark.parametrize("scene, seed, period", [("plane", 0, 12.0), ("sphere", 1, 16.0), ("head", 2, 12.0)])
def test_simulated_scenes_against_truth(tmp_path, scene, seed, period):
    from fringescan.session import SessionReader
    from fringescan.sim.metrics import (
        completeness,
        score_against_truth,
        visible_lit_truth_points,
    )
    from fringescan.sim.truth import Truth

    session, truth_dir = _sim_session(tmp_path, scene, (480, 360), seed, period_camera_px=period)
    reader = SessionReader(session)
    truth = Truth(truth_dir)
    res = reconstruct_frame(reader.rig, reader.read_frame(0), session_meta=reader.meta)
    score, extras = score_against_truth(res.cloud.points, truth, 0)
    # 480x360 is a third of the full resolution: ~3x the full-size error is expected
    assert score.n > 5000
    assert score.mean < 0.2, score.line()
    assert score.frac_over_2mm < 0.001, score.line()
    if scene == "sphere":
        assert abs(extras["radius_error_mm"]) < 0.2
    if scene != "plane":
        assert res.axis is not None and res.axis.angle_to(truth.projector.axis_direction) < 0.01
    surf = visible_lit_truth_points(truth, 0)
    # at 480x360 the limb of a sphere and the dark hair of the head are a large share of the surface
    assert completeness(res.cloud.points, surf) > {"plane": 0.9, "sphere": 0.85, "head": 0.5}[scene]


@pytest.mark.parametrize("size, channels", [((320, 240), 1), ((480, 360), 3)])
def test_warm_up_frame_runs_every_stage(size, channels):
    # the live scan compiles the kernels on this frame before any pattern is shown: it must reach the
    # dense stages (a frame rejected early would leave them to compile on the first real frame)
    from fringescan.reconstruction import warm_up_frame

    ar = make_rig(size=size, period_cam_px=11.0)
    frame = warm_up_frame(ar.rig, channels=channels)
    assert frame.left.size == size and frame.left.pos.ndim == (3 if channels == 3 else 2)
    res = reconstruct_frame(ar.rig, frame)
    # its fringes are drawn on the images, from no projector: no pencil fits them (warm_up_kernels
    # compiles the single-camera stages), and that is the only warning
    assert all("fringe planes do not fit" in w for w in res.warnings) and res.axis is not None
    assert len(res.cloud) > 0.3 * size[0] * size[1]
    from fringescan.core.fringes import fringe_maps
    assert fringe_maps(frame.left.pos, frame.left.neg, frame.left.white, faint_snr=7.5).averaged.any()
