"""A subject moving during a sequential triplet: the pipeline leaves the moved pixels undecoded and says so."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.reconstruction import ReconstructionOptions, reconstruct_frame
from fringescan.session import SessionReader
from fringescan.sim import simulate
from fringescan.sim.metrics import score_against_truth
from fringescan.sim.render import RenderOptions
from fringescan.sim.rig import SimRig
from fringescan.sim.scenes import HeadScene
from fringescan.sim.truth import Truth


def _session(tmp_path, seed, moving):
    rig = SimRig.default(size=(640, 480), period_camera_px=8.0)
    scene = HeadScene(rig, seed, moving=moving, yaw_amplitude_deg=60.0)
    simulate(scene, tmp_path, frames=1, seed=seed, rig=rig,
             options=RenderOptions(seed=seed, pattern_interval_frames=1 / 3 if moving else 0.0))
    reader = SessionReader(tmp_path / "session")
    return reader, Truth(tmp_path / "truth")


def test_a_still_triplet_is_decoded_as_without_the_check(tmp_path):
    reader, _ = _session(tmp_path, 0, moving=False)
    fr = reader.read_frame(0)
    on = reconstruct_frame(reader.rig, fr, session_meta=reader.meta)
    off = reconstruct_frame(reader.rig, fr, ReconstructionOptions(motion_max_shift_rad=0.0), session_meta=reader.meta)
    assert not any("moved during the triplet" in w for w in on.warnings)
    assert np.array_equal(on.cloud.points, off.cloud.points)


@pytest.mark.parametrize("seed", [1, 7])
def test_a_fast_turn_during_the_triplet_is_not_decoded_and_reported(tmp_path, seed):
    # the head turns fast (60 deg of yaw amplitude) while pos, neg and white are grabbed a third of a
    # frame apart
    reader, truth = _session(tmp_path, seed, moving=True)
    fr = reader.read_frame(0)
    on = reconstruct_frame(reader.rig, fr, session_meta=reader.meta)
    off = reconstruct_frame(reader.rig, fr, ReconstructionOptions(motion_max_shift_rad=0.0), session_meta=reader.meta)
    said = [w for w in on.warnings if "moved during the triplet" in w]
    assert said and "frame 0" in said[0]
    assert not any("moved during the triplet" in w for w in off.warnings)
    # the cloud no worse (scored at the pos exposure: the decoded surface is the one between pos and
    # neg, so some of the error is the motion's own)
    e_on = score_against_truth(on.cloud.points, truth, 0)[0]
    e_off = score_against_truth(off.cloud.points, truth, 0)[0]
    assert e_on.mean <= e_off.mean * 1.01
