"""Triplet consistency (core.motion): synthetic triplets with a known shift, and the simulator's
sequential capture against its truth (the fringes' phase at the pos and at the neg exposure)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from fringescan.core.fringes import gray
from fringescan.core.motion import estimate_period_px, triplet_motion
from fringescan.sim.render import Renderer, RenderOptions
from fringescan.sim.rig import SimRig
from fringescan.sim.scenes import HeadScene, make_scene


def _synthetic(period_px: float, gamma: float, seed: int, shift_rad: float, size=(480, 640)):
    """(pos, neg, white) uint8 of a textured, slanted, unevenly lit surface under a projector of
    response ``c ** gamma`` (not compensated), camera blur 0.8 px and noise; neg's fringes shifted by
    ``shift_rad`` (towards -x) inside a disc.  Returns the images and the disc mask."""
    rng = np.random.default_rng(seed)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    albedo = cv2.GaussianBlur(rng.random((h, w)), (0, 0), 4.0)
    albedo = np.clip(0.55 + 0.2 * (albedo - albedo.mean()) / albedo.std(), 0.1, 1.0)
    light = 0.6 + 0.4 * np.cos(xx / w * 2.0) * np.cos(yy / h * 1.5)   # projector irradiance
    ambient = 0.15 + 0.1 * yy / h
    phase = 2 * np.pi * (xx + 0.08 * yy + 3e-4 * xx ** 2 / 2) / period_px   # slanted, chirped fringes
    disc = (xx - 0.6 * w) ** 2 + (yy - 0.45 * h) ** 2 < (0.2 * h) ** 2
    shifted = phase + np.where(disc, shift_rad, 0.0)

    def shot(emitted):
        img = 200.0 * albedo * (ambient + light * emitted)
        img = cv2.GaussianBlur(img, (0, 0), 0.8)
        return np.clip(np.rint(img + rng.normal(0, 1.5, img.shape)), 0, 255).astype(np.uint8)

    pos = shot((0.5 + 0.5 * np.sin(phase)) ** gamma)
    neg = shot((0.5 - 0.5 * np.sin(shifted)) ** gamma)
    white = shot(np.ones((h, w)))
    return pos, neg, white, disc


@pytest.mark.parametrize("period_px, gamma, seed", [(4.5, 1.0, 0), (9.0, 2.2, 1), (24.0, 2.2, 2), (12.0, 1.0, 3)])
def test_synthetic_shift_is_measured_and_flagged(period_px, gamma, seed):
    pos, neg, white, _ = _synthetic(period_px, gamma, seed, 0.0)
    still = triplet_motion(pos, neg, white)
    assert still.moved_share < 0.005, f"still triplet: {100 * still.moved_share:.2f}% flagged"
    assert abs(estimate_period_px(pos, neg, white) / period_px - 1) < 0.3
    pos, neg, white, disc = _synthetic(period_px, gamma, seed, 1.5)
    m = triplet_motion(pos, neg, white)
    # the shift in radians of phase (neg's fringes lie towards -x: negative), inside the disc
    f = m.block_px
    inside = cv2.erode(disc.astype(np.uint8), np.ones((2 * int(period_px) + 1,) * 2, np.uint8)).astype(bool)
    outside = ~cv2.dilate(disc.astype(np.uint8), np.ones((4 * int(period_px) + 1,) * 2, np.uint8)).astype(bool)
    est = m.shift_rad[inside[: m.shift_rad.shape[0] * f: f, : m.shift_rad.shape[1] * f: f]]
    # an uncompensated gamma's harmonics (kept by sharp, long fringes) pull the estimate short
    tol = 0.15 if gamma == 1.0 else 0.35
    assert abs(np.median(est) + 1.5) < tol, f"median shift {np.median(est):.3f} rad, expected -1.5"
    assert m.moved[inside].mean() > 0.95
    assert m.moved[outside].mean() < 0.005
    assert np.abs(m.shift_rad[outside[: m.shift_rad.shape[0] * f: f, : m.shift_rad.shape[1] * f: f]]).max() < 0.8


def test_rejects_bad_input():
    a = np.zeros((40, 50), np.uint8)
    with pytest.raises(ValueError, match="one shape"):
        triplet_motion(a, a[:, :-1], a)
    with pytest.raises(ValueError, match="period_px"):
        triplet_motion(a, a, a, period_px=-1.0)
    m = triplet_motion(a, a, a)  # nothing lit: nothing moved
    assert m.moved_share == 0.0 and not m.moved.any()


def test_colour_images_read_as_grey():
    pos, neg, white, _ = _synthetic(10.0, 1.0, 4, 1.5)
    grey = triplet_motion(pos, neg, white)
    rgb = triplet_motion(*(np.repeat(a[..., None], 3, axis=2) for a in (pos, neg, white)))
    assert grey.moved_share > 0.05
    assert np.array_equal(grey.moved, rgb.moved)


@pytest.mark.parametrize("scene, seed, gamma, period, bits", [("head", 0, 2.2, 5.0, 8), ("sphere", 1, 1.0, 9.0, 8),
                                                              ("plane", 2, 2.2, 14.0, 16), ("moving-head", 3, 2.2, 7.0, 8)])
def test_still_triplets_flag_nothing(scene, seed, gamma, period, bits):
    # gamma not compensated, ambient light, camera blur: pos + neg keeps the fringe's even harmonics
    rig = SimRig.default(size=(640, 480), period_camera_px=period, gamma=gamma, defocus_px=1.0)
    r = Renderer(rig, make_scene(scene, rig, seed=seed), RenderOptions(seed=seed, ambient=0.25, camera_blur_px=0.7,
                                                                       bit_depth=bits))
    frame = r.render_frame(0)
    for cam in ("left", "right"):
        t = getattr(frame, cam)
        m = triplet_motion(t.pos, t.neg, t.white)
        assert m.lit_pixels > 0.1 * t.pos.size
        assert m.moved_share < 0.005, f"{scene} {cam}: {100 * m.moved_share:.2f}% flagged"


def _local_shift(shift: np.ndarray, ok: np.ndarray, k: int = 9) -> tuple[np.ndarray, np.ndarray]:
    # the circular mean of the true shift over k x k pixels and its coherence (1: one shift throughout)
    z = np.where(ok, np.exp(1j * np.nan_to_num(shift)), 0)
    zr, zi = cv2.blur(z.real, (k, k)), cv2.blur(z.imag, (k, k))
    cnt = cv2.blur(ok.astype(np.float64), (k, k))
    mean = zr + 1j * zi
    return np.angle(mean), np.where(cnt > 0.99, np.abs(mean) / np.maximum(cnt, 1e-9), 0.0)


@pytest.mark.parametrize("seed", [7, 1])
def test_moving_head_flags_where_the_fringes_moved(seed):
    # a fast head turn (up to 60 deg yaw) captured sequentially: pos, neg, white 1/3 frame apart
    rig = SimRig.default(size=(640, 480), period_camera_px=5.0, gamma=2.2)
    scene = HeadScene(rig, seed, moving=True, yaw_amplitude_deg=60.0)
    r = Renderer(rig, scene, RenderOptions(seed=seed, pattern_interval_frames=1 / 3, ambient=0.2, camera_blur_px=0.6))
    frame = r.render_frame(0)
    t = frame.left
    shift = r.truth_maps(1 / 3)["left"]["phase"].astype(np.float64) - r.truth_maps(0.0)["left"]["phase"]
    mod = gray(t.white) - 0.5 * (gray(t.pos) + gray(t.neg))
    ok = np.isfinite(shift) & (mod > 8)
    loc, coh = _local_shift(shift, ok)
    sure = ok & (coh > 0.9)
    # the fringes moved by over a quarter period between pos and neg: pos - neg decodes a phase over
    # an eighth of a period from both exposures' and keeps under 71% of its amplitude
    moved = sure & (np.abs(loc) > np.pi / 2) & (np.abs(loc) < 2.2)
    still = sure & (np.abs(loc) < 0.4)
    assert moved.sum() > 500  # the scene does move that much
    m = triplet_motion(t.pos, t.neg, t.white)
    assert m.moved[moved].mean() > 0.7, f"{100 * m.moved[moved].mean():.0f}% of the moved pixels flagged"
    assert m.moved[still].mean() < 0.005
    # the estimate follows the truth where it is coherent and the shift moderate (it reads short of
    # the truth as the texture moves too: 5-8% here)
    f = m.block_px
    bh, bw = m.shift_rad.shape
    est = m.shift_rad[np.minimum(np.arange(t.pos.shape[0]) // f, bh - 1)][:, np.minimum(np.arange(t.pos.shape[1]) // f, bw - 1)]
    mid = sure & (np.abs(loc) > 0.3) & (np.abs(loc) < 1.2)
    ratio = np.median(-est[mid] / loc[mid])
    assert 0.85 < ratio < 1.05, f"estimate / truth {ratio:.2f}"
