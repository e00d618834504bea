"""The matcher's work shared out on threads (issue 3 speed): each shortcut against its plain definition.

The range splitter, the descriptors of a subset of rows, the fused grow-and-extend pass and the
find-free region labelling must give what the plain formulations give, and one thread must keep
everything on the caller's thread.
"""
from __future__ import annotations

import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from fringescan.core.fringes import Crossings
from fringescan.core.matching import (
    CurveOrder,
    _grow_and_extend,
    _split,
    extend_runs,
    grow_matches,
    local_widths,
    log_side_gaps,
    match_regions,
    texture_descriptors,
    unmatch_edge_slides,
)


def _two(pool):
    def map_rows(fn, ranges):
        return list(pool.map(lambda r: fn(*r), ranges))
    return map_rows


def _crossings(rng, h=40, per_row=(0, 30), width=300.0):
    xs, rs = [], [0]
    for _ in range(h):
        n = int(rng.integers(*per_row))
        xs.append(np.sort(rng.uniform(0, width, n)))
        rs.append(rs[-1] + n)
    x = np.concatenate(xs)
    return Crossings(x, np.where(rng.random(x.size) < 0.5, 1, -1).astype(np.int8), np.array(rs, np.int64),
                     np.ones(x.size, np.float32))


@pytest.mark.parametrize("seed", [0, 1])
def test_split_cuts_where_the_running_sum_says(seed):
    rng = np.random.default_rng(seed)
    for t in range(2000):
        n = int(rng.integers(0, 60))
        w = [rng.random(n) < 0.3, rng.integers(0, 6, n), rng.random(n), np.ones(n)][t % 4]
        parts = int(rng.integers(1, 5))
        cum = np.cumsum(np.asarray(w, np.float64))
        if parts < 2 or n < 2:
            want = [(0, n)]
        else:
            b = np.r_[0, np.clip(np.searchsorted(cum, cum[-1] * np.arange(1, parts) / parts), 0, n), n]
            want = [(int(p), int(q)) for p, q in zip(b[:-1], b[1:]) if q > p]
        got = _split(w, parts)
        assert got == want
        assert all(isinstance(v, int) for r in got for v in r)


@pytest.mark.parametrize("seed", [0, 1])
def test_local_widths_are_the_median_gaps(seed):
    # the sliding sorted window against np.median of each crossing's gaps; whole-pixel columns tie gaps
    rng = np.random.default_rng(seed)
    for t in range(40):
        c = _crossings(rng, 12, (0, 16), width=60.0)
        if t % 2:
            c = Crossings(np.floor(c.x), c.polarity, c.row_start, c.slope)
        for radius in (0, 1, 3, 5):
            want = np.zeros(len(c))
            for y in range(c.row_start.size - 1):
                a0, a1 = c.row_start[y], c.row_start[y + 1]
                for a in range(a0, a1):
                    g = np.diff(c.x[max(a0, a - radius):min(a1 - 1, a + radius) + 1])
                    want[a] = np.median(g) if g.size else 0.0
            got = local_widths(c, radius)
            assert got.dtype == np.float32
            np.testing.assert_array_equal(got, want.astype(np.float32))


@pytest.mark.parametrize("seed", [0, 1])
def test_descriptors_of_some_rows_are_those_of_all_rows(seed):
    rng = np.random.default_rng(seed)
    h, w = 40, 320
    white = rng.uniform(0, 200, (h, w)).astype(np.float32)
    mask = rng.random((h, w)) < 0.9
    c = _crossings(rng, h, width=w - 1.0)
    widths = local_widths(c)
    widths[rng.random(len(c)) < 0.1] = 0.4  # below one pixel: the descriptor spans one
    rows = np.sort(rng.choice(h, 9, replace=False))
    on = np.isin(c.rows, rows)
    with ThreadPoolExecutor(2) as pool:
        for near in (False, True):
            full = texture_descriptors(white, c, widths, mask, near)
            assert (full >= 0).mean() > 0.5
            for map_rows in (None, _two(pool)):
                sub = texture_descriptors(white, c, widths, mask, near, rows=rows, map_rows=map_rows)
                np.testing.assert_array_equal(sub[on], full[on])
                assert np.all(sub[~on] == -1.0)
                np.testing.assert_array_equal(texture_descriptors(white, c, widths, mask, near, map_rows=map_rows), full)
    # a sample is the bilinear white image at its offset, over the mean of the patch's samples
    a = int(np.flatnonzero(np.all(full >= 0, axis=1) & (c.rows > 5) & (c.rows < h - 6))[0])
    hw = max(float(widths[a]), 1.0)
    y = float(c.rows[a])
    xx = c.x[a] - hw  # first offset of the close-up descriptor: -1 half-period, 2 rows up
    x0 = int(xx)
    raw = [white[int(y - 2), x0] * (1 - (xx - x0)) + white[int(y - 2), x0 + 1] * (xx - x0)]
    mean = 0.0
    for yo in (-2.0, 0.0, 2.0):
        for xo in (-1.0, -0.5, 0.0, 0.5, 1.0):
            p = c.x[a] + xo * hw
            q = int(p)
            mean += white[int(y + yo), q] * (1 - (p - q)) + white[int(y + yo), q + 1] * (p - q)
    assert full[a, 0] == pytest.approx(raw[0] / max(mean / 15, 1.0), rel=1e-5)


