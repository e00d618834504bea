"""Region of interest: the face on the white image, else the region the projector lights well."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numba
import numpy as np

from .fusion import label_areas


@dataclass(frozen=True, eq=False)
class Region:
    """Where to reconstruct in one rectified view.

    mask : (H, W) bool.  box : (x0, y0, x1, y1) bounding box of the mask, pixels, end-exclusive.
    method : "face" (face detector, box grown to the head, cut by the modulation mask),
        "modulation" (lit region only) or "empty".
    """

    mask: np.ndarray
    box: tuple[int, int, int, int]
    method: str


def modulation_mask(modulation: np.ndarray, min_modulation: float = 4.0, rel_threshold: float = 0.04,
                    min_area_frac: float = 0.002) -> np.ndarray:
    """(H, W) bool: pixels where the fringe modulation ``Ia`` is high enough to decode.

    The threshold is the larger of ``min_modulation`` grey levels and ``rel_threshold`` times the
    98th percentile of the lit pixels, so it follows exposure.  Specks are removed and holes
    smaller than a fringe closed; connected parts under ``min_area_frac`` of the image are dropped.
    """
    full = np.asarray(modulation, np.float32)
    # the region is smooth at the scale of a fringe: find it at half resolution (4x less work)
    m = cv2.resize(full, (full.shape[1] // 2, full.shape[0] // 2), interpolation=cv2.INTER_AREA) \
        if min(full.shape) >= 64 else full
    lit = m > min_modulation
    if not lit.any():
        return np.zeros(full.shape, bool)
    thr = max(min_modulation, rel_threshold * float(np.percentile(m[lit][::7], 98)))
    mask = (m > thr).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    n, lab = cv2.connectedComponents(mask, connectivity=8)  # areas counted below: 6x cheaper than WithStats
    # back to full resolution as cv2.resize(INTER_NEAREST) picks pixels, in the same pass as the cut
    h, w = full.shape
    yi = np.minimum(np.floor(np.arange(h) * (1.0 / (h / m.shape[0]))).astype(np.int64), m.shape[0] - 1)
    xi = np.minimum(np.floor(np.arange(w) * (1.0 / (w / m.shape[1]))).astype(np.int64), m.shape[1] - 1)
    out = np.empty(full.shape, np.bool_)
    _big_parts_upsampled(lab, n, float(min_area_frac * m.size), full, np.float32(thr * 0.5), yi, xi, out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _big_parts_upsampled(lab, n, min_area, full, thr, yi, xi, out):
    # out = (part of lab at least min_area large, picked at (yi, xi)) & (full > thr)
    area = label_areas(lab, n)
    keep = np.empty(n, np.bool_)
    for i in range(n):
        keep[i] = i > 0 and area[i] >= min_area
    w = out.shape[1]
    ks = np.empty(lab.shape[1], np.bool_)
    kept = np.empty(w, np.bool_)  # the kept-part flags of the source row, at full width
    prev = -1
    for y in range(out.shape[0]):
        if yi[y] != prev:
            prev = yi[y]
            for i in range(lab.shape[1]):
                ks[i] = keep[lab[prev, i]]
            for x in range(w):
                kept[x] = ks[xi[x]]
        for x in range(w):
            out[y, x] = kept[x] & (full[y, x] > thr)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _to_uint8(img, top, out):
    # np.clip(img / top * 255, 0, 255).astype(np.uint8) in float32, as numpy computes it, in one pass
    for y in range(img.shape[0]):
        for x in range(img.shape[1]):
            v = np.float32(img[y, x]) / top * np.float32(255.0)
            out[y, x] = np.uint8(min(max(v, np.float32(0.0)), np.float32(255.0)))


@lru_cache(maxsize=1)
def _face_cascade():
    path = getattr(cv2, "data", None)
    if path is None:
        return None
    c = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    return None if c.empty() else c


def detect_face(white: np.ndarray, work_width_px: int = 200, min_weight: float = 1.0) -> tuple[int, int, int, int] | None:
    """Largest frontal face on a white image, (x0, y0, x1, y1) pixels, or None.

    white : (H, W) grey image.  The detector runs on a copy scaled to ``work_width_px`` wide (200: an
    integer factor of the usual widths, cv2's fast area path; still twice the 24 px window for a face
    of 1/8 of the frame).
    min_weight : least cascade level weight (confidence) of a detection that is believed.
    """
    cascade = _face_cascade()
    if cascade is None:
        return None
    img = np.asarray(white)
    s = min(1.0, work_width_px / img.shape[1])
    if img.dtype == np.float32 and img.ndim == 2:
        # averaged down first, then scaled to uint8: the conversion runs on the small copy only
        top = np.float32(max(float(img.max()), 1e-6))
        f = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else img
        small = np.empty(f.shape, np.uint8)
        _to_uint8(f, top, small)
    else:
        if img.dtype != np.uint8:
            img = np.clip(img / max(float(img.max()), 1e-6) * 255.0, 0, 255).astype(np.uint8)
        small = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else img
    small = cv2.equalizeHist(small)
    side = max(24, small.shape[1] // 8)  # a face nearer than 1/8 of the frame is not the subject
    faces, _, weights = cascade.detectMultiScale3(small, scaleFactor=1.15, minNeighbors=4, minSize=(side, side),
                                                  outputRejectLevels=True)
    # a weak detection is a false face in smooth texture (seen on a blotchy plane: weight < 0, where
    # faces score 5-9): taking it would cut a plane or a bust down to a wrong head box
    faces = [f for f, wt in zip(faces, np.asarray(weights).reshape(-1)) if wt >= min_weight]
    if len(faces) == 0:
        return None
    x, y, w, h = max(faces, key=lambda f: f[2] * f[3])
    return int(x / s), int(y / s), int((x + w) / s), int((y + h) / s)


def region_of_interest(white: np.ndarray, modulation: np.ndarray, use_face: bool = True,
                       head_scale: tuple[float, float] = (2.2, 2.6), min_modulation: float = 4.0,
                       rows: tuple[int, int] | None = None) -> Region:
    """Where to reconstruct: the lit region, cut to the head when a face is found.

    white, modulation : (H, W) rectified white image and fringe modulation, grey levels.
    head_scale : (width, height) factors growing the detector's face box to the whole head.
    rows : optional (y0, y1): keep only these rows (the other view's head rows, on a rectified pair).
    """
    lit = keep_rows(modulation_mask(modulation, min_modulation=min_modulation), rows)
    face = detect_face(white) if use_face and lit.any() else None
    return region_from(lit, face, head_scale)


def finite_box(values: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) bounding box of the finite entries of a 2-D array, end-exclusive; (0, 0, 0, 0) when none."""
    return tuple(int(v) for v in _finite_box_kernel(np.asarray(values)))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _finite_box_kernel(a):
    # each row is scanned from both ends up to its first finite value only
    h, w = a.shape
    x0, y0, x1, y1 = w, h, 0, 0
    for y in range(h):
        lo = 0
        while lo < w and not np.isfinite(a[y, lo]):
            lo += 1
        if lo == w:
            continue
        hi = w - 1
        while not np.isfinite(a[y, hi]):
            hi -= 1
        x0, x1 = min(x0, lo), max(x1, hi + 1)
        y0, y1 = min(y0, y), y + 1
    if y1 == 0:
        return 0, 0, 0, 0
    return x0, y0, x1, y1


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) bounding box of a bool mask, end-exclusive; (0, 0, 0, 0) when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return 0, 0, 0, 0
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def keep_rows(mask: np.ndarray, rows: tuple[int, int] | None) -> np.ndarray:
    """The mask with everything outside rows (y0, y1) cleared (a copy); the mask itself when rows is None."""
    if rows is None:
        return mask
    out = mask.copy()
    out[:max(0, rows[0])] = False
    out[max(0, rows[1]):] = False
    return out


def region_from(lit: np.ndarray, face: tuple[int, int, int, int] | None = None,
                head_scale: tuple[float, float] = (2.2, 2.6)) -> Region:
    """The region of a modulation mask (see :func:`modulation_mask`), cut to the head around a face box.

    lit : (H, W) bool.  face : (x0, y0, x1, y1) from :func:`detect_face`, or None.  The head box
    (the face box grown by ``head_scale``) is used when the lit region fills enough of it.
    """
    method = "modulation"
    if face is not None and lit.any():
        x0, y0, x1, y1 = face
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        hw, hh = 0.5 * (x1 - x0) * head_scale[0], 0.5 * (y1 - y0) * head_scale[1]
        head = (slice(max(0, int(cy - hh)), max(0, int(cy + hh))), slice(max(0, int(cx - hw)), max(0, int(cx + hw))))
        inside = lit[head]  # its size is the head box's area within the image
        if np.count_nonzero(inside) > 0.3 * inside.size * 0.5:
            cut = np.zeros_like(lit)
            cut[head] = inside
            lit = cut
            method = "face"
    box = mask_box(lit)
    if box[2] == 0:
        return Region(mask=lit, box=box, method="empty")
    return Region(mask=lit, box=box, method=method)
