"""Patches of matches that slid whole fringe periods inside a larger surface (faint texture):
core.matching.join_slipped_regions, alone against known partners and in the pipeline against the
simulator's truth."""
import numpy as np
import pytest

from fringescan.core.axis import link_fringe_curves
from fringescan.core.fringes import Crossings
from fringescan.core.matching import MatchOptions, join_slipped_regions, local_widths


def _rows(seed: int, h: int = 40, k: int = 50, step_rows: tuple[int, int] | None = None, constant: bool = False):
    """Rows of ``k`` left crossings 10 px apart on a slanted surface, every one seen by the right
    camera (its half-period 8 px: the disparity changes along the row).  With ``step_rows``, those rows
    hold a real depth edge instead: from the 29th crossing on the surface lies nearer, hiding 2, 4 or 6
    right crossings (a varying number, as a nose over a cheek does)."""
    rng = np.random.default_rng(seed)
    kk = np.arange(k)
    Lx, Lp, Rx, Rp, true = [], [], [], [], []
    rs_l, rs_r = [0], [0]
    for y in range(h):
        xl = 20.0 + 10.0 * kk + rng.uniform(-0.2, 0.2, k)
        pol = np.where(kk % 2 == 0, 1, -1).astype(np.int8)
        xr = 5.0 + 8.0 * kk + 0.05 * y
        part = rs_r[-1] + kk
        if step_rows is not None and step_rows[0] <= y < step_rows[1]:
            # right crossings only the right camera sees, before the left crossings' 29th partner
            hidden = 2 if constant else 2 * (1 + (y % 3))  # whole periods, as a real edge may hide: 1, 2 or 3
            xr = 5.0 + 8.0 * np.arange(k + hidden) + 0.05 * y
            rpol = np.where(np.arange(k + hidden) % 2 == 0, 1, -1)
            part = rs_r[-1] + np.concatenate([kk[:28], kk[28:] + hidden])
        else:
            rpol = pol
        Lx.append(xl)
        Lp.append(pol)
        Rx.append(xr)
        Rp.append(rpol.astype(np.int8))
        true.append(part)
        rs_l.append(rs_l[-1] + k)
        rs_r.append(rs_r[-1] + xr.size)
    left = Crossings(np.concatenate(Lx), np.concatenate(Lp), np.array(rs_l, np.int64), np.ones(rs_l[-1], np.float32))
    right = Crossings(np.concatenate(Rx), np.concatenate(Rp), np.array(rs_r, np.int64), np.ones(rs_r[-1], np.float32))
    return left, right, np.concatenate(true)


def _slide(left, match, rows: tuple[int, int], cols: tuple[int, int], periods: int) -> np.ndarray:
    """The matches of a patch (rows, crossing columns) moved ``periods`` fringe periods along the right row."""
    m = match.copy()
    for y in range(*rows):
        a0 = left.row_start[y]
        m[a0 + cols[0]:a0 + cols[1]] += 2 * periods
    return m


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("periods", [1, -1, 2])
def test_a_slid_patch_inside_a_surface_moves_back(seed, periods):
    left, right, true = _rows(seed)
    match = _slide(left, true, (12, 22), (20, 30), periods)
    slid = match != true
    assert slid.sum() == 100
    labels = link_fringe_curves(left.x, left.polarity, left.row_start)
    out, moved = join_slipped_regions(left, right, match, labels, local_widths(left))
    assert moved == 100
    np.testing.assert_array_equal(out, true)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_real_depth_edge_is_left_alone(seed):
    # the nearer side hides a varying number of right crossings: no one even count along the edge
    left, right, true = _rows(seed, step_rows=(10, 20))
    labels = link_fringe_curves(left.x, left.polarity, left.row_start)
    out, moved = join_slipped_regions(left, right, true, labels, local_widths(left))
    assert moved == 0
    np.testing.assert_array_equal(out, true)
    # the control: an edge hiding one period on every row cannot be told from a slide (and is moved)
    left, right, true = _rows(seed, step_rows=(10, 20), constant=True)
    labels = link_fringe_curves(left.x, left.polarity, left.row_start)
    _, moved = join_slipped_regions(left, right, true, labels, local_widths(left))
    assert moved > 0


