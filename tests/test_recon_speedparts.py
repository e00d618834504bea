"""The compiled / float32 fast paths of the dense stage against float64 references and known truth.

Each fast kernel (numba, float32 moments, one-call remap) must give what the plain numpy
formulation gives: these tests keep the straightforward versions as references.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from fringescan.core.dense import smooth_disparity
from fringescan.core.fusion import fuse_maps, left_right_consistent, remove_outliers
from fringescan.core.records import DenseMaps
from fringescan.core.rectify import compute_rectification, rectify_image, rectify_images
from fringescan.core.triangulate import disparity_map_points
from fringescan.sim.rig import SimRig


def _quadric_map(h, w, seed, offset_px):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    c = rng.uniform(-1, 1, 6) * np.array([1, 0.05, 0.05, 2e-3, 2e-3, 2e-3])
    truth = offset_px + c[0] + c[1] * xx + c[2] * yy + c[3] * xx ** 2 + c[4] * xx * yy + c[5] * yy ** 2
    return truth, rng


def _wls_centre(d, q, y, x, ry, rx):
    """Float64 reference: weighted least-squares quadric of the window, value at the centre."""
    h, w = d.shape
    rows, vals, ws = [], [], []
    for yy in range(max(0, y - ry), min(h, y + ry + 1)):
        for xx in range(max(0, x - rx), min(w, x + rx + 1)):
            if q[yy, xx] > 0:
                dx, dy = xx - x, yy - y
                rows.append([1, dx, dy, dx * dx, dx * dy, dy * dy])
                vals.append(d[yy, xx])
                ws.append(q[yy, xx])
    A, b, sw = np.array(rows, float), np.array(vals), np.sqrt(np.array(ws))
    return np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)[0][0]


@pytest.mark.parametrize("seed, offset_px", [(0, 350.0), (1, -120.0), (2, 900.0)])
def test_float32_smoothing_exact_on_quadric_and_matches_float64_fit(seed, offset_px):
    h, w, r = 70, 90, (6, 5)
    truth, rng = _quadric_map(h, w, seed, offset_px)
    d = truth.copy()
    d[rng.random((h, w)) < 0.1] = np.nan  # holes
    wt = rng.uniform(0.1, 1.0, (h, w)).astype(np.float32)
    # a quadric is fitted exactly whatever the weights and holes, even at large disparities
    out = smooth_disparity(d, wt, r, 1.5, order=2)
    ok = np.isfinite(d)
    assert np.array_equal(np.isfinite(out), ok)
    assert np.max(np.abs(out - truth)[ok]) < 2e-4
    # with noise: the same centre values as a float64 weighted least-squares fit (interior, no edges)
    noisy = truth + rng.normal(0, 0.1, (h, w))
    noisy[~ok] = np.nan
    out = smooth_disparity(noisy, wt, r, 1.5, order=2)
    q = np.where(ok, wt.astype(np.float64), 0.0)
    for _ in range(40):
        y, x = int(rng.integers(8, h - 8)), int(rng.integers(8, w - 8))
        if not ok[y, x]:
            continue
        ref = _wls_centre(np.where(ok, noisy, 0.0), q, y, x, *r)
        if abs(noisy[y, x] - out[y, x]) <= 0.75:  # not refitted as an edge pixel
            assert abs(out[y, x] - ref) < 2e-4, (y, x)


def test_smoothing_keeps_a_depth_step():
    h, w = 60, 80
    truth, rng = _quadric_map(h, w, 5, 200.0)
    truth[:, 40:] += 12.0  # another surface
    d = truth + rng.normal(0, 0.05, (h, w))
    out = smooth_disparity(d, np.ones((h, w), np.float32), (6, 5), 1.5, order=2)
    err = np.abs(out - truth)
    assert np.max(err) < 0.3  # nothing pulled towards the other surface
    assert np.median(err) < 0.03


def _rig(size):
    return SimRig.default(size=size).to_rig()


@pytest.mark.parametrize("size, dtype", [((160, 120), np.uint8), ((200, 150), np.uint16)])
def test_rectify_images_bit_identical_to_one_by_one(size, dtype):
    rig = _rig(size)
    rect = compute_rectification(rig)
    rng = np.random.default_rng(size[0])
    top = 255 if dtype == np.uint8 else 4095
    tri = {k: rng.integers(0, top, size[::-1]).astype(dtype) for k in ("pos", "neg", "white")}
    for cam in ("left", "right"):
        got = rectify_images(rect, cam, tri)
        assert list(got) == ["pos", "neg", "white"]
        for k, img in tri.items():
            assert np.array_equal(got[k], rectify_image(rect, cam, img))
    # colour images and pairs take the other paths, same results
    rgb = {"white": rng.integers(0, 255, size[::-1] + (3,)).astype(np.uint8)}
    assert np.array_equal(rectify_images(rect, "left", rgb)["white"], rectify_image(rect, "left", rgb["white"]))
    pair = {k: tri[k] for k in ("pos", "neg")}
    got = rectify_images(rect, "right", pair)
    assert all(np.array_equal(got[k], rectify_image(rect, "right", pair[k])) for k in pair)


@pytest.mark.parametrize("camera, seed", [("left", 0), ("right", 1)])
def test_disparity_map_points_match_triangulation(camera, seed):
    rect = compute_rectification(_rig((320, 240)))
    W, H = rect.size
    rng = np.random.default_rng(seed)
    y0, x0, ch, cw = 30, 50, 120, 200
    off = rect.cx_left - rect.cx_right
    near = 400.0
    disp = off + rng.uniform(50, 1.2 * rect.focal_px * rect.baseline_mm / near - off, (ch, cw))
    disp[rng.random((ch, cw)) < 0.2] = np.nan
    disp[0, :5] = off - 3.0  # behind the cameras
    xyz, valid, full = disparity_map_points(rect, disp, (y0, x0), camera, near)
    assert xyz.shape == (H, W, 3) and xyz.dtype == np.float32 and valid.shape == (H, W)
    yy, xx = np.nonzero(np.isfinite(disp))
    dv = disp[yy, xx]
    X = xx + x0
    ref = rect.triangulate(X, X - dv, yy + y0) if camera == "left" else rect.triangulate(X + dv, X, yy + y0)
    good = np.all(np.isfinite(ref), axis=1) & (dv - off < rect.focal_px * rect.baseline_mm / near)
    want = np.zeros((H, W), bool)
    want[yy[good] + y0, X[good]] = True
    assert np.array_equal(valid, want) and 0 < valid.sum() < np.isfinite(disp).sum()
    assert np.allclose(xyz[valid], ref[good].astype(np.float32), atol=1e-3)
    assert np.all(np.isnan(xyz[~valid])) and np.all(np.isnan(full[~valid]))
    assert np.array_equal(full[y0:y0 + ch, x0:x0 + cw][valid[y0:y0 + ch, x0:x0 + cw]], dv[good])
    # depth from the disparity: z_rect = f B / (d - off)
    z = rect.to_rect(xyz[valid].astype(np.float64))[:, 2]
    assert np.allclose(z, rect.focal_px * rect.baseline_mm / (dv[good] - off), rtol=1e-5)
    with pytest.raises(ValueError, match="does not fit"):
        disparity_map_points(rect, disp, (H - 10, 0), camera, near)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_left_right_consistency_finds_the_corrupted_pixels(seed):
    rng = np.random.default_rng(seed)
    h, w = 40, 200
    d0 = rng.uniform(10, 30)
    dl = np.full((h, w), d0) + 0.01 * np.arange(h)[:, None]
    dr = dl.copy()  # a fronto-parallel surface: the same disparity on both grids
    bad = rng.random((h, w)) < 0.05
    dl[bad] += rng.choice([-3.0, 3.0], bad.sum())
    dl[:, :3] = np.nan
    ok_l, ok_r = left_right_consistent(dl, dr, 0.5)
    xb = np.rint(np.arange(w)[None, :] - dl)
    expect = ~bad & np.isfinite(dl) & (xb >= 0)
    assert np.array_equal(ok_l, expect)
    # a right pixel is confirmed unless its left partner is corrupted, NaN or off the grid
    part = np.rint(np.arange(w)[None, :] + dr).astype(int)
    inside = part < w
    pc = np.clip(part, 0, w - 1)
    lv = np.take_along_axis(dl, pc, axis=1)
    with np.errstate(invalid="ignore"):
        expect_r = inside & (np.abs(lv - dr) < 0.5)
    assert np.array_equal(ok_r, expect_r)


def _fuse_reference(maps, disp_left):
    L, R = maps["left"], maps["right"]
    ys, xs = np.nonzero(L.valid)
    pts = L.xyz[ys, xs].astype(np.float64)
    src = np.zeros(ys.size, np.uint8)
    w = L.valid.shape[1]
    xr = xs - disp_left[ys, xs]
    x0 = np.floor(np.nan_to_num(xr, nan=-1)).astype(np.int64)
    ok = (x0 >= 0) & (x0 + 1 < w)
    x0c = np.clip(x0, 0, w - 2)
    fx = (xr - x0c)[:, None]
    pr = R.xyz[ys, x0c] * (1 - fx) + R.xyz[ys, x0c + 1] * fx
    ok &= np.all(np.isfinite(pr), axis=1)
    pts[ok] = 0.5 * (pts[ok] + pr[ok])
    src[ok] = 2
    return pts.astype(np.float32), L.texture[ys, xs], src


@pytest.mark.parametrize("seed", [0, 3])
def test_fuse_maps_averages_partner_points(seed):
    rng = np.random.default_rng(seed)
    h, w = 50, 120
    # a plane seen by both maps: the fused point must stay on it
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    disp = 20.0 + 0.05 * xx + rng.normal(0, 0.2, (h, w))
    pl = np.stack([xx, yy, 500 + 0.3 * xx - 0.2 * yy], 2).astype(np.float32)
    vl, vr = rng.random((h, w)) > 0.15, rng.random((h, w)) > 0.15
    xl = np.where(vl[..., None], pl, np.nan)
    xr_ = np.where(vr[..., None], pl + np.float32(0.5), np.nan)
    tex = rng.integers(0, 255, (h, w, 3)).astype(np.uint8)
    maps = {"left": DenseMaps(xl, tex, vl), "right": DenseMaps(xr_, tex, vr)}
    cloud = fuse_maps(maps, np.where(vl, disp, np.nan))
    ref_p, ref_c, ref_s = _fuse_reference(maps, np.where(vl, disp, np.nan))
    assert np.allclose(cloud.points, ref_p, atol=1e-4)
    assert np.array_equal(cloud.colors, ref_c) and np.array_equal(cloud.source, ref_s)
    assert 0 < (cloud.source == 2).sum() < len(cloud)
    lone = maps["left"]
    assert np.array_equal(fuse_maps({"left": lone}, disp).source, np.zeros(vl.sum(), np.uint8))


def _outliers_reference(disparity, median_px=1.0, edge_px=1.5, frac=0.01, min_px=50):
    d = np.asarray(disparity, np.float64).copy()
    valid = np.isfinite(d)
    fill = np.where(valid, d, 0).astype(np.float32)
    hi = np.where(valid, fill, 1e6).astype(np.float32)
    lo = np.where(valid, fill, -1e6).astype(np.float32)
    mh, ml = cv2.medianBlur(hi, 5), cv2.medianBlur(lo, 5)
    count = cv2.boxFilter(valid.astype(np.float32), -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
    med = np.where(count >= 13, 0.5 * (mh + ml), np.where(np.abs(fill - mh) < np.abs(fill - ml), mh, ml))
    bad = (count >= 13) & (np.abs(fill - med) > median_px)
    d[valid & (bad | (count < 5))] = np.nan
    valid = np.isfinite(d)
    with np.errstate(invalid="ignore"):
        dx = np.abs(np.diff(np.where(valid, d, np.nan), axis=1))
        dy = np.abs(np.diff(np.where(valid, d, np.nan), axis=0))
    jump = np.zeros_like(valid)
    jump[:, 1:] |= ~(dx <= edge_px) & valid[:, 1:] & valid[:, :-1]
    jump[1:, :] |= ~(dy <= edge_px) & valid[1:, :] & valid[:-1, :]
    n, lab, stats, _ = cv2.connectedComponentsWithStats((valid & ~jump).astype(np.uint8), connectivity=4)
    if n > 1:
        keep = np.zeros(n, bool)
        keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= max(min_px, frac * valid.sum())
        good = cv2.dilate(keep[lab].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & valid
        d[~good] = np.nan
    return d


@pytest.mark.parametrize("seed", [0, 1])
def test_remove_outliers_drops_spikes_and_islands(seed):
    rng = np.random.default_rng(seed)
    h, w = 90, 140
    truth, _ = _quadric_map(h, w, seed, 150.0)
    d = truth + rng.normal(0, 0.05, (h, w))
    spikes = rng.random((h, w)) < 0.01
    d[spikes] += rng.choice([-6.0, 6.0], spikes.sum())
    d[10:16, 100:108] += 25.0  # a small island: a slipped fringe
    d[rng.random((h, w)) < 0.05] = np.nan
    out = remove_outliers(d)
    assert np.array_equal(np.isnan(out), np.isnan(_outliers_reference(d)))
    kept = np.isfinite(out)
    # spikes go (a few where holes leave their window nearly empty may stay: judged one-sided)
    spiky = spikes & np.isfinite(d)
    assert kept[spiky].mean() < 0.05
    assert not kept[11:15, 101:107].any()  # its rim is on a jump and joins the part it touches
    assert kept.sum() > 0.8 * h * w
    assert np.percentile(np.abs(out - truth)[kept], 99.5) < 0.3
