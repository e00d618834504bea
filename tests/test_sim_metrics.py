"""Truth sets for completeness: seen in the window of frames, against the per-frame visible set."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from fringescan.sim import simulate
from fringescan.sim.metrics import seen_vertices, visible_lit_truth_points, window_seen_truth_points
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
