"""`fringescan bench live`: end-to-end latency of the live pipeline on the simulated rig.

Latency is host time from the moment the white images of a triplet are grabbed to the moment its
cloud has been logged to Rerun (a real .rrd sink in a temporary folder). Two runs:

- ``paced``: simulated time (the capture waits for the worker, queue of 1, every frame finished):
  latency = reconstruction + logging + at most one frame's wait in the queue. The first frame
  (warm-up: caches, JIT) is reported apart.
- ``live``: the simulated devices on the host clock with the drop-oldest queue, as a real rig runs:
  latency includes waiting in the queue; drops show how far the reconstruction is behind capture.
  Run twice: reconstruction in a child process (the default) and on a thread, to compare.
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np


def _run_once(size, frames: int, seed: int, scene: str, realtime: bool, rrd: Path, worker: str):
    from fringescan import viewer
    from fringescan.config import CaptureConfig, ScanConfig, SimConfig
    from fringescan.live import Scanner, ViewerSink, open_devices

    cfg = ScanConfig(sim=SimConfig(scene=scene, size=tuple(size), seed=seed, realtime=realtime))
    t0 = time.perf_counter()
    devices = open_devices(cfg)
    open_s = time.perf_counter() - t0
    rec = viewer.open_recording(argparse.Namespace(save=str(rrd), headless=True, connect=False, serve=False,
                                                   url=None, stdout=False))
    capture = CaptureConfig(worker=worker)
    if not realtime:  # every frame reconstructed: no deadline on the drain at the end
        capture = dataclasses.replace(capture, queue_size=1, shutdown_timeout_s=600.0)
    scanner = Scanner(devices, capture)
    sink = ViewerSink(rec, devices.rig, scanner.counters)
    per_frame = []

    def on_result(item, result, fused, timings):
        latency_ms = sink(item, result, fused, timings)
        per_frame.append((item.frame.index, latency_ms, timings["reconstruction"], len(result.cloud),
                          timings["capture"]))
        return latency_ms

    scanner.worker.on_result = on_result
    try:
        t0 = time.perf_counter()
        report = scanner.run(frames=frames)
        wall_s = time.perf_counter() - t0
    finally:
        viewer.close_recording(rec)
        devices.close()
    return report, per_frame, wall_s, open_s


def _pct(values, q):
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(args: argparse.Namespace) -> None:
    size = tuple(args.size)
    frames = max(int(args.frames), 2)
    scene = getattr(args, "scene", None) or "moving-head"
    print(f"sim rig {size[0]}x{size[1]}, scene {scene}, {frames} triplets per run, seed {args.seed}")
    with tempfile.TemporaryDirectory() as tmp:
        for mode, realtime, worker in (("paced", False, "process"), ("live", True, "process"),
                                       ("live", True, "thread")):
            report, per_frame, wall_s, open_s = _run_once(size, frames, args.seed, scene, realtime,
                                                          Path(tmp) / f"{mode}.rrd", worker)
            mode = f"{mode}, {worker}"
            c = report.counters
            lat = [p[1] for p in per_frame]
            rec = [p[2] for p in per_frame]
            steady = lat[1:] if not realtime else lat
            print(f"[{mode}] setup {open_s:.1f} s; {report.triplets_attempted} triplets in {wall_s:.1f} s "
                  f"({report.triplets_attempted / wall_s:.2f} triplets/s host time); "
                  f"{c.triplets_accepted} accepted, {c.discarded_torn + c.discarded_incomplete} discarded, "
                  f"{c.queue_dropped} dropped from the queue, {len(per_frame)} clouds logged")
            if per_frame:
                print(f"[{mode}] latency white grabbed -> cloud logged: p50 {_pct(steady, 50):.0f} ms, "
                      f"p95 {_pct(steady, 95):.0f} ms"
                      + (f" (first frame, warm-up: {lat[0]:.0f} ms)" if not realtime else "")
                      + f"; reconstruction p50 {_pct(rec[1:] or rec, 50):.0f} ms; "
                      f"capture (3 patterns, render included) p50 {_pct([p[4] for p in per_frame], 50):.0f} ms; "
                      f"cloud p50 {_pct([p[3] for p in per_frame], 50):.0f} points; shutdown {report.shutdown_s:.2f} s")
            if report.error:
                print(f"[{mode}] error: {report.error}")