def _regions_reference(match, rows, labels, disp, hw, max_jump):
    """match_regions written out: components of the row and curve links by breadth-first search,
    numbered in the order of their smallest member."""
    n = match.size
    nb = [[] for _ in range(n)]
    for a in range(n - 1):
        if rows[a] == rows[a + 1] and match[a] >= 0 and match[a + 1] == match[a] + 1:
            nb[a].append(a + 1)
            nb[a + 1].append(a)
    order = np.lexsort((rows, labels))
    for s0, s1 in zip(order[:-1], order[1:]):
        if (labels[s0] == labels[s1] and rows[s1] - rows[s0] <= 2 and match[s0] >= 0 and match[s1] >= 0
                and abs(disp[s0] - disp[s1]) < max_jump * hw[s0]):
            nb[s0].append(s1)
            nb[s1].append(s0)
    out = np.full(n, -1)
    r = 0
    for a in range(n):
        if match[a] < 0 or out[a] >= 0:
            continue
        out[a] = r
        todo = [a]
        while todo:
            for b in nb[todo.pop()]:
                if out[b] < 0:
                    out[b] = r
                    todo.append(b)
        r += 1
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_regions_are_the_linked_components(seed):
    from fringescan.core.axis import link_fringe_curves

    rng = np.random.default_rng(seed)
    L = _crossings(rng, 30, (2, 25))
    R = Crossings(L.x - 20 + rng.normal(0, 0.6, len(L)), L.polarity, L.row_start, L.slope)
    # partners mostly the same crossing (runs along the rows), some a neighbour, some none
    match = np.arange(len(L)) + rng.choice([0, 0, 0, 0, 1, -1], len(L))
    match[(rng.random(len(L)) < 0.15) | (match < 0) | (match >= len(R))] = -1
    labels = link_fringe_curves(L.x, L.polarity, L.row_start, max_dx_px=6.0)
    if seed == 2:
        labels = rng.integers(0, 8, len(L))  # few long curves, not crossing indices
    widths = np.maximum(local_widths(L), 0.5)
    hw = np.maximum(widths.astype(np.float64), 1.0)
    disp = np.where(match >= 0, L.x - R.x[np.maximum(match, 0)], np.nan)
    for jump in (0.2, 0.5, 2.0):
        want = _regions_reference(match, L.rows, labels, disp, hw, jump)
        assert 5 < want.max() < len(L) // 2
        for order in (None, np.lexsort((L.rows, labels)), CurveOrder.of(L.rows, labels)):
            got = match_regions(L, R, match, labels, widths, max_jump_widths=jump, curve_order=order)
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("seed", [0, 1])
def test_grow_and_extend_in_one_pass_equals_the_two_calls(seed):
    from dataclasses import replace

    from fringescan.core.matching import MatchOptions, crossing_features, disparity_prior

    rng = np.random.default_rng(seed)
    h, w = 30, 400
    yy, xx = np.mgrid[0:h, 0:w + 30].astype(np.float64)
    tex = 100 + 50 * np.sin(xx / 7.0 + rng.uniform(0, 6)) * np.cos(yy / 5.0) + rng.normal(0, 2, xx.shape)
    # a right view 30 px to the left: its image the left one shifted, its crossings too, some missing
    white_l, white_r = tex[:, :w].astype(np.float32), tex[:, 30:].astype(np.float32)
    L = _crossings(rng, h, (10, 40), width=w - 60.0)
    L = Crossings(L.x + 40, L.polarity, L.row_start, L.slope)
    xr, keep = L.x - 30 + rng.normal(0, 0.05, len(L)), rng.random(len(L)) < 0.95
    rs = np.r_[0, np.cumsum([keep[L.row_start[y]:L.row_start[y + 1]].sum() for y in range(h)])].astype(np.int64)
    R = Crossings(xr[keep], L.polarity[keep], rs, np.ones(int(keep.sum()), np.float32))
    truth = np.full(len(L), -1)
    truth[keep] = np.arange(int(keep.sum()))
    match = np.where(rng.random(len(L)) < 0.5, truth, -1)
    o = replace(MatchOptions(), disparity_range_px=(0.0, 80.0))
    lw, rw = local_widths(L), local_widths(R)
    near = crossing_features(L, R, white_l, white_r * 0.9, near=True, widths=(lw, rw))
    gaps = (log_side_gaps(L), log_side_gaps(R))
    hw = np.maximum(lw, 1.0)
    prior = disparity_prior(L, R, match, rows_radius=4, widths=lw)
    g, added = grow_matches(L, R, match, prior, hw, near, o.disparity_range_px, o.grow_tol_widths, o, o.grow_max_cost,
                            gaps=gaps)
    want, extended = extend_runs(L, R, g, hw, near, prior, o.disparity_range_px, options=o, max_cost=o.extend_max_cost,
                                 gaps=gaps)
    assert added > 50 and extended > 0, (added, extended)
    with ThreadPoolExecutor(2) as pool:
        for map_rows in (None, _two(pool)):
            got, a2, e2 = _grow_and_extend(L, R, match, prior, hw, near, gaps, o, map_rows)
            np.testing.assert_array_equal(got, want)
            assert (a2, e2) == (added, extended)
    # the grown matches are mostly the true partners
    new = (want >= 0) & (match < 0)
    assert np.mean(want[new] == truth[new]) > 0.9


