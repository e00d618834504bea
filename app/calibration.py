"""The calibration workflow around ``fringescan.core.calibration``: folders, rig.json, live capture.

From a folder
    ``calibrate_folder(DIR, board)`` reads the pairs ``left_NNN.png`` / ``right_NNN.png`` (NNN any
    digits; a pair is the two images with the same NNN), detects the board in each, and calibrates.
    ``response_from_folder(DIR)`` reads the grey ramp ``ramp_LLL_left.png`` / ``ramp_LLL_right.png``
    (LLL the command level 000..255, levels 000 and 255 required) of a matte surface lit by the
    projector and fits its response.

Live
    ``LiveCalibrator`` watches both cameras under white projection, accepts a view when the board
    has been still for ``still_frames`` grabs (no corner moved more than ``still_px``) and the view
    adds coverage (fills an empty cell of the coverage grid) or is new (its corners lie at least
    ``novelty_fraction`` of the image diagonal from every accepted view's), and stops at ``views``.
    ``measure_ramp_live`` shows the grey ramp and grabs it.
"""
from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from fringescan.core.calibration import (
    Board,
    CalibrationOptions,
    CalibrationReport,
    Detection,
    ResponseFit,
    StereoCalibration,
    board_motion_px,
    calibrate_stereo,
    coverage_map,
    detect_board,
    measure_response,
    new_coverage_cells,
    view_novelty_px,
)
from fringescan.core.rig import Rig

log = logging.getLogger(__name__)

PAIR_RE = re.compile(r"^(left|right)_(\d+)\.png$", re.IGNORECASE)
RAMP_RE = re.compile(r"^ramp_(\d{3})_(left|right)\.png$", re.IGNORECASE)


def read_image(path: Path) -> np.ndarray:
    """A PNG as (H, W) or (H, W, 3) RGB uint8/uint16; OSError naming the file when unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"{path}: not a readable image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if img.dtype not in (np.uint8, np.uint16):
        raise OSError(f"{path}: images must be 8- or 16-bit, got {img.dtype}")
    return img


def _folder(path: str | Path, what: str) -> Path:
    folder = Path(path)
    if not folder.is_dir():
        raise OSError(f"{folder}: {what} folder not found")
    return folder


def find_pairs(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """(name NNN, left path, right path) of every board view pair in ``folder``, sorted by NNN."""
    folder = _folder(folder, "board view")
    found: dict[str, dict[str, Path]] = {}
    for p in folder.iterdir():
        m = PAIR_RE.match(p.name)
        if m:
            found.setdefault(m.group(2), {})[m.group(1).lower()] = p
    if not found:
        raise ValueError(f"{folder}: no board views (expected left_NNN.png and right_NNN.png pairs)")
    lonely = sorted(f"{d[have].name} has no {other}_{n}.png" for n, d in found.items()
                    for have, other in (("left", "right"), ("right", "left")) if have in d and other not in d)
    if lonely:
        raise ValueError(f"{folder}: unpaired images: {'; '.join(lonely[:5])}" + (" ..." if len(lonely) > 5 else ""))
    return [(n, found[n]["left"], found[n]["right"]) for n in sorted(found, key=lambda s: (int(s), s))]


@dataclass(frozen=True, eq=False)
class FolderDetections:
    """Detections of a folder's pairs: names, per-view left/right Detection or None, image sizes."""

    names: list[str]
    left: list[Detection | None]
    right: list[Detection | None]
    size_left: tuple[int, int]
    size_right: tuple[int, int]


def detect_folder(folder: str | Path, board: Board,
                  progress: Callable[[Iterable], Iterable] | None = None) -> FolderDetections:
    """Detect the board in every pair of ``folder``; all left (and all right) images must share a size."""
    pairs = find_pairs(folder)
    names, left, right = [], [], []
    sizes: dict[str, tuple[int, int]] = {}
    it = progress(pairs) if progress else pairs
    for name, pl, pr in it:
        for side, path, out in (("left", pl, left), ("right", pr, right)):
            img = read_image(path)
            size = (img.shape[1], img.shape[0])
            if sizes.setdefault(side, size) != size:
                raise ValueError(f"{path}: size {size[0]}x{size[1]} differs from the other {side} images "
                                 f"({sizes[side][0]}x{sizes[side][1]})")
            out.append(detect_board(img, board))
        names.append(name)
    if not any(d is not None for d in left) or not any(d is not None for d in right):
        side = "left" if not any(d is not None for d in left) else "right"
        raise ValueError(f"{folder}: the board ({describe_board(board)}) was not found in any {side} image; "
                         "check --board/--charuco (inner corners for a checkerboard) and the focus")
    return FolderDetections(names, left, right, sizes["left"], sizes["right"])


