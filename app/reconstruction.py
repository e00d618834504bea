"""Spatial reconstruction of one stereo frame (paper sections 2-4): sparse, axis, dense, fused.

``reconstruct_frame(rig, frame)`` runs every stage of ``fringescan.core`` in order and times each
one; it never raises on a frame it cannot reconstruct (black, saturated, no fringes): it returns
an empty cloud and says why in ``warnings``.
"""
from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import TypeVar

import cv2
import numpy as np

from .core.axis import ProjectorAxis, estimate_axis, flat_scene, link_fringe_curves
from .core.dense import DenseOptions, HalfPeriodPhase, half_period_phase, match_dense, smooth_disparity
from .core.fringes import Crossings, find_crossings, fringe_maps, sine_lut_from_response, white_noise
from .core.fusion import attached, detached_single, fuse_maps, left_right_consistent, remove_outliers, scattered
from .core.localize import detect_face, finite_box, keep_rows, modulation_mask, region_from
from .core.matching import MatchOptions, match_crossings, view_columns
from .core.motion import triplet_motion
from .core.projector import (
    ProjectorModel,
    ViewGeometry,
    crossing_orders,
    fit_projector_model,
    match_with_projector,
    off_pencil_matches,
    projector_disparity,
    refit_projector_model,
    right_only_pixels,
    slip_separation,
    unoccluded,
)
from .core.records import DenseMaps, PointCloud, StereoFrame
from .core.rectify import (
    Rectification,
    compute_rectification,
    rectified_valid,
    rectify_images,
)
from .core.rig import Rig
from .core.triangulate import disparity_map_points


@dataclass(frozen=True)
class ReconstructionOptions:
    """Everything the spatial reconstruction can be told.

    depth_range_mm : (near, far) depths accepted for matches, mm (only bounds the search).
    min_modulation : fringe modulation ``Ia`` (grey levels) below which pixels are not decoded (2.5: a
        black frame does not decode).
    faint_snr, faint_sigma_px : where the local modulation is under ``faint_snr`` times the image's
        noise (of ``pos - neg``, measured on the rectified view), the fringe signals are averaged along
        the fringes (Gaussian sigma along and across them, px; see ``average_faint_fringes``) before
        decoding; 0 decodes every pixel alone.
    faint_min_modulation : the floor of ``min_modulation`` for averaged pixels (their noise is lower).
    faint_tier2 : where an averaged pixel is still too faint, it is averaged again along its fringe's
        curve, this many times longer (``fringe_maps``); 0 does not.  2 covers 0.4-1.2 points more of
        the dark hair on heads, and doubles the share of points beyond 2 mm on some noisy rigs (70
        simulated rigs: 7 got worse, one 0.11 -> 0.22%): off unless asked for.
    motion_max_shift_rad : pixels whose fringes moved more than this (radians of phase) between the pos
        and neg exposures are not decoded (``core.motion.triplet_motion``: a subject moving during a
        sequential triplet); 0 decodes them.
    faint_max_noise_mm : such a pixel is kept where its neighbourhood's depth scatters (before the
        smoothing) by at most this, RMS: its noise is in pixels, so a coarser camera keeps less.
    use_face : localise the face on the white image (else: the well-modulated region only).
    linearise : "auto" (use rig.response_lut unless the session says the patterns were
        pre-compensated), True, or False.
    coarse_rows : about how many rows the first matching pass uses (then every row is matched near the
        disparity they agree on); at least the image height makes the first pass use every row.
    lr_tolerance_px : a dense pixel is kept when the other view's map holds its disparity within this.
    dense : bool, compute the intra-fringe dense maps (else the cloud is the sparse one).
    threads : 1 or 2; with 2 the left and right views' independent work runs side by side (one
        view on the calling thread, the other on a small shared pool thread).
    single_view : also triangulate, against the projector's fringe planes, the pixels that only one
        camera decodes (the other camera occluded, or too dark there).
    single_view_one_end : also triangulate a half-period with one known order against the projector, where
        the half-period beside it and its far end agree (``projector_disparity``'s ``crossings``): a
        little more of the hair (0.1-1 point), but more points beyond 2 mm on some rigs (one of 70:
        0.08 -> 0.16%), so off unless asked for.
    single_view_attached : drop the single-view areas that meet the stereo surface along many rows and
        continue it on almost none (``detached_single``): fringe orders counted a fringe off.
    noise_aware_texture : the matcher's texture scales (``MatchOptions``) are raised to what the white
        image's own noise makes two samples of one surface differ by (a dim frame; ``white_noise``).
    pencil_check : with the pencil fitted on the frame, unmatch the patches of stereo pairs whose points sit
        off its fringe planes (``off_pencil_matches``).
    min_slip_separation : an earlier frame's projector pencil is used to match (left, right and
        projector agreeing) only where a stereo pair slipped by one fringe period lands at least this
        far (half-periods, median) off its planes; a projector near the line through the two cameras
        cannot tell such a slip, and the search runs instead.
    """

    depth_range_mm: tuple[float, float] = (150.0, 4000.0)
    min_modulation: float = 2.5
    faint_snr: float = 7.5
    faint_sigma_px: tuple[float, float] = (2.0, 0.7)
    faint_min_modulation: float = 1.0
    faint_max_noise_mm: float = 0.75
    faint_tier2: float = 0.0
    motion_max_shift_rad: float = 0.8
    use_face: bool = True
    linearise: str | bool = "auto"
    coarse_rows: int = 160
    lr_tolerance_px: float = 0.5
    dense: bool = True
    threads: int = 2
    single_view: bool = True
    min_slip_separation: float = 0.2
    pencil_check: bool = True
    single_view_one_end: bool = False
    single_view_attached: bool = True
    noise_aware_texture: bool = True
    match: MatchOptions = field(default_factory=MatchOptions)
    dense_options: DenseOptions = field(default_factory=DenseOptions)

    def __post_init__(self) -> None:
        near, far = self.depth_range_mm
        if not 0 < near < far:
            raise ValueError(f"depth_range_mm must be (near, far) with 0 < near < far, got {self.depth_range_mm}")
        if self.linearise not in ("auto", True, False):
            raise ValueError(f"linearise must be 'auto', True or False, got {self.linearise!r}")
        if self.threads not in (1, 2):
            raise ValueError(f"threads must be 1 or 2, got {self.threads!r}")


