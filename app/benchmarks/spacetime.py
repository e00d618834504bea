"""`fringescan bench spacetime`: time per frame of the space-time fusion and its accuracy, beside pycpd.

Scene: the synthetic moving face of ``fringescan.sim.synthetic_face`` (exact truth and true correspondences),
ray-cast on a ``--size`` stereo pair with the focal length chosen so that one frame holds about 150k
dense points (both cameras together), read noise 0.15 mm along the rays.  Printed per frame: time per
stage, registration RMS against the true correspondences, RMS distance to the true surface for the
spatial input and the fused output.  Then the registration alone on one subsample, ours against pycpd
(dense M x N matrix; only a few thousand points are feasible): time and error.  Last, the simulator's
moving head and static head through the real spatial pipeline (as many points as it reconstructs at
``--size``: about 420k at 1600x1200), scored against the simulator's truth.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

TARGET_POINTS = 150_000
FACE_AREA_MM2 = 21_700.0      # projected area of the synthetic face at 700 mm (measured)


def _rms(a) -> float:
    a = np.asarray(a, np.float64)
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


def run(args: argparse.Namespace) -> None:
    _synthetic(args)
    for scene in ("moving-head", "head"):
        _simulated(args, scene)


def _simulated(args: argparse.Namespace, scene: str) -> None:
    """A simulated scene through the real spatial pipeline, scored against its truth (the static "head"
    gives the noise figure: same surface every frame, fresh camera noise)."""
    import tempfile

    from scipy.spatial import cKDTree

    try:
        from fringescan.reconstruction import reconstruct_frame
        from fringescan.session import SessionReader
        from fringescan.sim import simulate
        from fringescan.sim.metrics import (
            completeness,
            score_against_truth,
            visible_lit_truth_points,
            window_completeness_bound,
            window_hidden_share,
            window_seen_truth_points,
        )
        from fringescan.sim.truth import Truth
    except ImportError as exc:
        print(f"simulator or reconstruction not available ({exc}): simulated part skipped")
        return
    from fringescan.spacetime import TemporalFuser

    frames = max(int(args.frames), 2) + 1
    w, h = (int(v) for v in args.size)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        session = simulate(scene, tmp, frames=frames, size=(w, h), seed=args.seed)
        print(f"\nsimulated {scene}, {frames} frames {w}x{h}, seed {args.seed}: "
              f"{time.perf_counter() - t0:.0f} s (not counted)")
        reader = SessionReader(session)
        truth = Truth(f"{tmp}/truth")
        fuser = TemporalFuser(reader.rig, window=3)
        prev_pts = None
        spatial_clouds: dict[int, np.ndarray] = {}
        for frame in reader:
            res = reconstruct_frame(reader.rig, frame)
            t0 = time.perf_counter()
            out = fuser.push(res)
            ms = 1000 * (time.perf_counter() - t0)
            rep = fuser.last
            i = frame.index
            s_sp, _ = score_against_truth(res.cloud.points, truth, i)
            s_fu, _ = score_against_truth(out.points, truth, i)
            surf = visible_lit_truth_points(truth, i)
            # the measure: surface seen by at least one camera in the window (and lit)
            seen = window_seen_truth_points(truth, i, fuser.window)
            line = (f"frame {i}: {len(res.cloud)} spatial pts, {len(out)} fused ({rep.carried} carried from earlier "
                    f"frames), K used {rep.frames_used}, {ms:.0f} ms | mean/RMS to truth mesh: spatial "
                    f"{s_sp.mean:.4f}/{s_sp.rms:.4f} mm, fused {s_fu.mean:.4f}/{s_fu.rms:.4f} mm (RMS "
                    f"{s_fu.rms / s_sp.rms:.2f}x); beyond 2 mm: spatial {100 * s_sp.frac_over_2mm:.3f}% (max "
                    f"{s_sp.max:.2f} mm), fused {100 * s_fu.frac_over_2mm:.3f}% (max {s_fu.max:.2f} mm) | completeness (1 mm) "
                    f"of the surface both cameras see now {100 * completeness(res.cloud.points, surf):.1f}% -> "
                    f"{100 * completeness(out.points, surf):.1f}%, of the surface seen by a camera in the window "
                    f"{100 * completeness(res.cloud.points, seen):.1f}% -> {100 * completeness(out.points, seen):.1f}%")
            # what the window can give at best: the share of its surface hidden from both cameras now,
            # and the completeness of the window's spatial clouds moved by the true motion
            spatial_clouds = {j: c for j, c in spatial_clouds.items() if j > i - fuser.window}
            spatial_clouds[i] = res.cloud.points
            if i > 0:
                bound = window_completeness_bound(truth, spatial_clouds, i, fuser.window, seen=seen)
                line += (f" (hidden from both cameras now: {100 * window_hidden_share(truth, i, fuser.window):.1f}% of it; "
                         f"the window's spatial clouds moved by the true motion reach {100 * bound:.1f}%)")
            if rep.registration is not None and prev_pts is not None:
                v0, _ = truth.mesh(i - 1)
                v1, _ = truth.mesh(i)
                d, _ = cKDTree(prev_pts[::5]).query(v0, distance_upper_bound=2.0)
                sel = np.isfinite(d)      # truth vertices the previous frame observed
                err = _rms(np.linalg.norm(rep.registration.field(v0[sel]) - v1[sel], axis=1))
                line += (f" | registration RMS {err:.3f} mm vs true correspondences "
                         f"(motion RMS {_rms(np.linalg.norm(v1[sel] - v0[sel], axis=1)):.2f} mm)")
            prev_pts = np.concatenate([m.xyz[m.valid] for m in res.maps.values()]) if res.maps else None
            print(line + ("; " + "; ".join(rep.warnings) if rep.warnings else ""), flush=True)


def _synthetic(args: argparse.Namespace) -> None:
    from types import SimpleNamespace

    from fringescan.core.cpd import CPDOptions, register
    from fringescan.core.records import PointCloud
    from fringescan.core.rig import CameraModel, Rig
    from fringescan.sim.synthetic_face import (SyntheticCamera, SyntheticFace, subsample_with_normals,
                                               surface_distance, synthetic_frame)
    from fringescan.spacetime import TemporalFuser

    w, h = (int(v) for v in args.size)
    frames = max(int(args.frames), 2)
    focal = 700.0 * np.sqrt(TARGET_POINTS / 2 / FACE_AREA_MM2)
    cams = SyntheticCamera.pair(size=(w, h), focal_px=focal, toe_deg=14.7)
    K = cams["left"].K
    rig = Rig(CameraModel(K, np.zeros(5), (w, h)), CameraModel(K, np.zeros(5), (w, h)), np.eye(3),
              -cams["right"].centre)
    face = SyntheticFace()
    print(f"scene: synthetic moving face (yaw {face.yaw_deg_per_frame} deg/frame, expression "
          f"{face.expression_mm} mm), cameras {w}x{h}, f = {focal:.0f} px, noise 0.15 mm, seed {args.seed}")

    t0 = time.perf_counter()
    synth = [synthetic_frame(face, cams, i, noise_mm=0.15, seed=args.seed) for i in range(frames + 1)]
    print(f"rendered {frames + 1} frames in {time.perf_counter() - t0:.1f} s (not counted)")

    fuser = TemporalFuser(rig, window=3)
    # warm-up on frame 0 compiles the numba kernels (cached on disk afterwards)
    t0 = time.perf_counter()
    for fr in synth[:1]:
        pts = np.concatenate([m.xyz[m.valid] for m in fr.maps.values()])
        fuser.push(SimpleNamespace(index=fr.index, cloud=PointCloud(pts, np.zeros(pts.shape, np.uint8)),
                                   maps=fr.maps))
    print(f"frame 0 (first, K=1, includes kernel compilation on a fresh checkout): "
          f"{1000 * (time.perf_counter() - t0):.0f} ms")
    totals = []
    for fr in synth[1:]:
        pts = np.concatenate([m.xyz[m.valid] for m in fr.maps.values()])
        res = SimpleNamespace(index=fr.index, cloud=PointCloud(pts, np.zeros(pts.shape, np.uint8)),
                              maps=fr.maps)
        t0 = time.perf_counter()
        out = fuser.push(res)
        total_ms = 1000 * (time.perf_counter() - t0)
        totals.append(total_ms)
        rep = fuser.last
        prev = synth[fr.index - 1]
        ab = np.concatenate([prev.truth_ab[c][prev.maps[c].valid] for c in prev.maps])
        p0, p1 = face.surface(ab[:, 0], ab[:, 1], prev.t), face.surface(ab[:, 0], ab[:, 1], fr.t)
        reg_rms = _rms(np.linalg.norm(rep.registration.field(p0) - p1, axis=1)) if rep.registration else np.nan
        motion = _rms(np.linalg.norm(p1 - p0, axis=1))
        sp = _rms(surface_distance(face, pts, fr.t))
        d_fu = surface_distance(face, out.points, fr.t)
        fu = _rms(d_fu)
        stages = " ".join(f"{k}={v:.0f}" for k, v in rep.timings_ms.items() if k != "total")
        print(f"frame {fr.index}: {len(pts)} pts in, {len(out)} out ({rep.carried} carried), K used {rep.frames_used}: "
              f"{total_ms:.0f} ms [{stages}] | registration RMS {reg_rms:.3f} mm (true motion RMS "
              f"{motion:.2f} mm) | RMS to surface: spatial {sp:.3f} mm, fused {fu:.3f} mm "
              f"({fu / sp:.2f}x), fused beyond 2 mm {100 * np.mean(d_fu > 2.0):.3f}% {'; '.join(rep.warnings)}", flush=True)
    print(f"time per frame (K=3, {len(synth[-1].maps['left'].valid.nonzero()[0]) * 2 // 1000}k points): "
          f"median {np.median(totals):.0f} ms, max {np.max(totals):.0f} ms")

    # --- registration alone, same subsample: ours vs pycpd ------------------------------------------

    count = 1500
    a, b = synth[0], synth[1]
    src, _, ab = subsample_with_normals(a, count, args.seed)
    dst, nrm, _ = subsample_with_normals(b, count, args.seed + 1)
    true_disp = face.surface(ab[:, 0], ab[:, 1], b.t) - face.surface(ab[:, 0], ab[:, 1], a.t)
    want = src + true_disp
    print(f"registration of one {len(src)}-point subsample onto a {len(dst)}-point one "
          f"(true motion RMS {_rms(np.linalg.norm(true_disp, axis=1)):.2f} mm), error at the source points:")
    opts = CPDOptions()
    for name, kw in (("ours, point-to-plane (used)", dict(target_normals=nrm)), ("ours, isotropic CPD", {})):
        t0 = time.perf_counter()
        r = register(src, dst, opts, **kw)
        dt = time.perf_counter() - t0
        err = _rms(np.linalg.norm(r.moved - want, axis=1))
        print(f"  {name:30s} {dt:7.2f} s  RMS {err:.3f} mm  ({r.iterations} iterations)")
    try:
        from pycpd import DeformableRegistration
    except ImportError:
        print("  pycpd not installed (pip install pycpd): skipped")
        return
    t0 = time.perf_counter()
    reg = DeformableRegistration(X=dst, Y=src, alpha=opts.lam, beta=opts.beta_mm, max_iterations=100)
    moved, _ = reg.register()
    dt = time.perf_counter() - t0
    print(f"  {'pycpd deformable (dense)':30s} {dt:7.2f} s  RMS {_rms(np.linalg.norm(moved - want, axis=1)):.3f} mm "
          f"({reg.iteration} iterations)")
    print("  probreg: not installed (no wheel; builds from source in about 4 min): not compared")
