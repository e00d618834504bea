"""Unit tests of the reconstruction's core pieces on synthetic arrays with known truth."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.axis import estimate_axis, fit_plane, link_fringe_curves
from fringescan.core.dense import DenseOptions, half_period_phase, smooth_disparity
from fringescan.core.fringes import (
    Crossings,
    find_crossings,
    fringe_maps,
    sine_lut_from_response,
)
from fringescan.core.matching import MatchOptions, match_crossings, match_rows
from fringescan.core.mesh import grid_mesh
from fringescan.core.triangulate import triangulate_rays


def fringe_images(phase: np.ndarray, ia=90.0, ib=100.0, noise=0.0, seed=0, gamma=None, ambient=0.0):
    """pos, neg, white float images of a known phase map (optionally through a projector gamma)."""
    rng = np.random.default_rng(seed)
    if gamma is None:
        pos, neg, white = ib + ia * np.sin(phase), ib - ia * np.sin(phase), np.full(phase.shape, ib + ia)
    else:
        k = 2 * ia
        pos = ambient + k * ((1 + np.sin(phase)) / 2) ** gamma
        neg = ambient + k * ((1 - np.sin(phase)) / 2) ** gamma
        white = np.full(phase.shape, ambient + k)
    return tuple(np.clip(a + rng.normal(0, noise, a.shape), 0, 255).astype(np.float32) for a in (pos, neg, white))


@pytest.mark.parametrize("period, phase0, noise", [(4.0, 0.3, 0.0), (12.5, 1.1, 0.0), (30.0, -0.7, 0.0),
                                                    (12.5, 0.2, 1.5), (7.3, 2.0, 1.5)])
def test_crossings_subpixel_and_polarity(period, phase0, noise):
    h, w = 40, 300
    x = np.arange(w, dtype=np.float64)
    slope = 0.01 * np.arange(h)[:, None]  # each row a little different
    phase = 2 * np.pi * x[None, :] / period + phase0 + slope
    fm = fringe_maps(*fringe_images(phase, noise=noise, seed=3))
    c = find_crossings(fm)
    # truth: zeros of sin(phase): phase = k pi
    errs, pol_ok, found = [], [], 0
    for y in range(h):
        k = np.arange(np.ceil(phase[y, 0] / np.pi), np.floor(phase[y, w - 1] / np.pi) + 1)
        xt = (k * np.pi - phase0 - slope[y, 0]) * period / (2 * np.pi)
        pt = np.where(k % 2 == 0, 1, -1)  # sin rises through even multiples of pi
        xs = c.x[c.row_start[y]:c.row_start[y + 1]]
        ps = c.polarity[c.row_start[y]:c.row_start[y + 1]]
        for xv, pv in zip(xs, ps):
            j = np.argmin(np.abs(xt - xv))
            errs.append(xv - xt[j])
            pol_ok.append(pv == pt[j])
        found += len(xs)
        assert len(xs) >= len(xt) - 2
    errs = np.array(errs)
    assert all(pol_ok)
    # a 4 px fringe is far from straight over a pixel: two-point interpolation errs ~0.05 px there
    tol = (0.01 if period >= 6 else 0.06) if noise == 0 else 0.08
    assert np.sqrt(np.mean(errs ** 2)) < tol, np.sqrt(np.mean(errs ** 2))
    assert abs(np.mean(errs)) < (tol / 2 if period >= 6 else tol)


def test_crossings_ignore_unlit_and_mask():
    phase = 2 * np.pi * np.arange(200)[None, :] / 10.0 + np.zeros((10, 1))
    pos, neg, white = fringe_images(phase, noise=1.0)
    pos[:, 100:] = neg[:, 100:] = white[:, 100:] = 5.0 + np.random.default_rng(1).normal(0, 1.0, (10, 100))
    fm = fringe_maps(pos, neg, white)
    c = find_crossings(fm)
    assert c.x.max() < 101
    mask = np.zeros((10, 200), bool)
    mask[:, :50] = True
    assert find_crossings(fm, mask).x.max() < 51


@pytest.mark.parametrize("gamma, ambient", [(2.2, 0.0), (2.2, 60.0), (1.8, 25.0)])
def test_gamma_linearisation_recovers_sine(gamma, ambient):
    phase = np.linspace(0, 6 * np.pi, 500)[None, :]
    imgs = fringe_images(phase, ia=80, gamma=gamma, ambient=ambient)
    lut = (np.arange(256) / 255.0) ** gamma
    fm = fringe_maps(*imgs, sine_lut=sine_lut_from_response(lut))
    assert np.max(np.abs(fm.sine - np.sin(phase))) < 3e-3
    raw = fringe_maps(*imgs)
    assert np.max(np.abs(raw.sine - np.sin(phase))) > 0.1  # without it the fringe is distorted


def test_sine_lut_rejects_bad_response():
    with pytest.raises(ValueError, match="response_lut"):
        sine_lut_from_response(np.zeros(10))
    with pytest.raises(ValueError, match="flat"):
        sine_lut_from_response(np.full(256, 0.5))


def _crossings_from_rows(rows_x, rows_p) -> Crossings:
    x = np.concatenate([np.asarray(r, float) for r in rows_x])
    p = np.concatenate([np.asarray(r, np.int8) for r in rows_p])
    rs = np.r_[0, np.cumsum([len(r) for r in rows_x])].astype(np.int64)
    return Crossings(x, p, rs, np.ones(len(x), np.float32))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dp_matching_with_occlusions_and_false_crossings(seed):
    rng = np.random.default_rng(seed)
    h, w = 60, 400
    # textured white images, the right one a shifted copy (disparity varies smoothly along the row)
    tex = np.cumsum(np.cumsum(rng.normal(0, 1, (h + 8, w + 200)), 1), 0)
    tex = np.clip(110 + 35 * (tex - tex.mean()) / tex.std(), 10, 250)
    disp = 40.0 + 5 * np.sin(np.arange(h) / 15.0)
    wl = tex[:h, 100:100 + w].astype(np.float32)
    wr = np.stack([np.interp(np.arange(w) + disp[y], np.arange(w + 200) - 100, tex[y]) for y in range(h)]).astype(np.float32)
    Lx, Lp, Rx, Rp, truth = [], [], [], [], []
    for y in range(h):
        xl = np.arange(60.0, 380.0, 6.0) + rng.uniform(-0.3, 0.3) + 0.01 * y
        pol = np.where(np.arange(xl.size) % 2 == 0, 1, -1)
        xr = xl - disp[y]
        keep_r = np.ones(xr.size, bool)
        keep_r[rng.choice(xr.size, 3, replace=False)] = False  # occluded in the right view
        xr_k, pr_k = xr[keep_r], pol[keep_r]
        ridx = np.cumsum(keep_r) - 1
        # two false crossings in the right view
        fx = rng.uniform(xr.min(), xr.max(), 2)
        allx = np.r_[xr_k, fx]
        allp = np.r_[pr_k, np.array([1, -1])]
        order = np.argsort(allx)
        Rx.append(allx[order])
        Rp.append(allp[order])
        pos_in_sorted = np.argsort(order)
        t = np.where(keep_r, pos_in_sorted[np.clip(ridx, 0, None)], -1)
        Lx.append(xl)
        Lp.append(pol)
        truth.append(t)
    L, R = _crossings_from_rows(Lx, Lp), _crossings_from_rows(Rx, Rp)
    offs = np.r_[0, np.cumsum([len(r) for r in Rx])][:-1]
    t_global = np.concatenate([np.where(t >= 0, t + o, -1) for t, o in zip(truth, offs)])
    m = match_crossings(L, R, wl, wr, MatchOptions())
    has = t_global >= 0
    correct = (m == t_global) & has
    wrong = (m >= 0) & (m != t_global)
    assert correct.sum() / has.sum() > 0.95
    assert wrong.sum() / max(1, (m >= 0).sum()) < 0.01
    # the single pass also works on this easy case, and never pairs opposite polarities
    m1 = match_rows(L, R, wl, wr)
    ok = m1 >= 0
    assert np.all(L.polarity[ok] == R.polarity[m1[ok]])


def test_triangulate_rays_known_points():
    rng = np.random.default_rng(0)
    P = rng.uniform([-100, -100, 500], [100, 100, 900], (1000, 3))
    o1, o2 = np.zeros(3), np.array([180.0, 5.0, -3.0])
    X, gap = triangulate_rays(o1, P - o1, o2, (P - o2) * rng.uniform(0.5, 2, (1000, 1)))
    assert np.max(np.abs(X - P)) < 1e-9
    assert np.max(gap) < 1e-9
    # a ray pair offset by 1 mm: midpoint and gap
    X2, gap2 = triangulate_rays(np.zeros(3), np.array([0.0, 0, 1]), np.array([100.0, 1.0, 0]),
                                np.array([-100.0, 0, 700]))
    assert abs(gap2[()] - 1.0) < 1e-9 and abs(X2[1] - 0.5) < 1e-9
    # parallel and behind-the-camera rays give NaN
    Xp, _ = triangulate_rays(np.zeros(3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
    assert np.all(np.isnan(Xp))


@pytest.mark.parametrize("seed", [0, 1])
def test_axis_from_planes_through_a_known_line(seed):
    rng = np.random.default_rng(seed)
    d_true = np.array([0.05, 1.0, 0.03]) + rng.normal(0, 0.02, 3)
    d_true /= np.linalg.norm(d_true)
    p_true = np.array([60.0, -80.0, 20.0]) + rng.normal(0, 5, 3)
    pts, labels = [], []
    for k, ang in enumerate(np.linspace(-0.25, 0.25, 15)):
        # a fringe plane contains the axis and a direction turning about it
        base = np.cross(d_true, [0, 0, 1.0])
        base /= np.linalg.norm(base)
        other = np.cross(d_true, base)
        u = np.cos(ang) * other + np.sin(ang) * base
        t = rng.uniform(500, 800, 200)
        s = rng.uniform(-150, 150, 200)
        X = p_true + np.outer(t, u) + np.outer(s, d_true)
        X += rng.normal(0, 0.02, X.shape) + np.outer(0.002 * (t - 650) ** 2 / 650, np.cross(u, d_true)) * 0
        pts.append(X)
        labels.append(np.full(200, k))
    axis = estimate_axis(np.concatenate(pts), np.concatenate(labels))
    assert axis is not None and axis.n_planes == 15
    assert axis.angle_to(d_true) < 1e-3
    # the estimated line passes through the true one
    v = axis.point - p_true
    assert np.linalg.norm(v - (v @ d_true) * d_true) < 1.0
    n, _, rms = fit_plane(pts[0])
    assert rms < 0.05 and abs(n @ d_true) < 1e-3


def test_link_fringe_curves_follows_slanted_fringes():
    rows_x = [np.array([10.0, 20.0, 30.0]) + 0.5 * y for y in range(20)]
    rows_p = [np.array([1, -1, 1]) for _ in range(20)]
    c = _crossings_from_rows(rows_x, rows_p)
    lab = link_fringe_curves(c.x, c.polarity, c.row_start)
    assert len(np.unique(lab)) == 3
    assert len(np.unique(lab[0::3])) == 1


@pytest.mark.parametrize("period", [9.0, 16.0, 27.0])
def test_half_period_phase_from_flanks(period):
    h, w = 20, 260
    x = np.arange(w, dtype=np.float64)
    phase = 2 * np.pi * (x[None, :] + 0.3) / period + 0.02 * np.arange(h)[:, None]
    fm = fringe_maps(*fringe_images(phase, noise=0.5, seed=1))
    c = find_crossings(fm)
    ph = half_period_phase(fm.sine, c, DenseOptions())
    ok = np.isfinite(ph.psi)
    assert ok.mean() > 0.85
    psi_true = np.mod(phase, np.pi)
    # modulo pi: a pixel exactly on a crossing is the end (pi) of one half-period, the start (0) of the next
    err = 0.5 * np.angle(np.exp(2j * (ph.psi - psi_true)))[ok]
    assert np.sqrt(np.mean(err ** 2)) < 0.06
    assert np.all(ph.segment[ok] >= 0)


def test_smooth_disparity_unbiased_on_curved_surface_and_keeps_edges():
    rng = np.random.default_rng(0)
    h, w = 80, 90
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    truth = 50 + 0.2 * xx + 0.004 * (xx - 40) ** 2 + 0.003 * (yy - 30) ** 2
    truth[:, 60:] -= 8.0  # a depth step
    d = truth + rng.normal(0, 0.1, truth.shape)
    d[30:35, 10:20] = np.nan  # a hole
    out = smooth_disparity(d, np.ones_like(d), (5, 4), 1.5, order=2)
    ok = np.isfinite(out)
    assert np.array_equal(ok, np.isfinite(d))
    err = (out - truth)[ok]
    assert abs(err.mean()) < 0.01
    assert err.std() < 0.05  # noise 0.1 px averaged down
    # next to the step the two surfaces do not mix
    assert np.max(np.abs(out[:, 55:66] - truth[:, 55:66])[np.isfinite(out[:, 55:66])]) < 0.35


def test_grid_mesh_breaks_at_jumps():
    h, w = 10, 12
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    xyz = np.stack([xx, yy, np.full((h, w), 500.0)], -1)
    xyz[:, 6:, 2] += 50.0  # a step: no faces across
    valid = np.ones((h, w), bool)
    valid[0, 0] = False
    m = grid_mesh(xyz, valid)
    assert m.vertices.shape == (h * w - 1, 3)
    # full quads: 2 per cell, minus the step column and the cell at the invalid corner
    expected = 2 * (h - 1) * (w - 2) - 1
    assert m.faces.shape[0] == expected
    z = m.vertices[m.faces][:, :, 2]
    assert np.all(np.ptp(z, axis=1) < 1.0)
    assert np.all((m.uv >= 0) & (m.uv <= 1))
