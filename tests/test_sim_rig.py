"""The simulated rig's geometry: what the defaults promise, round trips, the projector's axis."""
from __future__ import annotations

import math

import numpy as np
import pytest
from fringescan.session import read_rig, write_rig
from fringescan.sim.rig import ProjectorModel, SimRig


def _axis(R: np.ndarray) -> np.ndarray:
    return R.T @ np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize("toe_in_deg, baseline_mm, distance_mm, size", [
    (7.0, 180.0, 700.0, (1600, 1200)), (0.0, 150.0, 650.0, (640, 480)), (18.0, 200.0, 750.0, (2448, 2048))])
def test_default_rig_geometry(toe_in_deg, baseline_mm, distance_mm, size):
    rig = SimRig.default(size=size, toe_in_deg=toe_in_deg, baseline_mm=baseline_mm,
                         subject_distance_mm=distance_mm)
    assert rig.left.size == size and rig.right.size == size
    assert rig.to_rig().baseline_mm == pytest.approx(baseline_mm, rel=0.01)
    right_centre = -rig.R.T @ rig.T
    assert right_centre[0] > 0.95 * baseline_mm * math.cos(math.radians(toe_in_deg))
    # optical axes converge by twice the toe-in (plus the right camera's small mounting error)
    angle = math.degrees(math.acos(np.clip(_axis(np.eye(3)) @ _axis(rig.R), -1, 1)))
    assert angle == pytest.approx(2 * toe_in_deg, abs=0.5)
    # the subject is ahead of both cameras at the requested distance from the baseline midpoint
    mid = 0.5 * right_centre
    assert np.linalg.norm(rig.subject_point - mid) == pytest.approx(distance_mm, rel=0.01)
    for cam in ("left", "right"):
        R, T = rig.pose(cam)
        X = R @ rig.subject_point + T
        c = rig.camera(cam)
        u = c.K[0, 0] * X[0] / X[2] + c.K[0, 2]
        # in frame (centred when the toe-in is the natural convergence, atan(baseline / 2 / distance))
        assert 0.1 * size[0] < u < 0.9 * size[0]
    # projector above the cameras (y down), between them, looking at the subject
    C = rig.projector.centre
    assert C[1] < -50 and 0 < C[0] < right_centre[0]
    x, y = rig.projector.project(rig.subject_point)
    assert 0 < x < rig.projector.size[0] and 0 < y < rig.projector.size[1]
    # the default fringe is 12 camera pixels on the subject
    assert rig.camera_period_px("left") == pytest.approx(12.0, rel=0.01)


def test_fringe_planes_share_the_projector_axis():
    rig = SimRig.default(projector_roll_deg=3.0)
    p = rig.projector
    C, a = p.centre, p.axis_direction
    rng = np.random.default_rng(0)
    for col in (100.0, 640.0, 1100.0):
        # points lit by projector column `col` at random rows and depths
        rows = rng.uniform(0, p.size[1], 20)
        depth = rng.uniform(400, 1000, 20)
        rays = np.linalg.solve(p.K, np.stack([np.full(20, col), rows, np.ones(20)]))
        Xp = rays * depth
        X = (Xp - p.T[:, None]).T @ p.R     # left frame
        assert np.allclose(p.project(X)[:, 0], col)
        # they lie in one plane, and that plane contains the axis line
        n = np.linalg.svd(X - X.mean(0))[2][2]
        assert np.abs((X - X.mean(0)) @ n).max() < 1e-6
        assert abs(n @ a) < 1e-9 and abs(n @ (C - X.mean(0))) < 1e-6


def test_to_rig_round_trips_through_rig_json(tmp_path):
    rig = SimRig.default(size=(800, 600), gamma=2.2)
    write_rig(tmp_path / "rig.json", rig.to_rig())
    back = read_rig(tmp_path / "rig.json")
    assert np.allclose(back.left.K, rig.left.K) and np.allclose(back.right.dist, rig.right.dist)
    assert np.allclose(back.R, rig.R) and np.allclose(back.T, rig.T)
    assert back.response_lut is None
    measured = rig.to_rig(measured_response=True).response_lut
    assert measured.shape == (256,)
    assert measured[128] == pytest.approx(0.002 + 0.998 * (128 / 255) ** 2.2)
    again = SimRig.from_json(rig.to_json())
    assert np.allclose(again.projector.K, rig.projector.K) and again.projector.gamma == 2.2
    assert np.allclose(again.subject_point, rig.subject_point)


@pytest.mark.parametrize("kw, match", [
    ({"period_px": 0.0}, "period_px"), ({"gamma": -1.0}, "gamma"), ({"defocus_px": -0.1}, "defocus_px"),
    ({"levels": 1}, "levels"), ({"black_level": 1.0}, "black_level")])
def test_bad_projector_values_raise_naming_them(kw, match):
    rig = SimRig.default(size=(320, 240))
    p = rig.projector
    args = {"K": p.K, "size": p.size, "R": p.R, "T": p.T}
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        ProjectorModel(**args)


def test_bad_rig_values_raise_naming_them():
    with pytest.raises(ValueError, match="size"):
        SimRig.default(size=(0, 240))
    with pytest.raises(ValueError, match="baseline_mm"):
        SimRig.default(baseline_mm=-1.0)
    with pytest.raises(ValueError, match="toe_in_deg"):
        SimRig.default(toe_in_deg=60.0)
    with pytest.raises(ValueError, match="period"):
        SimRig.default(period_px=10.0, period_camera_px=12.0)
    rig = SimRig.default(size=(320, 240))
    with pytest.raises(ValueError, match="rotation"):
        ProjectorModel(rig.projector.K, (320, 240), np.diag([1.0, 1.0, -1.0]), np.zeros(3))