def _whites(left, truth_match, rows: tuple[int, int], cols: tuple[int, int], periods: int, w: int = 520,
            seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rectified white images of a textured surface whose right view sees the patch (rows, crossing
    columns) ``periods`` periods further along (``truth_match``: its true partners)."""
    rng = np.random.default_rng(seed)
    f, ph = rng.uniform(0.5, 1.6, 6), rng.uniform(0, 2 * np.pi, 6)

    def tex(u):
        return 100.0 + 12.0 * np.sin(f[:, None, None] * u[None] + ph[:, None, None]).sum(axis=0)

    h = left.row_start.size - 1
    x = np.arange(w, dtype=np.float64)[None, :].repeat(h, 0)
    u_left = (x - 20.0) / 10.0  # the left crossing index along the row (the surface coordinate)
    j = (x - 5.0) / 8.0
    y = np.arange(h)[:, None]
    band = (y >= rows[0]) & (y < rows[1]) & (j >= cols[0] + 2 * periods) & (j < cols[1] + 2 * periods)
    u_right = np.where(band, j - 2 * periods, j)
    return tex(u_left).astype(np.float32), tex(u_right).astype(np.float32)


def test_the_texture_keeps_a_patch_that_a_real_edge_offsets():
    # an edge hiding one period on every row of a patch, with texture that shows it: the count alone
    # would move the patch (see the control above), the white images keep it
    left, right, true = _rows(0)
    labels = link_fringe_curves(left.x, left.polarity, left.row_start)
    actual = _slide(left, true, (12, 22), (20, 30), 1)
    whites = _whites(left, actual, (12, 22), (20, 30), 1)
    _, moved = join_slipped_regions(left, right, actual, labels, local_widths(left))
    assert moved == 100
    out, moved = join_slipped_regions(left, right, actual, labels, local_widths(left), whites=whites)
    assert moved == 0
    np.testing.assert_array_equal(out, actual)
    # and a patch that slid on this texture still moves back: the texture agrees
    whites = _whites(left, true, (12, 22), (20, 30), 0)
    out, moved = join_slipped_regions(left, right, actual, labels, local_widths(left), whites=whites)
    assert moved == 100
    np.testing.assert_array_equal(out, true)


def test_a_patch_too_far_or_too_large_is_left_alone():
    left, right, true = _rows(0)
    labels = link_fringe_curves(left.x, left.polarity, left.row_start)
    far = _slide(left, true, (12, 22), (20, 30), 5)  # beyond max_periods (3)
    out, moved = join_slipped_regions(left, right, far, labels, local_widths(left))
    assert moved == 0
    # half the surface slid: neither side is the larger by min_ratio, nothing decides
    half = _slide(left, true, (0, 40), (0, 25), 1)
    out, moved = join_slipped_regions(left, right, half, labels, local_widths(left))
    assert moved == 0


# a sphere of the random-rig sweep (`fringescan bench rigs --seed 16 --count 1`: 800x600, 5.1 px a
# period, 2.6 DN of noise, defocused) whose faint texture let the row matcher slide patches by 1-2
# periods, which neither the texture order correction nor the projector's pencil (a slide lands 0.16
# half-periods off its planes) caught: 2.5% of its points were 5-7 mm off


def test_slid_patches_of_faint_texture_rejoin_the_surface(tmp_path):
    from fringescan.benchmarks.rigs import draw_case
    from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
    from fringescan.session import SessionReader
    from fringescan.sim import simulate
    from fringescan.sim.metrics import score_against_truth
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.truth import Truth

    c = draw_case(16)
    simulate(c["scene"], tmp_path, seed=16, rig=SimRig.default(**c["rig"]), options=RenderOptions(**c["render"]),
             measured_response=c["measured_response"])
    reader = SessionReader(tmp_path / "session")
    truth = Truth(tmp_path / "truth")
    frame = reader.read_frame(0)
    scores = {}
    for rule in (True, False):
        res = reconstruct_frame(reader.rig, frame, ReconstructionOptions(match=MatchOptions(join_slips=rule)),
                                session_meta=reader.meta)
        scores[rule], _ = score_against_truth(res.cloud.points, truth, 0)
    assert scores[False].frac_over_2mm > 0.01  # a real trap
    assert scores[True].frac_over_2mm < 0.001
    assert scores[True].mean < 0.5 * scores[False].mean
    assert scores[True].n > scores[False].n
