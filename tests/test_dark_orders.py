"""Depth from one camera where a fringe order is missing at one end of a half-period (dark hair), against truth.

The scene is exact: a pinhole projector beside the camera (its fringe planes a pencil about a vertical
axis) and a tilted plane, so each pixel's true fringe order and depth have closed forms.
"""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.dense import HalfPeriodPhase
from fringescan.core.fringes import Crossings
from fringescan.core.projector import ProjectorModel, ViewGeometry, projector_disparity

# the projector 60 mm left of the camera (a quarter of the stereo baseline, as on a rig with the projector
# between the cameras), same orientation, focal 1200 px, 5 projector pixels per half-period: order
# q = (F / p) tan(angle about its vertical axis)
_F, _P, _PX = 1200.0, 5.0, -60.0
_CAM = ViewGeometry(camera_x_mm=0.0, baseline_mm=240.0, focal_px=900.0, cx=300.0, cy=0.0, cx_offset=0.0)
_PENCIL = ProjectorModel(direction=np.array([0.0, 1.0, 0.0]), point=np.array([_PX, 0.0, 0.0]),
                         e1=np.array([0.0, 0.0, 1.0]), e2=np.array([1.0, 0.0, 0.0]),
                         coeffs=np.array([0.0, _F, _P, 0.0]), order_rms=0.0, n_fringes=20)
_W = 600


def _plane(z0, slope):
    """Column -> (depth, fringe order) on the plane z = z0 + slope * X seen on row 0."""
    def at(x):
        u = (np.asarray(x, float) - _CAM.cx) / _CAM.focal_px
        z = z0 / (1.0 - slope * u)
        return z, (_F / _P) * (u - _PX / z)
    return at


def _crossing_x(z0, slope, q):
    # the column where the plane's order is q (closed form of _plane's inverse)
    u = (np.asarray(q, float) * _P / _F + _PX / z0) / (1.0 + _PX * slope / z0)
    return _CAM.focal_px * u + _CAM.cx


def _phase(xs, q_cross=None, order_at=None):
    """One row's half-period phase between consecutive crossings ``xs``: the true phase from the orders
    ``q_cross`` of the crossings and the scene's ``order_at``, else linear between the crossings."""
    psi = np.full((1, _W), np.nan, np.float32)
    seg = np.full((1, _W), -1, np.int32)
    for k in range(len(xs) - 1):
        for x in range(int(np.ceil(xs[k])), int(np.floor(xs[k + 1])) + 1):
            # the phase inside the half-period, 0 at its first crossing
            frac = (x - xs[k]) / (xs[k + 1] - xs[k]) if order_at is None else order_at(x)[1] - q_cross[k]
            psi[0, x] = np.pi * np.clip(frac, 0.0, 1.0)
            seg[0, x] = k
    return HalfPeriodPhase(psi, seg, np.ones((1, _W), np.float32), np.zeros((1, _W), np.int8))


def _crossings(xs, first_polarity=1):
    """One row of change-overs at ``xs``, alternating in polarity (as every sign change of a signal does)."""
    pol = np.where(np.arange(len(xs)) % 2 == 0, first_polarity, -first_polarity).astype(np.int8)
    return Crossings(x=np.asarray(xs, float), polarity=pol, row_start=np.array([0, len(xs)], np.int64),
                     slope=np.ones(len(xs), np.float32))


def _columns(xs, k):
    """The pixel columns of half-period k (between crossings k and k + 1), less each run's outer pixel."""
    return np.arange(int(np.ceil(xs[k])), int(np.floor(xs[k + 1])) + 1)


SCENES = [(600.0, 0.0), (700.0, 0.35), (520.0, -0.3)]