@dataclass(frozen=True, eq=False)
class FrameResult:
    """The reconstruction of one frame.

    cloud : fused, cleaned dense cloud (world = left camera frame, mm).
    maps : {"left", "right"}: DenseMaps on each camera's rectified grid (see ``rectification``).
    sparse : (N, 3) float32 mm, triangulated matched change-overs.
    axis : estimated projector axis, or None when too few fringe planes were found.
    projector : the fringe planes' pencil (rectified left frame), or None (no axis, or too few planes).
    rectification : the rectifying transforms (maps, projection matrices) of this rig.
    timings_ms : per-stage wall time.  warnings : what went wrong, in words.
    disparity : {"left", "right"}: (H, W) float64 cleaned disparity ``x_left - x_right``, px.
    """

    index: int
    cloud: PointCloud
    maps: dict[str, DenseMaps]
    sparse: np.ndarray
    axis: ProjectorAxis | None
    timings_ms: dict[str, float]
    warnings: list[str]
    rectification: Rectification | None = None
    disparity: dict[str, np.ndarray] = field(default_factory=dict)
    projector: ProjectorModel | None = None
    single_view_points: int = 0

    @property
    def dense_to_sparse_ratio(self) -> float:
        return len(self.cloud) / max(1, len(self.sparse))


_RECT_CACHE: list[tuple[Rig, Rectification, dict[str, np.ndarray], tuple[np.ndarray, np.ndarray]]] = []
_RECT_LOCK = threading.Lock()


