"""Region of interest: the face on the white image, else the region the projector lights well."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np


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
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_frac * m.size
    mask = keep[lab].astype(np.uint8)
    if mask.shape != full.shape:
        mask = cv2.resize(mask, (full.shape[1], full.shape[0]), interpolation=cv2.INTER_NEAREST)
    return mask.astype(bool) & (full > thr * 0.5)


@lru_cache(maxsize=1)
def _face_cascade():
    path = getattr(cv2, "data", None)
    if path is None:
        return None
    c = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    return None if c.empty() else c


def detect_face(white: np.ndarray, work_width_px: int = 240, min_weight: float = 1.0) -> tuple[int, int, int, int] | None:
    """Largest frontal face on a white image, (x0, y0, x1, y1) pixels, or None.

    white : (H, W) grey image.  The detector runs on a copy scaled to ``work_width_px`` wide.
    min_weight : least cascade level weight (confidence) of a detection that is believed.
    """
    cascade = _face_cascade()
    if cascade is None:
        return None
    img = np.asarray(white)
    if img.dtype != np.uint8:
        img = np.clip(img / max(float(img.max()), 1e-6) * 255.0, 0, 255).astype(np.uint8)
    s = min(1.0, work_width_px / img.shape[1])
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
    lit = modulation_mask(modulation, min_modulation=min_modulation)
    if rows is not None:
        lit[:max(0, rows[0])] = False
        lit[max(0, rows[1]):] = False
    method = "modulation"
    if use_face and lit.any():
        face = detect_face(white)
        if face is not None:
            x0, y0, x1, y1 = face
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            hw, hh = 0.5 * (x1 - x0) * head_scale[0], 0.5 * (y1 - y0) * head_scale[1]
            box = np.zeros_like(lit)
            box[max(0, int(cy - hh)):max(0, int(cy + hh)), max(0, int(cx - hw)):max(0, int(cx + hw))] = True
            if (lit & box).sum() > 0.3 * box.sum() * 0.5:
                lit = lit & box
                method = "face"
    if not lit.any():
        return Region(mask=lit, box=(0, 0, 0, 0), method="empty")
    ys, xs = np.nonzero(lit.any(axis=1))[0], np.nonzero(lit.any(axis=0))[0]
    return Region(mask=lit, box=(int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1), method=method)