@pytest.mark.parametrize("z0, slope", SCENES)
def test_a_half_period_with_one_known_end_gets_the_true_depth(z0, slope):
    order_at = _plane(z0, slope)
    q_true = np.arange(-12.0, 14.0)  # even orders rising, as the first crossing's
    xs = _crossing_x(z0, slope, q_true)
    assert xs[0] > 2 and xs[-1] < _W - 2 and np.all(np.diff(xs) > 3)
    phase = _phase(xs, q_true, order_at)
    mod = np.full((1, _W), 3.0, np.float32)  # faint, above the floor
    q = q_true.copy()
    k0 = 10
    q[k0 + 1:k0 + 5] = np.nan  # the count stopped: crossings k0+1 .. k0+4 have no order (hair)
    before = projector_disparity(_PENCIL, phase, q, mod, 1.0, _CAM, (100.0, 3000.0))
    after = projector_disparity(_PENCIL, phase, q, mod, 1.0, _CAM, (100.0, 3000.0), crossings=_crossings(xs))
    # before: no depth from crossing k0 to k0 + 5 (every half-period there has an unknown end)
    cols = np.arange(int(np.ceil(xs[k0])), int(np.floor(xs[k0 + 5])) + 1)
    assert not np.isfinite(before[0, cols]).any()
    # after: the half-period after k0 (closed by an unknown crossing) and the one before k0 + 5 have it
    for k in (k0, k0 + 4):
        got = after[0, _columns(xs, k)]
        assert np.isfinite(got).sum() >= len(got) - 1, k
    # and only those: the half-periods with no known end stay empty
    for k in (k0 + 1, k0 + 2, k0 + 3):
        assert not np.isfinite(after[0, _columns(xs, k)]).any(), k
    # every depth is the plane's (disparity f B / z), the new ones as the old
    ok = np.isfinite(after[0])
    z, _ = order_at(np.flatnonzero(ok))
    np.testing.assert_allclose(after[0, ok], _CAM.focal_px * _CAM.baseline_mm / z, atol=0.02)
    assert np.array_equal(np.isfinite(before[0]), ok & np.isfinite(before[0]))


@pytest.mark.parametrize("z0, slope", SCENES)
@pytest.mark.parametrize("fault", ["stray", "lost", "lost-one", "step"])
def test_one_known_end_is_not_trusted_where_the_far_crossing_is_not_the_next_order(z0, slope, fault):
    q_true = np.arange(-12.0, 14.0)
    xs = _crossing_x(z0, slope, q_true)
    k0 = 10
    hp = xs[k0 + 1] - xs[k0]
    if fault == "stray":
        # noise makes a crossing halfway through the half-period: the "half-period" is half as wide
        xs = np.sort(np.r_[xs, xs[k0] + 0.5 * hp])
    elif fault == "lost":
        # two crossings lost in the dark: the gap spans three half-periods
        xs = np.delete(xs, [k0 + 1, k0 + 2])
    elif fault == "lost-one":
        # one lost: the next crossing has the known one's polarity
        xs = np.delete(xs, [k0 + 1])
    else:
        # the surface steps back beyond crossing k0: the next crossing lands 0.2 half-periods later
        # (within the width test) but the depth it stands for breaks the slope (by 3 px)
        xs = xs.copy()
        xs[k0 + 1:] += 0.2 * hp
    phase = _phase(xs)
    mod = np.full((1, _W), 3.0, np.float32)
    q = np.full(len(xs), np.nan)
    q[:k0 + 1] = q_true[:k0 + 1]  # known up to k0, the rest unknown
    cr = _crossings(xs)
    d = projector_disparity(_PENCIL, phase, q, mod, 1.0, _CAM, (100.0, 3000.0), crossings=cr)
    assert not np.isfinite(d[0, _columns(xs, k0)]).any()
    # the known half-periods keep theirs
    assert np.isfinite(d[0, _columns(xs, k0 - 2)]).sum() >= 2


def test_one_known_end_needs_the_crossings_and_works_from_the_right():
    z0, slope = 650.0, 0.2
    order_at = _plane(z0, slope)
    q_true = np.arange(-12.0, 14.0)
    xs = _crossing_x(z0, slope, q_true)
    phase = _phase(xs, q_true, order_at)
    mod = np.full((1, _W), 3.0, np.float32)
    q = q_true.copy()
    q[:8] = np.nan  # known from crossing 8 on: the half-period 7 -> 8 has only its right end
    d0 = projector_disparity(_PENCIL, phase, q, mod, 1.0, _CAM, (100.0, 3000.0))
    d1 = projector_disparity(_PENCIL, phase, q, mod, 1.0, _CAM, (100.0, 3000.0), crossings=_crossings(xs))
    off = projector_disparity(_PENCIL, phase, q, mod, 1.0, _CAM, (100.0, 3000.0), crossings=_crossings(xs),
                              one_end_ratio=0.0)
    assert np.array_equal(np.isfinite(off), np.isfinite(d0))
    cols = _columns(xs, 7)
    assert not np.isfinite(d0[0, cols]).any()
    assert np.isfinite(d1[0, cols]).sum() >= len(cols) - 1
    z, _ = order_at(cols)
    got = d1[0, cols]
    np.testing.assert_allclose(got[np.isfinite(got)], (_CAM.focal_px * _CAM.baseline_mm / z)[np.isfinite(got)], atol=0.02)
    assert not np.isfinite(d1[0, _columns(xs, 6)]).any()
    with pytest.raises(ValueError, match="crossings"):
        projector_disparity(_PENCIL, phase, q, mod, 1.0, _CAM, (100.0, 3000.0), crossings=_crossings(xs[:-1]))
