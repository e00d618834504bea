"""The `fringescan` command: one subcommand per module in fringescan.commands."""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# Before numpy loads: threaded BLAS on small matrices oversubscribes 2-core machines (measured 4-10x
# slower registration); the hot loops are numba/OpenCV. Set the variable to override.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def keep_freed_memory() -> bool:
    """Let glibc keep freed memory for the next frame instead of handing it back to the kernel.

    Every frame allocates and frees the same tens of MB (full-grid maps); by default glibc returns
    them (large blocks are mmap'd, and each thread's arena has its own 64 MB heaps) and the next frame
    faults every page back in: in a VM that cost 20-60 ms CPU per 38 MB map, up to 100 ms of a head
    frame.  One arena, blocks up to 32 MB from the heap, no trimming: the process keeps its peak
    footprint.  Call before threads start; True where the C library has ``mallopt`` (glibc)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -3, -8
    return bool(mallopt(M_ARENA_MAX, 1) & mallopt(M_MMAP_THRESHOLD, 32 * 2**20)
                & mallopt(M_TRIM_THRESHOLD, 2**31 - 1))


if os.environ.get("FRINGESCAN_GLIBC_DEFAULTS") != "1":
    keep_freed_memory()

# Each module defines `add_parser(subparsers)` and `run(args) -> int`; imported lazily so that
# `fringescan simulate` does not pay for Rerun or harvesters.
COMMANDS = {
    "simulate": "Render a simulated rig scanning a scene into a session folder.",
    "reconstruct": "Reconstruct every frame of a session into point clouds (and meshes).",
    "scan": "Live scan: drive projector and cameras, stream 3D to Rerun.",
    "replay": "Stream a recorded session through the live pipeline and viewer.",
    "calibrate": "Calibrate the stereo pair and the projector response.",
    "bench": "Measure speed and memory; prints figures.",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fringescan", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        module = _load(name)
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_parser(p)
        p.set_defaults(_run=module.run)
    return parser


def _load(name: str):
    return importlib.import_module(f"fringescan.commands.{name}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (OSError, ValueError) as exc:  # user-facing faults: say what went wrong, no traceback
        if args.verbose:
            raise
        print(f"fringescan {args.command}: error: {exc}", file=sys.stderr)
        return 2
