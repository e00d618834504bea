"""Run extension by fringe order (core.matching.extend_runs) against known partners."""
import numpy as np
import pytest

from fringescan.core.fringes import Crossings
from fringescan.core.matching import MatchOptions, crossing_features, extend_runs, local_widths


def _crossings(rows_x, rows_p) -> Crossings:
    x = np.concatenate([np.asarray(r, float) for r in rows_x])
    p = np.concatenate([np.asarray(r, np.int8) for r in rows_p])
    rs = np.r_[0, np.cumsum([len(r) for r in rows_x])].astype(np.int64)
    return Crossings(x, p, rs, np.ones(len(x), np.float32))


def _rim_scene(seed, hidden=()):
    """Rows of 36 crossings whose disparity grows fast towards the right end (a rim); the right view
    misses the crossings ``hidden`` (an occlusion).  Returns crossings, images and the true partners."""
    rng = np.random.default_rng(seed)
    h, w, k = 24, 420, 36
    kk = np.arange(k)
    tex = np.cumsum(np.cumsum(rng.normal(0, 1, (h + 8, w)), 1), 0)
    wl = np.clip(110 + 35 * (tex - tex.mean()) / tex.std(), 10, 250)[:h].astype(np.float32)
    xs = np.arange(w, dtype=np.float64)
    wr = np.empty_like(wl)
    Lx, Lp, Rx, Rp, part = [], [], [], [], []
    off = 0
    for y in range(h):
        xl = 60.0 + 9.0 * kk + rng.uniform(-0.3, 0.3)
        d = 40.0 + 0.1 * np.clip(kk - 20, 0, None) ** 2 + 0.05 * y
        pol = np.where(kk % 2 == 0, 1, -1).astype(np.int8)
        # the right image: the left one seen through the disparity (x_right = x_left - d(x_left))
        dl = np.interp(xs, xl, d)
        wr[y] = np.interp(xs, xs - dl, wl[y])
        keep = np.ones(k, bool)
        keep[list(hidden)] = False
        Lx.append(xl)
        Lp.append(pol)
        Rx.append((xl - d)[keep])
        Rp.append(pol[keep])
        part.append(np.where(keep, off + np.cumsum(keep) - 1, -1))
        off += int(keep.sum())
    return _crossings(Lx, Lp), _crossings(Rx, Rp), wl, wr, np.concatenate(part)


@pytest.mark.parametrize("seed", [0, 1])
def test_extend_runs_follows_the_order_to_the_rim(seed):
    L, R, wl, wr, part = _rim_scene(seed)
    kk = np.tile(np.arange(36), 24)
    match = np.where(kk <= 20, part, -1)  # the interior matched, the rim left to extend
    feats = crossing_features(L, R, wl, wr, near=True)
    m, added = extend_runs(L, R, match, local_widths(L), feats, options=MatchOptions())
    assert added > 0
    rim = kk > 20
    assert np.mean(m[rim] == part[rim]) > 0.95
    assert np.all((m < 0) | (m == part))  # never a wrong partner
    # a prior that disagrees with the order blocks the extension
    bad_prior = np.where(rim, R.x[np.maximum(part, 0)] + 18.0, np.nan)  # a fringe further
    m2, _ = extend_runs(L, R, match, local_widths(L), feats, prior_x_right=bad_prior, options=MatchOptions())
    assert np.all(m2[rim] < 0)


@pytest.mark.parametrize("seed", [0, 1])
def test_extend_runs_stops_at_an_occlusion(seed):
    # two fringes hidden in the right view: the next right crossing has the right polarity but lies
    # a fringe further, a disparity jump the extension must not take
    L, R, wl, wr, part = _rim_scene(seed, hidden=(24, 25))
    kk = np.tile(np.arange(36), 24)
    match = np.where(kk <= 20, part, -1)
    feats = crossing_features(L, R, wl, wr, near=True)
    m, _ = extend_runs(L, R, match, local_widths(L), feats, options=MatchOptions())
    assert np.all((m < 0) | (m == part))
    assert np.mean(m[(kk > 20) & (kk < 24)] == part[(kk > 20) & (kk < 24)]) > 0.95
    assert np.all(m[(kk == 24) | (kk == 25)] < 0)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_candidate_dp_equals_the_full_dp(seed):
    # the row DP over candidate pairs only finds the same optimum as the one over all n x m cells,
    # whatever the windows, priors and edge-skip price
    from fringescan.core.matching import _dp_rows, _dp_rows_sparse, log_side_gaps

    rng = np.random.default_rng(seed)
    rows_l, pol_l, rows_r, pol_r = [], [], [], []
    for _ in range(40):
        n, m = rng.integers(0, 40, 2)
        rows_l.append(np.sort(rng.uniform(0, 400, n)))
        pol_l.append(rng.choice([-1, 1], n))
        rows_r.append(np.sort(rng.uniform(0, 400, m)))
        pol_r.append(rng.choice([-1, 1], m))
    L, R = _crossings(rows_l, pol_l), _crossings(rows_r, pol_r)
    lf = rng.uniform(0, 2, (len(L), 9)).astype(np.float32)
    rf = rng.uniform(0, 2, (len(R), 9)).astype(np.float32)
    lf[rng.random(lf.shape) < 0.1] = -1.0  # samples off the object
    rf[rng.random(rf.shape) < 0.1] = -1.0
    lw, rw = local_widths(L), local_widths(R)
    (lgl, lgr), (rgl, rgr) = log_side_gaps(L), log_side_gaps(R)
    prior = np.where(rng.random(len(L)) < 0.5, L.x - rng.uniform(0, 60, len(L)), np.nan)
    centre = rng.uniform(0, 60, len(L))
    half = rng.uniform(2, 80, len(L))
    rows = np.arange(40)
    for edge_frac in (0.8, 1.0):
        args = (L.x, L.polarity, L.row_start, lw, lgl, lgr, lf, R.x, R.polarity, R.row_start, rw, rgl, rgr, rf,
                prior, 1.0, edge_frac, 1.5, 2.0, 8.0, centre - half, centre + half, rows)  # cheap pairs: many matches
        full = _dp_rows(*args, np.full(len(L), -1, np.int64))
        sparse = _dp_rows_sparse(*args, np.full(len(L), -1, np.int64))
        assert (full >= 0).sum() > 50
        np.testing.assert_array_equal(full, sparse)