def _rectification_entry(rig: Rig) -> tuple[Rectification, dict[str, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    with _RECT_LOCK:
        for r, rect, inner, right_view in _RECT_CACHE:
            if r is rig:
                return rect, inner, right_view
    rect = compute_rectification(rig)
    # each view's decodable pixels, and the right view's columns per row: fixed for the rig, so
    # found once here rather than every frame
    inner = {cam: _inner(rectified_valid(rect, cam, getattr(rig, cam).size)) for cam in ("left", "right")}
    right_view = view_columns(inner["right"])
    with _RECT_LOCK:
        _RECT_CACHE.append((rig, rect, inner, right_view))
        del _RECT_CACHE[:-4]
    return rect, inner, right_view


def rectification_for(rig: Rig) -> Rectification:
    """The rig's rectification, computed once per Rig object (kept for the last 4 rigs)."""
    return _rectification_entry(rig)[0]


_POOL: ThreadPoolExecutor | None = None
_POOL_PID = 0
_POOL_LOCK = threading.Lock()
_T = TypeVar("_T")
_U = TypeVar("_U")


def _pool() -> ThreadPoolExecutor:
    """The shared two-thread pool (made again in a child process: threads do not survive a fork)."""
    global _POOL, _POOL_PID
    with _POOL_LOCK:
        if _POOL is None or _POOL_PID != os.getpid():
            _POOL = ThreadPoolExecutor(2, thread_name_prefix="fringescan-view")
            _POOL_PID = os.getpid()
            # the views already run side by side: OpenCV's own threads on top of both oversubscribe
            # the cores (2 cores, head at 1600x1200, interleaved runs: 590 -> 554 ms wall, 928 -> 898 ms
            # CPU a frame, medians)
            cv2.setNumThreads(max(1, (os.cpu_count() or 2) // 2))
        return _POOL


def _both(threads: int, left: Callable[[], _T], right: Callable[[], _U]) -> tuple[_T, _U]:
    """``(left(), right())``; with two threads ``right`` runs on the pool while ``left`` runs here.

    The work must release the GIL to overlap (OpenCV calls, numba kernels with ``nogil=True``).
    """
    if threads < 2:
        return left(), right()
    fut = _pool().submit(right)
    try:
        a = left()
    finally:
        wait([fut])  # never leave the other view's work running behind an error
    return a, fut.result()


def _map_rows(fn: Callable[[int, int], _T], ranges) -> list[_T]:
    """``[fn(lo, hi) for lo, hi in ranges]`` (core.matching's ``MapRows``): the first range on this
    thread, the others on the pool (the kernels release the GIL).  Call it from outside the pool."""
    futs = [_pool().submit(fn, lo, hi) for lo, hi in ranges[1:]]
    try:
        first = fn(*ranges[0])
    finally:
        wait(futs)  # never leave a range running behind an error
    return [first] + [f.result() for f in futs]


class _Clock:
    def __init__(self) -> None:
        self.t = time.perf_counter()
        self.ms: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + 1e3 * (now - self.t)
        self.t = now


def _texture_rgb(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    if a.ndim == 2:
        a = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_GRAY2RGB)  # 4x faster than np.repeat
    return a


def _empty(index: int, rect, clock: _Clock, warnings: list[str], shape=None) -> FrameResult:
    maps = {}
    if shape is not None:
        h, w = shape
        for cam in ("left", "right"):
            maps[cam] = DenseMaps(np.full((h, w, 3), np.nan, np.float32), np.zeros((h, w, 3), np.uint8),
                                  np.zeros((h, w), bool))
    clock.ms["total"] = sum(clock.ms.values())
    return FrameResult(index, PointCloud.empty(), maps, np.zeros((0, 3), np.float32), None, clock.ms,
                       warnings, rect)


def _inner(mask: np.ndarray, margin_px: int = 3) -> np.ndarray:
    """The mask shrunk by a margin: the last pixels before the image edge hold cut fringes."""
    k = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def _crop(boxes: list[tuple[int, int, int, int]], shape: tuple[int, int], pad: int) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) bounding box of (x0, y0, x1, y1) boxes grown by ``pad`` pixels (whole image if all empty)."""
    h, w = shape
    boxes = [b for b in boxes if b[2] > b[0]]
    if not boxes:
        return 0, h, 0, w
    x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
    x1, y1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
    return max(0, y0 - pad), min(h, y1 + pad), max(0, x0 - pad), min(w, x1 + pad)


def reconstruct_frame(rig: Rig, frame: StereoFrame, options: ReconstructionOptions | None = None,
                      session_meta: dict | None = None, projector: ProjectorModel | None = None,
                      depth_hint_mm: tuple[float, float] | None = None) -> FrameResult:
    """Reconstruct one stereo frame.

    rig : the calibrated rig (rig.json).  frame : both cameras' raw triplets.
    session_meta : session.json (optional); only its ``precompensated`` flag is read, never the period.
    projector : the projector pencil of an earlier frame of this rig (``FrameResult.projector``): the
        change-overs are then matched against it (left, right and projector must agree), several times
        faster than the search; when it matches too few the search runs and the pencil is fitted again.
    depth_hint_mm : (near, far) where the subject is expected (e.g. near the last frame's depths): the
        matching against the pencil looks only there; the search, if it runs, uses the full range.
    """
    o = options or ReconstructionOptions()
    if not isinstance(rig, Rig):
        raise TypeError(f"rig must be a Rig, got {type(rig).__name__}")
    if not isinstance(frame, StereoFrame):
        raise TypeError(f"frame must be a StereoFrame, got {type(frame).__name__}")
    for cam, tri in (("left", frame.left), ("right", frame.right)):
        want = getattr(rig, cam).size
        if tri.size != want:
            raise ValueError(f"frame {frame.index}: {cam} images are {tri.size[0]}x{tri.size[1]}, "
                             f"rig.json says {want[0]}x{want[1]}")
    clock = _Clock()
    warnings: list[str] = []
    rect, inner, right_view = _rectification_entry(rig)
    clock.lap("rectify_setup")
    nt = o.threads

    def per_view(fn: Callable[[str], _T]) -> dict[str, _T]:
        # the two views at once; each stage's lap is then the wall time of both together
        left, right = _both(nt, lambda: fn("left"), lambda: fn("right"))
        return {"left": left, "right": right}

    # --- rectify and decode the fringes
    sine_lut = None
    meta = session_meta or {}
    proj_meta = meta.get("projector") if isinstance(meta.get("projector"), dict) else {}
    pre = bool(meta.get("precompensated") or proj_meta.get("precompensated"))
    if rig.response_lut is not None and (o.linearise is True or (o.linearise == "auto" and not pre)):
        sine_lut = sine_lut_from_response(rig.response_lut)
    # the triplet in one remap
    views = per_view(lambda cam: rectify_images(rect, cam, dict(getattr(frame, cam).items())))
    clock.lap("rectify")

    # averaged pixels decode down to the lower floor; a pixel left alone needs the higher one (the
    # stages below take one floor, the lower, and such a pixel's modulation is cleared)
    fms = per_view(lambda cam: fringe_maps(views[cam]["pos"], views[cam]["neg"], views[cam]["white"], sine_lut,
                                           o.faint_snr, o.faint_sigma_px, plain_floor=o.min_modulation,
                                           faint_tier2=o.faint_tier2))
    floor = min(o.min_modulation, o.faint_min_modulation) if o.faint_snr > 0 else o.min_modulation
    clock.lap("phase")

    # the face is looked for in the left view; the right view keeps its lit region on the same rows.
    # The detector (the longest part) runs here while the pool finds both lit regions.
    def lit_masks() -> dict[str, np.ndarray]:
        return {c: modulation_mask(np.where(inner[c], fms[c].modulation, 0), min_modulation=floor,
                                   rel_threshold=0.01 if fms[c].averaged is not None else 0.04) for c in ("left", "right")}

    face, lit = _both(nt, lambda: detect_face(fms["left"].white) if o.use_face else None, lit_masks)
    regions = {"left": region_from(lit["left"], face)}
    lb = regions["left"].box
    regions["right"] = region_from(keep_rows(lit["right"], (lb[1], lb[3]) if regions["left"].method == "face" else None))
    clock.lap("localize")
    h, w = rect.size[1], rect.size[0]
    if any(regions[c].method == "empty" for c in regions):
        warnings.append(f"frame {frame.index}: no fringes found (image black, saturated or unlit)")
        return _empty(frame.index, rect, clock, warnings, (h, w))
    if o.motion_max_shift_rad > 0:
        def motion(c: str) -> float:
            # where the subject moved between pos and neg, pos - neg encodes no one phase: not decoded
            # (looked for in the view's region, with a margin for the window)
            x0, y0, x1, y1 = regions[c].box
            sl = (slice(max(0, y0 - 16), min(h, y1 + 16)), slice(max(0, x0 - 16), min(w, x1 + 16)))
            v = views[c]
            tm = triplet_motion(v["pos"][sl], v["neg"][sl], v["white"][sl], max_shift_rad=o.motion_max_shift_rad)
            fms[c].modulation[sl][tm.moved] = 0.0
            return tm.moved_share

        moved = per_view(motion)
        if max(moved.values()) > 0.005:
            warnings.append(f"frame {frame.index}: the subject moved during the triplet: {100 * moved['left']:.1f}% "
                            f"of the left view and {100 * moved['right']:.1f}% of the right not decoded")
        clock.lap("motion")

    # --- sparse: change-overs, row matching, triangulation
    cross = per_view(lambda c: find_crossings(fms[c], regions[c].mask, min_modulation=floor))
    clock.lap("crossings")
    if min(len(cross["left"]), len(cross["right"])) < 10:
        warnings.append(f"frame {frame.index}: too few fringe change-overs "
                        f"({len(cross['left'])} left, {len(cross['right'])} right)")
        return _empty(frame.index, rect, clock, warnings, (h, w))
    near, far = o.depth_range_mm
    f, B = rect.focal_px, rect.baseline_mm
    off = rect.cx_left - rect.cx_right
    mo = dataclasses.replace(o.match, disparity_range_px=(f * B / far + off, f * B / near + off))
    if o.noise_aware_texture:
        # the descriptors are gain-normalised: in a dim frame noise alone makes a pair's samples differ
        # by about 1.13 sqrt(2) sigma / level; the texture cost must not count that against the pair
        noise = per_view(lambda c: white_noise(views[c]["pos"], views[c]["neg"], views[c]["white"], regions[c].mask))
        rel = np.nanmean([noise["left"], noise["right"]])
        if np.isfinite(rel):
            floor_ = 1.13 * np.sqrt(2.0) * float(rel)
            mo = dataclasses.replace(mo, texture_scale=max(mo.texture_scale, floor_),
                                     coarse_texture_scale=max(mo.coarse_texture_scale, floor_))
    views_geo = {c: ViewGeometry(0.0 if c == "left" else B, B, f, rect.cx_left if c == "left" else rect.cx_right,
                                 rect.cy, off) for c in ("left", "right")}
    rows_l = cross["left"].rows

    def triangulated(match: np.ndarray) -> np.ndarray:
        # (N_left, 3) world points of the matched change-overs, NaN where unmatched
        pts = rect.triangulate(cross["left"].x, cross["right"].x[np.maximum(match, 0)], rows_l)
        pts[match < 0] = np.nan
        return pts

    match, sparse_all = None, None
    redo_rows = np.zeros(0, np.int64)  # rows whose dense match must be made again (matches dropped there)
    if projector is not None and not projector.separation >= o.min_slip_separation:
        projector = None  # it cannot check pairs on this rig (or was fitted on a flat scene): search
    if projector is not None:
        # the pencil of an earlier frame (the projector is fixed to the rig): pairs checked against it
        mid = h // 2
        d_range = mo.disparity_range_px
        if depth_hint_mm is not None:
            lo, hi = max(near, depth_hint_mm[0]), min(far, depth_hint_mm[1])
            if lo < hi:
                d_range = (f * B / hi + off, f * B / lo + off)
        top, bottom = _both(nt, lambda: match_with_projector(projector, cross["left"], cross["right"], views_geo["left"],
                                                             d_range, rows=(0, mid)),
                            lambda: match_with_projector(projector, cross["left"], cross["right"], views_geo["left"],
                                                         d_range, rows=(mid, h)))
        match = np.maximum(top, bottom)  # each is -1 outside its rows
        # the pairs must sit on the pencil's planes about as tightly as the points it was fitted on
        # (a pencil fitted on a flat scene is loose off it, and can hold a shifted labelling loosely)
        m = match >= 0
        fit = np.nan
        if m.mean() >= 0.5:
            sparse_all = triangulated(match)
            q = projector.order(rect.to_rect(sparse_all[m]))
            fit = float(np.sqrt(np.nanmean((q - np.rint(q)) ** 2)))
        if not m.mean() >= 0.5 or not fit <= max(0.03, 3 * projector.order_rms):
            # the rig changed, or the pencil was not this projector's
            warnings.append(f"frame {frame.index}: the earlier frame's projector pencil matched "
                            f"{100 * m.mean():.0f}% of the change-overs" + (f" {fit:.3f} half-periods off its planes"
                                                                           if np.isfinite(fit) else "")
                            + "; searching instead")
            match, projector, sparse_all = None, None, None
        else:
            row_match = match
    do = o.dense_options

    def phase_of(c: str) -> HalfPeriodPhase:
        return half_period_phase(fms[c].sine, cross[c], do, fms[c].modulation, floor)

    # the intra-fringe phases (they need no match) come after the search, both views at once: beside it
    # they made three threads on two cores (two free cores, head 1600x1200: matching + phases 156 -> 149 ms)
    if match is None:
        # the search shares its rows with the pool (one range here, one there)
        match, row_match = match_crossings(cross["left"], cross["right"], fms["left"].white, fms["right"].white,
                                           mo, coarse_rows=o.coarse_rows,
                                           masks=(regions["left"].mask, regions["right"].mask),
                                           with_row_matches=True, map_rows=_map_rows if nt >= 2 else None,
                                           right_view=right_view)
    clock.lap("matching")
    ok = match >= 0
    if ok.sum() < 10:
        warnings.append(f"frame {frame.index}: no left/right fringe matches")
        return _empty(frame.index, rect, clock, warnings, (h, w))
    if sparse_all is None:
        sparse_all = triangulated(match)
    sparse = sparse_all[ok].astype(np.float32)
    clock.lap("triangulate")

    # --- the dense matching needs only the phases and the matches: with two threads it runs on the
    # pool while the projector's axis and pencil are fitted here
    ph, dense_future = None, None
    if o.dense:
        ph = per_view(phase_of)
        clock.lap("dense_phase")
        inv = np.full(len(cross["right"]), -1, np.int64)
        inv[match[ok]] = np.flatnonzero(ok)

        def dense_match(a: str, b: str, match_ab: np.ndarray):
            return match_dense(ph[a], cross[a], cross[b], ph[b], match_ab, with_box=True)

        def dense_both(m: np.ndarray, m_inv: np.ndarray):
            return dense_match("left", "right", m), dense_match("right", "left", m_inv)

        if nt >= 2:
            dense_future = _pool().submit(dense_both, match, inv)
    try:
        # --- projector axis from the fringe curves, on the row matcher's matches: the ones grown later
        # (rims, steep sides) are right as a rule, but a slip among them tilts a fringe plane
        labels = link_fringe_curves(cross["left"].x, cross["left"].polarity, cross["left"].row_start)
        # change-overs decoded from averaged signals serve the dense map, not the fits: a slip among them
        # tilts a plane, and their curves, linked through the hair, join fringes the plain ones keep apart
        plain = {c: _plain(cross[c], fms[c].averaged) for c in ("left", "right")}
        fit_ok = (row_match >= 0) & plain["left"] & plain["right"][np.maximum(match, 0)]
        axis_labels = labels if plain["left"].all() else _subset_labels(cross["left"], plain["left"])
        axis_pts = np.where(fit_ok[:, None], sparse_all, np.nan)
        axis = estimate_axis(axis_pts, axis_labels, min_extent_mm=max(5.0, 0.02 * float(np.ptp(sparse[:, 1]))))
        if axis is None and not flat_scene(axis_pts):  # a flat scene cannot fix it: nothing is wrong
            warnings.append(f"frame {frame.index}: projector axis not estimated (too few fringe planes)")
        clock.lap("axis")
        # --- the projector's fringe planes, and every change-over's fringe order (counted along the rows
        # from the matched ones, so those only one camera sees have one too)
        orders = {}
        sparse_rect = rect.to_rect(sparse_all)
        if projector is not None:
            # the earlier frame's pencil, refined on this frame's points (the subject's depths here)
            projector = refit_projector_model(projector, sparse_rect[ok])
        fitted_here = projector is None
        if projector is None and axis is not None and o.dense:
            projector = fit_projector_model(rect.R1 @ axis.direction, rect.R1 @ axis.point,
                                            np.where(fit_ok[:, None], sparse_rect, np.nan), cross["left"])
            if projector is None and o.single_view:
                warnings.append(f"frame {frame.index}: the projector's fringe planes do not fit the matched "
                                "change-overs (wrong matches, or the subject moved): no single-camera points")
        if projector is not None:
            # whether the next frames may match against it
            projector = dataclasses.replace(projector, separation=slip_separation(projector, cross["left"], cross["right"],
                                                                                  match, views_geo["left"]))
        if fitted_here and projector is not None and o.pencil_check:
            # the projector as a third view: a patch of pairs that sits off its fringe planes is wrong (a
            # right pair is on one; a pencil that cannot tell slips only lets some wrong ones through)
            slipped = off_pencil_matches(projector, sparse_rect, match, cross["left"])
            if slipped.any():
                redo_rows = np.unique(cross["left"].rows[slipped])
                match = match.copy()
                match[slipped] = -1
                ok = match >= 0
                sparse_all = np.where(ok[:, None], sparse_all, np.nan)
                sparse_rect = np.where(ok[:, None], sparse_rect, np.nan)
                sparse = sparse_all[ok].astype(np.float32)
                inv = np.full(len(cross["right"]), -1, np.int64)
                inv[match[ok]] = np.flatnonzero(ok)
        if projector is not None and o.single_view and o.dense:
            pts_r = np.full((len(cross["right"]), 3), np.nan)
            pts_r[match[ok]] = sparse_rect[ok]
            pts = {"left": sparse_rect, "right": pts_r}

            def orders_of(c: str) -> np.ndarray:
                # the right view's fringe curves are linked on its own thread
                lab = labels if c == "left" else link_fringe_curves(cross[c].x, cross[c].polarity, cross[c].row_start)
                return crossing_orders(projector, pts[c], cross[c], fms[c].modulation, views_geo[c], lab)

            orders = per_view(orders_of)
        clock.lap("projector")
        if not o.dense:
            cols = np.full((len(sparse), 3), 255, np.uint8)
            clock.ms["total"] = sum(clock.ms.values())
            return FrameResult(frame.index, PointCloud(sparse, cols, np.full(len(sparse), 2, np.uint8)), {}, sparse,
                               axis, clock.ms, warnings, rect)
        # --- dense: the camera-projector depth of each view, the phases matched both ways, smoothed,
        # triangulated
        single = {}
        if orders:
            single = per_view(lambda c: projector_disparity(projector, ph[c], orders[c], fms[c].modulation,
                                                            floor, views_geo[c], o.depth_range_mm,
                                                            cross[c] if o.single_view_one_end else None))
            clock.lap("single_view")
    except BaseException:
        if dense_future is not None:
            wait([dense_future])  # never leave the pool's work running behind an error
        raise
    (xr_of_l, w_l, box_l), (xl_of_r, w_r, box_r) = (dense_future.result() if dense_future is not None
                                                     else dense_both(match, inv))
    if redo_rows.size:
        # the rows that lost pairs, with the matches kept (the same on both grids: rectified rows)
        box_l = _box_union(box_l, match_dense(ph["left"], cross["left"], cross["right"], ph["right"], match, True,
                                              redo_rows, (xr_of_l, w_l))[2])
        box_r = _box_union(box_r, match_dense(ph["right"], cross["right"], cross["left"], ph["left"], inv, True,
                                              redo_rows, (xl_of_r, w_r))[2])
    clock.lap("dense_match")
    # the dense maps only live inside the matched rows and columns: work on that crop
    boxes = [box_l, box_r] + [finite_box(single[c]) for c in single]
    y0, y1, x0, x1 = _crop(boxes, xr_of_l.shape, pad=2)
    xs = np.arange(x0, x1, dtype=np.float64)[None, :]
    sl = (slice(y0, y1), slice(x0, x1))
    raw = {"left": xs - xr_of_l[sl], "right": xl_of_r[sl] - xs}
    wgt = {"left": w_l[sl], "right": w_r[sl]}
    only = {}

    def with_single(c: str) -> None:
        # where the stereo match found nothing, the camera-projector depth (weighed as one view's phase)
        sv = single[c][sl]
        only[c] = np.isnan(raw[c]) & np.isfinite(sv)
        if o.single_view_attached:
            only[c] &= ~detached_single(raw[c], sv, only[c])
        raw[c] = np.where(only[c], sv, raw[c])
        wgt[c] = np.where(only[c], ph[c].weight[sl], wgt[c])

    def smoothed(c: str) -> np.ndarray:
        if c in single:
            with_single(c)
        # a pixel on a jump stays only where it continues the kept surface (not the rim of a dropped island)
        disp = smooth_disparity(remove_outliers(raw[c], attach_px=do.edge_px), wgt[c], do.smooth_radius_px,
                                do.edge_px, do.smooth_order)
        if fms[c].averaged is not None:
            av = fms[c].averaged[sl]
            if o.faint_max_noise_mm > 0:
                # a faint pixel is kept where its neighbourhood's depth noise (before smoothing) is
                # within bounds: in millimetres, so a coarser camera keeps less of the hair than a finer one
                disp[scattered(raw[c], disp, av, f * B, off, o.faint_max_noise_mm)] = np.nan
            # and only on a surface that also holds pixels decoded alone (see ``attached``)
            disp[av & ~attached(disp, av, do.edge_px)] = np.nan
        return disp

    disp_l, disp_r = _both(nt, lambda: smoothed("left"), lambda: smoothed("right"))
    clock.lap("dense_smooth")
    # each view must confirm the other's disparity (crop offsets cancel: both share x0); a single-view
    # pixel needs only not to be contradicted (the other camera may not see it)
    ok_l, ok_r = left_right_consistent(disp_l, disp_r, o.lr_tolerance_px)
    if only:
        ok_l |= unoccluded(disp_l, only["left"], disp_r, -1.0, o.lr_tolerance_px)
        ok_r |= unoccluded(disp_r, only["right"], disp_l, 1.0, o.lr_tolerance_px)
    disp_l[~ok_l] = np.nan
    disp_r[~ok_r] = np.nan
    clock.lap("fusion")
    crop_disp = {"left": disp_l, "right": disp_r}

    def dense_points(cam: str):
        # one pass over the crop: points, validity (positive disparity, beyond the near limit) and
        # the full-grid disparity
        xyz, valid, full = disparity_map_points(rect, crop_disp[cam], (y0, x0), cam, near)
        return DenseMaps(xyz, _texture_rgb(views[cam]["white"]), valid), full

    dense = per_view(dense_points)
    maps = {c: dense[c][0] for c in dense}
    disparity = {c: dense[c][1] for c in dense}
    clock.lap("dense_triangulate")
    disp_l = disparity["left"]
    if only:
        # a single-view left pixel is not averaged with the right map: at its partner column the
        # right camera sees another surface (the one occluding it) or nothing
        pair = disp_l.copy()
        pair[sl][only["left"]] = np.nan
        cloud = fuse_maps(maps, pair)
    else:
        cloud = fuse_maps(maps, disp_l)
    n_single = int(sum(np.count_nonzero(only[c] & (ok_l if c == "left" else ok_r)) for c in only))
    if only:
        # what the right camera alone saw is on no left pixel: append it
        extra = right_only_pixels(maps["right"].valid, disparity["right"], maps["left"].valid)
        if extra.size:
            R_ = maps["right"]
            cloud = PointCloud(np.concatenate([cloud.points, R_.xyz.reshape(-1, 3)[extra]]),
                               np.concatenate([cloud.colors, R_.texture.reshape(-1, 3)[extra]]),
                               np.concatenate([cloud.source, np.ones(extra.size, np.uint8)]))
    # the sparse cloud keeps the change-overs the dense map confirms (a wrong match there is an
    # isolated slip that the dense cleaning removed)
    xi = np.clip(np.rint(cross["left"].x).astype(np.int64), 0, w - 1)
    with np.errstate(invalid="ignore"):
        d_sp = cross["left"].x - cross["right"].x[np.maximum(match, 0)]
        confirmed = ok & (np.abs(disp_l[rows_l, xi] - d_sp) < 1.0)
    sparse = sparse_all[confirmed].astype(np.float32)
    clock.lap("fusion")
    clock.ms["total"] = sum(clock.ms.values())
    return FrameResult(frame.index, cloud, maps, sparse, axis, clock.ms, warnings, rect,
                       {"left": disp_l, "right": disparity["right"]}, projector, n_single)


def _box_union(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    # (x0, y0, x1, y1) end-exclusive boxes, (0, 0, 0, 0) when empty
    if a[2] <= a[0] or a[3] <= a[1]:
        return b
    if b[2] <= b[0] or b[3] <= b[1]:
        return a
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


def _plain(cross: Crossings, averaged: np.ndarray | None) -> np.ndarray:
    """(N,) bool: the change-overs on pixels whose signals were not averaged (all when none were)."""
    if averaged is None:
        return np.ones(len(cross), bool)
    xi = np.clip(np.rint(cross.x).astype(np.int64), 0, averaged.shape[1] - 1)
    return ~averaged[cross.rows, xi]


def _subset_labels(cross: Crossings, keep: np.ndarray) -> np.ndarray:
    """Fringe-curve labels linked among the ``keep`` change-overs only; the others get labels of their own."""
    rows = cross.rows[keep]
    start = np.zeros(cross.row_start.size, np.int64)
    np.cumsum(np.bincount(rows, minlength=cross.row_start.size - 1), out=start[1:])
    sub = link_fringe_curves(cross.x[keep], cross.polarity[keep], start)
    out = np.arange(len(cross), dtype=np.int64) + (int(sub.max()) + 1 if sub.size else 0)
    out[keep] = sub
    return out


def warm_up_frame(rig: Rig, channels: int = 1, dtype=np.uint8) -> StereoFrame:
    """A synthetic frame of the rig's size: a textured plane at 700 mm under vertical fringes, seen by
    both cameras (the right view shifted by the plane's disparity), with a dark strip.  No face is in
    it, so the modulation fallback runs, and it has matches for every later stage."""
    from .core.records import Triplet

    rng = np.random.default_rng(0)
    B = float(np.linalg.norm(rig.T))
    top = 255.0 if np.dtype(dtype) == np.uint8 else 65535.0
    trips = {}
    for cam in ("left", "right"):
        model = getattr(rig, cam)
        w, h = model.size
        shift = 0.0 if cam == "left" else float(model.K[0, 0]) * B / 700.0
        x = np.arange(w, dtype=np.float64)[None, :] + shift
        y = np.arange(h, dtype=np.float64)[:, None]
        # smooth texture that moves with the fringes (the same surface in both views)
        tex = 0.75 + 0.2 * np.sin(x / 37.0 + 0.3 * np.sin(y / 53.0)) * np.cos(y / 29.0 + x / 91.0)
        # and a dark strip, as hair is: its fringes are averaged (that kernel compiles here too)
        tex = np.where((x >= 0.1 * w) & (x < 0.25 * w), 0.02 * tex, tex)
        s = np.sin(2.0 * np.pi * x / 12.0) * np.ones((h, 1))
        imgs = [np.clip(top * tex * (0.5 + 0.4 * v) + rng.normal(0, 0.004 * top, (h, w)), 0, top).astype(dtype)
                for v in (s, -s, np.ones_like(s))]
        if channels == 3:
            imgs = [np.repeat(a[..., None], 3, axis=2) for a in imgs]
        trips[cam] = Triplet(*imgs)
    return StereoFrame(index=0, left=trips["left"], right=trips["right"])



def warm_up_kernels() -> None:
    """Compile (or load from the disk cache) the kernels ``warm_up_frame`` may not reach, so that the
    first real frames do not compile them: the projector-pencil ones on a tiny exact scene (a frontal
    wall under a pinhole projector; the plane fits no pencil, its fringe curves are straight lines),
    and the faint-fringe gates (at a low resolution the strip's averaged pixels may all be dropped
    before them)."""
    from .core.dense import HalfPeriodPhase

    model = ProjectorModel(direction=np.array([0.0, 1.0, 0.0]), point=np.array([-120.0, 0.0, 0.0]),
                           e1=np.array([0.0, 0.0, 1.0]), e2=np.array([1.0, 0.0, 0.0]),
                           coeffs=np.array([0.0, 1000.0, 4.0, 0.0]), order_rms=0.0, n_fringes=8)
    view = ViewGeometry(0.0, 180.0, 800.0, 320.0, 1.0, 0.0)
    q = np.arange(8.0)
    x = np.tile(800.0 * (-120.0 / 700.0 + q * 0.004) + 320.0, 2)
    pol = np.tile(np.where(q % 2 == 0, 1, -1).astype(np.int8), 2)
    cr = Crossings(x=x, polarity=pol, row_start=np.array([0, 8, 16], np.int64), slope=np.ones(16, np.float32))
    z = np.full(16, 700.0)
    pts = np.stack([(x - 320.0) * z / 800.0, np.repeat([-1.0, 0.0], 8) * z / 800.0, z], axis=1)
    mod = np.full((2, 400), 20.0, np.float32)
    orders = crossing_orders(model, pts, cr, mod, view, np.arange(16))
    psi = np.full((2, 400), np.nan, np.float32)
    seg = np.full((2, 400), -1, np.int32)
    phase = HalfPeriodPhase(psi, seg, np.ones((2, 400), np.float32), np.zeros((2, 400), np.int8))
    disp = projector_disparity(model, phase, orders, mod, 2.5, view, (100.0, 3000.0))
    match_with_projector(model, cr, cr, view, (-1000.0, 1000.0), rows=(0, 2))
    off_pencil_matches(model, pts * np.array([1.0, 1.0, 1.03]), np.arange(16), cr)  # points between planes
    only = np.zeros((2, 400), bool)
    unoccluded(disp, only, disp, -1.0, 0.5)
    right_only_pixels(only, disp, only)
    d = np.full((4, 4), 30.0)
    faint = np.zeros((4, 4), bool)
    faint[:, 2:] = True
    attached(d, faint)


class ScanReconstructor:
    """``reconstruct_frame`` for the frames of one scan: each frame's change-overs are matched against
    the projector pencil of the frame before (the projector is fixed to the rig), the first frame and
    any frame the pencil no longer fits search instead.  Call it as ``reconstruct_frame(rig, frame)``."""

    def __init__(self, options: ReconstructionOptions | None = None, depth_margin: float = 0.15) -> None:
        self.options = options or ReconstructionOptions()
        self.depth_margin = depth_margin
        self.pencil: ProjectorModel | None = None
        self.depth_mm: tuple[float, float] | None = None
        self._rig: Rig | None = None

    def __call__(self, rig: Rig, frame: StereoFrame, session_meta: dict | None = None) -> FrameResult:
        if rig is not self._rig:
            self.pencil, self.depth_mm, self._rig = None, None, rig
        hint = None
        if self.depth_mm is not None:
            # the subject moves little between frames: match near the last frame's depths (a few
            # candidates per change-over, not the whole row)
            hint = (self.depth_mm[0] * (1 - self.depth_margin), self.depth_mm[1] * (1 + self.depth_margin))
        result = reconstruct_frame(rig, frame, self.options, session_meta=session_meta, projector=self.pencil,
                                   depth_hint_mm=hint)
        if result.projector is not None:
            self.pencil = result.projector
        z = np.asarray(result.sparse, np.float64)[:, 2] if len(result.sparse) > 100 else None
        self.depth_mm = (float(np.percentile(z, 0.1)), float(np.percentile(z, 99.9))) if z is not None else None
        return result
