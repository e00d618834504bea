"""Matches that slid whole fringe periods against the edge of the right view (cameras toed in past
their convergence, a wall filling the view): core.matching.unmatch_edge_slides, alone and in the
pipeline, against known partners and the simulator's truth."""
import numpy as np
import pytest

from fringescan.core.axis import link_fringe_curves
from fringescan.core.fringes import Crossings
from fringescan.core.matching import MatchOptions, local_widths, unmatch_edge_slides


def _scene(seed: int, slide_pairs: int):
    """Rows of 60 left crossings 10 px apart at disparity 100 px; the right view ends at column 399,
    so the left crossings from x = 500 on have no partner.  The returned match pairs the crossings
    with their true partners up to the last ``slide_pairs`` pairs of crossings before the edge, and
    pairs the out-of-view crossings with the right view's last ones instead (a slide of
    ``slide_pairs`` fringe periods), as a row matcher does on a smooth wall."""
    rng = np.random.default_rng(seed)
    h, k = 30, 60
    kk = np.arange(k)
    Lx, Lp, Rx, Rp = [], [], [], []
    true = []
    rs_l, rs_r = [0], [0]
    for _ in range(h):
        xl = 20.0 + 10.0 * kk + rng.uniform(-0.2, 0.2)
        pol = np.where(kk % 2 == 0, 1, -1).astype(np.int8)
        xr = xl - 100.0
        seen = (xr >= 0) & (xr <= 399)
        Lx.append(xl)
        Lp.append(pol)
        Rx.append(xr[seen])
        Rp.append(pol[seen])
        part = np.full(k, -1, np.int64)
        part[seen] = rs_r[-1] + np.arange(seen.sum())
        true.append(part)
        rs_l.append(rs_l[-1] + k)
        rs_r.append(rs_r[-1] + int(seen.sum()))
    left = Crossings(np.concatenate(Lx), np.concatenate(Lp), np.array(rs_l, np.int64), np.ones(h * k, np.float32))
    right = Crossings(np.concatenate(Rx), np.concatenate(Rp), np.array(rs_r, np.int64),
                      np.ones(rs_r[-1], np.float32))
    true = np.concatenate(true)
    match = true.copy()
    n_shift = 2 * slide_pairs  # crossings
    for y in range(h):
        a0 = rs_l[y]
        row_true = true[a0:a0 + k]
        last_seen = int(np.flatnonzero(row_true >= 0).max())
        # the out-of-view crossings take the partners of the last n_shift seen ones, which stay unmatched
        out_of_view = np.arange(last_seen + 1, k)[:n_shift]
        match[a0 + last_seen + 1 - n_shift:a0 + last_seen + 1] = -1
        match[a0 + out_of_view] = row_true[last_seen + 1 - n_shift + np.arange(out_of_view.size)]
    return left, right, match, true


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("slide_pairs", [3, 6])
def test_a_slide_against_the_right_view_edge_is_unmatched(seed, slide_pairs):
    left, right, match, true = _scene(seed, slide_pairs)
    slid = (match >= 0) & (match != true)
    assert slid.sum() > 100
    labels = link_fringe_curves(left.x, left.polarity, left.row_start)
    widths = local_widths(left)
    view = (np.zeros(30), np.full(30, 399.0))
    out, dropped = unmatch_edge_slides(left, right, match, labels, widths, view)
    assert dropped == slid.sum()
    assert np.all(out[slid] == -1)
    # every true match is kept
    good = (match >= 0) & (match == true)
    np.testing.assert_array_equal(out[good], match[good])


@pytest.mark.parametrize("seed", [0, 1])
def test_a_depth_step_that_stays_in_view_is_kept(seed):
    # the same matches, but the right view reaches far enough that the nearer part, moved back to
    # continue its neighbour, would still be seen: a real depth step a whole number of periods deep
    left, right, match, true = _scene(seed, 3)
    labels = link_fringe_curves(left.x, left.polarity, left.row_start)
    view = (np.zeros(30), np.full(30, 1000.0))
    out, dropped = unmatch_edge_slides(left, right, match, labels, local_widths(left), view)
    assert dropped == 0
    np.testing.assert_array_equal(out, match)


# planes filling the view of cameras toed in past their convergence (from a sweep over random rigs:
# without the rule 8% and 1% of their points were 100-150 mm off).  The first one's slid points came
# through the single-camera path, which a flat scene no longer takes (it does not fix the projector's
# axis): there the rule must only do no harm
_WALLS = {
    "800x600 toe 10.9": dict(size=(800, 600), baseline_mm=174.1, toe_in_deg=10.87, subject_distance_mm=831.9,
                             period_camera_px=8.28, projector_offset_mm=(0.2, -105.5, -6.9), projector_roll_deg=-2.74,
                             defocus_px=1.84, seed=8, read_noise_dn=1.34, ambient=0.268, exposure=0.67,
                             camera_blur_px=0.88),
    "1024x768 toe 15.9": dict(size=(1024, 768), baseline_mm=194.4, toe_in_deg=15.87, subject_distance_mm=619.7,
                              period_camera_px=19.58, projector_offset_mm=(8.6, -105.7, 6.7), projector_roll_deg=-1.43,
                              defocus_px=0.62, seed=12, read_noise_dn=2.84, ambient=0.183, exposure=0.611,
                              camera_blur_px=0.91),
}


