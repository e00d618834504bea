"""Faint fringes (dark hair, grazing light): averaged along the fringes before decoding, against truth."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.fringes import average_faint_fringes, diff_noise, find_crossings, fringe_maps
from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
from test_recon_scenes import Plane, make_rig, render


def _fringe_images(amplitude, slant, period=12.0, size=(320, 240), noise=1.5, seed=0, base=30.0):
    """pos, neg, white of straight fringes x - slant * y = const, ``amplitude`` grey levels of Ia,
    with the true crossing columns of every row (rising and falling)."""
    rng = np.random.default_rng(seed)
    w, h = size
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    phi = 2 * np.pi * (x - slant * y) / period
    a = np.broadcast_to(np.asarray(amplitude, np.float64), (h, w))
    imgs = [base + a * (1 + s * np.sin(phi)) + rng.normal(0, noise, (h, w)) for s in (1.0, -1.0, 0.0)]
    imgs[2] = base + 2 * a + rng.normal(0, noise, (h, w))
    return [np.clip(np.rint(i), 0, 255).astype(np.uint8) for i in imgs]


def _crossing_errors(cross, slant, period, rows, cols):
    # distance of each crossing in the given rows and columns to the nearest true one (x = slant y + k P / 2)
    ys = cross.rows
    sel = np.isin(ys, rows) & (cross.x > cols[0]) & (cross.x < cols[1])
    u = (cross.x[sel] - slant * ys[sel]) / (period / 2)
    return np.abs(u - np.rint(u)) * (period / 2), sel.sum()


@pytest.mark.parametrize("slant, seed", [(0.0, 0), (0.6, 1), (-1.0, 2)])
def test_faint_fringes_averaged_along_their_slant(slant, seed):
    # left half faint (Ia 2 grey levels, read noise 1.5), right half bright (Ia 60)
    w, h, period = 320, 240, 12.0
    amp = np.where(np.arange(w)[None, :] < w // 2, 2.0, 60.0) * np.ones((h, 1))
    pos, neg, white = _fringe_images(amp, slant, period, (w, h), seed=seed)
    raw = fringe_maps(pos, neg, white)
    noise = diff_noise(raw)
    avg = average_faint_fringes(raw, snr=7.5)
    assert avg.averaged is not None
    rows = np.arange(20, h - 20)
    # the faint half is averaged, the bright half is left exactly as it was
    assert avg.averaged[rows, 20:w // 2 - 20].mean() > 0.95
    assert not avg.averaged[:, w // 2 + 20:].any()
    np.testing.assert_array_equal(avg.diff[:, w // 2 + 20:], raw.diff[:, w // 2 + 20:])
    np.testing.assert_array_equal(avg.sine[:, w // 2 + 20:], raw.sine[:, w // 2 + 20:])
    # pos - neg's noise: read noise times sqrt(2) (these images are not resampled)
    assert noise == pytest.approx(1.5 * np.sqrt(2), rel=0.2)
    # the faint half's change-overs: decoded pixel by pixel a third of them are off by more than a
    # pixel (noise crossings); averaged, about all of them are there and close to the truth
    cols = (20, w // 2 - 20)
    true_n = len(rows) * (cols[1] - cols[0]) / (period / 2)
    e_raw, _ = _crossing_errors(find_crossings(raw, min_modulation=1.0), slant, period, rows, cols)
    e_avg, n_avg = _crossing_errors(find_crossings(avg, min_modulation=1.0), slant, period, rows, cols)
    assert np.mean(e_raw > 1.0) > 0.2
    assert np.mean(e_avg > 1.0) < 0.01
    assert abs(n_avg - true_n) < 0.03 * true_n
    assert np.sqrt(np.mean(e_avg ** 2)) < min(0.35, 0.4 * np.sqrt(np.mean(e_raw ** 2)))
    # the averaged fringe keeps its contrast whatever its slant (a vertical average washes a slanted
    # one out: 0.6 of it at slant 1): sin(phi) follows the true one with a slope near 1
    y, x = np.mgrid[0:h, 0:w]
    sl = (slice(20, h - 20), slice(*cols))
    t = np.sin(2 * np.pi * (x - slant * y) / period)[sl]
    assert np.sum(avg.sine[sl] * t) / np.sum(t * t) > 0.85


def test_input_maps_are_not_changed():
    amp = np.where(np.arange(320)[None, :] < 160, 2.0, 60.0) * np.ones((240, 1))
    pos, neg, white = _fringe_images(amp, 0.3)
    raw = fringe_maps(pos, neg, white)
    before = [a.copy() for a in (raw.diff, raw.sine, raw.modulation)]
    out = average_faint_fringes(raw)
    assert out.averaged is not None and out.averaged.any()
    for a, b in zip(before, (raw.diff, raw.sine, raw.modulation)):
        np.testing.assert_array_equal(a, b)
    # in one call, as the pipeline does it: the same maps
    one = fringe_maps(pos, neg, white, faint_snr=7.5)
    np.testing.assert_array_equal(one.diff, out.diff)
    np.testing.assert_array_equal(one.averaged, out.averaged)


def test_unlit_and_evenly_lit_images_are_left_alone():
    # nothing faint beside a bright part: no noise measure, nothing averaged (a frame lit evenly
    # faint is not told from one lit evenly bright)
    rng = np.random.default_rng(3)
    black = [np.clip(np.rint(rng.normal(2, 1.5, (240, 320))), 0, 255).astype(np.uint8) for _ in range(3)]
    fm = fringe_maps(*black)
    assert average_faint_fringes(fm) is fm
    bright = fringe_maps(*_fringe_images(60.0, 0.2))
    assert average_faint_fringes(bright) is bright


class _DarkBand:
    """Albedo of a subject with dark hair beside the face: the plane's left part reflects 5% of the light."""

    def __call__(self, X):
        return np.where(X[..., 0] < -25.0, 0.05, 1.0)


