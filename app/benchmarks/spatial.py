"""`fringescan bench spatial`: speed, memory and accuracy of the spatial reconstruction on simulated
sessions, next to OpenCV's StereoSGBM on the same rectified images with the same scoring."""
from __future__ import annotations

import argparse
import os
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

# (name, scene, simulate keywords): the cases
CASES = (
    ("plane", "plane", {}),
    ("sphere", "sphere", {}),
    ("head", "head", {}),
    ("hard-head", "head", {"gamma": 2.2, "measured_response": True, "ambient": 0.35, "read_noise_dn": 3.0,
                           "period_camera_px": 14.0}),
)


def _simulate(scene: str, out: Path, size, frames: int, seed: int, kw: dict) -> Path:
    from fringescan.sim import simulate
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig

    rig_kw = {k: kw[k] for k in ("gamma", "period_camera_px") if k in kw}
    opt_kw = {k: kw[k] for k in ("ambient", "read_noise_dn") if k in kw}
    rig = SimRig.default(size=tuple(size), **rig_kw)
    options = RenderOptions(seed=seed, **opt_kw)
    return simulate(scene, out, frames=frames, seed=seed, rig=rig, options=options,
                    measured_response=kw.get("measured_response", False), progress=False)


def sgbm_points(result, frame, rig, num_disp_px: int | None = None) -> tuple[np.ndarray, float]:
    """StereoSGBM on the same rectified positive-fringe images, restricted to the region our pipeline
    reconstructed (its left map's valid pixels); returns (points (N, 3) mm, milliseconds)."""
    import cv2
    from fringescan.core.fringes import gray
    from fringescan.core.rectify import rectify_image

    rect = result.rectification
    L = rectify_image(rect, "left", frame.left.pos)
    R = rectify_image(rect, "right", frame.right.pos)
    L8 = np.clip(gray(L) / max(1.0, float(gray(L).max())) * 255, 0, 255).astype(np.uint8)
    R8 = np.clip(gray(R) / max(1.0, float(gray(R).max())) * 255, 0, 255).astype(np.uint8)
    disp = result.disparity["left"]
    ok = np.isfinite(disp)
    # search range from our own disparities (SGBM gets the same prior knowledge of depth)
    dmin = int(np.floor(np.nanpercentile(disp[ok], 0.5))) - 16
    dmax = int(np.ceil(np.nanpercentile(disp[ok], 99.5))) + 16
    nd = int(np.ceil((dmax - dmin) / 16.0) * 16) if num_disp_px is None else num_disp_px
    bs = 5
    t0 = time.perf_counter()
    sg = cv2.StereoSGBM_create(minDisparity=dmin, numDisparities=nd, blockSize=bs, P1=8 * bs * bs,
                               P2=32 * bs * bs, uniquenessRatio=5, speckleWindowSize=100, speckleRange=2,
                               mode=cv2.STEREO_SGBM_MODE_SGBM)
    d = sg.compute(L8, R8).astype(np.float32) / 16.0
    ms = 1e3 * (time.perf_counter() - t0)
    valid = (d > dmin) & ok
    ys, xs = np.nonzero(valid)
    pts = rect.triangulate(xs.astype(float), xs - d[valid].astype(float), ys.astype(float))
    return pts[np.all(np.isfinite(pts), axis=1)], ms


def _modulation_classes(points: np.ndarray, surf: np.ndarray, truth, frame) -> str:
    """Share of the visible, lit surface in classes of measured fringe modulation and how much of each
    class has a point within 1 mm: a surface lit at grazing incidence or dark (hair) shows fringes
    below the read noise, which no decoder can recover."""
    from scipy.spatial import cKDTree

    from fringescan.sim.metrics import modulation_at

    if len(surf) == 0:
        return "no surface"
    with np.errstate(invalid="ignore"):
        mod = np.fmin(modulation_at(surf, frame, truth.sim_rig, "left"), modulation_at(surf, frame, truth.sim_rig, "right"))
    if len(points):
        d, _ = cKDTree(np.asarray(points, np.float64)).query(surf, distance_upper_bound=1.0)
        covered = np.isfinite(d)
    else:
        covered = np.zeros(len(surf), bool)
    parts = []
    for lo, hi in ((-np.inf, 1.0), (1.0, 2.5), (2.5, 4.0), (4.0, 10.0), (10.0, np.inf)):
        sel = (mod >= lo) & (mod < hi)
        name = f"<{hi:g}" if lo == -np.inf else (f">={lo:g}" if hi == np.inf else f"{lo:g}-{hi:g}")
        parts.append(f"{name} DN {100 * sel.mean():.1f}% (covered {100 * covered[sel].mean() if sel.any() else 0:.0f}%)")
    return ", ".join(parts)


