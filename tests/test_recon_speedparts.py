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


# --- the sparse stages' fast paths against their straightforward versions ---------------------------

def _axis_reference(points, labels, min_points=30, max_plane_rms_mm=0.5, min_extent_mm=20.0):
    """The per-curve loop estimate_axis replaced: one SVD plane fit per curve (normals, offsets, RMS)."""
    from fringescan.core.axis import fit_plane

    pts = np.asarray(points, np.float64)
    ok = np.all(np.isfinite(pts), axis=1)
    pts, lab = pts[ok], np.asarray(labels)[ok]
    order = np.argsort(lab, kind="stable")
    lab, pts = lab[order], pts[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    ends = np.r_[starts[1:], lab.size]
    normals, offsets, rmss, weights = [], [], [], []
    for s, e in zip(starts, ends):
        if e - s < min_points:
            continue
        p = pts[s:e]
        if np.ptp(p, axis=0).max() < min_extent_mm:
            continue
        n, off, rms = fit_plane(p)
        r = np.abs(p @ n - off)
        keep = r < max(3.0 * rms, 0.05)
        if keep.sum() >= min_points and not keep.all():
            n, off, rms = fit_plane(p[keep])
        if rms > max_plane_rms_mm:
            continue
        normals.append(n)
        offsets.append(off)
        rmss.append(rms)
        weights.append(np.sqrt(e - s))
    return np.array(normals), np.array(offsets), np.array(rmss)


def _fringe_planes(rng, n_planes=14, per=150):
    d = np.array([0.05, 1.0, 0.03]) + rng.normal(0, 0.02, 3)
    d /= np.linalg.norm(d)
    p0 = np.array([60.0, -80.0, 20.0]) + rng.normal(0, 5, 3)
    base = np.cross(d, [0, 0, 1.0])
    base /= np.linalg.norm(base)
    other = np.cross(d, base)
    pts, labels = [], []
    for k, ang in enumerate(np.linspace(-0.25, 0.25, n_planes)):
        u = np.cos(ang) * other + np.sin(ang) * base
        m = per if k % 5 else 20  # some curves too short to be used
        t, s = rng.uniform(600, 700, m), rng.uniform(-60, 60, m)
        if k % 7 == 3:
            s *= 0.05  # and one too narrow
        X = p0 + np.outer(t, u) + np.outer(s, d) + rng.normal(0, 0.03, (m, 3))
        X[rng.random(m) < 0.05] += rng.normal(0, 3.0, 3)  # stray matches off the plane
        pts.append(X)
        labels.append(np.full(m, k))
    pts, labels = np.concatenate(pts), np.concatenate(labels)
    pts[rng.random(len(pts)) < 0.03] = np.nan  # unmatched change-overs
    return pts, labels, d


@pytest.mark.parametrize("seed, label_map", [(0, "index"), (1, "sparse"), (2, "shuffled")])
def test_estimate_axis_matches_the_per_curve_fits(seed, label_map):
    from fringescan.core.axis import estimate_axis

    rng = np.random.default_rng(seed)
    pts, labels, d_true = _fringe_planes(rng)
    if label_map == "sparse":  # labels far apart: not usable as indices
        labels = labels * 1_000_003 + 17
    elif label_map == "shuffled":
        perm = rng.permutation(len(pts))
        pts, labels = pts[perm], labels[perm]
    N, off, rms = _axis_reference(pts, labels, min_extent_mm=20.0)
    axis = estimate_axis(pts, labels, min_extent_mm=20.0)
    # the planes it keeps are the per-curve fits (the sign of a normal is free), in the same order
    assert axis is not None and len(N) >= axis.n_planes >= 6
    dots = np.abs(axis.plane_normals @ N.T)
    idx = np.argmax(dots, axis=1)
    assert np.all(np.diff(idx) > 0) and np.allclose(dots[np.arange(len(idx)), idx], 1.0, atol=1e-12)
    sign = np.sign(np.sum(axis.plane_normals * N[idx], axis=1))
    assert np.allclose(axis.plane_offsets * sign, off[idx], atol=1e-7)
    assert np.allclose(axis.plane_rms_mm, rms[idx], atol=1e-9)
    assert axis.angle_to(d_true) < 2e-3
    assert estimate_axis(pts[:50], labels[:50]) is None


def _modulation_mask_reference(modulation, min_modulation=4.0, rel_threshold=0.04, min_area_frac=0.002):
    """modulation_mask as written with cv2 only (stats from connectedComponentsWithStats, cv2.resize back)."""
    full = np.asarray(modulation, np.float32)
    m = cv2.resize(full, (full.shape[1] // 2, full.shape[0] // 2), interpolation=cv2.INTER_AREA) \
        if min(full.shape) >= 64 else full
    lit = m > min_modulation
    if not lit.any():
        return np.zeros(full.shape, bool)
    thr = max(min_modulation, rel_threshold * float(np.percentile(m[lit][::7], 98)))
    mask = cv2.morphologyEx((m > thr).astype(np.uint8), cv2.MORPH_OPEN,
                            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_frac * m.size
    mask = keep[lab].astype(np.uint8)
    if mask.shape != full.shape:
        mask = cv2.resize(mask, (full.shape[1], full.shape[0]), interpolation=cv2.INTER_NEAREST)
    return mask.astype(bool) & (full > thr * 0.5)


@pytest.mark.parametrize("shape, seed", [((240, 320), 0), ((157, 201), 1), ((48, 60), 2), ((481, 639), 3)])
def test_modulation_mask_matches_the_cv2_formulation(shape, seed):
    from fringescan.core.localize import modulation_mask

    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    # a lit blob, a second small one (dropped), specks and noise
    mod = 80.0 * np.exp(-(((yy - 0.5 * h) / (0.3 * h)) ** 2 + ((xx - 0.45 * w) / (0.25 * w)) ** 2))
    mod += 60.0 * ((yy - 0.15 * h) ** 2 + (xx - 0.85 * w) ** 2 < (0.03 * min(h, w)) ** 2)
    mod[:, : w // 8] = 0.0  # an unlit strip
    mod += rng.normal(0, 2.0, shape) + 50.0 * (rng.random(shape) < 0.002)
    mod = np.clip(mod, 0, None).astype(np.float32)
    got = modulation_mask(mod)
    want = _modulation_mask_reference(mod)
    assert np.array_equal(got, want)
    assert 0.05 < got.mean() < 0.9 and not got[:, : w // 8 - 2].any()
    assert not modulation_mask(np.zeros(shape, np.float32)).any()


@pytest.mark.parametrize("dtype, lut", [(np.uint8, False), (np.uint8, True), (np.uint16, False)])
def test_fringe_maps_on_raw_channels_equal_the_float_path(dtype, lut):
    from fringescan.core.fringes import fringe_maps, gray, sine_lut_from_response

    rng = np.random.default_rng(7)
    h, w = 90, 130
    top = 255 if dtype == np.uint8 else 4095
    phase = 2 * np.pi * np.arange(w)[None, :] / 11.0 + 0.02 * np.arange(h)[:, None]
    ia, ib = 0.35 * top, 0.45 * top
    imgs = [ib + ia * np.sin(phase), ib - ia * np.sin(phase), np.full(phase.shape, ib + ia)]
    imgs = [np.clip(a + rng.normal(0, 0.01 * top, a.shape), 0, top).astype(dtype) for a in imgs]
    stacked = cv2.merge(imgs)  # channel views of one interleaved image, as a remap of a stack gives
    views = [stacked[..., i] for i in range(3)]
    table = sine_lut_from_response(np.linspace(0, 1, 256) ** 2.2) if lut else None
    ref = fringe_maps(*(gray(a) for a in imgs), sine_lut=table)
    for got in (fringe_maps(*views, sine_lut=table), fringe_maps(*imgs, sine_lut=table)):
        for k in ("diff", "sine", "modulation", "white"):
            assert np.array_equal(getattr(got, k), getattr(ref, k)), k


@pytest.mark.parametrize("period, seed", [(9.0, 0), (17.0, 1)])
def test_crossings_in_a_mask_band_are_the_unmasked_ones_inside_it(period, seed):
    from fringescan.core.fringes import find_crossings, fringe_maps

    rng = np.random.default_rng(seed)
    h, w = 60, 240
    phase = 2 * np.pi * np.arange(w)[None, :] / period + 0.05 * np.arange(h)[:, None] + rng.uniform(0, 6)
    pos, neg = 100 + 80 * np.sin(phase), 100 - 80 * np.sin(phase)
    imgs = [np.clip(a + rng.normal(0, 1.0, a.shape), 0, 255).astype(np.float32) for a in (pos, neg, np.full((h, w), 180.0))]
    fm = fringe_maps(*imgs)
    full = find_crossings(fm)
    y0, y1, x0, x1 = 10, 45, 37, 190
    band = np.zeros((h, w), bool)
    band[y0:y1, x0:x1] = True
    got = find_crossings(fm, band)
    rows = full.rows
    xi = np.floor(full.x).astype(int)
    inside = (rows >= y0) & (rows < y1) & (xi >= x0) & (xi + 1 < x1)
    assert np.array_equal(got.x, full.x[inside]) and np.array_equal(got.polarity, full.polarity[inside])
    assert np.array_equal(got.rows, rows[inside]) and len(got) > 100
    assert len(find_crossings(fm, np.zeros((h, w), bool))) == 0


def test_face_image_scaling_matches_numpy():
    from fringescan.core.localize import _to_uint8

    rng = np.random.default_rng(4)
    for top in (255.0, 231.0, 17.3, 4095.0):
        img = (rng.random((120, 170)) * top).astype(np.float32)
        m = max(float(img.max()), 1e-6)
        out = np.empty(img.shape, np.uint8)
        _to_uint8(img, np.float32(m), out)
        assert np.array_equal(out, np.clip(img / m * 255.0, 0, 255).astype(np.uint8))


@pytest.mark.parametrize("seed", [0, 1])
def test_two_threads_give_the_one_thread_result(seed):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
    from test_recon_scenes import Sphere, make_rig, render

    ar = make_rig(size=(320, 240), period_cam_px=10.0)
    frame = render(ar, Sphere(np.array([10.0 * seed, 0.0, 700.0]), 70.0), seed=seed)
    one = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False, threads=1))
    two = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False, threads=2))
    assert len(one.cloud) > 3000 and not one.warnings and two.warnings == one.warnings
    assert np.array_equal(one.cloud.points, two.cloud.points) and np.array_equal(one.sparse, two.sparse)
    for cam in ("left", "right"):
        assert np.array_equal(one.maps[cam].xyz, two.maps[cam].xyz, equal_nan=True)
        assert np.array_equal(one.maps[cam].texture, two.maps[cam].texture)
        assert np.array_equal(one.disparity[cam], two.disparity[cam], equal_nan=True)
    assert np.array_equal(one.axis.direction, two.axis.direction)
    assert list(one.timings_ms) == list(two.timings_ms) and two.timings_ms["total"] > 0
    with pytest.raises(ValueError, match="threads"):
        ReconstructionOptions(threads=3)


@pytest.mark.parametrize("seed", [0, 1])
def test_finite_box_is_the_box_of_the_finite_mask(seed):
    from fringescan.core.localize import finite_box, mask_box

    rng = np.random.default_rng(seed)
    for _ in range(100):
        h, w = (int(v) for v in rng.integers(1, 30, 2))
        a = np.full((h, w), np.nan)
        for _ in range(int(rng.integers(0, 5))):
            a[rng.integers(0, h), rng.integers(0, w)] = rng.choice([1.0, np.inf, -2.0])
        box = finite_box(a)
        assert box == mask_box(np.isfinite(a))
        if np.isfinite(a).any():
            x0, y0, x1, y1 = box
            assert np.isfinite(a[y0:y1, x0:x1]).sum() == np.isfinite(a).sum()
        else:
            assert box == (0, 0, 0, 0)


@pytest.mark.parametrize("seed", [0, 1])
def test_rectified_triangulation_matches_the_numpy_formulation(seed):
    rect = compute_rectification(_rig((320, 240)))
    rng = np.random.default_rng(seed)
    n = 5000
    xl = rng.uniform(0, 320, n)
    xr = xl - rng.uniform(-10, 120, n) + (rect.cx_right - rect.cx_left)  # some disparities not positive
    y = rng.uniform(0, 240, n)
    xl[:7] = np.nan

    def reference(xl, xr, y):
        xl, xr, y = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (xl, xr, y)))
        a0 = xl - rect.cx_left
        d = a0 - (xr - rect.cx_right)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(d > 0, rect.focal_px * rect.baseline_mm / d, np.nan)
        s = z / rect.focal_px
        X = np.stack([a0 * s, (y - rect.cy) * s, z], axis=-1)
        return rect.to_world(X)

    got = rect.triangulate(xl, xr, y)
    want = reference(xl, xr, y)
    assert got.shape == (n, 3) and np.array_equal(np.isnan(got), np.isnan(want))
    assert 0.05 < np.isnan(got[:, 0]).mean() < 0.5
    assert np.allclose(got, want, rtol=0, atol=1e-9, equal_nan=True)
    # broadcasting: one row for all, a 2-D block
    assert np.allclose(rect.triangulate(xl[7:19].reshape(3, 4), 150.0, 33), reference(xl[7:19].reshape(3, 4), 150.0, 33),
                       atol=1e-9, equal_nan=True)
    # the point projects back to where it was seen
    ok = np.isfinite(got[:, 0])
    assert np.allclose(rect.project(got[ok], "left"), np.stack([xl[ok], y[ok]], axis=1), atol=1e-6)
