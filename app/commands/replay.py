"""`fringescan replay SESSION`: stream a recorded session through the live pipeline and viewer."""
from __future__ import annotations

import argparse
import sys


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", metavar="SESSION", help="session folder (rig.json, frames/)")
    p.add_argument("--frames", type=int, default=0, metavar="N", help="replay the first N frames (0: all)")
    p.add_argument("--spacetime", action="store_true", help="also log the space-time fused cloud")
    from fringescan.viewer import add_viewer_args

    add_viewer_args(p)


def run(args: argparse.Namespace) -> int:
    from fringescan import viewer
    from fringescan.commands.scan import make_fuser
    from fringescan.live import Counters, ViewerSink, replay_session
    from fringescan.session import SessionReader

    if args.frames < 0:
        raise ValueError(f"--frames must be >= 0, got {args.frames}")
    rig = SessionReader(args.session).rig  # validates the session before the viewer opens
    fuser = make_fuser(args.spacetime, rig)
    rec = viewer.open_recording(args)
    try:
        counters = Counters()
        sink = ViewerSink(rec, rig, counters)

        def on_result(item, result, fused, timings):
            counters.reconstructed += 1
            return sink(item, result, fused, timings)

        report = replay_session(args.session, on_result=on_result, fuser=fuser, rig=rig,
                                frames=args.frames or None)
        viewer.flush_recording(rec, timeout_s=5.0)
        print(report.summary(), file=sys.stderr, flush=True)
        if getattr(args, "serve", False):
            viewer.serve_until_interrupted(rec)
    finally:
        viewer.close_recording(rec, timeout_s=2.0)
    return 130 if report.interrupted else 0
