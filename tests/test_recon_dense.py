"""The dense stage's fast kernels against direct computations and known truth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from fringescan.core.dense import _asin01, smooth_disparity
from fringescan.core.fusion import remove_outliers


def _direct_fit(d, wt, y, x, ry, rx, order):
    """Weighted least-squares polynomial of the window around (y, x), solved by numpy: the centre value."""
    h, w = d.shape
    ys, xs = np.mgrid[max(0, y - ry):min(h, y + ry + 1), max(0, x - rx):min(w, x + rx + 1)]
    v, q = d[ys, xs], wt[ys, xs]
    ok = np.isfinite(v) & (q > 0)
    dx, dy = (xs - x)[ok].astype(float), (ys - y)[ok].astype(float)
    cols = [np.ones_like(dx), dx, dy] + ([dx * dx, dx * dy, dy * dy] if order == 2 else [])
    A = np.stack(cols, 1) * np.sqrt(q[ok])[:, None]
    b = v[ok] * np.sqrt(q[ok])
    return np.linalg.lstsq(A, b, rcond=None)[0][0]


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("order", [1, 2])
def test_smooth_disparity_equals_direct_weighted_fit(seed, order):
    # smooth surface (no depth edge: the moment path everywhere), varying weights, holes and a cut border
    rng = np.random.default_rng(seed)
    h, w = 60, 70
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    d = 120 + 0.3 * xx - 0.1 * yy + 0.003 * (xx - 30) ** 2 + 0.002 * (yy - 25) ** 2 + rng.normal(0, 0.05, (h, w))
    d[rng.random((h, w)) < 0.1] = np.nan
    d[:, :8] = np.nan
    d[20:26, 30:41] = np.nan
    wt = rng.uniform(0.1, 1.0, (h, w))
    ry, rx = 6, 5
    out = smooth_disparity(d, wt, (ry, rx), 1.5, order=order)
    assert np.array_equal(np.isfinite(out), np.isfinite(d))
    pix = [(y, x) for y, x in zip(*np.nonzero(np.isfinite(d)))]
    pick = rng.choice(len(pix), 300, replace=False)
    err = [out[pix[i]] - _direct_fit(d, wt, *pix[i], ry, rx, order) for i in pick]
    assert np.max(np.abs(err)) < 2e-3  # float32 moments, a fraction of the 0.05 px noise left


def test_asin01_accuracy():
    s = np.linspace(0.0, 1.0, 200001)
    approx = np.array([_asin01(v) for v in s[::50]])
    assert np.max(np.abs(approx - np.arcsin(s[::50]))) < 3e-8


@pytest.mark.parametrize("seed", [0, 3])
def test_remove_outliers_drops_wrong_order_islands_and_spikes(seed):
    rng = np.random.default_rng(seed)
    h, w = 120, 150
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    truth = 200 + 0.05 * xx + 0.02 * yy
    d = truth + rng.normal(0, 0.05, (h, w))
    d[~((xx - 75) ** 2 / 70 ** 2 + (yy - 60) ** 2 / 55 ** 2 < 1)] = np.nan  # an oval object
    # a strip one half-period off (a fringe matched to the wrong partner) at the rim
    strip = (xx >= 10) & (xx < 16) & (yy >= 50) & (yy < 70) & np.isfinite(d)  # under 1% of the valid pixels
    d[strip] += 9.0
    spikes = (rng.integers(20, 100, 12), rng.integers(40, 110, 12))
    d[spikes] += 4.0
    out = remove_outliers(d, attach_px=1.5)
    assert not np.isfinite(out[strip]).any()
    assert not np.isfinite(out[spikes]).any()
    good = np.isfinite(d) & ~strip
    good[spikes] = False
    kept = np.isfinite(out) & good
    assert kept.sum() > 0.98 * good.sum()
    assert np.array_equal(out[kept], d[kept])  # kept pixels are untouched
    # by default a pixel on the jump stays with the surface it touches: some of the strip's outline
    loose = remove_outliers(d)
    assert np.array_equal(np.isfinite(loose) & ~strip, np.isfinite(out) & ~strip)
    inner = cv2.erode(strip.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert np.isfinite(loose[strip]).any() and not np.isfinite(loose[inner]).any()
