"""Calibration figures on the simulator (issue 4), against the simulated rig's truth.

Stereo: 15 board views, read noise 1.5 grey levels. At 1600x1200 (the default rig): focal lengths
within 0.3%, principal points within 2 px, baseline within 0.2 mm, relative rotation within
0.05 degrees. At 800x600 (other rigs, for speed) the same, except the rotation within 0.1
degrees: it rests on the principal points, whose angular error doubles at half the resolution.
Projector response: within 1% (0.01 of full scale) of the true gamma-2.2 curve.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from fringescan.calibration import LiveCalibrator, LiveOptions
from fringescan.core.calibration import (
    CharucoSpec,
    Checkerboard,
    calibrate_stereo,
    detect_board,
    measure_response,
    view_novelty_px,
)
from fringescan.sim.boards import (
    BoardSimulator,
    open_sim_devices,
    ramp_levels,
    render_ramp,
    write_ramp,
    write_views,
)
from fringescan.sim.rig import SimRig


def rig_errors(true: SimRig, est) -> dict[str, float]:
    """Worst focal error (fraction), principal point error (px), baseline error (mm), rotation (deg)."""
    pairs = ((est.left, true.left), (est.right, true.right))
    dR = est.R @ true.R.T
    return {"focal": max(abs(a.K[i, i] / b.K[i, i] - 1) for a, b in pairs for i in (0, 1)),
            "pp_px": max(abs(a.K[i, 2] - b.K[i, 2]) for a, b in pairs for i in (0, 1)),
            "baseline_mm": abs(np.linalg.norm(est.T) - np.linalg.norm(true.T)),
            "rotation_deg": math.degrees(math.acos(min(1.0, (np.trace(dR) - 1) / 2)))}


def calibrate_sim(rig: SimRig, board, seed: int, n_views: int = 15):
    sim = BoardSimulator(rig, board)
    _, views = sim.render_views(n_views, seed)
    left = [detect_board(v["left"], board) for v in views]
    right = [detect_board(v["right"], board) for v in views]
    return calibrate_stereo(left, right, rig.left.size, rig.right.size)


def test_stereo_figures_full_size():
    rig = SimRig.default()  # 1600x1200, 180 mm baseline, toed in 7 degrees, subject at 700 mm
    cal = calibrate_sim(rig, Checkerboard(9, 6, 20.0), seed=0)
    e = rig_errors(rig, cal.rig)
    print("1600x1200 errors:", e)
    assert cal.report.n_used == 15
    assert e["focal"] < 0.003 and e["pp_px"] < 2.0 and e["baseline_mm"] < 0.2 and e["rotation_deg"] < 0.05


@pytest.mark.parametrize("case", ["toed-in", "charuco"])
def test_stereo_figures_other_rigs(case):
    if case == "toed-in":
        rig = SimRig.default(size=(800, 600), toe_in_deg=15.0, baseline_mm=150.0,
                             distortion=(-0.15, 0.2, -0.0008, 0.0005, 0.0))
        board, seed = Checkerboard(9, 6, 20.0), 1
    else:
        rig = SimRig.default(size=(800, 600), toe_in_deg=10.0, baseline_mm=200.0)
        board, seed = CharucoSpec(9, 7, 22.0, 16.0), 2
    cal = calibrate_sim(rig, board, seed)
    e = rig_errors(rig, cal.rig)
    print(case, "800x600 errors:", e)
    assert e["focal"] < 0.003 and e["pp_px"] < 2.0 and e["baseline_mm"] < 0.2 and e["rotation_deg"] < 0.1
    assert cal.report.epipolar_rms_px < 0.15 and cal.report.rms_stereo_px < 0.15


@pytest.mark.parametrize("size,levels,ambient,seed", [((800, 600), 17, 0.1, 0), ((640, 480), 9, 0.35, 3)])
def test_response_figure(size, levels, ambient, seed):
    rig = SimRig.default(size=size, gamma=2.2)
    fit = measure_response(render_ramp(rig, ramp_levels(levels), seed=seed, ambient=ambient))
    c = np.arange(256) / 255.0
    err = np.abs(fit.lut - c ** 2.2).max()
    print(size, levels, "response max error", err)
    assert err < 0.01
    assert fit.disagreement < 0.01 and min(fit.lit_pixels.values()) > 50_000


def test_response_leaves_out_saturated_pixels():
    rig = SimRig.default(size=(640, 480), gamma=2.2)
    ramp = render_ramp(rig, ramp_levels(17), seed=1, exposure=1.15)  # the brightest part clips
    fit = measure_response(ramp)
    assert min(fit.saturated_fraction.values()) > 0.01
    assert np.abs(fit.lut - (np.arange(256) / 255.0) ** 2.2).max() < 0.01


def test_calibrate_command_from_folders(tmp_path, capsys):
    from fringescan.cli import main
    from fringescan.session import read_rig

    rig = SimRig.default(size=(640, 480), toe_in_deg=3.0, gamma=2.2)
    board = Checkerboard(9, 6, 20.0)
    _, views = BoardSimulator(rig, board).render_views(12, seed=4)
    write_views(tmp_path / "views", views)
    write_ramp(tmp_path / "ramp", render_ramp(rig, ramp_levels(17), seed=4))
    out = tmp_path / "rig.json"
    rc = main(["calibrate", "--from", str(tmp_path / "views"), "--board", "9x6", "--square-mm", "20",
               "--response", str(tmp_path / "ramp"), "--out", str(out), "--report", str(tmp_path / "r.json")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "views used 12/12" in text and "equivalent gamma 2.2" in text
    got = read_rig(out)
    e = rig_errors(rig, got)
    assert e["focal"] < 0.003 and e["pp_px"] < 3.0 and e["baseline_mm"] < 0.3
    assert np.abs(got.response_lut - (np.arange(256) / 255.0) ** 2.2).max() < 0.01
    report = json.loads((tmp_path / "r.json").read_text())
    assert len(report["stereo"]["views"]) == 12 and report["response"]["levels"][-1] == 255

    # --rig + --response: only the response changes
    out2 = tmp_path / "rig2.json"
    assert main(["calibrate", "--rig", str(out), "--response", str(tmp_path / "ramp"), "--out", str(out2)]) == 0
    assert np.allclose(read_rig(out2).left.K, got.left.K)

    # faults: wrong board size, missing folder, an unpaired image, no board arguments
    few = tmp_path / "few"
    write_views(few, views[:2])  # a failed search costs 0.5 s an image: keep it short
    assert main(["calibrate", "--from", str(few), "--board", "8x5", "--square-mm", "20", "--out", str(out)]) == 2
    assert "was not found in any left image" in capsys.readouterr().err
    assert main(["calibrate", "--from", str(tmp_path / "nope"), "--board", "9x6", "--square-mm", "20",
                 "--out", str(out)]) == 2
    assert "board view folder not found" in capsys.readouterr().err
    (tmp_path / "views" / "left_099.png").write_bytes((tmp_path / "views" / "left_000.png").read_bytes())
    assert main(["calibrate", "--from", str(tmp_path / "views"), "--board", "9x6", "--square-mm", "20",
                 "--out", str(out)]) == 2
    assert "left_099.png has no right_099.png" in capsys.readouterr().err
    assert main(["calibrate", "--from", str(tmp_path / "views"), "--out", str(out)]) == 2
    assert "--board" in capsys.readouterr().err
    (tmp_path / "ramp" / "ramp_255_left.png").unlink()
    assert main(["calibrate", "--rig", str(out2), "--response", str(tmp_path / "ramp"), "--out", str(out)]) == 2
    assert "ramp_255_left.png is missing" in capsys.readouterr().err


def test_live_loop_on_simulated_devices():
    rig = SimRig.default(size=(640, 480), gamma=2.2, baseline_mm=170.0)
    board = Checkerboard(9, 6, 20.0)
    projector, cameras, _ = open_sim_devices(rig, board, seed=6, n_poses=8)
    states = []
    live = LiveCalibrator(projector, cameras, board, LiveOptions(views=6),
                          on_update=lambda imgs, st: states.append((st.still_count, st.accepted)))
    with projector, cameras["left"], cameras["right"]:
        live.collect()
    assert len(live.accepted) == 6
    # views are taken only when still: never two from one held pose, never from a moving board
    accepted_at = [i for i in range(1, len(states)) if states[i][1] > states[i - 1][1]]
    assert all(states[i - 1][0] >= 1 for i in accepted_at)
    for i in range(1, len(live.accepted)):
        assert view_novelty_px([a["left"] for a in live.accepted[:i]], live.accepted[i]["left"]) > 5.0
    cal = live.calibrate()
    e = rig_errors(rig, cal.rig)
    assert e["focal"] < 0.003 and e["pp_px"] < 3.0 and e["baseline_mm"] < 0.3


def test_live_command_saves_rerun_recording(tmp_path):
    from fringescan.cli import main
    from fringescan.session import read_rig
    from rerun.chunk import RrdReader

    rrd = tmp_path / "calib.rrd"
    out = tmp_path / "rig.json"
    rc = main(["calibrate", "--backend", "sim", "--board", "9x6", "--square-mm", "20", "--views", "6",
               "--size", "640", "480", "--seed", "2", "--measure-response", "--ramp-levels", "9",
               "--out", str(out), "--save", str(rrd)])
    assert rc == 0
    rig = read_rig(out)
    assert rig.response_lut is not None and abs(rig.response_lut[128] - (128 / 255) ** 2.2) < 0.01
    paths = {}
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        paths[chunk.entity_path] = paths.get(chunk.entity_path, 0) + chunk.num_rows
    for entity in ("/calibration/left/image", "/calibration/right/image/corners", "/calibration/status",
                   "/calibration/accepted", "/world/right"):
        assert any(p.rstrip("/") == entity for p in paths), f"{entity} missing from {sorted(paths)}"


def _grid_normals(points: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals of an organised (H, W, 3) point grid (NaN where undefined)."""
    n = np.cross(np.gradient(points, axis=1), np.gradient(points, axis=0))
    with np.errstate(invalid="ignore"):
        return n / np.linalg.norm(n, axis=2, keepdims=True)


