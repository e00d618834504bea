"""Fringe orders counted along a row across a jump in depth (onto a surface only one camera sees): the
count stops where a fringe curve's matched crossings name another order, and a curve does not carry
an order into a row whose known orders it breaks (orders only grow along a rectified row)."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.projector import crossing_orders
from test_recon_projector import _CAM, _PENCIL, _row_crossings, _wall_point, _wall_x

HALF = _CAM.focal_px * 4.0 / 1000.0  # px per half-period on a frontal wall (3.2)


def _step_scene(jump, q_far):
    """Rows 0-2: a far wall (k = 0..5) beside a near one (k = 6..11) whose orders jump by ``jump``
    across the step; the far wall's depth puts the step one half-period wide, so a count from the near
    wall runs back onto the far one unnoticed (the near wall continued).  Rows 3-5: the far wall only.
    Returns the six rows' columns and their true orders."""
    z_near = 700.0
    z_far = 120.0 * _CAM.focal_px / (120.0 * _CAM.focal_px / z_near - (jump - 1) * HALF)
    k = np.arange(12)
    q_a = np.where(k < 6, q_far - 5 + k, q_far + jump + (k - 6))
    x_a = np.where(k < 6, _wall_x(q_a, z_far), _wall_x(q_a, z_near))
    q_b = q_far - 5 + k
    x_b = _wall_x(q_b, z_far)
    assert np.allclose(x_b[:6], x_a[:6]) and abs((x_a[6] - x_a[5]) - HALF) < 1e-6
    return [x_a] * 3 + [x_b] * 3, np.array([q_a] * 3 + [q_b] * 3, float)


def _matched(rows_x, q_true, cols_of_row):
    pts = np.full((6 * 12, 3), np.nan)
    for row in range(6):
        for j in cols_of_row(row):
            pts[row * 12 + j] = _wall_point(q_true[row, j], rows_x[row][j], row)
    return pts


@pytest.mark.parametrize("jump, q_far", [(7, 10), (9, 21)])
def test_a_count_run_back_across_a_step_is_not_carried_into_rows_it_contradicts(jump, q_far):
    # rows 0-2 are matched on the near wall, rows 3-5 at the far wall's right end; a dip between k = 3
    # and 4 stops the count there.  The far wall's fringe curves run through all six rows
    rows_x, q_true = _step_scene(jump, q_far)
    k = np.arange(12)
    cr = _row_crossings(rows_x, [np.where(q % 2 == 0, 1, -1) for q in q_true])
    mod = np.full((6, 400), 20.0, np.float32)
    mod[3:, int(round(0.5 * (rows_x[3][3] + rows_x[3][4])))] = 4.0
    pts = _matched(rows_x, q_true, lambda row: (8, 9) if row < 3 else (10, 11))
    labels = np.arange(len(cr))
    for row in range(6):
        labels[row * 12:row * 12 + 6] = k[:6]  # one curve per far-wall fringe through all six rows
    q = crossing_orders(_PENCIL, pts, cr, mod, _CAM, labels=labels).reshape(6, 12)
    # the near wall is counted right; the count onto the far wall in rows 0-2 ran back (nothing there
    # tells it: the premise of this scene)
    np.testing.assert_array_equal(q[:3, 6:], q_true[:3, 6:])
    assert np.any(q[:3, :6] != q_true[:3, :6])
    # rows 3-5: right where counted from their own match, and no order taken from the wrong curves
    np.testing.assert_array_equal(q[3:, 4:], q_true[3:, 4:])
    assert np.all(np.isnan(q[3:, :4]))
    # every order given along a row grows
    for row in range(6):
        v = q[row][np.isfinite(q[row])]
        assert np.all(np.diff(v) > 0)


@pytest.mark.parametrize("jump, q_far", [(7, 10), (9, 21)])
def test_a_count_run_back_stops_where_the_curve_of_matched_crossings_names_another_order(jump, q_far):
    # the same step; rows 3-5 are matched at k = 4, 5 on the far wall, whose curves run up into rows
    # 0-2: the count there from the near wall stops at k = 5 (its curve's matched members say q_far,
    # not q_far + jump - 1), the curves then give rows 0-2 the far wall's orders, and the count goes on
    # from them
    rows_x, q_true = _step_scene(jump, q_far)
    cr = _row_crossings(rows_x, [np.where(q % 2 == 0, 1, -1) for q in q_true])
    mod = np.full((6, 400), 20.0, np.float32)
    pts = _matched(rows_x, q_true, lambda row: (8, 9) if row < 3 else (4, 5))
    labels = np.arange(len(cr))
    for row in range(6):
        labels[row * 12:row * 12 + 6] = np.arange(6)
    q = crossing_orders(_PENCIL, pts, cr, mod, _CAM, labels=labels).reshape(6, 12)
    np.testing.assert_array_equal(q, q_true)
    # the premise: without the curves the count runs back onto the far wall
    q = crossing_orders(_PENCIL, pts, cr, mod, _CAM).reshape(6, 12)
    assert np.any(q[:3, :6] != q_true[:3, :6])


def test_a_curve_that_agrees_with_its_rows_still_carries_its_order():
    # the same far wall, matched in rows 0-2 only; rows 3-5 take its orders along the curves
    k = np.arange(8)
    x = _wall_x(k + 4, 800.0)
    cr = _row_crossings([x] * 6, [np.where((k + 4) % 2 == 0, 1, -1)] * 6)
    mod = np.full((6, 400), 20.0, np.float32)
    pts = np.full((len(cr), 3), np.nan)
    for row in range(3):
        pts[row * 8 + 2], pts[row * 8 + 3] = _wall_point(6, x[2], row), _wall_point(7, x[3], row)
    # rows 3-5 cannot count (a dip between every pair of crossings)
    for j in range(7):
        mod[3:, int(round(0.5 * (x[j] + x[j + 1])))] = 4.0
    labels = np.tile(k, 6)
    q = crossing_orders(_PENCIL, pts, cr, mod, _CAM, labels=labels).reshape(6, 8)
    np.testing.assert_array_equal(q, np.tile(k + 4.0, (6, 1)))
