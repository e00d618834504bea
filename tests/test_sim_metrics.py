"""Truth sets for completeness: seen in the window of frames, against the per-frame visible set."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from fringescan.sim import simulate
from fringescan.sim.metrics import (
    moved_by_true_motion,
    seen_vertices,
    visible_lit_truth_points,
    window_completeness_bound,
    window_hidden_share,
    window_seen_truth_points,
)
from fringescan.sim.truth import Truth


@pytest.mark.parametrize("seed", [0, 1])
def test_window_seen_surface_grows_with_the_window_and_agrees_with_the_cameras(tmp_path, seed):
    simulate("moving-head", tmp_path, frames=3, size=(320, 240), seed=seed, progress=False)
    truth = Truth(tmp_path / "truth")
    v2, _ = truth.mesh(2)
    now = window_seen_truth_points(truth, 2, 1)
    win = window_seen_truth_points(truth, 2, 3)
    # the window holds this frame's seen surface and more (the head turns: a side comes into view)
    assert len(win) > len(now) > 0.1 * len(v2)
    assert np.isinf(cKDTree(win).query(now, distance_upper_bound=1e-9)[0]).sum() == 0
    # what both cameras see (sampled on the left grid) lies on vertices seen by at least one camera
    both = visible_lit_truth_points(truth, 2)
    d, _ = cKDTree(now).query(both)
    assert np.mean(d < 1.5) > 0.97
    # and a vertex behind the head is never seen: the seen set faces the cameras (z below the far side)
    seen = seen_vertices(truth, 2)
    assert seen.sum() < 0.8 * len(seen)
    assert np.median(v2[seen, 2]) < np.median(v2[~seen, 2])


@pytest.mark.parametrize("seed", [0, 1])
def test_window_bound_and_hidden_share_follow_the_truth(tmp_path, seed):
    simulate("moving-head", tmp_path, frames=3, size=(320, 240), seed=seed, progress=False)
    truth = Truth(tmp_path / "truth")
    seen = {j: seen_vertices(truth, j) for j in range(3)}
    verts = {j: truth.mesh(j)[0] for j in range(3)}
    # the true motion carries frame 0's vertices exactly onto frame 2's
    np.testing.assert_allclose(moved_by_true_motion(truth, verts[0], 0, 2), verts[2], atol=1e-9)
    # hidden share: what frames 0-1 saw and frame 2 does not, of the window's seen surface
    win = seen[0] | seen[1] | seen[2]
    want = np.count_nonzero(win & ~seen[2]) / np.count_nonzero(win)
    assert window_hidden_share(truth, 2, 3) == pytest.approx(want)
    assert window_hidden_share(truth, 2, 1) == 0.0
    assert want > 0.03  # the head turns: some surface left view
    # the bound: the seen vertices of every frame as "clouds" cover the window's surface; frame 2's
    # alone miss much of its hidden share (not all: a hidden vertex at the rim of the seen part has a
    # seen neighbour within the 1 mm radius)
    full = window_completeness_bound(truth, {j: verts[j][seen[j]] for j in range(3)}, 2, 3)
    assert full == pytest.approx(1.0)
    alone = window_completeness_bound(truth, {2: verts[2][seen[2]]}, 2, 3)
    assert 1.0 - want - 1e-9 <= alone < full - 0.25 * want
