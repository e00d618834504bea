"""`fringescan simulate SCENE --out DIR`: render a simulated rig scanning a scene into a session + truth."""
from __future__ import annotations

import argparse

SCENES = ("plane", "sphere", "head", "moving-head")


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", choices=SCENES, help="what the rig scans")
    p.add_argument("--out", required=True, metavar="DIR", help="writes DIR/session and DIR/truth")
    p.add_argument("--frames", type=int, default=1, help="frames (capture instants) to render")
    p.add_argument("--size", nargs=2, type=int, default=(1600, 1200), metavar=("W", "H"),
                   help="camera resolution in pixels (default 1600 1200)")
    p.add_argument("--seed", type=int, default=0, help="scene pose and noise seed")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--period", type=float, metavar="PX",
                   help="fringe period in projector pixels (default: 12 camera pixels on the subject)")
    g.add_argument("--period-camera", type=float, metavar="PX",
                   help="fringe period as left-camera pixels on the subject")
    p.add_argument("--gamma", type=float, default=1.0, help="projector response exponent (2.2 = typical LCD)")
    p.add_argument("--precompensate", action="store_true", help="patterns pre-compensated for the gamma")
    p.add_argument("--measured-response", action="store_true",
                   help="rig.json carries the projector's (true) measured response LUT")
    p.add_argument("--ambient", type=float, default=0.05, help="ambient light, fraction of projector white")
    p.add_argument("--read-noise", type=float, default=1.5, metavar="DN",
                   help="read noise sigma, grey levels of an 8-bit scale")
    p.add_argument("--no-noise", action="store_true", help="no shot or read noise")
    p.add_argument("--bit-depth", type=int, choices=(8, 16), default=8)
    p.add_argument("--color", action="store_true", help="RGB images (default grey)")
    p.add_argument("--toe-in", type=float, default=7.0, metavar="DEG",
                   help="each camera turned towards the subject by DEG (0 = parallel)")
    p.add_argument("--baseline", type=float, default=180.0, metavar="MM")
    p.add_argument("--distance", type=float, default=700.0, metavar="MM", help="subject distance")
    p.add_argument("--no-distortion", action="store_true", help="ideal pinhole cameras")
    p.add_argument("--projector-defocus", type=float, default=0.5, metavar="PX",
                   help="projector blur sigma, projector pixels")
    p.add_argument("--camera-blur", type=float, default=0.3, metavar="PX", help="camera blur sigma, pixels")
    p.add_argument("--pixelated", action="store_true", help="projector shows square pixels, not a continuous sine")
    p.add_argument("--msaa", type=int, default=4, choices=(0, 4),
                   help="anti-aliasing coverage samples per pixel (0 = off; llvmpipe offers 4)")
    p.add_argument("--pattern-interval", type=float, default=0.0, metavar="FRAMES",
                   help="time between the pos, neg and white exposures (frames; 1/3 = sequential capture "
                        "at 3x the frame rate): a moving subject moves within a triplet")
    p.add_argument("--no-truth", action="store_true", help="write the session only")


def run(args: argparse.Namespace) -> int:
    import time

    from fringescan.sim import simulate
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig

    w, h = args.size
    if min(w, h) < 16:
        raise ValueError(f"--size must be at least 16x16 pixels, got {w}x{h}")
    rig = SimRig.default(size=(w, h), baseline_mm=args.baseline, toe_in_deg=args.toe_in,
                         subject_distance_mm=args.distance,
                         distortion=None if args.no_distortion else (-0.08, 0.12, 0.0004, -0.0003, 0.0),
                         period_px=args.period, period_camera_px=args.period_camera, gamma=args.gamma,
                         precompensated=args.precompensate, defocus_px=args.projector_defocus,
                         pixelated=args.pixelated)
    options = RenderOptions(seed=args.seed, bit_depth=args.bit_depth, color=args.color, ambient=args.ambient,
                            read_noise_dn=args.read_noise, noise=not args.no_noise,
                            camera_blur_px=args.camera_blur, msaa_samples=args.msaa,
                            pattern_interval_frames=args.pattern_interval)
    t0 = time.perf_counter()
    session = simulate(args.scene, args.out, frames=args.frames, seed=args.seed, rig=rig, options=options,
                       measured_response=args.measured_response, truth=not args.no_truth, progress=True)
    print(f"wrote {session} ({args.frames} frames, {w}x{h}, fringe period {rig.projector.period_px:.2f} "
          f"projector px = {rig.camera_period_px('left'):.1f} camera px) and "
          f"{'no truth' if args.no_truth else session.parent / 'truth'} in {time.perf_counter() - t0:.1f} s")
    return 0
