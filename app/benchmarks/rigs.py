"""`fringescan bench rigs`: the spatial reconstruction on random rigs, scenes and captures.

Every case draws its own rig (camera size, baseline, toe-in, distance, fringe period, projector pose
and gamma), scene (head, moving head, sphere, plane) and capture (ambient light, read noise, exposure,
defocus, colour, a sequential triplet) from its number, so ``--seed S --count N`` is cases S .. S+N-1,
the same on every machine.  Each case is rendered, reconstructed as a scan (``ScanReconstructor``: the
first frame searches, later ones may match against its pencil) and scored against the truth.  It
prints figures, asserts nothing: the cases a change makes worse are the ones to look at.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

SIZES = ((640, 480), (800, 600), (1024, 768), (1280, 960), (1600, 1200))
SCENES = ("head", "head", "moving-head", "sphere", "plane")


def draw_case(case: int) -> dict:
    """The rig, scene and capture of case ``case`` (keywords of SimRig.default and RenderOptions)."""
    rng = np.random.default_rng([case, 99])
    size = SIZES[rng.integers(len(SIZES))]
    scene = SCENES[rng.integers(len(SCENES))]
    gamma = (1.0, 1.0, 2.2)[rng.integers(3)]
    rig = dict(size=size, baseline_mm=float(rng.uniform(120, 260)), toe_in_deg=float(rng.uniform(0, 15)),
               subject_distance_mm=float(rng.uniform(550, 900)), period_camera_px=float(rng.uniform(5, 25)),
               projector_offset_mm=(float(rng.uniform(-40, 40)), float(rng.uniform(-120, -50)),
                                    float(rng.uniform(-10, 30))),
               projector_roll_deg=float(rng.uniform(-4, 4)), gamma=gamma,
               precompensated=bool(gamma > 1 and rng.random() < 0.5))
    render = dict(ambient=float(rng.uniform(0, 0.3)), read_noise_dn=float(rng.uniform(0.5, 3.0)),
                  exposure=float(rng.uniform(0.35, 0.95)), camera_blur_px=float(rng.uniform(0.2, 0.8)),
                  color=bool(rng.random() < 0.3), seed=int(case))
    if scene == "moving-head" and rng.random() < 0.5:
        render["pattern_interval_frames"] = float(rng.uniform(0.02, 0.12))
    return dict(scene=scene, rig=rig, render=render, measured_response=bool(gamma > 1 and not rig["precompensated"]))


def describe(c: dict) -> str:
    r, o = c["rig"], c["render"]
    g = f"gamma {r['gamma']:.1f}" + (" precompensated" if r["precompensated"] else
                                      " measured" if c["measured_response"] else "")
    seq = f", sequential {o['pattern_interval_frames']:.2f}" if "pattern_interval_frames" in o else ""
    return (f"{c['scene']} {r['size'][0]}x{r['size'][1]}, period {r['period_camera_px']:.1f} px, baseline "
            f"{r['baseline_mm']:.0f} mm, toe-in {r['toe_in_deg']:.1f} deg, {r['subject_distance_mm']:.0f} mm, {g}, "
            f"ambient {o['ambient']:.2f}, noise {o['read_noise_dn']:.1f} DN, exposure {o['exposure']:.2f}, "
            f"blur {o['camera_blur_px']:.2f}" + (", colour" if o["color"] else "") + seq)


def run(args: argparse.Namespace) -> None:
    from fringescan.reconstruction import ScanReconstructor
    from fringescan.session import SessionReader
    from fringescan.sim import simulate
    from fringescan.sim.metrics import completeness, score_against_truth, visible_lit_truth_points
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.truth import Truth

    first, count, frames = int(args.seed), max(1, int(getattr(args, "count", 12))), max(1, int(args.frames))
    print(f"spatial reconstruction on random rigs: cases {first}..{first + count - 1}, {frames} frame(s) each "
          "(mean distance to the truth, share beyond 2 mm, completeness of the visible lit surface, wall time)")
    worst = []
    with tempfile.TemporaryDirectory(prefix="fringescan-rigs-") as tmp:
        for case in range(first, first + count):
            c = draw_case(case)
            out = Path(tmp) / f"case{case}"
            simulate(c["scene"], out, frames=frames, seed=case, rig=SimRig.default(**c["rig"]),
                     options=RenderOptions(**c["render"]), measured_response=c["measured_response"])
            reader, truth = SessionReader(out / "session"), Truth(out / "truth")
            rec = ScanReconstructor()
            parts, over = [], 0.0
            for frame in reader:
                t0 = time.perf_counter()
                res = rec(reader.rig, frame, session_meta=reader.meta)
                ms = 1e3 * (time.perf_counter() - t0)
                score, extras = score_against_truth(res.cloud.points, truth, frame.index)
                comp = completeness(res.cloud.points, visible_lit_truth_points(truth, frame.index))
                over = max(over, score.frac_over_2mm)
                parts.append(f"mean {score.mean:.4f} mm, {100 * score.frac_over_2mm:.3f}% > 2 mm, {100 * comp:.1f}% "
                             f"complete, {ms:.0f} ms" + (f", radius {extras['radius_error_mm']:+.3f} mm"
                                                         if "radius_error_mm" in extras else "")
                             + (f" [{'; '.join(res.warnings)}]" if res.warnings else ""))
            worst.append((over, case))
            print(f"case {case}: {describe(c)}\n  " + "\n  ".join(f"frame {i}: {p}" for i, p in enumerate(parts)),
                  flush=True)
    bad = sorted((w for w in worst if w[0] > 0.001), reverse=True)
    print(f"cases with over 0.1% of points beyond 2 mm: {len(bad)} of {count}"
          + (": " + ", ".join(f"{case} ({100 * o:.2f}%)" for o, case in bad) if bad else ""))
