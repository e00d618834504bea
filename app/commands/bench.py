"""`fringescan bench [AREA ...]`: print speed and memory figures (never asserted by tests)."""
from __future__ import annotations

import argparse
import importlib

AREAS = ("render", "spatial", "calibration", "live", "spacetime", "rigs")
DEFAULT_AREAS = tuple(a for a in AREAS if a != "rigs")  # rigs renders a scene per case: asked for by name


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("areas", nargs="*", choices=AREAS, metavar="AREA",
                   help=f"what to measure, any of {', '.join(AREAS)} (default: all but rigs)")
    p.add_argument("--size", nargs=2, type=int, default=(1600, 1200), metavar=("W", "H"))
    p.add_argument("--frames", type=int, default=3, help="frames per measurement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--case", dest="cases", action="append", metavar="NAME",
                   help="spatial: only this case (plane, sphere, head, hard-head); repeatable")
    p.add_argument("--count", type=int, default=12,
                   help="rigs: how many random cases, numbered from --seed (default 12)")


def run(args: argparse.Namespace) -> int:
    for area in args.areas or DEFAULT_AREAS:
        module = importlib.import_module(f"fringescan.benchmarks.{area}")
        print(f"== bench {area} ==", flush=True)
        module.run(args)
    return 0
