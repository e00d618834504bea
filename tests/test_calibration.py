"""Calibration building blocks against known truth: boards, detection, coverage, response fit."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.calibration import (
    CalibrationOptions,
    CharucoSpec,
    Checkerboard,
    Detection,
    board_motion_px,
    calibrate_stereo,
    canonical_corner_grid,
    coverage_map,
    detect_board,
    epipolar_errors_px,
    fit_response,
    isotonic,
    lit_region,
    measure_response,
    new_coverage_cells,
    parse_board,
    view_novelty_px,
)
from fringescan.sim.boards import BoardSimulator, ViewOptions
from fringescan.sim.rig import SimRig


# ------------------------------------------------------------------------------------- boards
def test_checkerboard_points_and_validation():
    b = Checkerboard(9, 6, 20.0)
    pts = b.object_points()
    assert pts.shape == (54, 3) and pts.dtype == np.float32
    assert np.allclose(pts[1] - pts[0], [20, 0, 0]) and np.allclose(pts[9] - pts[0], [0, 20, 0])
    assert b.asymmetric and not Checkerboard(7, 5, 10).asymmetric and not Checkerboard(6, 6, 10).asymmetric
    # the square between corners 0, 1, 9, 10 is black, its neighbours white, the border white
    assert b.albedo(np.array([10.0]), np.array([10.0]))[0] == 0
    assert b.albedo(np.array([30.0]), np.array([10.0]))[0] == 1
    assert b.albedo(np.array([-30.0]), np.array([10.0]))[0] == 1
    assert np.isnan(b.albedo(np.array([-50.0]), np.array([10.0]))[0])
    with pytest.raises(ValueError, match="square_mm"):
        Checkerboard(9, 6, 0)
    with pytest.raises(ValueError, match="3x3"):
        Checkerboard(2, 6, 10)


def test_parse_board_and_charuco_validation():
    assert parse_board("9x6", 20) == Checkerboard(9, 6, 20.0)
    ch = parse_board("7x5", 30, charuco=True, marker_mm=22)
    assert isinstance(ch, CharucoSpec) and ch.n_corners == 24
    assert ch.object_points().shape == (24, 3)
    with pytest.raises(ValueError, match="COLSxROWS"):
        parse_board("nine", 20)
    with pytest.raises(ValueError, match="--marker-mm"):
        parse_board("7x5", 30, charuco=True)
    with pytest.raises(ValueError, match="marker_mm"):
        CharucoSpec(7, 5, 30, 35)
    with pytest.raises(ValueError, match="dictionary"):
        CharucoSpec(7, 5, 30, 20, "DICT_NOPE")
    with pytest.raises(ValueError, match="do not fit"):
        CharucoSpec(20, 20, 30, 20, "DICT_4X4_50")


# ---------------------------------------------------------------------------------- detection
@pytest.fixture(scope="module")
def small_rig():
    return SimRig.default(size=(640, 480), toe_in_deg=5.0, baseline_mm=160.0)


@pytest.mark.parametrize("seed", [3, 11])
def test_checkerboard_detection_numbering_matches_truth_at_any_roll(small_rig, seed):
    """Corner k of the detection is board corner k, whatever the board's turn in the image."""
    board = Checkerboard(9, 6, 20.0)
    sim = BoardSimulator(small_rig, board, max_roll_deg=180.0)
    poses = sim.random_poses(6, seed)
    rolls = []
    for i, pose in enumerate(poses):
        for cam in ("left", "right"):
            img = sim.render(cam, pose, seed + i)
            det = detect_board(img, board)
            assert det is not None
            truth = sim.project_points(cam, pose, det.object_points)
            err = np.linalg.norm(det.corners - truth, axis=1)
            assert err.max() < 0.4, f"view {i} {cam}: corner error {err.max():.2f} px"
        x_axis = sim.project_points("left", pose, np.array([[0, 0, 0], [20.0, 0, 0]]))
        rolls.append(np.degrees(np.arctan2(*(x_axis[1] - x_axis[0])[::-1])))
    assert np.ptp(rolls) > 90  # the poses really did turn the board around