def test_one_thread_never_uses_the_pool(monkeypatch):
    sys.path.insert(0, str(Path(__file__).parent))
    import fringescan.reconstruction as rc
    from test_recon_scenes import Sphere, make_rig, render

    ar = make_rig(size=(320, 240), period_cam_px=10.0)
    frame = render(ar, Sphere(np.array([0.0, 0.0, 700.0]), 70.0), seed=3)
    two = rc.reconstruct_frame(ar.rig, frame, rc.ReconstructionOptions(use_face=False, threads=2))

    def no_pool():
        raise AssertionError("threads=1 handed work to the pool")

    monkeypatch.setattr(rc, "_pool", no_pool)
    one = rc.reconstruct_frame(ar.rig, frame, rc.ReconstructionOptions(use_face=False, threads=1))
    assert len(one.cloud) > 3000 and np.array_equal(one.cloud.points, two.cloud.points)
    with pytest.raises(AssertionError, match="pool"):
        rc.reconstruct_frame(ar.rig, frame, rc.ReconstructionOptions(use_face=False, threads=2))


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("slide_pairs", [3, 6])
def test_edge_slides_find_the_regions_once(seed, slide_pairs):
    # unmatching whole regions leaves the other regions as they were: the passes reuse the first pass's
    # regions, and give what single passes that find them afresh give
    sys.path.insert(0, str(Path(__file__).parent))
    from fringescan.core.axis import link_fringe_curves
    from test_recon_edge_slides import _scene

    left, right, match, true = _scene(seed, slide_pairs)
    # some rows' last matches moved a crossing on: more, smaller regions beside the slid ones
    rng = np.random.default_rng(seed)
    for y in rng.choice(30, 10, replace=False):
        a0 = left.row_start[y]
        row = match[a0:a0 + 60]
        keep = np.flatnonzero(row >= 0)[-4:]
        row[keep] = np.maximum(row[keep] - 2, row[keep][0])
    labels = link_fringe_curves(left.x, left.polarity, left.row_start)
    widths = local_widths(left)
    view = (np.zeros(30), np.full(30, 399.0))
    reg = match_regions(left, right, match, labels, widths)
    once, n1 = unmatch_edge_slides(left, right, match, labels, widths, view, max_passes=1)
    assert n1 > 100
    # the regions left are the regions of what is left (numbered alike: by their smallest member)
    after = match_regions(left, right, once, labels, widths)
    kept = np.where(once >= 0, reg, -1)
    assert np.array_equal(after >= 0, kept >= 0)
    np.testing.assert_array_equal(np.unique(kept[kept >= 0], return_inverse=True)[1], after[after >= 0])
    # all passes against single passes from scratch
    ref, total = match, 0
    for _ in range(4):
        ref, n = unmatch_edge_slides(left, right, ref, labels, widths, view, max_passes=1)
        total += n
        if n == 0:
            break
    for regions in (None, reg):
        got, dropped = unmatch_edge_slides(left, right, match, labels, widths, view, regions=regions)
        np.testing.assert_array_equal(got, ref)
        assert dropped == total
