"""The space-time stage's fast kernels against plain numpy and the synthetic face's truth: the motion field
interpolated on a map's lattice, bilinear sampling of maps, the corner gap, and the texture channels that
ride along with the super-resolution."""
from __future__ import annotations

import numpy as np
import pytest

from fringescan.core.cpd import DisplacementField
from fringescan.core.superres import SuperResOptions, super_resolve
from fringescan.core.temporal import between_samples, nearest_corner_gap, sample_maps
from fringescan.sim.synthetic_face import SyntheticCamera, SyntheticFace, synthetic_frame


def _field(points, seed, beta_mm, nonrigid_rms_mm):
    """A rigid turn plus a smooth kernel motion of a given size, centred on the points."""
    rng = np.random.default_rng(seed)
    a = np.deg2rad(2.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = rng.normal(0, 2.0, 3)
    centres = points[rng.choice(len(points), 60, replace=False)].astype(np.float64)
    f = DisplacementField(R, t, centres, rng.normal(0, 1.0, (60, 3)), beta_mm)
    g = f(points) - (points @ R.T + t)
    scale = nonrigid_rms_mm / np.sqrt(np.mean(np.sum(g.astype(np.float64) ** 2, 1)))
    return DisplacementField(R, t, centres, f.coeffs * scale, beta_mm)


@pytest.mark.parametrize("seed,beta", [(0, 50.0), (1, 30.0)])
def test_field_on_grid_matches_the_exact_field(seed, beta):
    cams = SyntheticCamera.pair(size=(400, 300), focal_px=700.0, toe_deg=14.7)
    frame = synthetic_frame(SyntheticFace(), cams, 0, noise_mm=0.15, seed=seed)
    m = frame.maps["left"]
    f = _field(m.xyz[m.valid], seed, beta, nonrigid_rms_mm=2.0)
    exact = f(m.xyz[m.valid])
    grid = f.on_grid(m.xyz, m.valid, stride=4, tol_mm=0.5)
    assert np.all(np.isnan(grid[~m.valid]))
    err = np.linalg.norm(grid[m.valid] - exact, axis=1)
    # against a registration error of about 0.1 mm, this is negligible
    assert np.sqrt(np.mean(err**2)) < 0.01 and err.max() < 0.1
    # stride 1 is the exact field everywhere
    assert np.allclose(f.on_grid(m.xyz, m.valid, stride=1)[m.valid], exact, atol=1e-4)
    # a depth step inside a cell (a pixel far from its corners' blend) is evaluated exactly
    xyz = m.xyz.copy()
    vs, us = np.nonzero(m.valid)
    i, j = vs[len(vs) // 2], us[len(us) // 2]
    i, j = i - i % 4 + 2, j - j % 4 + 2
    xyz[i, j] += np.array([0, 0, 30.0], np.float32)
    got = f.on_grid(xyz, m.valid, stride=4, tol_mm=0.5)[i, j]
    assert np.allclose(got, f(xyz[i, j][None])[0], atol=1e-3)


def _bilinear_reference(img, u, v):
    """The sampling rule written out in numpy: bilinear, the nearest pixel where a corner is NaN, NaN outside."""
    h, w = img.shape
    out = np.full(len(u), np.nan, np.float32)
    for n, (x, y) in enumerate(zip(u, v)):
        if not (-0.5 < x < w - 0.5 and -0.5 < y < h - 0.5):
            continue
        x, y = min(max(x, 0), w - 1.000001), min(max(y, 0), h - 1.000001)
        j0, i0 = min(int(np.floor(x)), w - 2), min(int(np.floor(y)), h - 2)
        fx, fy = x - j0, y - i0
        c = img[i0:i0 + 2, j0:j0 + 2]
        b = (1 - fy) * ((1 - fx) * c[0, 0] + fx * c[0, 1]) + fy * ((1 - fx) * c[1, 0] + fx * c[1, 1])
        out[n] = b if np.isfinite(b) else img[int(np.rint(y)), int(np.rint(x))]
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_sample_maps_and_corner_gap_follow_the_numpy_rule(seed):
    rng = np.random.default_rng(seed)
    img = rng.normal(700, 5, (30, 40)).astype(np.float32)
    img[rng.random(img.shape) < 0.2] = np.nan
    u = rng.uniform(-2, 42, 3000)
    v = rng.uniform(-2, 32, 3000)
    u[:5] = np.nan
    (a, b), slope = sample_maps(np.stack([img, 2 * img]), u, v)
    ref = _bilinear_reference(img, u, v)
    assert np.array_equal(np.isnan(a), np.isnan(ref))
    fin = np.isfinite(ref)
    assert np.allclose(a[fin], ref[fin], atol=1e-3) and np.allclose(b[fin], 2 * ref[fin], atol=2e-3)
    single, _ = sample_maps(img, u, v)
    assert np.array_equal(single, a, equal_nan=True)
    assert np.all(slope >= 0)
    value = rng.normal(700, 5, len(u)).astype(np.float32)
    gap = nearest_corner_gap(img, u, v, value)
    for n in range(0, len(u), 7):
        if not (np.isfinite(u[n]) and np.isfinite(v[n])):
            assert np.isnan(gap[n])
            continue
        j0, i0 = int(np.floor(u[n])), int(np.floor(v[n]))
        c = [img[i, j] for i in (i0, i0 + 1) for j in (j0, j0 + 1) if 0 <= i < 30 and 0 <= j < 40]
        d = [abs(value[n] - x) for x in c if np.isfinite(x)]
        assert (np.isnan(gap[n]) and not d) or np.isclose(gap[n], min(d), atol=1e-3)


def test_shift_add_channels_are_the_plain_shift_and_add():
    rng = np.random.default_rng(2)
    n = 20000
    uv = rng.uniform(2, 48, (n, 2))
    rng_mm = 700 + 0.05 * uv[:, :1] + rng.normal(0, 0.1, (n, 1))
    tex = rng.uniform(0, 255, (n, 3))
    w = (rng.random(n) > 0.1).astype(np.float32)
    box = (0, 0, 50, 50)
    opt = SuperResOptions()
    both = super_resolve(uv, rng_mm, w, box, np.array([0.1]), opt, shift_add=tex)
    alone = super_resolve(uv, rng_mm, w, box, np.array([0.1]), opt)
    plain = super_resolve(uv, tex, w, box, np.full(3, 3.0), SuperResOptions(iterations=0, robust_passes=0))
    assert np.allclose(both.image, alone.image, equal_nan=True)
    assert np.allclose(both.shift_add, plain.image, atol=1e-3, equal_nan=True)
    # the range is still the super-resolved one: closer to the true plane than the samples
    gu, gv = both.camera_coords()
    truth = 700 + 0.05 * gu
    assert np.sqrt(np.nanmean((both.image[0] - truth) ** 2)) < 0.05


def test_between_samples_keeps_points_among_samples_and_drops_extrapolated_ones():
    # samples on the integer pixels of columns 10..40, rows 5..35, but for a 6 x 6 hole at 20..25 x 15..20 and
    # a missing pixel at (32, 28)
    us, vs = np.meshgrid(np.arange(10, 41), np.arange(5, 36))
    keep = ~(((us >= 20) & (us <= 25) & (vs >= 15) & (vs <= 20)) | ((us == 32) & (vs == 28)))
    uv = np.stack([us[keep], vs[keep]], 1).astype(np.float64)
    box = (8, 3, 36, 36)
    # HR centres of a 1.5x grid over the box, as super_resolve places them: 1/6 or 1/2 px off the pixels
    ju, iv = np.meshgrid(np.arange(54), np.arange(54))
    gu, gv = 8 + (ju.ravel() + 0.5) / 1.5 - 0.5, 3 + (iv.ravel() + 0.5) / 1.5 - 0.5

    def among(t):      # within the samples' rectangle, not in the hole (a lone missing pixel is interpolated over)
        inside = (gu >= 10 - t) & (gu <= 40 + t) & (gv >= 5 - t) & (gv <= 35 + t)
        hole = (gu > 19 + t) & (gu < 26 - t) & (gv > 14 + t) & (gv < 21 - t)
        return inside & ~hole

    strict = between_samples(uv, box, gu, gv)
    assert np.array_equal(strict, among(0.0))
    # with a reach of 0.2 px the HR pixels 1/6 px outside the border samples stay, those 1/2 px out go
    reach = between_samples(uv, box, gu, gv, 0.2)
    assert np.array_equal(reach, among(0.2))
    assert (reach & ~strict).sum() > 0
    # a point on a pixel column needs that column only; beyond the reach it is dropped
    assert between_samples(uv, box, np.array([40.0, 40.0, 10.0, 32.0]), np.array([7.3, 35.0, 5.0, 28.0])).all()
    assert not between_samples(uv, box, np.array([40.3, 22.5]), np.array([7.3, 17.5]), 0.2).any()
    # sub-pixel samples (registered earlier frames) mark their nearest pixel
    moved = uv + np.random.default_rng(0).uniform(-0.45, 0.45, uv.shape)
    assert np.array_equal(between_samples(moved, box, gu, gv, 0.2), reach)
