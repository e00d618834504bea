"""`fringescan bench render`: time the simulator rendering one frame (six images) at --size.

Prints, per anti-aliasing setting, wall-clock and process CPU milliseconds per frame (the CPU
figure sums llvmpipe's threads, so it says what the frame costs on a loaded machine), split into
the GL part (shadow map, both cameras' rasterisation of the three patterns, read back) and the
camera part (exposure, blur, noise, quantisation), plus the one-off set-up and truth costs.
"""
from __future__ import annotations

import os
import time


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def run(args) -> None:
    import numpy as np
    from fringescan.sim.render import Renderer, RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.scenes import make_scene

    w, h = args.size
    frames = max(1, int(args.frames))
    rig = SimRig.default(size=(w, h))
    load = os.getloadavg()[0]
    print(f"render: {w}x{h}, {frames} frames per setting, {os.cpu_count()} cores, load average {load:.1f}")
    for scene_name in ("head", "moving-head"):
        scene = make_scene(scene_name, rig, seed=args.seed)
        for msaa in (4, 0):  # llvmpipe's multisampling offers 4 samples (2 runs as 4)
            t0, _ = _clock()
            r = Renderer(rig, scene, RenderOptions(seed=args.seed, msaa_samples=msaa))
            r.render_frame(0)  # warm-up: shader compile, uploads, profiles
            t1, _ = _clock()
            gl_w = gl_c = cam_w = cam_c = 0.0
            for i in range(1, frames + 1):
                a = _clock()
                lin = r._render(float(i), r._profiles[("frame",)], 3, 1)
                b = _clock()
                for ci, name in enumerate(("left", "right")):
                    for k in range(3):
                        r._to_camera(lin[name][k], np.random.default_rng([args.seed, i, ci, k]))
                c = _clock()
                gl_w += b[0] - a[0]
                gl_c += b[1] - a[1]
                cam_w += c[0] - b[0]
                cam_c += c[1] - b[1]
            n = frames
            # the whole frame as a session writer gets it (camera part on two threads, mesh update)
            a = _clock()
            for i in range(1, frames + 1):
                r.render_frame(i + 100)
            b = _clock()
            print(f"  {scene_name:12s} msaa {msaa}: render_frame {1e3 * (b[0] - a[0]) / n:7.1f} ms wall "
                  f"({1e3 * (b[1] - a[1]) / n:7.1f} ms CPU); split: GL {1e3 * gl_w / n:6.1f} ms "
                  f"({1e3 * gl_c / n:6.1f} CPU) + camera {1e3 * cam_w / n:6.1f} ms ({1e3 * cam_c / n:6.1f} CPU, "
                  f"one thread); set-up {1e3 * (t1 - t0):.0f} ms", flush=True)
        a = _clock()
        r.truth_maps(1.0)
        b = _clock()
        print(f"  {scene_name:12s} truth maps (depth + phase, both cameras): {1e3 * (b[0] - a[0]):.0f} ms wall "
              f"({1e3 * (b[1] - a[1]):.0f} ms CPU)", flush=True)
