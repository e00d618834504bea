"""Single-view areas whose fringe orders slipped a fringe: they meet the surface beside them with a jump on
every row, where an area only one camera sees continues it somewhere (``detached_single``)."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.fusion import detached_single

H, W = 60, 160


def _slanted(x, y):
    # a surface whose disparity falls along the rows and a little down the columns
    return 900.0 - 0.35 * x + 0.05 * y


def _maps(single_cols, stereo_cols, slip=0.0, band_slip=None):
    y, x = np.mgrid[0:H, 0:W].astype(float)
    d = _slanted(x, y)
    stereo = np.full((H, W), np.nan)
    single = np.full((H, W), np.nan)
    stereo[:, stereo_cols] = d[:, stereo_cols]
    single[:, single_cols] = d[:, single_cols] + slip
    if band_slip is not None:
        cols, off = band_slip
        single[:, cols] = d[:, cols] + off
    return stereo, single, np.isfinite(single)


@pytest.mark.parametrize("slip", [6.0, -9.5, 14.0])
def test_an_area_that_jumps_from_the_stereo_surface_on_every_row_is_dropped(slip):
    stereo, single, only = _maps(slice(0, 70), slice(74, W), slip=slip)   # a 3-pixel gap between them
    drop = detached_single(stereo, single, only)
    assert drop[only].all()


def test_an_area_that_continues_the_stereo_surface_across_a_gap_is_kept():
    stereo, single, only = _maps(slice(0, 70), slice(77, W))   # a 6-pixel gap, the same surface
    assert not detached_single(stereo, single, only).any()


def test_a_slipped_band_beyond_a_right_single_view_strip_is_dropped_and_the_strip_kept():
    # stereo | a right strip only one camera sees | a one-pixel gap | a band a fringe off: the band meets
    # the stereo surface nowhere, only the strip (once the strip is known to continue the stereo one)
    stereo, single, only = _maps(slice(40, 78), slice(80, W), band_slip=(slice(0, 39), 7.0))
    drop = detached_single(stereo, single, only)
    assert drop[:, :39].all()
    assert not drop[:, 40:78].any()


def test_an_area_beside_an_occluding_edge_that_continues_its_far_side_is_kept():
    # the cheek behind a nose: it jumps at the nose (left) and continues the stereo cheek (right)
    stereo, single, only = _maps(slice(50, 100), slice(103, W))
    stereo[:, :45] = _slanted(np.arange(45)[None, :], np.arange(H)[:, None]) + 25.0   # the nose, nearer
    assert not detached_single(stereo, single, only).any()


def test_an_area_that_meets_the_surface_on_few_rows_is_kept():
    stereo, single, only = _maps(slice(0, 70), slice(74, W), slip=6.0)
    stereo[5:, :] = np.nan        # the stereo surface beside it on five rows only
    assert not detached_single(stereo, single, only).any()


def test_shapes_must_agree():
    stereo, single, only = _maps(slice(0, 70), slice(74, W))
    with pytest.raises(ValueError, match="shape"):
        detached_single(stereo[:, :-1], single, only)
    assert not detached_single(stereo, single, np.zeros_like(only)).any()


# the random rig of `fringescan bench rigs --seed 29 --count 1` (parallel cameras 255 mm apart, a sphere
# running off the right image) at 800x600: strays where the right image ends set the fringe orders of
# the band only the left camera sees, a fringe off (13-14% of the points 4-6 mm off, both seeds)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_band_whose_orders_slipped_where_one_image_ends_is_dropped(tmp_path, seed):
    from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
    from fringescan.session import SessionReader
    from fringescan.sim import simulate
    from fringescan.sim.metrics import completeness, score_against_truth, visible_lit_truth_points
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.truth import Truth

    rig = SimRig.default(size=(800, 600), baseline_mm=255.0, toe_in_deg=0.33, subject_distance_mm=601.0,
                         period_camera_px=4.5, projector_offset_mm=(-0.9, -69.7, 15.0), projector_roll_deg=1.06)
    simulate("sphere", tmp_path, frames=1, seed=seed, rig=rig,
             options=RenderOptions(ambient=0.12, read_noise_dn=1.84, exposure=0.51, camera_blur_px=0.24, seed=seed))
    reader = SessionReader(tmp_path / "session")
    truth = Truth(tmp_path / "truth")
    frame = reader.read_frame(0)
    seen = visible_lit_truth_points(truth, 0)
    scores, comp = {}, {}
    for rule in (True, False):
        res = reconstruct_frame(reader.rig, frame, ReconstructionOptions(single_view_attached=rule),
                                session_meta=reader.meta)
        scores[rule], _ = score_against_truth(res.cloud.points, truth, 0)
        comp[rule] = completeness(res.cloud.points, seen)
    assert scores[False].frac_over_2mm > 0.05  # a real trap
    assert scores[True].frac_over_2mm < 0.001
    assert scores[True].mean < 0.05
    # what is dropped is the slipped band, not the surface beside it
    assert comp[True] > comp[False] - 0.002
