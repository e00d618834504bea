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