@pytest.mark.parametrize("seed, period", [(0, 12.0), (1, 16.0)])
def test_dark_part_of_a_plane_is_reconstructed(seed, period):
    ar = make_rig(size=(800, 600), period_cam_px=period)
    plane = Plane(np.array([10.0, 0.0, 690.0]), np.array([0.1 * (seed - 0.5), 0.05, -1.0]))
    frame = render(ar, plane, seed=seed, albedo=_DarkBand())
    out = {}
    for name, snr in (("plain", 0.0), ("averaged", 7.5)):
        res = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False, faint_snr=snr))
        pts = res.cloud.points.astype(np.float64)
        out[name] = (pts, plane.distance(pts))
    # the dark part's Ia is about 4 grey levels under 1.5 of read noise: decoded pixel by pixel little
    # of it is there; averaged, most of it, within half a millimetre RMS, and nothing far off
    pts, d = out["averaged"]
    dark, bright = pts[:, 0] < -30.0, pts[:, 0] > -20.0
    n_plain = np.count_nonzero(out["plain"][0][:, 0] < -30.0)
    assert dark.sum() > max(5 * n_plain, 0.15 * bright.sum())
    assert np.sqrt(np.mean(d[dark] ** 2)) < 0.6
    assert np.mean(np.abs(d) > 2.0) < 0.0005
    # the bright part is as good as before
    p0, d0 = out["plain"]
    assert np.sqrt(np.mean(d[bright] ** 2)) < 1.05 * np.sqrt(np.mean(d0[p0[:, 0] > -20.0] ** 2)) + 0.002


@pytest.mark.parametrize("axis, size, albedo, seed", [(0, (800, 600), 0.025, 0), (1, (400, 300), 0.05, 0),
                                                     (1, (400, 300), 0.05, 1)])
def test_a_faint_region_that_meets_no_lit_surface_is_not_kept(axis, size, albedo, seed):
    # a plane whose left part (axis 0) or top (axis 1: whole rows, out of the matcher's reach along
    # them) is so dark that its change-overs can slip by a fringe period as a block: decoded pixel by
    # pixel, 2-3% of the points of the dark-topped plane are off by a period; averaged, such a block
    # meets the lit part with a jump and is dropped, so nothing comes out far from the plane
    ar = make_rig(size=size, period_cam_px=12.0)
    plane = Plane(np.array([10.0, 0.0, 690.0]), np.array([-0.05 + 0.1 * seed, 0.05, -1.0]))
    frame = render(ar, plane, seed=seed, albedo=lambda X: np.where(X[..., axis] < -25.0, albedo, 1.0))
    res = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False))
    d = plane.distance(res.cloud.points.astype(np.float64))
    assert len(d) > 0.08 * size[0] * size[1]
    assert np.mean(np.abs(d) > 2.0) < 0.001


def test_attached_keeps_the_surfaces_the_seeds_are_on():
    from fringescan.core.fusion import attached

    d = np.full((60, 80), np.nan)
    y, x = np.mgrid[0:60, 0:80]
    d[:, :40] = 20.0 + 0.01 * x[:, :40]          # a lit surface, seeded
    d[:, 40:60] = 20.4 + 0.01 * x[:, 40:60]      # its faint continuation: no jump
    d[:, 60:] = 32.6 + 0.01 * x[:, 60:]          # a block slipped by a period: a 12 px jump
    d[25:35, 20:22] = np.nan
    faint = np.zeros(d.shape, bool)
    faint[:, 40:] = True
    keep = attached(d, faint, 1.5)
    assert keep[:, 40:59][np.isfinite(d[:, 40:59])].all()  # (the pixel at the step itself joins nothing)
    assert not keep[:, 60:].any() and not keep[:, :40].any()
    assert not keep[np.isnan(d)].any()


def test_scattered_measures_depth_noise_in_millimetres():
    from fringescan.core.fusion import scattered

    rng = np.random.default_rng(5)
    smooth = np.full((40, 60), 30.0)
    raw = smooth + rng.normal(0, 0.1, smooth.shape)   # 0.1 px of disparity noise
    raw[:, 30:] = smooth[:, 30:] + rng.normal(0, 0.4, (40, 30))
    faint = np.ones(smooth.shape, bool)
    # depth = fb / d: at d = 30 px and fb = 30000 px mm one pixel is 33 mm; 0.1 px is 3.3 mm
    out = scattered(raw, smooth, faint, 30000.0, 0.0, 6.0)
    assert not out[:, :25].any() and out[:, 35:].all()
    assert not scattered(raw, smooth, ~faint, 30000.0, 0.0, 6.0).any()
