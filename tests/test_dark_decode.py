"""Fringes too faint even for the first average (dark hair): the second, longer average along the fringe's curve."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from fringescan.core.fringes import find_crossings, fringe_maps
from fringescan.core.rectify import rectified_valid, rectify_image, rectify_images
from fringescan.reconstruction import rectification_for
from fringescan.session import SessionReader
from fringescan.sim import simulate
from fringescan.sim.render import RenderOptions
from fringescan.sim.rig import SimRig
from fringescan.sim.truth import Truth


def _nearest(rows_a, x_a, pol_a, rows_b, x_b, pol_b):
    # signed distance from each change-over a to the nearest b of its row and polarity (inf if none)
    key_b = rows_b.astype(np.int64) * 2 + (pol_b > 0)
    order = np.lexsort((x_b, key_b))
    kb, xb = key_b[order], x_b[order]
    key_a = rows_a.astype(np.int64) * 2 + (pol_a > 0)
    lo, hi = np.searchsorted(kb, key_a, "left"), np.searchsorted(kb, key_a, "right")
    i = np.searchsorted(kb * 1e5 + xb, key_a * 1e5 + x_a)
    out = np.full(x_a.size, np.inf)
    for j in (i - 1, i):
        jj = np.clip(j, 0, max(xb.size - 1, 0))
        d = np.where((j >= lo) & (j < hi), x_a - xb[jj] if xb.size else np.inf, np.inf)
        out = np.where(np.abs(d) < np.abs(out), d, out)
    return out


def _curved_fringes(seed, curvature, period=12.0, dark=1.2, size=(480, 300)):
    # the left third lit (Ia 60), the rest dark (Ia 1.2 against 1.5 of read noise); fringes
    # x + curvature (y - yc)^2 = const, bent like those on a cheek or a sphere (slant up to 1)
    rng = np.random.default_rng(seed)
    w, h = size
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    s = np.sin(2 * np.pi * (x + curvature * (y - h / 2) ** 2) / period)
    ia = np.where(x < w / 3, 60.0, dark)
    imgs = [6.0 + ia * (1 + s), 6.0 + ia * (1 - s), 6.0 + 2 * ia + 0 * x]
    imgs = [np.clip(np.rint(i + rng.normal(0, 1.5, i.shape)), 0, 255).astype(np.uint8) for i in imgs]
    # the true change-overs (phase k pi) of the dark part, 20 rows in from the top and bottom
    rows, xs, pols = [], [], []
    k = np.arange(0, int(2 * (w + curvature * h * h) / period) + 2)
    for r in range(20, h - 20):
        xt = k * period / 2 - curvature * (r - h / 2) ** 2
        sel = (xt > w / 3 + 15) & (xt < w - 20)
        rows.append(np.full(sel.sum(), r)), xs.append(xt[sel]), pols.append(np.where(k[sel] % 2 == 0, 1, -1))
    return imgs, np.concatenate(rows), np.concatenate(xs), np.concatenate(pols).astype(np.int8)


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("curvature", [0.0, 0.004])
def test_second_tier_finds_more_true_changeovers_and_follows_curved_fringes(seed, curvature):
    imgs, ty, tx, tp = _curved_fringes(seed, curvature)
    found = {}
    for tier in (0.0, 2.0):
        fm = fringe_maps(*imgs, None, 7.5, (2.0, 0.7), plain_floor=2.5, faint_tier2=tier)
        cr = find_crossings(fm, min_modulation=0.5)
        d = _nearest(ty, tx, tp, cr.rows, cr.x, cr.polarity)
        found[tier] = d[np.abs(d) < 0.5]
    # within half a pixel of the truth: about 0.67 of the dark part's change-overs with the first
    # average alone, 0.78-0.79 with the second (straight or bent fringes)
    n = tx.size
    assert found[0.0].size < 0.72 * n
    assert found[2.0].size > 0.75 * n
    # following the fringe's curve keeps the change-overs in place (a straight average 4 px long
    # would shift them by about curvature * sigma^2 = 0.06 px at 0.004)
    assert abs(np.mean(found[2.0])) < 0.03
    assert np.median(np.abs(found[2.0])) <= np.median(np.abs(found[0.0])) + 0.01


def _head(out, seed):
    # the bench head (dark hair) at 800x600
    simulate("head", out, frames=1, seed=seed, rig=SimRig.default(size=(800, 600)), options=RenderOptions(seed=seed),
             progress=False)
    return out


@pytest.fixture(scope="module")
def head_case(tmp_path_factory):
    made = {}

    def get(seed):
        if seed not in made:
            made[seed] = _head(tmp_path_factory.mktemp(f"dark_head_{seed}"), seed)
        return made[seed]
    return get


def _true_changeovers(phase):
    # (rows, x, polarity) where sin(phase) = 0 between adjacent lit pixels of a row
    a, b = phase[:, :-1], phase[:, 1:]
    ok = np.isfinite(a) & np.isfinite(b) & (np.abs(b - a) < 2.0)
    ka, kb = np.floor(a / np.pi), np.floor(b / np.pi)
    ys, xs = np.nonzero(ok & (ka != kb))
    k = np.maximum(ka[ys, xs], kb[ys, xs])
    pa, pb = a[ys, xs], b[ys, xs]
    return ys, xs + (k * np.pi - pa) / (pb - pa), np.sign(np.sin(pb) - np.sin(pa)).astype(np.int8)


@pytest.mark.parametrize("seed", [3, 4])
def test_second_tier_changeovers_in_dark_hair_are_real(head_case, seed):
    out = head_case(seed)
    reader, truth = SessionReader(out / "session"), Truth(out / "truth")
    rig, fr = reader.rig, reader.read_frame(0)
    rect = rectification_for(rig)
    for cam in ("left", "right"):
        v = rectify_images(rect, cam, dict(getattr(fr, cam).items()))
        phase = rectify_image(rect, cam, truth.phase(0, cam).astype(np.float32))
        off_px = cv2.distanceTransform(np.isnan(phase).astype(np.uint8), cv2.DIST_L2, 3)  # px off the lit surface
        ty, tx, tp = _true_changeovers(phase)
        valid = rectified_valid(rect, cam, getattr(rig, cam).size)
        cross = {}
        for tier in (0.0, 2.0):
            fm = fringe_maps(v["pos"], v["neg"], v["white"], None, 7.5, (2.0, 0.7), plain_floor=2.5, faint_tier2=tier)
            # every decodable pixel, at the floor the reconstruction decodes averaged pixels at
            cross[tier] = find_crossings(fm, valid & (fm.modulation > 0), min_modulation=1.0)
        c0, c2 = cross[0.0], cross[2.0]
        hit0 = np.abs(_nearest(ty, tx, tp, c0.rows, c0.x, c0.polarity)) < 0.5
        hit2 = np.abs(_nearest(ty, tx, tp, c2.rows, c2.x, c2.polarity)) < 0.5
        # more of the true change-overs are found (dark hair: 0.3-0.5% more, 70-110 a view at this size) ...
        assert hit2.sum() - hit0.sum() > 0.002 * tx.size, cam
        # ... and the new ones (none of the first tier's within half a pixel) are real change-overs
        new = np.abs(_nearest(c2.rows, c2.x, c2.polarity, c0.rows, c0.x, c0.polarity)) >= 0.5
        d_new = np.abs(_nearest(c2.rows[new], c2.x[new], c2.polarity[new], ty, tx, tp))
        xi = np.clip(np.rint(c2.x[new]).astype(int), 0, phase.shape[1] - 1)
        # (0.68-0.74 within half a pixel of a true one, 2-8% off the lit surface by more than a pixel)
        assert new.sum() > 50, cam
        assert np.mean(d_new < 0.5) > 0.6, cam
        assert np.mean(off_px[c2.rows[new], xi] > 1) < 0.12, cam