def run(args: argparse.Namespace) -> None:
    import resource

    from fringescan.reconstruction import reconstruct_frame
    from fringescan.session import SessionReader
    from fringescan.sim.metrics import (
        completeness,
        score_against_truth,
        usable_truth_points,
        visible_lit_truth_points,
    )
    from fringescan.sim.truth import Truth

    size = tuple(args.size)
    frames = max(1, int(args.frames))
    wanted = getattr(args, "cases", None) or []
    unknown = sorted(set(wanted) - {c[0] for c in CASES})
    if unknown:
        raise SystemExit(f"bench spatial: unknown case(s) {', '.join(unknown)}; "
                         f"choose from {', '.join(c[0] for c in CASES)}")
    cases = [c for c in CASES if not wanted or c[0] in wanted]
    from fringescan.reconstruction import ReconstructionOptions

    print(f"spatial reconstruction, {size[0]}x{size[1]}, {frames} frame(s) per case, seed {args.seed}, "
          f"{ReconstructionOptions().threads} threads (left and right views side by side); "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (wall times are inflated by it)")
    with tempfile.TemporaryDirectory(prefix="fringescan-bench-") as tmp:
        for name, scene, kw in cases:
            out = Path(tmp) / name
            t0 = time.perf_counter()
            session = _simulate(scene, out, size, frames, args.seed, kw)
            sim_s = time.perf_counter() - t0
            reader = SessionReader(session)
            truth = Truth(out / "truth")
            # warm-up (JIT); its projector pencil is what a scan's later frames start from
            first = reconstruct_frame(reader.rig, reader.read_frame(reader.indices[0]), session_meta=reader.meta)
            pencil = first.projector
            reconstruct_frame(reader.rig, reader.read_frame(reader.indices[0]), session_meta=reader.meta,
                              projector=pencil)
            stage_ms: dict[str, list[float]] = {}
            tracked_ms: dict[str, list[float]] = {}
            for index in reader.indices:
                frame = reader.read_frame(index)
                res = reconstruct_frame(reader.rig, frame, session_meta=reader.meta)  # timed run
                cpu0 = time.process_time()
                res = reconstruct_frame(reader.rig, frame, session_meta=reader.meta)
                cpu_ms = 1e3 * (time.process_time() - cpu0)
                tracemalloc.start()
                reconstruct_frame(reader.rig, frame, session_meta=reader.meta)  # memory run (tracing slows it)
                _, peak = tracemalloc.get_traced_memory()
                tracemalloc.stop()
                for k, v in res.timings_ms.items():
                    stage_ms.setdefault(k, []).append(v)
                score, extras = score_against_truth(res.cloud.points, truth, index)
                sparse_score, _ = score_against_truth(res.sparse, truth, index)
                surf = visible_lit_truth_points(truth, index)
                comp = completeness(res.cloud.points, surf)
                usable = usable_truth_points(truth, index, frame)
                comp_u = completeness(res.cloud.points, usable)
                axis_err = (res.axis.angle_to(truth.projector.axis_direction) if res.axis is not None else float("nan"))
                sg_pts, sg_ms = sgbm_points(res, frame, reader.rig)
                sg_score, sg_extras = score_against_truth(sg_pts, truth, index)
                sg_comp = completeness(sg_pts, surf)
                print(f"[{name}] frame {index}: sparse {len(res.sparse)}, dense {len(res.cloud)} "
                      f"(dense/sparse {res.dense_to_sparse_ratio:.1f}; {res.single_view_points} from one camera and "
                      f"the projector); simulated in {sim_s:.1f} s")
                print(f"  ours  : {score.line()}  signed {score.signed_mean:+.4f}  completeness "
                      f"{100 * comp:.2f}%  {res.timings_ms['total']:.0f} ms wall, {cpu_ms:.0f} ms CPU  "
                      f"peak numpy mem {peak / 2**20:.0f} MiB")
                print(f"  sparse: {sparse_score.line()}")
                print(f"  completeness on the surface with modulation >= 4 DN in both views "
                      f"({100 * len(usable) / max(1, len(surf)):.1f}% of it): {100 * comp_u:.2f}%")
                print("  visible-lit surface by fringe modulation (the lower of the two views): "
                      + _modulation_classes(res.cloud.points, surf, truth, frame))
                if extras:
                    print("  sphere: " + ", ".join(f"{k} {v:+.4f}" for k, v in extras.items()))
                print(f"  axis  : {axis_err:.5f} rad from truth" + (f" ({res.axis.n_planes} fringe planes)"
                                                                    if res.axis is not None else ""))
                print(f"  SGBM  : {sg_score.line()}  completeness {100 * sg_comp:.2f}%  {sg_ms:.0f} ms"
                      + (f"  radius err {sg_extras.get('radius_error_mm', float('nan')):+.4f}" if sg_extras else ""))
                if res.warnings:
                    print("  warnings: " + "; ".join(res.warnings))
                if pencil is not None and not pencil.separation >= ReconstructionOptions().min_slip_separation:
                    print(f"  tracked: not used: a pair slipped by one fringe period lands {pencil.separation:.3f} "
                          "half-periods off the pencil's planes (the projector is near the line through the "
                          "cameras), too close to check pairs; later frames search too")
                elif pencil is not None:
                    # a later frame of a scan: the change-overs matched against the pencil already known
                    cpu0 = time.process_time()
                    tr = reconstruct_frame(reader.rig, frame, session_meta=reader.meta, projector=pencil)
                    tr_cpu = 1e3 * (time.process_time() - cpu0)
                    for k, v in tr.timings_ms.items():
                        tracked_ms.setdefault(k, []).append(v)
                    tr_score, tr_extras = score_against_truth(tr.cloud.points, truth, index)
                    print(f"  tracked (pencil from the frame before): {tr_score.line()}  completeness "
                          f"{100 * completeness(tr.cloud.points, surf):.2f}%  {tr.timings_ms['total']:.0f} ms wall, "
                          f"{tr_cpu:.0f} ms CPU" + (f"  radius err {tr_extras['radius_error_mm']:+.4f}"
                                                   if "radius_error_mm" in tr_extras else "")
                          + (f"  warnings: {'; '.join(tr.warnings)}" if tr.warnings else ""))
            for label, ms in (("median ms per stage", stage_ms), ("tracked, median ms per stage", tracked_ms)):
                if ms:
                    med = {k: float(np.median(v)) for k, v in ms.items()}
                    print(f"  [{name}] {label}: " + " ".join(f"{k}={v:.1f}" for k, v in med.items()))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of this process {rss:.0f} MiB")