def test_canonical_numbering_undoes_turns_and_mirrors(small_rig):
    """Whatever order a detector lists the corners in, they come back in the board's numbering."""
    board = Checkerboard(9, 6, 20.0)
    sim = BoardSimulator(small_rig, board)
    for i, pose in enumerate(sim.random_poses(3, 8)):
        img = sim.render("right", pose, i)
        truth = sim.project_points("right", pose, board.object_points()).reshape(6, 9, 2)
        for g in (truth, truth[::-1, ::-1], truth[::-1], truth[:, ::-1]):
            out = canonical_corner_grid(img, g)
            assert out is not None and np.allclose(out, truth)
    assert canonical_corner_grid(np.full((480, 640), 128, np.uint8), truth) is None  # no contrast: no guess


def test_charuco_detection_matches_truth(small_rig):
    board = CharucoSpec(7, 5, 30.0, 22.0)
    sim = BoardSimulator(small_rig, board)
    for i, pose in enumerate(sim.random_poses(3, 5)):
        det = detect_board(sim.render("left", pose, i), board)
        assert det is not None and len(det) >= 20
        truth = sim.project_points("left", pose, det.object_points)
        assert np.linalg.norm(det.corners - truth, axis=1).max() < 0.4


def test_detection_none_without_board():
    rng = np.random.default_rng(0)
    blank = rng.integers(90, 110, (480, 640)).astype(np.uint8)
    assert detect_board(blank, Checkerboard(9, 6, 20)) is None
    assert detect_board(blank, CharucoSpec(7, 5, 30, 22)) is None
    with pytest.raises(ValueError, match="uint8 or uint16"):
        detect_board(blank.astype(np.float32), Checkerboard(9, 6, 20))


def _det(corners, ids=None, size=(100, 80)):
    corners = np.asarray(corners, np.float32)
    ids = np.arange(len(corners), dtype=np.int32) if ids is None else np.asarray(ids, np.int32)
    return Detection(corners, ids, np.zeros((len(corners), 3), np.float32), size)


def test_coverage_motion_and_novelty():
    a = _det([[5, 5], [95, 75], [55, 45]])
    counts = coverage_map([a, None], (100, 80), (4, 4))
    assert counts.shape == (4, 4) and counts.sum() == 3
    assert counts[0, 0] == 1 and counts[3, 3] == 1 and counts[2, 2] == 1
    b = _det([[5, 5], [30, 5]], size=(100, 80))
    assert new_coverage_cells(counts, b, (100, 80)) == 1       # (0, 1) is new, (0, 0) is not
    moved = _det([[6, 5], [95, 78], [55, 45]])
    assert board_motion_px(a, moved) == pytest.approx(3.0)
    assert board_motion_px(None, moved) == np.inf
    assert view_novelty_px([a], moved) == pytest.approx(4.0 / 3)
    assert view_novelty_px([], moved) == np.inf
    with pytest.raises(ValueError, match="cells"):
        coverage_map([a], (100, 80), (0, 3))


# -------------------------------------------------------------------------------- calibration
@pytest.fixture(scope="module")
def views(small_rig):
    """15 views of a 9x6 board at 640x480 (read noise 1.5) and their detections."""
    board = Checkerboard(9, 6, 20.0)
    sim = BoardSimulator(small_rig, board)
    poses, imgs = sim.render_views(15, seed=21)
    left = [detect_board(v["left"], board) for v in imgs]
    right = [detect_board(v["right"], board) for v in imgs]
    assert all(d is not None for d in left + right)
    return sim, poses, left, right


