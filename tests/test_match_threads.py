"""The search matcher on a caller's threads (``map_rows``) and its exact shortcuts (issue 3 speed).

The matches must not depend on how the rows are shared out, and the shortcuts (pruned DP cells,
sliding-window medians, reused white samples) must give what the plain definitions give.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import replace

import numpy as np
import pytest
from fringescan.core.axis import link_fringe_curves
from fringescan.core.fringes import Crossings, find_crossings, fringe_maps
from fringescan.core.localize import region_of_interest
from fringescan.core.matching import (
    correct_fringe_order,
    disparity_prior,
    local_widths,
    log_side_gaps,
    match_crossings,
)
from fringescan.core.rectify import rectify_image
from fringescan.reconstruction import ReconstructionOptions, rectification_for


def _sparse_inputs(tmp_path, scene, seed, size=(640, 480)):
    """Rectified crossings, white images, masks and matcher options of a simulated frame, and its truth."""
    from fringescan.session import SessionReader
    from fringescan.sim import simulate
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.truth import Truth

    out = tmp_path / f"{scene}-{seed}"
    simulate(scene, out, frames=1, seed=seed, rig=SimRig.default(size=size), options=RenderOptions(seed=seed),
             progress=False)
    reader = SessionReader(out / "session")
    frame = reader.read_frame(reader.indices[0])
    rect = rectification_for(reader.rig)
    fms, masks = {}, {}
    for cam in ("left", "right"):
        r = {k: rectify_image(rect, cam, v) for k, v in getattr(frame, cam).items()}
        fms[cam] = fringe_maps(r["pos"], r["neg"], r["white"])
        masks[cam] = region_of_interest(fms[cam].white, fms[cam].modulation, use_face=False).mask
    cross = {c: find_crossings(fms[c], masks[c]) for c in fms}
    o = ReconstructionOptions()
    f, B, off = rect.focal_px, rect.baseline_mm, rect.cx_left - rect.cx_right
    mo = replace(o.match, disparity_range_px=(f * B / o.depth_range_mm[1] + off, f * B / o.depth_range_mm[0] + off))
    return rect, cross, (fms["left"].white, fms["right"].white), (masks["left"], masks["right"]), mo, Truth(out / "truth")


@pytest.mark.parametrize("scene, seed", [("head", 0), ("sphere", 1)])
def test_two_threads_give_the_same_matches(tmp_path, scene, seed):
    rect, cross, whites, masks, mo, truth = _sparse_inputs(tmp_path, scene, seed)
    L, R = cross["left"], cross["right"]
    calls = []
    with ThreadPoolExecutor(2) as pool:
        def map_rows(fn, ranges):
            calls.append(len(ranges))
            futs = [pool.submit(fn, *r) for r in ranges[1:]]
            try:
                first = fn(*ranges[0])
            finally:
                wait(futs)
            return [first] + [f.result() for f in futs]

        m_thr, rm_thr = match_crossings(L, R, *whites, mo, masks=masks, with_row_matches=True, map_rows=map_rows)
    m, rm = match_crossings(L, R, *whites, mo, masks=masks, with_row_matches=True)
    assert len(calls) > 10 and max(calls) == 2  # the work was shared out
    np.testing.assert_array_equal(m_thr, m)
    np.testing.assert_array_equal(rm_thr, rm)
    # and the matches are real ones: their points lie on the true surface
    from fringescan.sim.metrics import MeshDistance

    ok = m >= 0
    assert ok.sum() > 5000
    pts = rect.triangulate(L.x[ok], R.x[m[ok]], L.rows[ok])
    fin = np.all(np.isfinite(pts), axis=1)
    d = MeshDistance(*truth.mesh(0), spacing_mm=1.0)(pts[fin])
    assert np.mean(d < 1.0) > 0.97


def _random_crossings(rng, h=60, per_row=(5, 30)):
    xs, rs = [], [0]
    for _ in range(h):
        n = int(rng.integers(*per_row))
        xs.append(np.sort(rng.uniform(0, 500, n)))
        rs.append(rs[-1] + n)
    x = np.concatenate(xs)
    return Crossings(x, np.where(rng.random(x.size) < 0.5, 1, -1).astype(np.int8), np.array(rs, np.int64),
                     np.ones(x.size, np.float32))


def _reference_prior(L, disp, labels, need, widths, rr, cw, min_votes, rr_fb):
    """disparity_prior's definition, written out: medians over the curve's window, else the 2D window."""
    rows = L.rows
    out = np.full(len(L), np.nan)
    order = np.lexsort((rows, labels))
    for lab in np.unique(labels):
        cur = order[labels[order] == lab]
        mk = cur[np.isfinite(disp[cur])]
        if mk.size < min_votes:
            continue
        y_first, y_last = rows[cur[0]], rows[cur[-1]]
        for a in cur:
            if not need[a]:
                continue
            y = rows[a]
            r = min(rr, y - y_first, y_last - y)
            if r < 8:
                r = min(rr, 8)
            vals = disp[mk[(rows[mk] >= y - r) & (rows[mk] <= y + r)]][:2 * rr + 2]
            if vals.size >= min_votes:
                out[a] = L.x[a] - np.median(vals)
    ok = np.isfinite(disp)
    for a in np.flatnonzero(need & np.isnan(out)):
        w = ok & (np.abs(rows - rows[a]) <= rr_fb) & (np.abs(L.x - L.x[a]) <= cw * widths[a])
        if w.sum() >= min_votes:
            out[a] = L.x[a] - np.median(disp[w])
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_disparity_prior_equals_its_definition(seed):
    # the sliding sorted window along a curve (and the 2D fallback) against plain medians; labels that
    # put several crossings of one curve on a row exercise the window's "first ones" rule
    rng = np.random.default_rng(seed)
    L = _random_crossings(rng)
    R = _random_crossings(rng)
    labels = link_fringe_curves(L.x, L.polarity, L.row_start, max_dx_px=4.0)
    if seed == 2:
        labels = rng.integers(0, 12, len(L))  # a few long, crowded curves
    match = np.where(rng.random(len(L)) < 0.6, rng.integers(0, len(R), len(L)), -1)
    disp = np.where(match >= 0, L.x - R.x[np.maximum(match, 0)], np.nan)
    need = rng.random(len(L)) < 0.7
    widths = np.maximum(local_widths(L), 1.0)
    with ThreadPoolExecutor(2) as pool:
        def two(fn, ranges):
            return list(pool.map(lambda r: fn(*r), ranges))

        for rr, rr_fb in ((12, None), (6, 3), (30, 9)):
            ref = _reference_prior(L, disp, labels, need, widths, rr, 4.0, 3, rr if rr_fb is None else rr_fb)
            assert np.isfinite(ref).sum() > 100
            for map_rows in (None, two):
                got = disparity_prior(L, R, match, labels, rows_radius=rr, widths=widths, need=need,
                                      fallback_rows_radius=rr_fb, map_rows=map_rows)
                np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)


def _dp_reference(lx, lp, lw, lgl, lgr, lf, rx, rp, rgl, rgr, rf, prior, occ, oe, tex_s, wid_s, pri_s, dlo, dhi):
    """The row DP of one row over all n x m cells, every pair priced in full (no cell skipped)."""
    n, m = lx.size, rx.size
    D = np.zeros((n + 1, m + 1))
    B = np.zeros((n + 1, m + 1), np.int8)
    D[0, :] = np.arange(m + 1) * oe
    B[0, :] = 2
    D[:, 0] = np.arange(n + 1) * oe
    B[1:, 0] = 1
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            best, bb = D[i - 1, j] + occ, 1
            if D[i, j - 1] + occ < best:
                best, bb = D[i, j - 1] + occ, 2
            a, b = i - 1, j - 1
            d = lx[a] - rx[b]
            if lp[a] == rp[b] and dlo[a] <= d <= dhi[a]:
                both = (lf[a] >= 0) & (rf[b] >= 0)
                tc = min(np.abs(lf[a] - rf[b])[both].astype(np.float64).sum() / max(both.sum(), 1) / tex_s, 3.0)
                wc = 3.0
                for t in (abs(lgl[a] - rgl[b]), abs(lgr[a] - rgr[b])):
                    if t < wc * wid_s:
                        wc = t / wid_s
                c = tc + wc
                if np.isfinite(prior[a]):
                    c += min(abs(rx[b] - prior[a]) / (max(lw[a], 1.0) * pri_s), 3.0)
                if D[i - 1, j - 1] + c < best:
                    best, bb = D[i - 1, j - 1] + c, 0
            D[i, j], B[i, j] = best, bb
    ends = [(D[i, j] + ((n - i) + (m - j)) * oe, i, j) for i in range(n + 1) for j in range(m + 1)
            if (i == 0 and j == 0) or B[i, j] == 0]
    _, i, j = min(ends, key=lambda e: e[0])
    out = np.full(n, -1)
    while i > 0 and j > 0:
        if B[i, j] == 0:
            out[i - 1] = j - 1
            i, j = i - 1, j - 1
        elif B[i, j] == 1:
            i -= 1
        else:
            j -= 1
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_pruned_row_dps_find_the_full_optimum(seed):
    # both row DPs skip the texture of pairs that cannot beat two skips; the optimum is the full one's
    from fringescan.core.matching import _dp_rows, _dp_rows_sparse

    rng = np.random.default_rng(seed)
    L, R = _random_crossings(rng, h=25, per_row=(3, 25)), _random_crossings(rng, h=25, per_row=(3, 25))
    lf = rng.uniform(0, 2, (len(L), 9)).astype(np.float32)
    rf = rng.uniform(0, 2, (len(R), 9)).astype(np.float32)
    lf[rng.random(lf.shape) < 0.1] = -1.0
    lw, rw = local_widths(L), local_widths(R)
    (lgl, lgr), (rgl, rgr) = log_side_gaps(L), log_side_gaps(R)
    prior = np.where(rng.random(len(L)) < 0.5, L.x - rng.uniform(0, 60, len(L)), np.nan)
    centre, half = rng.uniform(0, 60, len(L)), rng.uniform(5, 80, len(L))
    dlo, dhi = centre - half, centre + half
    for edge_frac in (0.8, 1.0):
        args = (L.x, L.polarity, L.row_start, lw, lgl, lgr, lf, R.x, R.polarity, R.row_start, rw, rgl, rgr, rf,
                prior, 1.0, edge_frac, 1.5, 2.0, 8.0, dlo, dhi, np.arange(25))
        full = _dp_rows(*args, np.full(len(L), -1, np.int64))
        sparse = _dp_rows_sparse(*args, np.full(len(L), -1, np.int64))
        ref = np.full(len(L), -1)
        for y in range(25):
            a0, a1, b0, b1 = L.row_start[y], L.row_start[y + 1], R.row_start[y], R.row_start[y + 1]
            r = _dp_reference(L.x[a0:a1], L.polarity[a0:a1], lw[a0:a1], lgl[a0:a1], lgr[a0:a1], lf[a0:a1],
                              R.x[b0:b1], R.polarity[b0:b1], rgl[b0:b1], rgr[b0:b1], rf[b0:b1], prior[a0:a1],
                              1.0, edge_frac * 1.0, 1.5, 2.0, 8.0, dlo[a0:a1], dhi[a0:a1])
            ref[a0:a1] = np.where(r >= 0, r + b0, -1)
        assert (ref >= 0).sum() > 50
        np.testing.assert_array_equal(full, ref)
        np.testing.assert_array_equal(sparse, ref)


@pytest.mark.parametrize("scene, seed", [("head", 2)])
def test_reused_order_samples_change_nothing(tmp_path, scene, seed):
    # the order correction takes the white samples of an earlier call where a partner is unchanged:
    # the same result as sampling afresh, even after many partners changed
    rect, cross, whites, masks, mo, truth = _sparse_inputs(tmp_path, scene, seed)
    L, R = cross["left"], cross["right"]
    m = match_crossings(L, R, *whites, mo, masks=masks)
    labels = link_fringe_curves(L.x, L.polarity, L.row_start)
    kw = dict(disparity_range_px=mo.disparity_range_px, z_threshold=mo.order_z_threshold)
    rng = np.random.default_rng(seed)
    # a third of the matches gone and a tenth moved a fringe on: other intervals, other partners
    u = rng.random(len(L))
    other = np.where(u < 0.3, -1, np.where((u > 0.9) & (m >= 0), m + 2, m))
    other[other >= len(R)] = -1
    _, info = correct_fringe_order(L, R, other, *whites, labels, **kw)
    fresh, info_f = correct_fringe_order(L, R, m, *whites, labels, **kw)
    reused, info_r = correct_fringe_order(L, R, m, *whites, labels, samples=info["samples"], **kw)
    np.testing.assert_array_equal(reused, fresh)
    assert info_r["regions"] == info_f["regions"] and info_r["moved"] == info_f["moved"]


@pytest.mark.parametrize("seed", [0, 1])
def test_near_mask_marks_every_neighbourhood(seed):
    # the marking skips what the last seed of the row marked; the set is that of the plain definition
    from fringescan.core.matching import _near_mask

    rng = np.random.default_rng(seed)
    L = _random_crossings(rng, h=40, per_row=(2, 40))
    seeds = rng.random(len(L)) < 0.3
    widths = rng.uniform(1, 12, len(L))
    got = _near_mask(L.x, L.rows, L.row_start, seeds, widths, 4, 2.0, 0, len(L))
    rows = L.rows
    ref = np.zeros(len(L), bool)
    for a in np.flatnonzero(seeds):
        ref |= (np.abs(rows - rows[a]) <= 4) & (L.x >= L.x[a] - 2.0 * widths[a]) & (L.x <= L.x[a] + 2.0 * widths[a])
    assert ref.sum() > 100 and not ref.all()
    np.testing.assert_array_equal(got, ref)
