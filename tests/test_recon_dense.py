"""The dense stage's fast kernels against direct computations and known truth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from fringescan.core.dense import DenseOptions, _asin01, half_period_phase, match_dense, smooth_disparity
from fringescan.core.fringes import find_crossings, fringe_maps
from fringescan.core.fusion import remove_outliers
from fringescan.core.localize import finite_box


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


@pytest.mark.parametrize("radius, order", [((8, 7), 2), ((7, 6), 1)])
def test_smooth_disparity_beyond_the_fused_radii_equals_direct_fit(radius, order):
    # radii past (6, 5) take the per-tap correlation path: the same fit
    rng = np.random.default_rng(5)
    h, w = 64, 72
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    d = 80 - 0.2 * xx + 0.15 * yy + 0.002 * (xx - 40) ** 2 + rng.normal(0, 0.05, (h, w))
    d[rng.random((h, w)) < 0.1] = np.nan
    d[40:47, 10:30] = np.nan
    wt = rng.uniform(0.1, 1.0, (h, w))
    ry, rx = radius
    out = smooth_disparity(d, wt, radius, 1.5, order=order)
    assert np.array_equal(np.isfinite(out), np.isfinite(d))
    pix = [(y, x) for y, x in zip(*np.nonzero(np.isfinite(d)))]
    pick = rng.choice(len(pix), 200, replace=False)
    err = [out[pix[i]] - _direct_fit(d, wt, *pix[i], ry, rx, order) for i in pick]
    assert np.max(np.abs(err)) < 2e-3


def _direct_edge_plane(d, wt, y, x, ry, rx, edge):
    """Edge-aware plane of the window around (y, x): neighbours within edge * (1 + |dx| / 2) of the
    centre (and weight > 0) only; the weighted mean when fewer than 9 of them or a line of data."""
    h, w = d.shape
    ys, xs = np.mgrid[max(0, y - ry):min(h, y + ry + 1), max(0, x - rx):min(w, x + rx + 1)]
    v, q = d[ys, xs], wt[ys, xs]
    with np.errstate(invalid="ignore"):
        ok = (np.abs(v - d[y, x]) <= edge * (1 + 0.5 * np.abs(xs - x))) & (q > 0)
    if not ok.any():
        return None
    mean = np.sum(q[ok] * v[ok]) / np.sum(q[ok])
    A = np.stack([np.ones(ok.sum()), (xs - x)[ok], (ys - y)[ok]], 1).astype(float)
    if ok.sum() < 9 or np.linalg.matrix_rank(A) < 3:
        return mean
    sw = np.sqrt(q[ok])
    return np.linalg.lstsq(A * sw[:, None], v[ok] * sw, rcond=None)[0][0]


@pytest.mark.parametrize("seed", [0, 1])
def test_refit_at_depth_edges_equals_direct_edge_aware_plane(seed):
    # two slanted surfaces meeting at a 5.5 to 20 px step along an oblique line, with holes: every pixel
    # whose window holds a jump is refitted by a plane on the other-surface-free neighbours
    rng = np.random.default_rng(seed)
    h, w = 70, 80
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    front = yy + 0.4 * xx < 50 + 5 * seed
    d = np.where(front, 150 + 0.1 * xx + 0.05 * yy, 141 - 0.05 * xx + 0.1 * yy) + rng.normal(0, 0.05, (h, w))
    d[rng.random((h, w)) < 0.08] = np.nan
    d[5:9, 60:75] = np.nan
    wt = rng.uniform(0.1, 1.0, (h, w))
    wt[rng.random((h, w)) < 0.02] = 0.0
    radius, edge = (6, 5), 1.5
    out = smooth_disparity(d, wt, radius, edge, order=2)
    assert np.array_equal(np.isfinite(out), np.isfinite(d))
    with np.errstate(invalid="ignore"):
        jx = np.abs(np.diff(d, axis=1)) > edge
        jy = np.abs(np.diff(d, axis=0)) > edge
    jump = np.zeros((h, w), bool)
    jump[:, 1:] |= jx
    jump[:, :-1] |= jx
    jump[1:] |= jy
    jump[:-1] |= jy
    near = cv2.dilate(jump.astype(np.uint8), np.ones((13, 11), np.uint8)).astype(bool) & np.isfinite(d)
    assert near.sum() > 500
    checked = 0
    for y, x in zip(*np.nonzero(near)):
        ref = _direct_edge_plane(d, wt, y, x, radius[0] // 2 + 1, radius[1] // 2 + 1, edge)
        if ref is None:
            continue
        assert abs(out[y, x] - ref) < 1e-8, (y, x)
        checked += 1
    assert checked > 500
    # and the smoothing keeps the step: no pixel is pulled towards the other surface
    truth = np.where(front, 150 + 0.1 * xx + 0.05 * yy, 141 - 0.05 * xx + 0.1 * yy)
    assert np.nanmax(np.abs(out - truth)) < 0.5


@pytest.mark.parametrize("period, shift, seed", [(14.0, 23.4, 0), (21.0, 37.7, 1)])
def test_match_dense_finds_the_shift_and_its_box(period, shift, seed):
    # view b sees view a's fringes shifted by a known disparity; crossings are paired by the shift
    rng = np.random.default_rng(seed)
    h, w = 40, 300
    x = np.arange(w, dtype=np.float64)[None, :]
    rows = 0.03 * np.arange(h)[:, None]
    views = []
    for off in (0.0, shift):
        phase = 2 * np.pi * (x + off + 0.3) / period + rows
        ia = 90.0 * np.ones((h, w))
        ia[:, :30] = 0.0  # unlit margins: the matched region is a box inside the image
        ia[:, 260:] = 0.0
        ia[:5] = 0.0
        imgs = [100 + sgn * ia * np.sin(phase) + rng.normal(0, 0.5, (h, w)) for sgn in (1, -1)] + [100 + ia]
        fm = fringe_maps(*[np.clip(a, 0, 255).astype(np.float32) for a in imgs])
        c = find_crossings(fm, ia > 0)
        views.append((fm, c, half_period_phase(fm.sine, c, DenseOptions(), fm.modulation, 4.0)))
    (_, ca, pa), (_, cb, pb) = views
    match = np.full(len(ca.x), -1, np.int64)
    for y in range(h):
        jb = np.arange(cb.row_start[y], cb.row_start[y + 1])
        for i in range(ca.row_start[y], ca.row_start[y + 1]):
            if jb.size:
                j = jb[np.argmin(np.abs(cb.x[jb] - (ca.x[i] - shift)))]
                if abs(cb.x[j] - (ca.x[i] - shift)) < 0.5 and cb.polarity[j] == ca.polarity[i]:
                    match[i] = j
    x_b, wgt, box = match_dense(pa, ca, cb, pb, match, with_box=True)
    x_b2, wgt2 = match_dense(pa, ca, cb, pb, match)
    assert np.array_equal(x_b, x_b2, equal_nan=True) and np.array_equal(wgt, wgt2)
    ok = np.isfinite(x_b)
    assert ok.sum() > 0.5 * (ia > 0).sum()
    assert np.median(np.abs(x_b - (x - shift))[ok]) < 0.05
    assert box == finite_box(x_b)
    assert box[0] >= 30 and box[2] <= 260 and box[1] >= 5
    # no finite column at all: the empty box
    none = np.full(len(ca.x), -1, np.int64)
    assert match_dense(pa, ca, cb, pb, none, with_box=True)[2] == (0, 0, 0, 0) == finite_box(np.full((h, w), np.nan))
    # matches dropped on some rows: redoing those rows of the first result gives the whole new result
    fewer = match.copy()
    cut = (ca.rows % 7 == 3) & (ca.x > 120) & (ca.x < 180)
    fewer[cut] = -1
    redo = np.unique(ca.rows[cut])
    x_new, w_new = match_dense(pa, ca, cb, pb, fewer)
    x_up, w_up = x_b.copy(), wgt.copy()
    part = match_dense(pa, ca, cb, pb, fewer, True, redo, (x_up, w_up))
    assert np.array_equal(x_up, x_new, equal_nan=True) and np.array_equal(w_up, w_new)
    assert not np.array_equal(x_new, x_b, equal_nan=True)
    assert part[2] == finite_box(np.where(np.isin(np.arange(h), redo)[:, None], x_new, np.nan))
