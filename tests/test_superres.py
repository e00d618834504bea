"""Multi-frame super-resolution (L1 + bilateral TV) against known images."""
from __future__ import annotations

import numpy as np
import pytest

from fringescan.core.superres import SuperResOptions, super_resolve


def surface(u, v):
    return 700.0 + 4.0 * np.sin(u / 9.0) + 3.0 * np.cos(v / 7.0) + 0.8 * u


def samples(frames, noise, rng, size=(60, 45), outlier_frame=None):
    w, h = size
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    uv, z = [], []
    for k in range(frames):
        du, dv = (0.0, 0.0) if k == 0 else rng.uniform(-0.5, 0.5, 2)
        u, v = (uu + du).ravel(), (vv + dv).ravel()
        val = surface(u, v) + rng.normal(0, noise, u.size)
        if k == outlier_frame:
            bad = rng.random(u.size) < 0.2
            val[bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(5, 20, bad.sum())
        uv.append(np.stack([u, v], 1))
        z.append(val)
    return np.concatenate(uv), np.concatenate(z)[:, None]


def interior_rms(res, size, margin=3):
    u, v = res.camera_coords()
    inner = res.valid & (u > margin) & (u < size[0] - 1 - margin) & (v > margin) & (v < size[1] - 1 - margin)
    return float(np.sqrt(np.mean((res.image[0] - surface(u, v))[inner] ** 2)))


@pytest.mark.parametrize("scale,seed", [(1.0, 0), (2.0, 1)])
def test_three_shifted_frames_reduce_noise(scale, seed):
    rng = np.random.default_rng(seed)
    noise = 0.3
    uv, z = samples(3, noise, rng)
    res = super_resolve(uv, z, np.ones(len(z)), (0, 0, 60, 45), np.array([noise]),
                        SuperResOptions(scale=scale))
    assert res.image.shape == (1, int(45 * scale), int(60 * scale))
    assert interior_rms(res, (60, 45)) < 0.6 * noise


def test_one_frame_of_twenty_percent_outliers_is_rejected():
    rng = np.random.default_rng(2)
    uv, z = samples(3, 0.2, rng, outlier_frame=1)
    res = super_resolve(uv, z, np.ones(len(z)), (0, 0, 60, 45), np.array([0.2]), SuperResOptions())
    u, v = res.camera_coords()
    err = np.abs(res.image[0] - surface(u, v))[res.valid & (u > 3) & (u < 56) & (v > 3) & (v < 41)]
    assert np.percentile(err, 99) < 1.0 and np.sqrt(np.mean(err**2)) < 0.25


def test_holes_stay_holes_and_steps_stay_sharp():
    rng = np.random.default_rng(3)
    w, h = 50, 40
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    step = np.where(uu < 25, 700.0, 720.0)             # a 20 mm depth discontinuity
    keep = ((uu - 12) ** 2 + (vv - 20) ** 2) > 36       # a hole of radius 6 px
    uv = np.stack([uu[keep], vv[keep]], 1)
    z = (step[keep] + rng.normal(0, 0.1, keep.sum()))[:, None]
    res = super_resolve(uv, z, np.ones(len(z)), (0, 0, w, h), np.array([0.1]), SuperResOptions(scale=2))
    u, v = res.camera_coords()
    assert not res.valid[(u - 12) ** 2 + (v - 20) ** 2 < 9].any()
    far = res.valid & (np.abs(u - 24.5) > 1.0)
    assert np.max(np.abs(res.image[0] - np.where(u < 24.5, 700.0, 720.0))[far]) < 0.6


def test_bad_arguments_are_named():
    uv = np.zeros((5, 2))
    with pytest.raises(ValueError, match="values"):
        super_resolve(uv, np.zeros((4, 1)), np.ones(5), (0, 0, 4, 4), np.ones(1))
    with pytest.raises(ValueError, match="eps"):
        super_resolve(uv, np.zeros((5, 2)), np.ones(5), (0, 0, 4, 4), np.ones(1))
    with pytest.raises(ValueError, match="box"):
        super_resolve(uv, np.zeros((5, 1)), np.ones(5), (0, 0, 0, 4), np.ones(1))
    with pytest.raises(ValueError, match="scale"):
        SuperResOptions(scale=0)
