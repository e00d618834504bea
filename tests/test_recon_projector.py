"""The projector's pencil of fringe planes, fringe orders and depth from one camera, against truth."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.dense import HalfPeriodPhase
from fringescan.core.fringes import Crossings
from fringescan.core.projector import (
    ProjectorModel,
    ViewGeometry,
    crossing_orders,
    fit_projector_model,
    projector_disparity,
    unoccluded,
)
from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
from test_recon_scenes import Sphere, make_rig, render


def _true_order(ar, X: np.ndarray) -> np.ndarray:
    """Half-periods of the projected fringe at world points: integer on the change-overs."""
    Xp = X @ ar.proj_R.T + ar.proj_T
    u = ar.proj_K[0, 0] * Xp[:, 0] / Xp[:, 2] + ar.proj_K[0, 2]
    return (2 * np.pi * u / ar.period_proj_px + ar.phase0_rad) / np.pi


def _world_model_orders(res, X):
    rect = res.rectification
    return res.projector.order(rect.to_rect(X))


@pytest.mark.parametrize("seed, period, toe", [(0, 10.0, 7.0), (1, 16.0, 12.0)])
def test_pencil_matches_the_true_projector_beyond_the_matched_region(seed, period, toe):
    ar = make_rig(size=(480, 360), period_cam_px=period, toe_in_deg=toe, proj_centre=(60.0 + 30 * seed, -90.0, 10.0))
    sph = Sphere(np.array([35.0 - 15 * seed, 0.0, 700.0]), 70.0)
    res = reconstruct_frame(ar.rig, render(ar, sph, seed=seed), ReconstructionOptions(use_face=False))
    assert res.projector is not None
    # fitted orders against the true projector columns: one affine map with slope +-1 and an integer
    # offset of the parity that makes rising change-overs even, on every sphere point including far
    # from the sparse points (the sphere's rim)
    g = np.linspace(-1, 1, 41)
    th, ph = np.meshgrid(g * 1.2, g * 1.2)
    X = sph.centre + sph.radius * np.stack([np.sin(th) * np.cos(ph), np.sin(ph), -np.cos(th) * np.cos(ph)], -1).reshape(-1, 3)
    q_true = _true_order(ar, X)
    q_fit = _world_model_orders(res, X)
    slope, icpt = np.polyfit(q_true, q_fit, 1)
    assert abs(abs(slope) - 1) < 2e-3
    resid = q_fit - (slope * q_true + icpt)
    assert np.sqrt(np.mean(resid ** 2)) < 0.02  # half-periods
    assert abs(icpt - np.rint(icpt)) < 0.05
    assert res.projector.order_rms < 0.05
    # the refined axis is the projector's
    d = res.rectification.R1.T @ res.projector.direction
    assert np.arccos(min(1.0, abs(d @ ar.axis_direction))) < 3e-3


def _albedo(X):
    return np.nan_to_num(0.75 + 0.25 * np.sin(X[..., 0] / 9.0) * np.cos(X[..., 1] / 13.0))


@pytest.mark.parametrize("seed, period", [(0, 11.0), (1, 15.0)])
def test_what_one_camera_sees_is_reconstructed_too(seed, period):
    # a ball: each camera sees a band of it beyond the other's limb (the stereo pair cannot match it)
    ar = make_rig(size=(480, 360), period_cam_px=period)
    ball = Sphere(np.array([40.0 - 20 * seed, 5.0, 700.0]), 80.0)
    frame = render(ar, ball, seed=seed, albedo=_albedo)
    stereo = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False, single_view=False))
    both = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False))
    assert both.single_view_points > 200
    rms = []
    for res in (stereo, both):
        d = np.abs(ball.distance(res.cloud.points.astype(np.float64)))
        rms.append(np.sqrt(np.mean(d ** 2)))
        assert np.mean(d > 1.0) < 0.001
    assert rms[1] < 1.15 * rms[0] < 0.12
    for cam in ("left", "right"):
        m1, m0 = both.maps[cam], stereo.maps[cam]
        added = m1.valid & ~m0.valid
        assert added.sum() > 150, cam
        e = np.abs(ball.distance(m1.xyz[added].astype(np.float64)))
        assert np.median(e) < 0.2 and np.mean(e > 0.5) < 0.08, cam
    # what only the right camera saw reaches the cloud too (source 1)
    assert np.count_nonzero(both.cloud.source == 1) > 50
    assert len(both.cloud) > len(stereo.cloud) + 150


def _row_crossings(xs_rows, pols_rows):
    x = np.concatenate([np.asarray(r, float) for r in xs_rows])
    pol = np.concatenate([np.asarray(p, np.int8) for p in pols_rows])
    rs = np.r_[0, np.cumsum([len(r) for r in xs_rows])].astype(np.int64)
    return Crossings(x=x, polarity=pol, row_start=rs, slope=np.ones(x.size, np.float32))


# an exact pencil: a projector beside the camera (same orientation), centre (-120, 0, 0) mm, focal
# 1000 px, 4 projector pixels per half-period, order 0 on its optical axis; a frontal wall at 700 mm
_CAM = ViewGeometry(camera_x_mm=0.0, baseline_mm=180.0, focal_px=800.0, cx=320.0, cy=240.0, cx_offset=0.0)
_PENCIL = ProjectorModel(direction=np.array([0.0, 1.0, 0.0]), point=np.array([-120.0, 0.0, 0.0]),
                         e1=np.array([0.0, 0.0, 1.0]), e2=np.array([1.0, 0.0, 0.0]),
                         coeffs=np.array([0.0, 1000.0, 4.0, 0.0]), order_rms=0.0, n_fringes=12)


def _wall_x(q, z=700.0):
    # the image column of order q's change-over on a frontal wall at depth z
    return _CAM.focal_px * (-120.0 / z + np.asarray(q, float) * 4.0 / 1000.0) + _CAM.cx


def _wall_point(q, x, y):
    # the point of order q seen at column x (on that order's plane)
    z = -120.0 / ((x - _CAM.cx) / _CAM.focal_px - q * 4.0 / 1000.0)
    return np.array([(x - _CAM.cx) * z / _CAM.focal_px, (y - _CAM.cy) * z / _CAM.focal_px, z])


def test_orders_count_along_rows_and_stop_where_the_count_is_unsafe():
    n = 12
    q_true = np.arange(n)
    xs = _wall_x(q_true)
    pol = np.where(q_true % 2 == 0, 1, -1)
    rows = [xs.copy() for _ in range(6)]
    rows[2][7:] += 2 * (xs[1] - xs[0])  # two half-periods lost: the gap is three times the one before
    rows[4][6:] += 1.8  # the wall steps back there: counting on would bend the depth by 2.7 px
    cr = _row_crossings(rows, [pol] * 6)
    mod = np.full((6, 400), 20.0, np.float32)
    mod[3, int(np.round(0.5 * (xs[8] + xs[9])))] = 4.0  # a dip between 8 and 9 (an edge the projector sees)
    pts = np.full((len(cr), 3), np.nan)

    def match(row, k, q):
        pts[row * n + k] = _wall_point(q, rows[row][k], row)

    for row in (0, 1):
        match(row, 2, 2), match(row, 3, 3)
    match(1, 9, 11), match(1, 10, 12)  # two more matches in row 1, two orders off the count
    for row in (2, 3, 4):
        match(row, 0, 0), match(row, 1, 1)
    match(5, 0, 1), match(5, 1, 2)  # a rising change-over cannot have an odd order
    q = crossing_orders(_PENCIL, pts, cr, mod, _CAM).reshape(6, n)
    np.testing.assert_array_equal(q[0], q_true)
    # row 1: counted from both ends; where the counts disagree, no order
    np.testing.assert_array_equal(q[1, [0, 1, 2, 3, 9, 10, 11]], [0, 1, 2, 3, 11, 12, 13])
    assert np.all(np.isnan(q[1, 4:9]))
    # row 2: up to the lost half-periods; row 3: up to the dip; row 4: up to the step
    np.testing.assert_array_equal(q[2, :7], q_true[:7])
    assert np.all(np.isnan(q[2, 7:]))
    np.testing.assert_array_equal(q[3, :9], q_true[:9])
    assert np.all(np.isnan(q[3, 9:]))
    np.testing.assert_array_equal(q[4, :6], q_true[:6])
    assert np.all(np.isnan(q[4, 6:]))
    assert np.all(np.isnan(q[5]))


def test_orders_carried_along_a_fringe_curve():
    xs = _wall_x(np.arange(6))
    pol = np.where(np.arange(6) % 2 == 0, 1, -1)
    cr = _row_crossings([xs, xs], [pol, pol])
    mod = np.full((2, 400), 20.0, np.float32)
    pts = np.full((len(cr), 3), np.nan)
    pts[0], pts[1] = _wall_point(0, xs[0], 0), _wall_point(1, xs[1], 0)  # only row 0 is matched
    labels = np.arange(12)
    labels[6 + 3], labels[6 + 4] = 3, 4  # two of row 1's crossings continue row 0's curves
    q = crossing_orders(_PENCIL, pts, cr, mod, _CAM, labels=labels)
    np.testing.assert_array_equal(q, np.r_[np.arange(6), np.arange(6)])
    assert np.all(np.isnan(crossing_orders(_PENCIL, pts, cr, mod, _CAM)[6:]))


def test_single_view_depth_on_the_exact_pencil():
    # a wall at 700 mm: every closed half-period between known orders gets its depth
    xs = _wall_x(np.arange(8))
    h, w = 1, 400
    psi = np.full((h, w), np.nan, np.float32)
    seg = np.full((h, w), -1, np.int32)
    for k in range(7):
        for x in range(int(np.ceil(xs[k])), int(np.floor(xs[k + 1])) + 1):
            psi[0, x] = np.pi * (x - xs[k]) / (xs[k + 1] - xs[k])
            seg[0, x] = k
    phase = HalfPeriodPhase(psi, seg, np.ones((h, w), np.float32), np.zeros((h, w), np.int8))
    q = np.arange(8, dtype=float)
    q[5] = np.nan
    d = projector_disparity(_PENCIL, phase, q, np.full((h, w), 20.0, np.float32), 2.5, _CAM, (100.0, 3000.0))
    ok = np.isfinite(d[0])
    want = _CAM.focal_px * _CAM.baseline_mm / 700.0
    np.testing.assert_allclose(d[0, ok], want, atol=0.02)
    # no depth in the half-periods next to the unknown order, nor at each run's outermost pixel
    cols = np.flatnonzero(ok)
    assert not np.any((cols >= np.floor(xs[4])) & (cols <= np.ceil(xs[6])))
    assert cols.min() > np.ceil(xs[0]) and cols.max() < np.floor(xs[7])
    assert ok.sum() >= 10


def test_unoccluded_keeps_hidden_points_and_drops_contradicted_ones():
    d_a = np.full((1, 40), np.nan)
    d_b = np.full((1, 40), np.nan)
    single = np.zeros((1, 40), bool)
    d_a[0, 20:23] = 5.0
    single[0, 20:23] = True
    d_b[0, 15] = 8.0   # a nearer surface in b hides pixel 20's point: kept
    d_b[0, 16] = 2.0   # b sees farther through where pixel 21's point would be: dropped
    # pixel 22's partner column is empty in b: kept
    ok = unoccluded(d_a, single, d_b, -1.0, 0.5)
    assert ok[0, 20] and not ok[0, 21] and ok[0, 22]
    assert not ok[0, :20].any()
    with pytest.raises(ValueError, match="shape"):
        unoccluded(d_a, single[:, :5], d_b, -1.0, 0.5)


def test_too_few_planes_gives_no_model():
    cr = _row_crossings([[10.0, 15.0]], [[1, -1]])
    pts = np.array([[0.0, 0.0, 700.0], [5.0, 0.0, 700.0]])
    assert fit_projector_model(np.array([0.0, 1.0, 0.0]), np.array([100.0, 0.0, 0.0]), pts, cr) is None
    with pytest.raises(ValueError, match="one per crossing"):
        fit_projector_model(np.array([0.0, 1.0, 0.0]), np.zeros(3), pts[:1], cr)


@pytest.mark.parametrize("seed", [0, 1])
def test_later_frames_match_against_the_known_pencil(seed):
    ar = make_rig(size=(480, 360), period_cam_px=11.0 + 3 * seed)
    first = reconstruct_frame(ar.rig, render(ar, Sphere(np.array([30.0, 0.0, 700.0]), 75.0), seed=seed,
                                                 albedo=_albedo), ReconstructionOptions(use_face=False))
    assert first.projector is not None
    # the next frame: the subject moved; the pencil is the rig's
    ball = Sphere(np.array([10.0 - 10 * seed, 8.0, 680.0 + 20 * seed]), 70.0)
    frame = render(ar, ball, seed=seed + 10, albedo=_albedo)
    search = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False))
    tracked = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False), projector=first.projector)
    assert not tracked.warnings and tracked.projector is not None
    # the pencil, refined on this frame, is still the projector's (and keeps the orders it had)
    X = tracked.sparse.astype(np.float64)
    q_fit = _world_model_orders(tracked, X)
    slope, icpt = np.polyfit(_true_order(ar, X), q_fit, 1)
    assert abs(abs(slope) - 1) < 2e-3
    assert np.sqrt(np.mean((q_fit - slope * _true_order(ar, X) - icpt) ** 2)) < 0.02
    pts = tracked.rectification.to_rect(X)
    np.testing.assert_allclose(tracked.projector.order(pts), first.projector.order(pts), atol=0.1)
    for res in (search, tracked):
        d = np.abs(ball.distance(res.cloud.points.astype(np.float64)))
        assert np.sqrt(np.mean(d ** 2)) < 0.12 and np.mean(d > 1.0) < 0.001
        ds = np.abs(ball.distance(res.sparse.astype(np.float64)))
        assert np.median(ds) < 0.1
    assert len(tracked.cloud) > 0.97 * len(search.cloud)
    # a pencil that is not this rig's projector: noticed, and the frame searched instead
    other = make_rig(size=(480, 360), period_cam_px=11.0 + 3 * seed, proj_centre=(-60.0, 80.0, 30.0))
    alien = reconstruct_frame(other.rig, render(other, Sphere(np.array([30.0, 0.0, 700.0]), 75.0), seed=seed,
                                                albedo=_albedo), ReconstructionOptions(use_face=False)).projector
    assert alien is not None
    fallback = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False), projector=alien)
    assert any("searching instead" in w for w in fallback.warnings)
    assert len(fallback.cloud) == len(search.cloud)


def test_scan_reconstructor_tracks_the_pencil_and_recovers_from_a_jump():
    from fringescan.reconstruction import ScanReconstructor

    ar = make_rig(size=(480, 360), period_cam_px=12.0)
    scan = ScanReconstructor(ReconstructionOptions(use_face=False))
    # the ball drifts, then jumps 250 mm back (far outside the last frame's depths and the margin)
    centres = [(30.0, 0.0, 700.0), (25.0, 3.0, 705.0), (20.0, 5.0, 960.0)]
    for k, c in enumerate(centres):
        ball = Sphere(np.array(c), 75.0)
        frame = render(ar, ball, seed=k, albedo=_albedo)
        res = scan(ar.rig, frame)
        alone = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False))
        d = np.abs(ball.distance(res.cloud.points.astype(np.float64)))
        d0 = np.abs(ball.distance(alone.cloud.points.astype(np.float64)))
        # as good as the frame reconstructed on its own (depth errors grow as z squared: 0.23 mm here at 960 mm)
        assert len(d) > 0.97 * len(d0) and np.sqrt(np.mean(d ** 2)) < 1.05 * np.sqrt(np.mean(d0 ** 2)) + 0.005, k
        s = (c[2] / 700.0) ** 2
        assert np.sqrt(np.mean(d ** 2)) < 0.25 * s and np.mean(d > s) < 0.002, k
        if k == 1:
            assert not res.warnings  # matched against the first frame's pencil
        if k == 2:
            assert any("searching instead" in w for w in res.warnings)
        assert scan.pencil is not None
    assert scan.depth_mm[0] > 850  # the depths now followed the jump


class _BallBeforeWall:
    """A ball in front of a curved wall; the ball shadows the wall from the projector."""

    def __init__(self, ball: Sphere, wall: Sphere):
        self.ball, self.wall = ball, wall

    def intersect(self, o, d):
        Xa, na = self.ball.intersect(o, d)
        Xb, nb = self.wall.intersect(o, d)
        ta = np.where(np.isfinite(Xa[..., 2]), np.linalg.norm(Xa - o, axis=-1), np.inf)
        tb = np.where(np.isfinite(Xb[..., 2]), np.linalg.norm(Xb - o, axis=-1), np.inf)
        front = (ta <= tb)[..., None]
        return np.where(front, Xa, Xb), np.where(front, na, nb)

    def shadowed(self, X, centre):
        v = centre - X
        dist = np.linalg.norm(v, axis=-1)
        d = v / np.where(dist > 0, dist, 1.0)[..., None]
        Xa, _ = self.ball.intersect(X + 1e-3 * d, d)
        ta = np.linalg.norm(Xa - X, axis=-1)
        return np.isfinite(ta) & (ta < dist) & (self.ball.distance(X) > 1e-3)

    def distance(self, X):
        return np.minimum(np.abs(self.ball.distance(X)), np.abs(self.wall.distance(X)))


@pytest.mark.parametrize("seed", [0, 1])
def test_tracked_pencil_on_a_ball_before_a_wall(seed):
    # each camera sees a crescent of wall beside the ball that the other cannot; the pencil comes from
    # an earlier frame of another subject (a lone ball nearer the rig)
    ar = make_rig(size=(480, 360), period_cam_px=11.0 + 2 * seed)
    pencil = reconstruct_frame(ar.rig, render(ar, Sphere(np.array([30.0, 0.0, 700.0]), 75.0), seed=5, albedo=_albedo),
                               ReconstructionOptions(use_face=False)).projector
    scene = _BallBeforeWall(Sphere(np.array([90.0 + 10 * seed, 0.0, 660.0]), 45.0),
                            Sphere(np.array([30.0 * seed, 0.0, 1130.0]), 350.0))
    frame = render(ar, scene, seed=seed, albedo=_albedo)
    stereo = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False, single_view=False), projector=pencil)
    both = reconstruct_frame(ar.rig, frame, ReconstructionOptions(use_face=False), projector=pencil)
    assert not both.warnings
    for res in (stereo, both):
        d = scene.distance(res.cloud.points.astype(np.float64))
        assert np.mean(d > 1.0) < 0.008 and np.mean(d > 2.0) < 0.003
        # the ball itself is found (the search matcher can lose a small subject well before its background)
        assert np.count_nonzero(np.abs(scene.ball.distance(res.cloud.points.astype(np.float64))) < 1.0) > 4000
    assert len(both.cloud) > len(stereo.cloud) + 1000
    for cam in ("left", "right"):
        m = both.maps[cam]
        added = m.valid & ~stereo.maps[cam].valid
        e = scene.distance(m.xyz[added].astype(np.float64))
        e0 = scene.distance(stereo.maps[cam].xyz[stereo.maps[cam].valid].astype(np.float64))
        # one camera and the projector (a shorter baseline than the pair's), on the far wall, in short
        # runs beside the ball: at 480x360 and 1 m a disparity error of 0.1 px is already 1 mm
        assert added.sum() > 800 and np.median(e) < min(0.35, 3 * np.median(e0)) and np.mean(e > 1.0) < 0.25, cam


@pytest.mark.parametrize("seed", [0, 1])
def test_a_projector_on_the_camera_baseline_does_not_check_pairs(seed):
    # with the projector on the line through the cameras, a pair slipped by one fringe period lands
    # near a fringe plane too: the pencil then must not match; a projector above the line can
    ball = Sphere(np.array([30.0 - 10 * seed, 0.0, 700.0]), 75.0)
    on = make_rig(size=(480, 360), period_cam_px=11.0 + 2 * seed, proj_centre=(90.0, 0.0, 5.0))
    above = make_rig(size=(480, 360), period_cam_px=11.0 + 2 * seed)
    frame = render(on, ball, seed=seed, albedo=_albedo)
    res = reconstruct_frame(on.rig, frame, ReconstructionOptions(use_face=False))
    assert res.projector is not None and res.projector.separation < 0.1
    again = reconstruct_frame(on.rig, frame, ReconstructionOptions(use_face=False), projector=res.projector)
    np.testing.assert_array_equal(again.cloud.points, res.cloud.points)  # searched, as without a pencil
    sep = reconstruct_frame(above.rig, render(above, ball, seed=seed, albedo=_albedo),
                            ReconstructionOptions(use_face=False)).projector.separation
    assert sep > ReconstructionOptions().min_slip_separation