def test_epipolar_error_is_zero_for_true_projections(small_rig, views):
    sim, poses, left, _ = views
    pts = left[0].object_points
    pl = sim.project_points("left", poses[0], pts)
    pr = sim.project_points("right", poses[0], pts)
    e = epipolar_errors_px(small_rig.left, small_rig.right, small_rig.R, small_rig.T, pl, pr)
    assert e.max() < 1e-4
    e_bad = epipolar_errors_px(small_rig.left, small_rig.right, small_rig.R, small_rig.T, pl, pr + [0, 2.0])
    assert np.median(e_bad) == pytest.approx(2.0, rel=0.1)  # 2 px across near-horizontal epipolar lines


def test_outlier_view_rejected_with_reason(small_rig, views):
    _, _, left, right = views
    left = list(left)
    bad = left[4]
    rng = np.random.default_rng(1)
    jitter = rng.normal(0, 3.0, bad.corners.shape).astype(np.float32)  # a torn or mis-detected view
    left[4] = Detection(bad.corners + jitter, bad.ids, bad.object_points, bad.image_size)
    right = list(right)
    right[7] = None
    cal = calibrate_stereo(left, right, small_rig.left.size, names=[f"v{i}" for i in range(15)])
    rep = {v.name: v for v in cal.report.views}
    assert not rep["v4"].used and "left reprojection" in rep["v4"].reason and "outlier" in rep["v4"].reason
    assert not rep["v7"].used and rep["v7"].reason == "board not found in the right image"
    assert cal.report.n_used == 13
    assert cal.report.rms_stereo_px < 0.15 and cal.report.epipolar_rms_px < 0.15
    assert 0 < cal.report.coverage_left <= 1 and cal.report.coverage_map_left.shape == (6, 8)
    # the rejected view did not spoil the result
    assert abs(cal.rig.left.K[0, 0] / small_rig.left.K[0, 0] - 1) < 0.003
    assert abs(cal.rig.baseline_mm - np.linalg.norm(small_rig.T)) < 0.3
    text = "\n".join(cal.report.lines())
    assert "rejected: board not found in the right image" in text and "epipolar error RMS" in text


def test_too_few_views_is_a_clear_error(small_rig, views):
    _, _, left, right = views
    left = list(left[:6]) + [None] * 3
    right = list(right[:6]) + [None] * 3
    right[0] = right[1] = None
    with pytest.raises(ValueError, match=r"only 4 usable board views \(need at least 5\)") as exc:
        calibrate_stereo(left, right, small_rig.left.size)
    assert "view 006: board not found in the left image" in str(exc.value)
    with pytest.raises(ValueError, match="left has 9 views but right has 2"):
        calibrate_stereo(left, right[:2], small_rig.left.size)
    cal = calibrate_stereo(list(views[2][:6]), list(views[3][:6]), small_rig.left.size,
                           options=CalibrationOptions(min_views=6))
    assert cal.report.n_used == 6


# ---------------------------------------------------------------------------- response fit
def test_isotonic_is_the_least_squares_monotone_fit():
    y = np.array([1.0, 3.0, 2.0, 4.0, 3.5, 5.0])
    assert np.allclose(isotonic(y), [1.0, 2.5, 2.5, 3.75, 3.75, 5.0])
    assert np.allclose(isotonic(np.arange(5.0)), np.arange(5.0))
    w = np.array([1.0, 1.0, 3.0])
    assert np.allclose(isotonic(np.array([0.0, 2.0, 1.0]), w), [0.0, 1.25, 1.25])


@pytest.mark.parametrize("gamma,n_levels,black,gain,seed", [(2.2, 17, 12.0, 180.0, 0), (1.8, 9, 3.0, 90.0, 1),
                                                            (2.6, 33, 30.0, 400.0, 2)])
def test_fit_response_recovers_power_curves(gamma, n_levels, black, gain, seed):
    rng = np.random.default_rng(seed)
    levels = np.unique(np.round(np.linspace(0, 255, n_levels)).astype(int))
    signal = black + gain * (levels / 255.0) ** gamma + rng.normal(0, 0.02, levels.size)
    lut = fit_response(levels, signal)
    c = np.arange(256) / 255.0
    assert lut.shape == (256,) and lut[0] == 0 and lut[255] == 1 and np.all(np.diff(lut) >= 0)
    assert np.abs(lut - c ** gamma).max() < (0.004 if n_levels >= 17 else 0.01)