def _align_rigidly(points: np.ndarray, target: np.ndarray, normals: np.ndarray, iters: int = 20) -> np.ndarray:
    """Point-to-plane ICP of ``points`` onto the surface sampled by ``target`` (with ``normals``).

    The paper scores its scans this way (ICP against a laser scan): a calibration places the
    world frame (the left camera as calibrated) a fraction of a degree off the true one, which moves
    the whole cloud rigidly; the shape is what the calibration must get right.
    """
    import cv2
    from scipy.spatial import cKDTree

    tree = cKDTree(target)
    p = points.copy()
    for _ in range(iters):
        d, i = tree.query(p)
        keep = d < max(np.percentile(d, 95), 0.05)
        a, q, n = p[keep], target[i[keep]], normals[i[keep]]
        x = np.linalg.lstsq(np.concatenate([np.cross(a, n), n], axis=1), ((q - a) * n).sum(1), rcond=None)[0]
        p = p @ cv2.Rodrigues(x[:3])[0].T + x[3:]
    return p


def test_calibrated_rig_reconstructs_like_the_true_rig(tmp_path):
    """Issue 4's third figure: a head scanned with the calibrated rig.json, within 10% of the true one."""
    from fringescan.reconstruction import reconstruct_frame
    from fringescan.session import SessionReader
    from fringescan.sim import simulate
    from fringescan.sim.metrics import MeshDistance
    from fringescan.sim.truth import Truth

    rig = SimRig.default(size=(640, 480))
    session = simulate("head", tmp_path / "scan", frames=1, size=(640, 480), seed=1, rig=rig)
    truth = Truth(session.parent / "truth")
    cal = calibrate_sim(rig, Checkerboard(9, 6, 20.0), seed=1)
    frame = SessionReader(session).read_frame(0)
    grid = truth.points(0, "left")
    target, normals = grid.reshape(-1, 3), _grid_normals(grid).reshape(-1, 3)
    ok = np.all(np.isfinite(target), axis=1) & np.all(np.isfinite(normals), axis=1)
    target, normals = target[ok], normals[ok]
    dist = MeshDistance(*truth.mesh(0))
    rng = np.random.default_rng(0)
    scores = {}
    for name, r in (("true", rig.to_rig()), ("calibrated", cal.rig)):
        pts = reconstruct_frame(r, frame).cloud.points.astype(np.float64)
        assert len(pts) > 20_000
        sub = pts[rng.choice(len(pts), 20_000, replace=False)]
        scores[name] = (float(dist(sub).mean()), float(dist(_align_rigidly(sub, target, normals)).mean()))
    print("mean distance to truth (raw, rigidly aligned), mm:", scores)
    assert scores["calibrated"][1] <= 1.10 * scores["true"][1]
    assert scores["calibrated"][0] < 1.0  # before alignment: the frame offset, well under a millimetre


def test_sim_boards_script_writes_views_ramp_and_truth(tmp_path):
    from fringescan.sim.boards import main

    assert main([str(tmp_path), "--views", "2", "--size", "400", "300", "--ramp", "--seed", "1"]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["left_000.png", "left_001.png", "ramp", "right_000.png", "right_001.png", "sim_rig.json"]
    assert len(list((tmp_path / "ramp").glob("ramp_*_left.png"))) == 17
    assert SimRig.from_json(json.loads((tmp_path / "sim_rig.json").read_text())).left.size == (400, 300)
