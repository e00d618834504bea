"""Fringes of 4-5 camera pixels a period, blurred: faint-fringe averaging against the simulator's truth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from fringescan.core.fringes import find_crossings, fringe_contrast, fringe_maps
from fringescan.core.rectify import compute_rectification, rectified_valid, rectify_image, rectify_images
from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
from fringescan.session import SessionReader
from fringescan.sim import simulate
from fringescan.sim.metrics import completeness, score_against_truth, visible_lit_truth_points
from fringescan.sim.render import RenderOptions
from fringescan.sim.rig import SimRig
from fringescan.sim.truth import Truth


@pytest.mark.parametrize("period", [4.0, 4.3, 12.0])
@pytest.mark.parametrize("contrast", [0.2, 0.6, 1.0])
def test_fringe_contrast_is_the_share_of_the_modulation_in_pos_minus_neg(period, contrast):
    # vertical fringes of exactly 4 px too: the sampling must not see one phase only
    rng = np.random.default_rng(int(10 * period + 10 * contrast))
    h, w, a, base = 240, 320, 40.0, 20.0
    x = np.arange(w, dtype=np.float64)[None, :] * np.ones((h, 1))
    s = contrast * np.sin(2 * np.pi * x / period + 0.3)
    pos, neg = base + a * (1 + s), base + a * (1 - s)
    white = base + 2 * a + 0 * x
    imgs = [np.clip(np.rint(i + rng.normal(0, 1.0, i.shape)), 0, 255).astype(np.uint8) for i in (pos, neg, white)]
    fm = fringe_maps(*imgs)
    assert fringe_contrast(fm) == pytest.approx(contrast, abs=0.03)
    assert np.isnan(fringe_contrast(fringe_maps(*[np.zeros((h, w), np.uint8)] * 3)))  # nothing lit


def _short_period_sphere(out, seed):
    # a drawn rig on which the matcher slid (sweep case 45): 4.2 px a period, 1 px of blur (pos - neg
    # keeps a fifth of the modulation), 20 deg toe-in, a sphere at the image's edge
    rig = SimRig.default(size=(1024, 768), baseline_mm=169.1, toe_in_deg=19.85, subject_distance_mm=666.2,
                         distortion=(-0.08, 0.12, 0.0004, -0.0003, 0.0), projector_offset_mm=(-42.3, -114.7, 11.9),
                         projector_roll_deg=-2.41, period_camera_px=4.23, defocus_px=0.73, gamma=2.2,
                         precompensated=True)
    opts = RenderOptions(seed=seed, exposure=0.827, ambient=0.228, read_noise_dn=1.16, camera_blur_px=1.05)
    simulate("sphere", out, frames=1, seed=seed, rig=rig, options=opts)
    return out


@pytest.fixture(scope="module")
def sphere_case(tmp_path_factory):
    made = {}

    def get(seed):
        if seed not in made:
            made[seed] = _short_period_sphere(tmp_path_factory.mktemp(f"short_{seed}"), seed)
        return made[seed]
    return get


@pytest.mark.parametrize("seed", [45, 1002])
def test_short_period_averaged_pixels_decode_on_the_surface(sphere_case, seed):
    # where the blurred fringe, averaged, stays under the noise (off the rim, in the shadow) the
    # average must not decode: its noise runs along the fringe and makes change-overs in lines
    out = sphere_case(seed)
    reader, truth = SessionReader(out / "session"), Truth(out / "truth")
    rig, fr = reader.rig, reader.read_frame(0)
    rect = compute_rectification(rig)
    for cam in ("left", "right"):
        v = rectify_images(rect, cam, dict(getattr(fr, cam).items()))
        phase = rectify_image(rect, cam, truth.phase(0, cam).astype(np.float32))
        off_px = cv2.distanceTransform(np.isnan(phase).astype(np.uint8), cv2.DIST_L2, 3)  # px off the surface
        fm = fringe_maps(v["pos"], v["neg"], v["white"], None, 7.5, (2.0, 0.7), plain_floor=2.5)
        assert fringe_contrast(fm) < 0.35
        assert fm.averaged is not None
        decoded = fm.averaged & (fm.modulation >= 1.0)  # the faint floor the reconstruction decodes them at
        assert decoded.sum() > 1000
        # more than 2 px off the surface: 32-40% without the contrast in the gate, about 10% with it
        assert np.mean(off_px[decoded] > 2) < 0.15, cam
        cross = find_crossings(fm, rectified_valid(rect, cam, getattr(rig, cam).size), min_modulation=1.0)
        xi = np.clip(np.rint(cross.x).astype(int), 0, phase.shape[1] - 1)
        av = fm.averaged[cross.rows, xi]
        assert np.mean(off_px[cross.rows[av], xi[av]] > 2) < 0.2, cam


def test_short_period_sphere_reconstruction(sphere_case):
    out = sphere_case(1002)
    reader, truth = SessionReader(out / "session"), Truth(out / "truth")
    r = reconstruct_frame(reader.rig, reader.read_frame(0), ReconstructionOptions(), session_meta=reader.meta)
    s, _ = score_against_truth(r.cloud.points, truth, 0)
    # the matcher slid without the gate: 1.4% of the points beyond 2 mm
    assert s.frac_over_2mm < 0.005
    assert s.mean < 0.2
    assert completeness(r.cloud.points, visible_lit_truth_points(truth, 0)) > 0.85