def _wall_scores(tmp_path, rig_kw: dict, opts, variants: dict) -> dict:
    """Simulate a wall on the rig ``SimRig.default(**rig_kw)`` with render options ``opts``, and score
    (against the truth) its reconstruction with each of ``variants`` (key: MatchOptions)."""
    from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
    from fringescan.session import SessionReader
    from fringescan.sim import simulate
    from fringescan.sim.metrics import score_against_truth
    from fringescan.sim.rig import SimRig
    from fringescan.sim.truth import Truth

    simulate("plane", tmp_path, seed=opts.seed, rig=SimRig.default(**rig_kw), options=opts)
    reader = SessionReader(tmp_path / "session")
    truth = Truth(tmp_path / "truth")
    frame = reader.read_frame(0)
    scores = {}
    for key, match in variants.items():
        res = reconstruct_frame(reader.rig, frame, ReconstructionOptions(match=match), session_meta=reader.meta)
        scores[key], _ = score_against_truth(res.cloud.points, truth, 0)
    return scores


@pytest.mark.parametrize("name", sorted(_WALLS))
def test_a_wall_seen_past_the_cameras_convergence_has_no_slid_regions(tmp_path, name):
    from fringescan.sim.render import RenderOptions

    c = dict(_WALLS[name])
    opts = RenderOptions(seed=c.pop("seed"), read_noise_dn=c.pop("read_noise_dn"), ambient=c.pop("ambient"),
                         exposure=c.pop("exposure"), camera_blur_px=c.pop("camera_blur_px"))
    scores = _wall_scores(tmp_path, c, opts, {rule: MatchOptions(edge_slides=rule, wide_order_search=False)
                                              for rule in (True, False)})
    if name != "800x600 toe 10.9":
        # the scene is a real trap: without the rule whole regions land fringes off
        assert scores[False].frac_over_2mm > 0.005
    assert scores[True].frac_over_2mm < 0.0005
    assert scores[True].mean < 0.2
    assert scores[True].n > 0.9 * scores[False].n


def _strays(seed: int, periods: int, nudge_px: float = 0.0):
    """Rows as in ``_scene``, every row matched to its true partners up to two crossings before the
    last one the right view holds; then one left crossing beyond the view (``2 periods - 1`` crossings
    past the last seen) paired ``periods`` fringes off with a free right crossing in view, as the row
    passes and the growing along curves leave behind a run that ends at the view's edge.  ``nudge_px``
    moves the stray left crossing, so its jump is no longer a whole number of periods."""
    left, right, _, true = _scene(seed, 1)
    k = 60
    match = true.copy()
    strays = []
    for y in range(30):
        a0 = y * k
        row_true = true[a0:a0 + k]
        last_seen = int(np.flatnonzero(row_true >= 0).max())
        match[a0 + last_seen - 1:a0 + last_seen + 1] = -1
        i_s = a0 + last_seen + 2 * periods - 1
        match[i_s] = row_true[last_seen - 1]
        left.x[i_s] += nudge_px
        strays.append(i_s)
    return left, right, match, true, np.array(strays)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("periods", [2, 5])
def test_a_match_that_its_row_run_puts_beyond_the_view_is_unmatched(seed, periods):
    from fringescan.core.matching import unmatch_beyond_view

    left, right, match, true, strays = _strays(seed, periods)
    assert np.all(match[strays] >= 0) and np.all(true[strays] == -1)
    view = (np.zeros(30), np.full(30, 399.0))
    out, dropped = unmatch_beyond_view(left, right, match, local_widths(left), view)
    assert dropped == strays.size
    assert np.all(out[strays] == -1)
    others = np.setdiff1d(np.flatnonzero(match >= 0), strays)
    np.testing.assert_array_equal(out[others], match[others])
    # the run's continuation in view (a wide right view): a depth step, kept
    out, dropped = unmatch_beyond_view(left, right, match, local_widths(left), (np.zeros(30), np.full(30, 2000.0)))
    assert dropped == 0
    # a jump of no whole number of periods is a depth edge, not a slide: kept
    left, right, match, _, strays = _strays(seed, periods, nudge_px=7.0)
    out, dropped = unmatch_beyond_view(left, right, match, local_widths(left), view)
    assert dropped == 0


# a wall of smooth texture seen by cameras toed in by 19 degrees, partly out of the right view: the
# coarse rows pair most of it 10-20 periods off, and the near order corrections cannot reach that
# (from a sweep over random rigs; two texture and noise draws of the same rig)
_FAR_SLID = dict(size=(1280, 960), baseline_mm=238.6, toe_in_deg=18.94, subject_distance_mm=845.8,
                 period_camera_px=20.12, projector_offset_mm=(-18.0, -67.6, 27.9), projector_roll_deg=-0.22,
                 defocus_px=0.76, distortion=None)


@pytest.mark.parametrize("seed", [24, 124])
def test_a_wall_slid_by_tens_of_periods_is_put_back_by_the_wide_order_search(tmp_path, seed):
    from fringescan.sim.render import RenderOptions

    opts = RenderOptions(seed=seed, read_noise_dn=0.7, ambient=0.065, exposure=0.909, camera_blur_px=1.0)
    scores = _wall_scores(tmp_path, _FAR_SLID, opts, {wide: MatchOptions(wide_order_search=wide, beyond_view=wide)
                                                      for wide in (True, False)})
    assert scores[False].frac_over_2mm > 0.02  # the trap: whole regions tens of periods off
    assert scores[True].frac_over_2mm < 0.0005
    assert scores[True].mean < 0.1