def test_fit_response_any_monotone_curve_and_noise():
    levels = np.arange(0, 256, 8).tolist() + [255]
    levels = np.array(levels)
    c = np.arange(256) / 255.0
    s_curve = lambda x: 0.5 - 0.5 * np.cos(np.pi * x)
    rng = np.random.default_rng(4)
    noisy = 5 + 200 * s_curve(levels / 255.0) + rng.normal(0, 0.3, levels.size)
    assert np.any(np.diff(noisy) < 0)  # the flat ends are no longer monotone
    lut = fit_response(levels, noisy)
    assert np.all(np.diff(lut) >= 0)
    assert np.abs(lut - s_curve(c)).max() < 0.01


def test_fit_response_bad_input():
    with pytest.raises(ValueError, match="include 0"):
        fit_response(np.array([10, 100, 200, 255]), np.array([1.0, 2, 3, 4]))
    with pytest.raises(ValueError, match="not brighter"):
        fit_response(np.array([0, 100, 200, 255]), np.array([5.0, 5, 5, 5]))
    with pytest.raises(ValueError, match="equal length"):
        fit_response(np.array([0, 100, 255]), np.array([1.0, 2]))
    with pytest.raises(ValueError, match="at least 4"):
        fit_response(np.array([0, 128, 255]), np.array([1.0, 2, 3]))
    with pytest.raises(ValueError, match="NaN"):
        fit_response(np.array([0, 100, 200, 255]), np.array([1.0, np.nan, 3, 4]))


def test_lit_region_leaves_out_saturated_and_dark_pixels():
    black = np.full((60, 80), 10, np.uint8)
    white = black.copy()
    white[10:50, 10:70] = 200
    white[20:30, 20:30] = 255  # saturated patch
    mask = lit_region(black, white)
    assert mask[35, 50] and not mask[25, 25] and not mask[2, 2] and not mask[10, 10]  # eroded edge
    with pytest.raises(ValueError, match="nothing is lit"):
        lit_region(black, black)


def test_measure_response_checks_the_ramp():
    img = np.zeros((40, 40), np.uint8)
    with pytest.raises(ValueError, match="levels 0 and 255"):
        measure_response({0: {"left": img}, 128: {"left": img}})
    with pytest.raises(ValueError, match="cameras"):
        measure_response({0: {"left": img, "right": img}, 255: {"left": img}})
    with pytest.raises(ValueError, match="empty"):
        measure_response({})


def test_rgb_and_16_bit_images_detect_like_gray(small_rig):
    board = Checkerboard(9, 6, 20.0)
    sim = BoardSimulator(small_rig, board, ViewOptions(noise_sigma=0.5))
    pose = sim.random_poses(1, 2)[0]
    gray = sim.render("left", pose, 0)
    truth = sim.project_points("left", pose, board.object_points())
    for img in (np.repeat(gray[..., None], 3, axis=2), gray.astype(np.uint16) * 257):
        det = detect_board(img, board)
        assert det is not None and np.linalg.norm(det.corners - truth, axis=1).max() < 0.4


@pytest.mark.parametrize("blur_px", [1.0, 2.0])
def test_detection_under_defocus(small_rig, blur_px):
    """Defocus (Gaussian blur) blurs the corners symmetrically: found, and no more than 0.3 px off."""
    board = Checkerboard(9, 6, 20.0)
    sim = BoardSimulator(small_rig, board, ViewOptions(blur_sigma_px=blur_px))
    for i, pose in enumerate(sim.random_poses(3, 4)):
        det = detect_board(sim.render("left", pose, i), board)
        assert det is not None
        assert np.linalg.norm(det.corners - sim.project_points("left", pose, det.object_points), axis=1).max() < 0.3
