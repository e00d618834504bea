"""`fringescan bench [AREA ...]`: print speed and memory figures (never asserted by tests)."""
from __future__ import annotations

import argparse
import importlib

AREAS = ("render", "spatial", "calibration", "live", "spacetime")


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("areas", nargs="*", choices=AREAS, metavar="AREA",
                   help=f"what to measure, any of {', '.join(AREAS)} (default: all)")
    p.add_argument("--size", nargs=2, type=int, default=(1600, 1200), metavar=("W", "H"))
    p.add_argument("--frames", type=int, default=3, help="frames per measurement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--case", dest="cases", action="append", metavar="NAME",
                   help="spatial: only this case (plane, sphere, head, hard-head); repeatable")


def run(args: argparse.Namespace) -> int:
    for area in args.areas or AREAS:
        module = importlib.import_module(f"fringescan.benchmarks.{area}")
        print(f"== bench {area} ==", flush=True)
        module.run(args)
    return 0
