"""A dim frame (exposure 0.1: the white image at about 15 grey levels): the matcher weighs texture against
the frame's own noise, and does not slide."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.fringes import white_noise
from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
from fringescan.session import SessionReader
from fringescan.sim import simulate
from fringescan.sim.metrics import score_against_truth
from fringescan.sim.render import RenderOptions
from fringescan.sim.rig import SimRig
from fringescan.sim.truth import Truth


@pytest.mark.parametrize("scene, seed", [("plane", 8), ("plane", 5)])
def test_a_dim_frame_does_not_slide(tmp_path, scene, seed):
    simulate(scene, tmp_path, frames=1, seed=seed, rig=SimRig.default(size=(800, 600)),
             options=RenderOptions(seed=seed, exposure=0.1, ambient=0.05))
    reader, truth = SessionReader(tmp_path / "session"), Truth(tmp_path / "truth")
    fr = reader.read_frame(0)
    on = reconstruct_frame(reader.rig, fr, session_meta=reader.meta)
    off = reconstruct_frame(reader.rig, fr, ReconstructionOptions(noise_aware_texture=False), session_meta=reader.meta)
    s_on = score_against_truth(on.cloud.points, truth, 0)[0]
    s_off = score_against_truth(off.cloud.points, truth, 0)[0]
    assert s_on.frac_over_2mm < 0.001 and s_on.mean < 0.3
    assert len(on.cloud) > 200_000
    # with fixed texture scales whole patches slide a period, or the matches are few
    assert s_off.frac_over_2mm > 0.01 or len(off.cloud) < 0.5 * len(on.cloud)


def test_white_noise_reads_the_noise_not_the_texture():
    rng = np.random.default_rng(0)
    h, w = 120, 200
    x = np.arange(w)[None, :]
    tex = 0.6 + 0.4 * np.sin(x / 3.0) * np.cos(np.arange(h)[:, None] / 5.0)  # strong fine texture
    ia = 60.0 * tex
    fringe = np.sin(2 * np.pi * x / 10.0)
    for sigma in (0.5, 2.0):
        pos = 5 + ia * (1 + fringe) + rng.normal(0, sigma, (h, w))
        neg = 5 + ia * (1 - fringe) + rng.normal(0, sigma, (h, w))
        white = 5 + 2 * ia + rng.normal(0, sigma, (h, w))
        rel = white_noise(pos, neg, white, np.ones((h, w), bool))
        level = float(np.median(white))
        assert abs(rel * level / sigma - 1) < 0.15
    assert np.isnan(white_noise(pos, neg, white, np.zeros((h, w), bool)))
