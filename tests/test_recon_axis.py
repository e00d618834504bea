"""Projector axis from fringe curves that include stray curves (linked across two fringes)."""
import numpy as np
import pytest

from fringescan.core.axis import estimate_axis


def _fan(rng, d_true, p_true, n_planes=100, half_angle=0.14, stray=0, short=0):
    """Curves on a face-like surface lit by a narrow fan of fringe planes through a known line.

    Each curve runs along a plane (vertical extent 150 mm, depth varying a few mm, noise 0.1 mm);
    ``stray`` curves jump from their plane to the next one half way up, as a linking error does;
    ``short`` more curves are short and nearly straight, receding in depth (under a jaw): the plane
    through such a curve may turn about it freely, so its normal is a wild guess.
    """
    base = np.cross(d_true, [0, 0, 1.0])
    base /= np.linalg.norm(base)
    other = np.cross(d_true, base)
    angles = np.linspace(-half_angle, half_angle, n_planes)
    pts, labels = [], []
    jumpers = set(rng.choice(n_planes - 1, stray, replace=False).tolist()) if stray else set()
    for k, ang in enumerate(angles):
        s = rng.uniform(-75, 75, 300)
        out = []
        for part, a in ((s < 0, ang), (s >= 0, angles[k + 1] if k in jumpers else ang)):
            u = np.cos(a) * other + np.sin(a) * base
            t = 650 + 15 * np.cos(s[part] / 40.0)  # the surface bulges: the curve is not a straight line
            out.append(p_true + np.outer(t, u) + np.outer(s[part], d_true))
        X = np.concatenate(out) + rng.normal(0, 0.1, (300, 3))
        pts.append(X)
        labels.append(np.full(300, k))
    for k in range(short):
        a = rng.uniform(-half_angle, half_angle)
        u = np.cos(a) * other + np.sin(a) * base
        t = rng.uniform(600, 640) + np.linspace(0, 60, 40)  # 60 mm in depth
        s = rng.uniform(-75, 75) + np.linspace(0, 10, 40) + 0.02 * (t - t.mean()) ** 2 / 60
        X = p_true + np.outer(t, u) + np.outer(s, d_true) + rng.normal(0, 0.1, (40, 3))
        pts.append(X)
        labels.append(np.full(40, n_planes + k))
    return np.concatenate(pts), np.concatenate(labels)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_axis_in_a_narrow_fan_with_stray_curves(seed):
    rng = np.random.default_rng(seed)
    d_true = np.array([0.04, 1.0, -0.11]) + rng.normal(0, 0.02, 3)
    d_true /= np.linalg.norm(d_true)
    p_true = np.array([90.0, -2.0, 20.0]) + rng.normal(0, 5, 3)
    pts, labels = _fan(rng, d_true, p_true, stray=8, short=20)
    axis = estimate_axis(pts, labels)
    assert axis is not None
    assert axis.angle_to(d_true) < 1.5e-3  # the issue asks 3e-3; a plain least-squares fit is off by several mrad
    v = axis.point - p_true
    assert np.linalg.norm(v - (v @ d_true) * d_true) < 2.0
    # the clean fan gives the same answer
    pts0, labels0 = _fan(np.random.default_rng(seed + 10), d_true, p_true)
    assert estimate_axis(pts0, labels0).angle_to(d_true) < 1e-3


@pytest.mark.parametrize("seed", [0, 1])
def test_a_flat_scene_fixes_no_axis(seed):
    # a wall: every fringe curve is a straight line on it, and each lies in a whole fan of planes,
    # so the axis they would give is the noise's.  1% stray matches 50-300 mm off do not make it curved
    from fringescan.core.axis import flat_scene

    rng = np.random.default_rng(seed)
    n = np.array([0.3 * rng.uniform(-1, 1), 0.2 * rng.uniform(-1, 1), -1.0])
    n /= np.linalg.norm(n)
    u = np.cross(n, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    centre = np.array([rng.uniform(-50, 50), 0.0, rng.uniform(600, 900)])
    pts, labels = [], []
    for k, a in enumerate(np.linspace(-100, 100, 60)):  # 60 fringe lines across the wall
        b = rng.uniform(-75, 75, 200)
        X = centre + np.outer(np.full(200, a) + 0.05 * b, u) + np.outer(b, v)
        X += rng.normal(0, 0.05, (200, 3)) + np.outer(rng.normal(0, 0.15, 200), [0, 0, 1.0])  # depth noise
        pts.append(X)
        labels.append(np.full(200, k))
    pts, labels = np.concatenate(pts), np.concatenate(labels)
    stray = rng.choice(len(pts), len(pts) // 100, replace=False)
    pts[stray] += np.outer(rng.uniform(50, 300, stray.size) * rng.choice([-1, 1], stray.size), n)
    assert flat_scene(pts)
    assert estimate_axis(pts, labels) is None
    # the curves of a bulging, face-like surface are not flat, and give their axis
    d_true = np.array([0.04, 1.0, -0.11]) / np.linalg.norm([0.04, 1.0, -0.11])
    fan, fan_labels = _fan(rng, d_true, np.array([90.0, -2.0, 20.0]))
    assert not flat_scene(fan)
    assert estimate_axis(fan, fan_labels) is not None
