"""`fringescan reconstruct SESSION --out DIR [--mesh] [--temporal K]`: a cloud (and mesh) per frame."""
from __future__ import annotations

import argparse


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", metavar="SESSION", help="session folder (rig.json + frames/)")
    p.add_argument("--out", required=True, metavar="DIR", help="writes DIR/cloud_NNNNNN.ply per frame")
    p.add_argument("--mesh", action="store_true",
                   help="also write mesh_NNNNNN.ply and mesh_NNNNNN.obj/.mtl/.png (texture)")
    p.add_argument("--temporal", type=int, default=1, metavar="K",
                   help="space-time fusion over a window of K frames (K > 1 needs fringescan.spacetime)")
    p.add_argument("--frames", type=str, default=None, metavar="A:B",
                   help="only frame numbers A <= n < B (default: all)")
    p.add_argument("--no-face", action="store_true",
                   help="no face detection: reconstruct the whole well-lit region")


def _frame_range(text: str | None, indices: list[int]) -> list[int]:
    if text is None:
        return indices
    try:
        a, b = text.split(":")
        lo = int(a) if a else min(indices, default=0)
        hi = int(b) if b else max(indices, default=0) + 1
    except ValueError:
        raise ValueError(f"--frames must be A:B (frame numbers), got {text!r}") from None
    return [i for i in indices if lo <= i < hi]


def run(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    import numpy as np
    from fringescan.core.mesh import stereo_mesh
    from fringescan.core.projector import right_only_pixels
    from fringescan.export import write_mesh_ply, write_obj, write_ply
    from fringescan.reconstruction import ReconstructionOptions, ScanReconstructor
    from fringescan.core.records import PointCloud
    from fringescan.session import SessionError, SessionReader
    from tqdm import tqdm

    log = logging.getLogger("fringescan.reconstruct")
    if args.temporal < 1:
        raise ValueError(f"--temporal must be >= 1, got {args.temporal}")
    reader = SessionReader(args.session)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fuser = None
    if args.temporal > 1:
        try:
            from fringescan.spacetime import TemporalFuser
        except ImportError as exc:
            raise ValueError(f"--temporal {args.temporal} needs the space-time module fringescan.spacetime, "
                             f"which is not installed here ({exc})") from None
        fuser = TemporalFuser(reader.rig, window=args.temporal)
    options = ReconstructionOptions(use_face=not args.no_face)
    scan = ScanReconstructor(options)  # later frames start from the projector pencil of the one before
    indices = _frame_range(args.frames, list(reader.indices))
    failed, unreadable = [], []
    bar = tqdm(indices, desc="reconstruct", unit="frame")
    for index in bar:
        try:
            frame = reader.read_frame(index)
        except SessionError as exc:  # one bad file costs its frame, not the session
            log.warning("frame %06d not reconstructed: %s", index, exc)
            unreadable.append(index)
            write_ply(out / f"cloud_{index:06d}.ply", PointCloud.empty())
            continue
        result = scan(reader.rig, frame, session_meta=reader.meta)
        for w in result.warnings:
            log.warning(w)
        cloud = fuser.push(result) if fuser is not None else result.cloud
        if len(result.cloud) == 0:
            failed.append(index)
        write_ply(out / f"cloud_{index:06d}.ply", cloud)
        t = result.timings_ms
        stages = " ".join(f"{k}={v:.0f}" for k, v in t.items() if k != "total")
        axis = ""
        if result.axis is not None:
            d = result.axis.direction
            axis = f"; projector axis ({d[0]:+.4f}, {d[1]:+.4f}, {d[2]:+.4f}) from {result.axis.n_planes} planes"
        tqdm.write(f"frame {index:06d}: {len(result.sparse)} sparse, {len(result.cloud)} dense"
                   f"{f', {len(cloud)} fused' if fuser is not None else ''} points "
                   f"({result.single_view_points} dense seen by one camera only); "
                   f"{t.get('total', 0):.0f} ms ({stages}){axis}")
        # with --temporal the mesh is the fused model (its finer grid), else the spatial one
        maps = fuser.last.maps if fuser is not None and fuser.last.fused else result.maps
        if args.mesh and "left" in maps:
            m, r = maps["left"], maps.get("right")
            only = None
            if r is not None and maps is result.maps and "right" in result.disparity:
                # what the right camera alone saw (in the cloud as source 1) is meshed from its map
                only = np.zeros(r.valid.shape, bool)
                only.flat[right_only_pixels(r.valid, result.disparity["right"], m.valid)] = True
            mesh, texture = stereo_mesh(m.xyz, m.valid, m.texture, r.xyz if only is not None else None, only,
                                        r.texture if only is not None else None)
            write_mesh_ply(out / f"mesh_{index:06d}.ply", mesh)
            write_obj(out / f"mesh_{index:06d}.obj", mesh, texture)
    if failed:
        log.warning("frames with no reconstruction (empty clouds written): %s",
                    ", ".join(f"{i:06d}" for i in failed))
    print(f"wrote {len(indices)} clouds to {out}" + (f" ({len(failed)} empty)" if failed else ""))
    if unreadable:
        log.error("unreadable frames (empty clouds written, see the warnings above): %s",
                  ", ".join(f"{i:06d}" for i in unreadable))
        return 1
    return 0