def calibrate_folder(folder: str | Path, board: Board, options: CalibrationOptions | None = None,
                     progress: Callable[[Iterable], Iterable] | None = None) -> StereoCalibration:
    """Stereo calibration from the board view pairs in ``folder``."""
    det = detect_folder(folder, board, progress)
    return calibrate_stereo(det.left, det.right, det.size_left, det.size_right, names=det.names, options=options)


def load_ramp(folder: str | Path) -> dict[int, dict[str, np.ndarray]]:
    """Read ``ramp_LLL_{left,right}.png``: level -> {"left": image, "right": image}."""
    folder = _folder(folder, "ramp")
    ramp: dict[int, dict[str, np.ndarray]] = {}
    for p in sorted(folder.iterdir()):
        m = RAMP_RE.match(p.name)
        if m:
            level = int(m.group(1))
            if level > 255:
                raise ValueError(f"{p}: ramp level {level} is beyond 255")
            ramp.setdefault(level, {})[m.group(2).lower()] = read_image(p)
    if not ramp:
        raise ValueError(f"{folder}: no ramp images (expected ramp_LLL_left.png and ramp_LLL_right.png, "
                         "LLL = 000..255)")
    for lv, imgs in ramp.items():
        for side in ("left", "right"):
            if side not in imgs:
                raise ValueError(f"{folder}: ramp_{lv:03d}_{side}.png is missing")
    for need in (0, 255):
        if need not in ramp:
            raise ValueError(f"{folder}: ramp level {need:03d} is missing (0 gives the black level, "
                             "255 full scale)")
    return ramp


def response_from_folder(folder: str | Path) -> ResponseFit:
    """Projector response from the ramp images in ``folder``."""
    return measure_response(load_ramp(folder))


def with_response(rig: Rig, lut: np.ndarray | None) -> Rig:
    """``rig`` with its projector response replaced."""
    return replace(rig, response_lut=lut)


def describe_board(board: Board) -> str:
    from fringescan.core.calibration import Checkerboard
    if isinstance(board, Checkerboard):
        return f"checkerboard {board.cols}x{board.rows} inner corners, {board.square_mm:g} mm squares"
    return (f"ChArUco {board.squares_x}x{board.squares_y} squares of {board.square_mm:g} mm, "
            f"markers {board.marker_mm:g} mm {board.dictionary}")


