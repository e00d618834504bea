"""The renderer against analytic truth: phase by the method's equation (2), depth, noise, shadows."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.ndimage as nd
from fringescan.core.patterns import pattern_image
from fringescan.sim.render import Renderer, RenderOptions
from fringescan.sim.rig import SimRig
from fringescan.sim.scenes import make_scene

CLEAN = RenderOptions(noise=False, camera_blur_px=0.0, bit_depth=16)


def _eq2(t) -> tuple[np.ndarray, np.ndarray]:
    """(Ip - In) / (2 It - Ip - In) and its denominator, float64."""
    ip, inn, it = (a.astype(np.float64) for a in (t.pos, t.neg, t.white))
    den = 2 * it - ip - inn
    return (ip - inn) / np.where(den > 0, den, 1.0), den


def _well_lit(phase: np.ndarray, den: np.ndarray) -> np.ndarray:
    """Lit by the projector, bright, away from shadow / projector-frame edges by 3 pixels."""
    ok = np.isfinite(phase) & (den > 0.15 * np.nanmax(den))
    return nd.binary_erosion(ok, iterations=3)


@pytest.mark.parametrize("seed, toe_in_deg, period_camera_px, size", [
    (0, 7.0, 20.0, (400, 300)),
    (3, 0.0, 9.0, (320, 240)),
    (8, 15.0, 28.0, (360, 280)),
])
def test_equation2_phase_matches_projector_geometry(seed, toe_in_deg, period_camera_px, size):
    rig = SimRig.default(size=size, toe_in_deg=toe_in_deg, period_camera_px=period_camera_px, defocus_px=0.0)
    scene = make_scene("plane", rig, seed=seed)
    r = Renderer(rig, scene, CLEAN)
    frame = r.render_frame(0)
    truth = r.truth_maps(0.0)
    for cam in ("left", "right"):
        s, den = _eq2(getattr(frame, cam))
        phase = truth[cam]["phase"].astype(np.float64)
        ok = _well_lit(phase, den)
        assert ok.mean() > 0.3, f"{cam}: too few well-lit pixels ({ok.mean():.2f})"
        st = np.sin(phase)
        # compare phases where arcsin is well conditioned (|sin| < 0.7): d phi = d s / cos(phi)
        flank = ok & (np.abs(st) < 0.7)
        err = np.abs(np.arcsin(np.clip(s, -1, 1)) - np.arcsin(st))[flank]
        assert err.max() < 0.01, f"{cam}: max phase error {err.max():.4f} rad"
        # everywhere lit: the measured sine follows the truth (the peaks included)
        assert np.abs(s - st)[ok].max() < 0.01


def test_gamma_breaks_the_phase_and_precompensation_restores_it():
    errs = {}
    for pre in (False, True):
        rig = SimRig.default(size=(320, 240), period_camera_px=16.0, gamma=2.2, precompensated=pre, defocus_px=0.0)
        r = Renderer(rig, make_scene("plane", rig, seed=1), CLEAN)
        frame, truth = r.render_frame(0), r.truth_maps(0.0)
        s, den = _eq2(frame.left)
        phase = truth["left"]["phase"].astype(np.float64)
        flank = _well_lit(phase, den) & (np.abs(np.sin(phase)) < 0.7)
        errs[pre] = np.abs(np.arcsin(np.clip(s, -1, 1)) - np.arcsin(np.sin(phase)))[flank].max()
    assert errs[False] > 0.1      # gamma 2.2 makes the fringe far from sinusoidal
    assert errs[True] < 0.02      # 8-bit pre-compensation: only the coarse command steps remain


@pytest.mark.parametrize("seed, toe_in_deg, size", [(0, 7.0, (320, 240)), (4, 12.0, (400, 300))])
def test_truth_depth_plane_and_sphere_match_the_analytic_surface(seed, toe_in_deg, size):
    rig = SimRig.default(size=size, toe_in_deg=toe_in_deg)
    plane = make_scene("plane", rig, seed=seed)
    sphere = make_scene("sphere", rig, seed=seed)
    for scene in (plane, sphere):
        r = Renderer(rig, scene, CLEAN)
        truth = r.truth_maps(0.0)
        for cam in ("left", "right"):
            depth = truth[cam]["depth"]
            X = truth[cam]["points"]
            hit = np.isfinite(depth)
            if scene is plane:
                n, d = scene.plane_at(0)
                assert hit.mean() > 0.8
                dist = np.abs(X[hit] @ n - d)
            else:
                c, radius = scene.sphere_at(0)
                assert 0.05 < hit.mean() < 0.6
                dist = np.abs(np.linalg.norm(X[hit] - c, axis=1) - radius)
                # every pixel whose centre ray meets the true sphere (and only those, up to the
                # silhouette) has a depth
                R, T = rig.pose(cam)
                cc = R @ c + T
                rays = r._targets[cam].rays
                dvec = np.concatenate([rays, np.ones((len(rays), 1))], 1)
                dvec /= np.linalg.norm(dvec, axis=1, keepdims=True)
                b = dvec @ cc
                miss = b ** 2 - (cc @ cc - radius ** 2)
                # rays passing 3 mm (a few pixels) inside the silhouette
                inside = (miss > radius ** 2 - (radius - 3.0) ** 2).reshape(depth.shape)
                outside = (miss < -(radius + 3.0) ** 2 + radius ** 2).reshape(depth.shape)
                assert not np.any(hit[outside])
                assert np.all(hit[inside])
            assert dist.max() < 0.01, f"{type(scene).__name__} {cam}: {dist.max():.4f} mm"
            # depth is z in that camera's frame
            R, T = rig.pose(cam)
            z = (X[hit] @ R.T + T)[:, 2]
            assert np.allclose(z, depth[hit], atol=1e-3)


def test_same_seed_same_bytes_other_seed_other_noise():
    rig = SimRig.default(size=(240, 180))
    scene = make_scene("sphere", rig, seed=2)
    a = Renderer(rig, scene, RenderOptions(seed=5)).render_frame(1)
    r = Renderer(rig, scene, RenderOptions(seed=5))
    r.render_frame(0)                      # rendering something else first changes nothing
    b = r.render_frame(1)
    c = Renderer(rig, scene, RenderOptions(seed=6)).render_frame(1)
    for cam in ("left", "right"):
        for k in ("pos", "neg", "white"):
            x, y, z = (getattr(getattr(f, cam), k) for f in (a, b, c))
            assert np.array_equal(x, y)
            assert not np.array_equal(x, z)
    # the difference between two seeds is noise of the configured size: read 1.5 DN plus shot noise
    o = RenderOptions()
    bg = (a.left.white < 3) & (c.left.white < 3)   # unlit background: read noise only (clipped at 0)
    lit = (a.left.white > 100) & (c.left.white > 100)
    diff = a.left.white.astype(float) - c.left.white.astype(float)
    level = a.left.white[lit].astype(float).mean()
    expected = np.sqrt(2 * (o.read_noise_dn ** 2 + level * 255.0 / o.full_well_e))
    assert 0.8 * expected < diff[lit].std() < 1.25 * expected
    assert diff[bg].std() < diff[lit].std()


def test_shadowed_pixels_get_no_fringe_and_lit_ones_do():
    rig = SimRig.default(size=(320, 240))
    r = Renderer(rig, make_scene("head", rig, seed=0), CLEAN)
    frame, truth = r.render_frame(0), r.truth_maps(0.0)
    for cam in ("left", "right"):
        t = getattr(frame, cam)
        depth, phase = truth[cam]["depth"], truth[cam]["phase"]
        unlit = nd.binary_erosion(np.isfinite(depth) & ~np.isfinite(phase), iterations=2)
        lit = nd.binary_erosion(np.isfinite(phase), iterations=2)
        assert unlit.sum() > 50, "the head casts no shadow the truth can see"
        amp = np.abs(t.pos.astype(float) - t.neg.astype(float))
        white = t.white.astype(float)
        # in shadow only ambient light: no fringe, dim
        assert np.percentile(amp[unlit], 95) < 0.02 * white.max()
        assert np.median(white[unlit]) < 0.3 * np.median(white[lit])
        # lit: the fringes show (sin^2 averages 1/2)
        s, _ = _eq2(t)
        assert np.mean(s[lit] ** 2) > 0.3


def test_ideal_model_holds_in_linear_light():
    """I_pos + I_neg = 2 Ib and I_white = Ib + Ia with |I_pos - Ib| <= Ia, pattern by pattern."""
    rig = SimRig.default(size=(240, 180), defocus_px=0.0)
    r = Renderer(rig, make_scene("sphere", rig, seed=1), RenderOptions(noise=False, camera_blur_px=0.0))
    pos, neg, white, black = (r.render_linear(0.0, k)["left"].astype(np.float64)
                              for k in ("pos", "neg", "white", "black"))
    lit = white > black + 0.05 * white.max()
    ib = 0.5 * (pos + neg)
    ia = white - ib
    assert np.all(np.abs(pos - ib)[lit] <= ia[lit] * 1.0005 + 1e-6)
    # the black pattern leaves the projector's black level plus ambient: Ib - Ia
    assert np.allclose((ib - ia)[lit], black[lit], atol=2e-3 * white.max())


def test_render_images_by_name_and_by_image():
    rig = SimRig.default(size=(240, 180), period_px=12.0)
    r = Renderer(rig, make_scene("plane", rig, seed=0), RenderOptions(noise=False))
    p = rig.projector
    analytic = r.render_images(0.0, "pos")
    image = r.render_images(0.0, pattern_image("pos", p.size, p.period_px))
    for cam in ("left", "right"):
        a, b = analytic[cam].astype(float), image[cam].astype(float)
        assert a.mean() > 20
        # square projector pixels vs a continuous sine: close, not identical
        assert np.abs(a - b).mean() < 3.0
    # a non-vertical image (a checker board) goes through the 2-D path
    yy, xx = np.mgrid[0:p.size[1], 0:p.size[0]]
    checker = (((xx // 64) + (yy // 64)) % 2 * 255).astype(np.uint8)
    img = r.render_images(0.0, checker)["left"]
    assert img.std() > 20
    with pytest.raises(ValueError, match="projector_image"):
        r.render_images(0.0, np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="pattern"):
        r.render_images(0.0, "stripes")


def test_a_coarse_mesh_is_refined_so_the_lens_distortion_stays_exact():
    """Two triangles spanning the view: the renderer splits them (the distortion is per vertex) and
    the phase still follows the geometry."""
    from fringescan.sim.mesh import Mesh

    rig = SimRig.default(size=(320, 240), defocus_px=0.0, levels=0, toe_in_deg=4.0)
    fine = make_scene("plane", rig, seed=5).mesh_at(0)
    n = round(np.sqrt(len(fine.vertices))) - 1
    corners = [0, n, (n + 1) * n, (n + 1) ** 2 - 1]
    coarse = Mesh(fine.vertices[corners], np.array([[0, 1, 2], [1, 3, 2]], np.int32), fine.uv[corners],
                  fine.texture, fine.normals[corners])

    class TwoTriangles:
        static = True

        def mesh_at(self, t=0.0):
            return coarse

    r = Renderer(rig, TwoTriangles(), CLEAN)
    assert len(r.mesh_at(0.0).faces) >= 2 * 4 ** 3
    frame, truth = r.render_frame(0), r.truth_maps(0.0)
    s, den = _eq2(frame.left)
    phase = truth["left"]["phase"].astype(np.float64)
    flank = _well_lit(phase, den) & (np.abs(np.sin(phase)) < 0.7)
    assert flank.sum() > 1000
    assert np.abs(np.arcsin(np.clip(s, -1, 1)) - np.arcsin(np.sin(phase)))[flank].max() < 0.01


def test_sequential_capture_moves_the_subject_within_a_triplet():
    rig = SimRig.default(size=(240, 180))
    scene = make_scene("moving-head", rig, seed=2)
    quiet = RenderOptions(noise=False)
    at_once = Renderer(rig, scene, quiet).render_frame(3)
    r = Renderer(rig, scene, RenderOptions(noise=False, pattern_interval_frames=1 / 3))
    seq = r.render_frame(3)
    assert np.array_equal(seq.left.pos, at_once.left.pos)           # the first exposure is at t
    later = r._to_camera(r.render_linear(3 + 2 / 3, "white")["left"], None)
    assert np.array_equal(seq.left.white, later)                     # the white one 2/3 frame later
    assert np.abs(seq.left.white.astype(int) - at_once.left.white).mean() > 0.2
    with pytest.raises(ValueError, match="pattern_interval_frames"):
        RenderOptions(pattern_interval_frames=1.5)
