"""`fringescan scan`: drive the projector and both cameras, reconstruct live, stream to Rerun.

With no hardware configured (``--backend sim``, the default) it scans the simulated rig (a moving
head unless ``--scene`` says otherwise). Rerun options follow ``rr.script_add_args``; with none it
spawns a viewer where there is a display, else saves ``fringescan-DATE.rrd`` here and prints the
path; ``--serve`` serves gRPC on 127.0.0.1 instead (see `fringescan.viewer`).
"""
from __future__ import annotations

import argparse
import sys


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("sim", "genicam", "v4l2"), default=None,
                   help="devices to drive (default: the config's, else sim)")
    p.add_argument("--config", metavar="FILE.toml", default=None, help="scan configuration (TOML)")
    p.add_argument("--frames", type=int, default=0, metavar="N", help="triplets to capture (0: until Ctrl-C)")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="write the session (and the config used, DIR/scan_config.toml) while scanning")
    p.add_argument("--scene", default=None, help="sim: plane, sphere, head, moving-head (default moving-head)")
    p.add_argument("--size", nargs=2, type=int, default=None, metavar=("W", "H"), help="sim: camera size")
    p.add_argument("--spacetime", action="store_true", help="also log the space-time fused cloud")
    from fringescan.viewer import add_viewer_args

    add_viewer_args(p)


def make_fuser(enabled: bool, rig):
    if not enabled:
        return None
    try:
        from fringescan.spacetime import TemporalFuser
    except ImportError as exc:
        raise ValueError(f"--spacetime: the space-time module is not available ({exc})") from None
    return TemporalFuser(rig)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import time

    from fringescan import viewer
    from fringescan.config import ScanConfig, config_to_toml, load_config
    from fringescan.live import ScanError, Scanner, SessionRecorder, ViewerSink, open_devices

    if args.frames < 0:
        raise ValueError(f"--frames must be >= 0, got {args.frames}")
    cfg = load_config(args.config) if args.config else ScanConfig()
    if args.backend:
        cfg = cfg.replace(backend=args.backend)
    if args.backend != "sim" and cfg.backend != "sim" and (args.scene or args.size):
        raise ValueError("--scene and --size apply to the sim backend only")
    sim_changes = {}
    if args.scene:
        sim_changes["scene"] = args.scene
    if args.size:
        sim_changes["size"] = tuple(args.size)
    if sim_changes:
        cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, **sim_changes))
    devices = open_devices(cfg)
    rec = None
    try:
        fuser = make_fuser(args.spacetime, devices.rig)
        record = None
        if args.record:
            meta = {"source": f"fringescan scan --backend {cfg.backend}",
                    "period_px": cfg.projector.period_px if cfg.backend != "sim" else None}
            record = SessionRecorder(args.record, devices.rig, meta=meta, config_toml=config_to_toml(cfg))
        scanner = Scanner(devices, cfg.capture, fuser=fuser, record=record)
        rec = viewer.open_recording(args)
        sink = ViewerSink(rec, devices.rig, scanner.counters)

        def on_result(item, result, fused, timings):
            latency_ms = sink(item, result, fused, timings)
            print(f"frame {item.frame.index}: {len(result.cloud)} points, latency {latency_ms:.0f} ms",
                  file=sys.stderr, flush=True)
            return latency_ms

        scanner.worker.on_result = on_result
        print("preparing the reconstruction (a first run on this machine compiles its kernels: about a minute)",
              file=sys.stderr, flush=True)
        try:
            print(f"reconstruction ready in {scanner.prepare():.1f} s", file=sys.stderr, flush=True)
        except ScanError as exc:
            print(f"fringescan scan: error: {exc}", file=sys.stderr)
            return 2
        print(f"scanning with the {cfg.backend} rig"
              + (f" ({cfg.sim.scene}, {cfg.sim.size[0]}x{cfg.sim.size[1]})" if cfg.backend == "sim" else "")
              + (f", {args.frames} triplets" if args.frames else ", Ctrl-C to stop"), file=sys.stderr, flush=True)
        report = scanner.run(frames=args.frames or None)
        if report.error:
            sink.message(report.error, level="ERROR")
        t0 = time.monotonic()
        viewer.flush_recording(rec, timeout_s=max(0.2, cfg.capture.shutdown_timeout_s - report.shutdown_s))
        report.shutdown_s += time.monotonic() - t0
        devices.close()
        print(report.summary(), file=sys.stderr, flush=True)
        if getattr(args, "serve", False):
            viewer.serve_until_interrupted(rec)
        viewer.close_recording(rec, timeout_s=0.5)
        rec = None
    finally:
        if rec is not None:
            viewer.close_recording(rec, timeout_s=0.5)
        devices.close()
    if report.interrupted:
        print("stopped by Ctrl-C", file=sys.stderr)
    if report.error:
        print(f"fringescan scan: error: {report.error}", file=sys.stderr)
        return 2
    return 0