def report_to_json(report: CalibrationReport | None, response: ResponseFit | None = None) -> dict:
    """The calibration report as JSON-able data (for ``--report FILE``)."""
    def num(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None
    doc: dict = {"format": "fringescan-calibration-report/1"}
    if report is not None:
        doc["stereo"] = {
            "views": [{"name": v.name, "corners_left": v.corners_left, "corners_right": v.corners_right,
                       "rms_left_px": num(v.rms_left_px), "rms_right_px": num(v.rms_right_px),
                       "rms_stereo_px": num(v.rms_stereo_px), "epipolar_rms_px": num(v.epipolar_rms_px),
                       "used": v.used, "reason": v.reason} for v in report.views],
            "rms_left_px": report.rms_left_px, "rms_right_px": report.rms_right_px,
            "rms_stereo_px": report.rms_stereo_px, "epipolar_rms_px": report.epipolar_rms_px,
            "epipolar_max_px": report.epipolar_max_px, "coverage_left": report.coverage_left,
            "coverage_right": report.coverage_right,
            "coverage_map_left": report.coverage_map_left.tolist(),
            "coverage_map_right": report.coverage_map_right.tolist(), "warnings": list(report.warnings)}
    if response is not None:
        doc["response"] = {"levels": response.levels.tolist(),
                           "signal": {k: v.tolist() for k, v in response.signal.items()},
                           "lit_pixels": response.lit_pixels, "disagreement": response.disagreement,
                           "saturated_fraction": response.saturated_fraction}
    return doc


def response_lines(fit: ResponseFit) -> list[str]:
    """The response measurement as text lines for a terminal."""
    c = np.arange(256) / 255.0
    with np.errstate(divide="ignore", invalid="ignore"):
        mid = (c > 0.1) & (c < 0.9) & (fit.lut > 0)
        g = np.log(fit.lut[mid]) / np.log(c[mid])
    out = [(f"projector response from {len(fit.levels)} levels; "
            f"lit pixels {', '.join(f'{k} {v}' for k, v in fit.lit_pixels.items())}"),
           (f"equivalent gamma {np.median(g):.3f} (range {g.min():.3f}..{g.max():.3f} over commands 0.1..0.9); "
            f"cameras disagree by at most {fit.disagreement:.4f}")]
    for cam, frac in fit.saturated_fraction.items():
        if frac > 0.01:
            out.append(f"warning: {100 * frac:.0f}% of the lit pixels saturate in the {cam} camera at level 255 "
                       "and were left out; lower the exposure")
    if fit.disagreement > 0.02:
        out.append("warning: the two cameras measure different responses (> 0.02): is one camera non-linear "
                   "or saturating?")
    return out


def write_report(path: str | Path, report: CalibrationReport | None, response: ResponseFit | None) -> None:
    Path(path).write_text(json.dumps(report_to_json(report, response), indent=1) + "\n")


# ------------------------------------------------------------------------------------------ live
@dataclass(frozen=True)
class LiveOptions:
    """When the live loop accepts a view (see the module docstring)."""

    views: int = 15
    still_frames: int = 3
    still_px: float = 1.0
    novelty_fraction: float = 0.05
    coverage_cells: tuple[int, int] = (8, 6)
    grab_timeout_s: float = 2.0
    max_grabs: int = 2000


@dataclass
class LiveState:
    """What the live loop knows after each grab (what the viewer draws)."""

    grabs: int = 0
    accepted: int = 0
    detections: dict | None = None          # camera -> Detection | None of the last grab
    still_count: int = 0
    coverage: dict | None = None            # camera -> (ny, nx) corner counts of accepted views
    last_event: str = ""


class LiveCalibrator:
    """Collect board views from a projector and two cameras, then calibrate.

    projector : a ``fringescan.drivers.base.Projector`` (shows white while views are taken).
    cameras : {"left": Camera, "right": Camera}, started (or startable) devices.
    on_update : called after every grab with (images dict, LiveState), e.g. the viewer.
    """

    def __init__(self, projector, cameras: dict, board: Board, options: LiveOptions | None = None,
                 on_update: Callable[[dict, LiveState], None] | None = None):
        if set(cameras) != {"left", "right"}:
            raise ValueError(f"cameras must be {{'left', 'right'}}, got {sorted(cameras)}")
        self.projector = projector
        self.cameras = cameras
        self.board = board
        self.options = options or LiveOptions()
        self.on_update = on_update
        self.accepted: list[dict[str, Detection]] = []
        self.images: list[dict[str, np.ndarray]] = []
        self.sizes: dict[str, tuple[int, int]] = {}

    def grab_pair(self) -> dict[str, np.ndarray]:
        """Trigger (where the camera needs it) and grab one image from each camera."""
        for cam in self.cameras.values():
            if cam.supports_software_trigger:
                cam.trigger()
        return {name: cam.grab(timeout_s=self.options.grab_timeout_s).pixels for name, cam in self.cameras.items()}

    def collect(self) -> list[dict[str, Detection]]:
        """Grab until ``views`` views are accepted; returns their detections."""
        o = self.options
        self.projector.white()
        _settle(self.projector, 0.05)
        state = LiveState(coverage={})
        previous: dict[str, Detection | None] = {"left": None, "right": None}
        while len(self.accepted) < o.views:
            if state.grabs >= o.max_grabs:
                raise ValueError(f"only {len(self.accepted)} of {o.views} views accepted after {state.grabs} grabs: "
                                 "is the board in view of both cameras and held still?")
            images = self.grab_pair()
            state.grabs += 1
            dets = {}
            for name, img in images.items():
                self.sizes[name] = (img.shape[1], img.shape[0])
                dets[name] = detect_board(img, self.board)
            state.detections = dets
            for name in dets:
                state.coverage.setdefault(name, np.zeros(o.coverage_cells[::-1], np.int32))
            if dets["left"] is None or dets["right"] is None:
                state.still_count = 0
                state.last_event = "board not seen by both cameras"
            else:
                motion = max(board_motion_px(previous[n], dets[n]) for n in dets)
                state.still_count = state.still_count + 1 if motion <= o.still_px else 0
                if state.still_count + 1 >= o.still_frames:
                    fresh = sum(new_coverage_cells(state.coverage[n], dets[n], self.sizes[n]) for n in dets)
                    diag = float(np.hypot(*self.sizes["left"]))
                    novel = min(view_novelty_px([a[n] for a in self.accepted], dets[n]) for n in dets)
                    if fresh > 0 or novel > o.novelty_fraction * diag:
                        self.accepted.append(dets)
                        self.images.append(images)
                        for n in dets:
                            state.coverage[n] = coverage_map([a[n] for a in self.accepted], self.sizes[n],
                                                             o.coverage_cells)
                        state.accepted = len(self.accepted)
                        state.still_count = 0
                        state.last_event = (f"view {len(self.accepted)}/{o.views} accepted "
                                            f"({fresh} new cells, {novel:.0f} px from the others)")
                        log.info(state.last_event)
                    else:
                        state.last_event = "still, but adds nothing: move or tilt the board"
                else:
                    state.last_event = "hold the board still" if motion > o.still_px else "still..."
            previous = dets
            if self.on_update is not None:
                self.on_update(images, state)
        return self.accepted

    def calibrate(self, options: CalibrationOptions | None = None) -> StereoCalibration:
        """Stereo calibration from the accepted views (call ``collect`` first)."""
        if not self.accepted:
            raise ValueError("no views accepted yet: call collect() first")
        return calibrate_stereo([a["left"] for a in self.accepted], [a["right"] for a in self.accepted],
                                self.sizes["left"], self.sizes["right"],
                                names=[f"{i:03d}" for i in range(len(self.accepted))], options=options)

    def save_views(self, folder: str | Path) -> None:
        """Write the accepted views as ``left_NNN.png`` / ``right_NNN.png`` (for ``--from`` later)."""
        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        for i, imgs in enumerate(self.images):
            for name, img in imgs.items():
                bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
                if not cv2.imwrite(str(out / f"{name}_{i:03d}.png"), bgr):
                    raise OSError(f"{out / f'{name}_{i:03d}.png'}: could not write the image")


def _settle(projector, settle_s: float) -> None:
    """Wait for the shown image to reach full light (display latency), on the devices' clock."""
    clock = getattr(projector, "clock", None)
    if clock is not None and hasattr(clock, "sleep"):
        clock.sleep(settle_s)
    else:
        import time
        time.sleep(settle_s)


def measure_ramp_live(projector, cameras: dict, levels: Sequence[int], *, timeout_s: float = 2.0,
                      average: int = 2, settle_s: float = 0.05, discard: int = 1) -> dict[int, dict[str, np.ndarray]]:
    """Show each uniform grey level and grab it with both cameras (mean of ``average`` grabs).

    After each change it waits ``settle_s`` and throws away ``discard`` grabs, so that no image
    mixes two levels (a display's latency, a camera's queued frame). The projector must accept
    custom images: ``load(name, image)`` then ``show(name)`` (the simulated projector and the
    window driver do).
    """
    if not hasattr(projector, "load"):
        raise ValueError(f"projector {type(projector).__name__} cannot show custom grey levels (no load())")
    w, h = projector.size
    ramp: dict[int, dict[str, np.ndarray]] = {}
    for lv in levels:
        name = f"ramp_{int(lv):03d}"
        projector.load(name, np.full((h, w), int(lv), np.uint8))
        projector.show(name, timeout_s=timeout_s)
        _settle(projector, settle_s)
        acc: dict[str, list[np.ndarray]] = {n: [] for n in cameras}
        dtypes: dict[str, np.dtype] = {}
        for k in range(discard + max(1, average)):
            for cam in cameras.values():
                if cam.supports_software_trigger:
                    cam.trigger()
            for n, cam in cameras.items():
                px = cam.grab(timeout_s=timeout_s).pixels
                if k >= discard:
                    dtypes[n] = px.dtype
                    acc[n].append(px.astype(np.float64))
        # Keep the camera's dtype (saturation is judged on it); noise averages down over the region.
        ramp[int(lv)] = {n: np.round(np.mean(v, axis=0)).astype(dtypes[n]) for n, v in acc.items()}
    projector.white()
    return ramp
