"""`fringescan bench calibration`: calibration accuracy and speed on the simulator.

For ``--frames N`` seeds (from ``--seed``) at ``--size W H``: render 15 views of a 9x6 board
(20 mm squares, read noise 1.5 grey levels) with the default rig, detect, calibrate, and print the
errors against the truth (focal %, principal point px, baseline mm, rotation deg) with the time of
each step; then the projector response (gamma 2.2, 17 levels) error and time.

Also runnable as ``python -m fringescan.benchmarks.calibration [--size W H] [--frames N] [--seed S]``.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np


def _errors(true, est) -> dict[str, float]:
    pairs = ((est.left, true.left), (est.right, true.right))
    dR = est.R @ true.R.T
    return {"focal_%": 100 * max(abs(a.K[i, i] / b.K[i, i] - 1) for a, b in pairs for i in (0, 1)),
            "pp_px": max(abs(a.K[i, 2] - b.K[i, 2]) for a, b in pairs for i in (0, 1)),
            "baseline_mm": abs(np.linalg.norm(est.T) - np.linalg.norm(true.T)),
            "rotation_deg": math.degrees(math.acos(min(1.0, (np.trace(dR) - 1) / 2)))}


def run(args: argparse.Namespace) -> None:
    from fringescan.core.calibration import (
        Checkerboard,
        calibrate_stereo,
        detect_board,
        measure_response,
    )
    from fringescan.sim.boards import BoardSimulator, ramp_levels, render_ramp
    from fringescan.sim.rig import SimRig

    size = tuple(args.size)
    rig = SimRig.default(size=size, gamma=2.2)
    board = Checkerboard(9, 6, 20.0)
    t0 = time.perf_counter()
    sim = BoardSimulator(rig, board)
    print(f"rig {size[0]}x{size[1]}, board 9x6 x 20 mm, 15 views, read noise 1.5; "
          f"ray tables {1e3 * (time.perf_counter() - t0):.0f} ms", flush=True)
    worst: dict[str, float] = {}
    for seed in range(args.seed, args.seed + max(1, args.frames)):
        t = time.perf_counter()
        _, views = sim.render_views(15, seed)
        t_render = (time.perf_counter() - t) / 30
        t = time.perf_counter()
        left = [detect_board(v["left"], board) for v in views]
        right = [detect_board(v["right"], board) for v in views]
        t_detect = (time.perf_counter() - t) / 30
        t = time.perf_counter()
        cal = calibrate_stereo(left, right, size)
        t_cal = time.perf_counter() - t
        e = _errors(rig, cal.rig)
        for k, v in e.items():
            worst[k] = max(worst.get(k, 0.0), v)
        print(f"seed {seed}: " + ", ".join(f"{k} {v:.4f}" for k, v in e.items())
              + f"; stereo RMS {cal.report.rms_stereo_px:.3f} px, epipolar RMS {cal.report.epipolar_rms_px:.3f} px"
              + f"; render {1e3 * t_render:.0f} ms/image, detect {1e3 * t_detect:.0f} ms/image, "
                f"calibrate {1e3 * t_cal:.0f} ms", flush=True)
    print("worst: " + ", ".join(f"{k} {v:.4f}" for k, v in worst.items())
          + "  (issue 4: focal 0.3%, pp 2 px, baseline 0.2 mm, rotation 0.05 deg)")
    t = time.perf_counter()
    ramp = render_ramp(rig, ramp_levels(17), seed=args.seed)
    t_ramp = time.perf_counter() - t
    t = time.perf_counter()
    fit = measure_response(ramp)
    t_fit = time.perf_counter() - t
    err = np.abs(fit.lut - (np.arange(256) / 255.0) ** 2.2).max()
    print(f"response: max error {err:.5f} of full scale against gamma 2.2 (issue 4: 0.01); "
          f"render 17 levels {1e3 * t_ramp:.0f} ms, fit {1e3 * t_fit:.0f} ms")


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m fringescan.benchmarks.calibration")
    p.add_argument("--size", nargs=2, type=int, default=(1600, 1200), metavar=("W", "H"))
    p.add_argument("--frames", type=int, default=3, help="seeds to run")
    p.add_argument("--seed", type=int, default=0)
    run(p.parse_args())
