"""`fringescan simulate`: a valid session and its truth, reproducible, with clear errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
from fringescan.cli import main
from fringescan.session import SessionReader
from fringescan.sim import simulate
from fringescan.sim.truth import Truth


def test_simulate_plane_writes_a_session_and_its_truth(tmp_path, capsys):
    out = tmp_path / "plane"
    rc = main(["simulate", "plane", "--out", str(out), "--size", "200", "150", "--frames", "2", "--seed", "3"])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    s = SessionReader(out / "session")
    assert s.indices == [0, 1] and len(s) == 2
    frame = s.read_frame(1)
    assert frame.left.pos.shape == (150, 200) and frame.left.pos.dtype == np.uint8
    assert frame.meta["t"] > 0
    assert s.rig.response_lut is None
    t = Truth(out / "truth")
    assert t.indices == [0, 1]
    depth = t.depth(1, "left")
    assert depth.shape == (150, 200) and depth.dtype == np.float32
    # the truth agrees with the analytic plane it records, through the camera model
    plane = t.scene["plane"]
    X = t.points(1, "right")
    ok = np.isfinite(X[..., 0])
    assert ok.mean() > 0.8
    assert np.abs(X[ok] @ np.asarray(plane["normal"]) - plane["offset_mm"]).max() < 0.01
    v, f = t.mesh(0)
    assert v.shape[1] == 3 and f.dtype == np.int32
    proj = json.loads((out / "truth" / "projector.json").read_text())
    axis = proj["axis"]
    assert np.allclose(np.linalg.norm(axis["direction"]), 1.0)
    assert np.allclose(axis["point"], t.projector.centre)
    assert np.isfinite(t.phase(0, "left")).mean() > 0.5


def test_same_seed_same_bytes(tmp_path):
    for name in ("a", "b", "c"):
        seed = 1 if name != "c" else 2
        simulate("sphere", tmp_path / name, frames=1, size=(160, 120), seed=seed, truth=False)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a" / "session").rglob("*.png"))
    assert len(files) == 6
    same = [(tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files]
    other = [(tmp_path / "a" / f).read_bytes() == (tmp_path / "c" / f).read_bytes() for f in files]
    assert all(same) and not any(other)


def test_gamma_measured_response_and_16_bit(tmp_path):
    out = tmp_path / "g"
    rc = main(["simulate", "plane", "--out", str(out), "--size", "160", "120", "--gamma", "2.2",
               "--measured-response", "--bit-depth", "16", "--ambient", "0.35", "--read-noise", "3",
               "--period-camera", "14", "--no-truth"])
    assert rc == 0
    s = SessionReader(out / "session")
    lut = s.rig.response_lut
    assert lut is not None and lut[255] == pytest.approx(1.0) and lut[128] == pytest.approx(0.002 + 0.998 * (128 / 255) ** 2.2)
    frame = s.read_frame(0)
    assert frame.left.white.dtype == np.uint16 and frame.left.white.max() > 4000
    assert s.meta["gamma"] == 2.2 and s.meta["period_camera_px"] == pytest.approx(14.0, rel=0.01)
    assert not (out / "truth").exists()


def test_errors_name_the_fault(tmp_path, capsys):
    out = tmp_path / "x"
    (out / "session").mkdir(parents=True)
    (out / "session" / "junk").write_text("x")
    assert main(["simulate", "plane", "--out", str(out), "--size", "160", "120"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["simulate", "plane", "--out", str(tmp_path / "y"), "--size", "4", "4"]) == 2
    assert "--size" in capsys.readouterr().err
    assert main(["simulate", "plane", "--out", str(tmp_path / "z"), "--size", "160", "120", "--gamma", "0"]) == 2
    assert "gamma" in capsys.readouterr().err
    with pytest.raises(ValueError, match="frames"):
        simulate("plane", tmp_path / "w", frames=0)
