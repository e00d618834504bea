"""Stereo calibration from board views, and the projector's response from a grey ramp.

Pure: images and detections in, camera models, rotations and reports out (no files, clocks or
viewer calls). The workflow around it (folders, live capture, rig.json) is in
``fringescan.calibration``.

Boards
    ``Checkerboard(cols, rows, square_mm)``: ``cols x rows`` *inner* corners. Corner ``(c, r)`` is
    number ``r * cols + c`` at board point ``(c * square_mm, r * square_mm, 0)``; the board's z axis
    points away from a camera that sees its printed side. The square whose corners are inner
    corners 0, 1, cols and cols + 1 is black. A checkerboard seen in two cameras must be
    asymmetric (``cols != rows`` and ``cols + rows`` odd, e.g. 9x6) so that both cameras number its
    corners the same way.
    ``CharucoSpec(squares_x, squares_y, square_mm, marker_mm, dictionary)``: OpenCV's ChArUco board
    (origin at the board's top-left outer corner); its markers name every corner, so partial views
    count.

Calibration
    ``calibrate_stereo`` calibrates each camera alone (``cv2.calibrateCamera``, rejecting views whose
    reprojection error is an outlier), then the pair (``cv2.stereoCalibrate`` with the intrinsics
    fixed, outlier views rejected again, then a joint refinement of all parameters), and reports
    per-view and overall RMS reprojection error, epipolar error and image coverage.

Projector response
    ``fit_response(levels, signal)`` turns the mean camera signal at each commanded grey level into a
    monotone 256-entry response LUT (entry i: emitted intensity 0..1 when i/255 is asked): black
    level subtracted, normalised by level 255, weighted isotonic regression, then monotone cubic
    (PCHIP) interpolation.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from fringescan.core.rig import CameraModel, Rig

ARUCO_DICTIONARIES = tuple(n for n in dir(cv2.aruco) if n.startswith("DICT_"))


# --------------------------------------------------------------------------------------- boards
@dataclass(frozen=True)
class Checkerboard:
    """A checkerboard of ``cols x rows`` inner corners, ``square_mm`` apart."""

    cols: int
    rows: int
    square_mm: float

    def __post_init__(self) -> None:
        if int(self.cols) != self.cols or int(self.rows) != self.rows or min(self.cols, self.rows) < 3:
            raise ValueError(f"board: need at least 3x3 inner corners, got {self.cols}x{self.rows}")
        if not (np.isfinite(self.square_mm) and self.square_mm > 0):
            raise ValueError(f"square_mm must be > 0, got {self.square_mm}")

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def asymmetric(self) -> bool:
        """True when no rotation maps the board onto itself (the corner numbering is unique)."""
        return self.cols != self.rows and (self.cols + self.rows) % 2 == 1

    def object_points(self) -> np.ndarray:
        """(cols * rows, 3) float32 board points of the inner corners, mm, row-major."""
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        pts = np.stack([c.ravel(), r.ravel(), np.zeros(c.size)], axis=1) * self.square_mm
        return pts.astype(np.float32)

    def albedo(self, u_mm: np.ndarray, v_mm: np.ndarray, margin_squares: float = 1.0) -> np.ndarray:
        """Printed reflectance at board points: 1 white, 0 black, NaN off the sheet.

        The sheet extends ``margin_squares`` white squares beyond the outer squares (the white
        border corner detectors need). u_mm, v_mm : same-shape float arrays, board frame.
        """
        inv = 1.0 / self.square_mm
        a = np.floor(u_mm * inv)
        b = np.floor(v_mm * inv)
        inside = (a >= -1) & (a <= self.cols - 1) & (b >= -1) & (b <= self.rows - 1)
        # (a + b) even: black; the white border around the squares stays 1
        white = ((a + b).astype(np.int64) & 1).astype(np.float64)
        out = np.where(inside, white, 1.0)
        lo = -(1.0 + margin_squares)
        sheet = (a >= lo) & (a < self.cols + margin_squares) & (b >= lo) & (b < self.rows + margin_squares)
        return np.where(sheet, out, np.nan)

    def sheet_extent_mm(self, margin_squares: float = 1.0) -> tuple[float, float, float, float]:
        """(u_min, u_max, v_min, v_max) of the printed sheet, mm."""
        s = self.square_mm
        return (-(1 + margin_squares) * s, (self.cols + margin_squares) * s,
                -(1 + margin_squares) * s, (self.rows + margin_squares) * s)


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board of ``squares_x x squares_y`` squares; markers from ``dictionary``."""

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False

    def __post_init__(self) -> None:
        if min(self.squares_x, self.squares_y) < 3:
            raise ValueError(f"charuco: need at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not (self.square_mm > 0 and 0 < self.marker_mm < self.square_mm):
            raise ValueError(f"charuco: need 0 < marker_mm < square_mm, got marker_mm={self.marker_mm}, "
                             f"square_mm={self.square_mm}")
        if self.dictionary not in ARUCO_DICTIONARIES:
            raise ValueError(f"charuco dictionary {self.dictionary!r} unknown; one of {', '.join(ARUCO_DICTIONARIES)}")
        n_markers = (self.squares_x * self.squares_y) // 2
        dict_size = int(self.dictionary.rsplit("_", 1)[-1]) if self.dictionary.rsplit("_", 1)[-1].isdigit() else None
        if dict_size is not None and n_markers > dict_size:
            raise ValueError(f"charuco: {n_markers} markers do not fit in {self.dictionary} ({dict_size} markers)")

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), float(self.square_mm),
                                       float(self.marker_mm), d)
        board.setLegacyPattern(self.legacy_pattern)
        return board

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) float32 board points of the chessboard corners, mm, indexed by corner id."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float32).reshape(-1, 3)

    def image(self, px_per_mm: float) -> np.ndarray:
        """(H, W) uint8 image of the whole board, ``px_per_mm`` pixels per mm, origin top-left."""
        w = round(self.squares_x * self.square_mm * px_per_mm)
        h = round(self.squares_y * self.square_mm * px_per_mm)
        return self.cv_board().generateImage((w, h), marginSize=0, borderBits=1)


Board = Checkerboard | CharucoSpec


def parse_board(spec: str, square_mm: float, *, charuco: bool = False, marker_mm: float | None = None,
                dictionary: str = "DICT_5X5_100") -> Board:
    """Board from the command line: ``"9x6"`` inner corners, or ``"7x5"`` squares with ``charuco``."""
    try:
        a, b = (int(v) for v in spec.lower().split("x"))
    except ValueError:
        raise ValueError(f"board size {spec!r} must be COLSxROWS, e.g. 9x6") from None
    if charuco:
        if marker_mm is None:
            raise ValueError("--charuco needs --marker-mm")
        return CharucoSpec(a, b, float(square_mm), float(marker_mm), dictionary)
    return Checkerboard(a, b, float(square_mm))


# ------------------------------------------------------------------------------------ detection
@dataclass(frozen=True, eq=False)
class Detection:
    """The board found in one image.

    corners : (N, 2) float32 pixels.  ids : (N,) int32 corner numbers on the board.
    object_points : (N, 3) float32 board points, mm.  image_size : (width, height).
    """

    corners: np.ndarray
    ids: np.ndarray
    object_points: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.ids.size)


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 gray of an 8/16-bit gray or RGB image (16-bit scaled by its bit range)."""
    img = np.asarray(image)
    if img.ndim == 3:
        if img.shape[2] != 3:
            raise ValueError(f"image must be (H, W) or (H, W, 3), got {img.shape}")
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ValueError(f"image must be uint8 or uint16, got {img.dtype}")
    return img


def detect_board(image: np.ndarray, board: Board) -> Detection | None:
    """Find the board's corners in one image with sub-pixel accuracy; None when it is not there.

    image : (H, W) or (H, W, 3) uint8/uint16. A checkerboard must show all its inner corners
    (numbering made canonical); a ChArUco board any 6 or more.
    """
    gray = to_gray(image)
    size = (gray.shape[1], gray.shape[0])
    if isinstance(board, Checkerboard):
        pattern = (board.cols, board.rows)
        # Search a half-size copy of large images: a failed search costs 7 s at 1600x1200 and 1 s
        # at half size; the corners are refined at full size below, so nothing is lost.
        scale = 2 if min(size) >= 900 else 1
        search = cv2.resize(gray, None, fx=1 / scale, fy=1 / scale, interpolation=cv2.INTER_AREA) if scale > 1 else gray
        # The classic detector is fast (5 ms at 800x600) and, refined below, the most accurate on
        # the simulator (0.045 px RMS against 0.050 for the sector-based detector's own refinement);
        # the sector-based one finds boards it misses (blur, strong perspective).
        found, corners = cv2.findChessboardCorners(
            search, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
        if not found:
            found, corners = cv2.findChessboardCornersSB(search, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found or corners is None or len(corners) != board.n_corners:
            return None
        corners = (corners.astype(np.float32) + 0.5) * scale - 0.5  # pixel centres at integers
        g = corners.reshape(board.rows, board.cols, 2)
        spacing = min(np.linalg.norm(np.diff(g, axis=0), axis=2).min(), np.linalg.norm(np.diff(g, axis=1), axis=2).min())
        half = int(np.clip(round(0.35 * spacing), 2, 12))  # window inside one square: no other corner
        corners = cv2.cornerSubPix(gray, corners.astype(np.float32), (half, half), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-5))
        grid = canonical_corner_grid(gray, corners.reshape(board.rows, board.cols, 2))
        if grid is None:
            return None
        ids = np.arange(board.n_corners, dtype=np.int32)
        return Detection(grid.reshape(-1, 2).astype(np.float32), ids, board.object_points(), size)
    if isinstance(board, CharucoSpec):
        detector = cv2.aruco.CharucoDetector(board.cv_board())
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < 6:
            return None
        ids = ids.reshape(-1).astype(np.int32)
        order = np.argsort(ids)
        ids, corners = ids[order], corners.reshape(-1, 2)[order].astype(np.float32)
        # Refine with a window matched to the square size (the detector's default is 3 px).
        row, col = np.divmod(ids, board.squares_x - 1)
        nxt = np.nonzero((np.diff(row) == 0) & (np.diff(col) == 1))[0]
        if nxt.size:
            spacing = float(np.min(np.linalg.norm(corners[nxt + 1] - corners[nxt], axis=1)))
            # stay inside the white gap between a corner and the nearest marker's black border
            gap_px = 0.5 * (board.square_mm - board.marker_mm) * spacing / board.square_mm
            half = int(np.clip(round(min(0.35 * spacing, 0.8 * gap_px)), 2, 12))
            corners = cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2), (half, half), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-5)).reshape(-1, 2)
        return Detection(corners, ids, board.object_points()[ids], size)
    raise TypeError(f"board must be a Checkerboard or CharucoSpec, got {type(board).__name__}")


def canonical_corner_grid(gray: np.ndarray, grid: np.ndarray) -> np.ndarray | None:
    """Renumber a detected (rows, cols, 2) corner grid to the board's own numbering.

    A detector may return the corners mirrored or turned by 180 degrees. The board's axes, seen
    from its printed side, have the same handedness as the image axes, which fixes a mirror; the
    colour of the square between the first four corners (black) fixes the half turn.
    """
    g = np.asarray(grid, dtype=np.float64)
    ex, ey = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    if ex[0] * ey[1] - ex[1] * ey[0] < 0:
        g = g[::-1]
    # Mean of the first square (bilinear patch inside the four corners) against its neighbours.
    def square_mean(i: int, j: int) -> float:
        quad = np.array([g[i, j], g[i, j + 1], g[i + 1, j + 1], g[i + 1, j]], dtype=np.float32)
        mask = np.zeros(gray.shape, np.uint8)
        shrunk = (quad - quad.mean(0)) * 0.6 + quad.mean(0)  # stay clear of the edges
        cv2.fillConvexPoly(mask, np.round(shrunk * 16).astype(np.int32), 1, shift=4)
        vals = gray[mask > 0]
        return float(vals.mean()) if vals.size else np.nan
    first, nxt = square_mean(0, 0), square_mean(0, 1)
    if not (np.isfinite(first) and np.isfinite(nxt)) or abs(first - nxt) < 3:
        return None  # cannot tell the colours apart: do not guess a numbering
    if first > nxt:  # first square white: the grid is turned by 180 degrees
        g = g[::-1, ::-1]
    return g


def board_motion_px(previous: Detection | None, current: Detection) -> float:
    """Largest displacement of a corner seen in both detections, px (inf if none is shared)."""
    if previous is None:
        return float("inf")
    common, ia, ib = np.intersect1d(previous.ids, current.ids, return_indices=True)
    if common.size == 0:
        return float("inf")
    return float(np.max(np.linalg.norm(previous.corners[ia] - current.corners[ib], axis=1)))


def view_novelty_px(accepted: Sequence[Detection], current: Detection) -> float:
    """Mean corner distance from ``current`` to the nearest accepted view, px (inf if none).

    Large when the board moved or tilted since every accepted view: a proxy for new information.
    """
    best = float("inf")
    for det in accepted:
        common, ia, ib = np.intersect1d(det.ids, current.ids, return_indices=True)
        if common.size == 0:
            continue
        best = min(best, float(np.mean(np.linalg.norm(det.corners[ia] - current.corners[ib], axis=1))))
    return best


# ------------------------------------------------------------------------------------- coverage
def coverage_map(detections: Sequence[Detection | None], image_size: tuple[int, int],
                 cells: tuple[int, int] = (8, 6)) -> np.ndarray:
    """How many board corners fall in each cell of a ``cells = (nx, ny)`` grid over the image.

    Returns (ny, nx) int32 counts; cells that stay 0 are image regions no view constrains.
    """
    nx, ny = int(cells[0]), int(cells[1])
    if nx < 1 or ny < 1:
        raise ValueError(f"cells must be >= 1, got {cells}")
    w, h = image_size
    counts = np.zeros((ny, nx), np.int32)
    for det in detections:
        if det is None or len(det) == 0:
            continue
        cx = np.clip((det.corners[:, 0] / w * nx).astype(int), 0, nx - 1)
        cy = np.clip((det.corners[:, 1] / h * ny).astype(int), 0, ny - 1)
        np.add.at(counts, (cy, cx), 1)
    return counts


def new_coverage_cells(counts: np.ndarray, detection: Detection, image_size: tuple[int, int]) -> int:
    """How many empty cells of ``counts`` (a ``coverage_map``) ``detection`` would fill."""
    ny, nx = counts.shape
    mine = coverage_map([detection], image_size, (nx, ny))
    return int(np.count_nonzero((mine > 0) & (counts == 0)))


# ---------------------------------------------------------------------------------- calibration
@dataclass(frozen=True)
class CalibrationOptions:
    """How ``calibrate_stereo`` fits and which views it throws out.

    outlier_factor : a view is an outlier when its RMS error exceeds this many times the median.
    min_outlier_rms_px : never reject a view whose RMS error is below this, px.
    max_view_rms_px : always reject a view whose RMS error is above this, px.
    min_views : fewest stereo views left after rejection before it gives up.
    fix_k3 : fit only k1, k2, p1, p2 (for narrow lenses where k3 is noise).
    rational : fit the 8-coefficient rational model.
    joint_refine : after the stereo fit with fixed intrinsics, refine everything together.
    coverage_cells : (nx, ny) grid for the coverage report.
    """

    outlier_factor: float = 3.0
    min_outlier_rms_px: float = 0.3
    max_view_rms_px: float = 2.0
    min_views: int = 5
    min_corners: int = 6
    fix_k3: bool = False
    rational: bool = False
    joint_refine: bool = True
    coverage_cells: tuple[int, int] = (8, 6)


@dataclass(frozen=True)
class ViewReport:
    """One board view: per-camera and stereo RMS reprojection error (px), and its fate."""

    name: str
    corners_left: int
    corners_right: int
    rms_left_px: float
    rms_right_px: float
    rms_stereo_px: float
    epipolar_rms_px: float
    used: bool
    reason: str = ""


@dataclass(frozen=True, eq=False)
class CalibrationReport:
    """What the calibration achieved.

    rms_*_px : overall RMS reprojection error of the final fit over the views used, px.
    epipolar_rms_px, epipolar_max_px : distance of each corner from the epipolar line of its match
    in the other image (undistorted, symmetric), px.
    coverage_left, coverage_right : fraction of coverage cells holding a corner of a used view;
    coverage_map_left/right : (ny, nx) int32 corner counts per cell.
    """

    views: tuple[ViewReport, ...]
    rms_left_px: float
    rms_right_px: float
    rms_stereo_px: float
    epipolar_rms_px: float
    epipolar_max_px: float
    coverage_left: float
    coverage_right: float
    coverage_map_left: np.ndarray
    coverage_map_right: np.ndarray
    warnings: tuple[str, ...] = ()

    @property
    def n_used(self) -> int:
        return sum(v.used for v in self.views)

    def lines(self) -> list[str]:
        """The report as text lines for a terminal."""
        out = [f"{'view':<14}{'corners L/R':>12}{'rms L':>8}{'rms R':>8}{'stereo':>8}{'epi':>8}  status"]
        for v in self.views:
            f = lambda x: f"{x:8.3f}" if np.isfinite(x) else f"{'-':>8}"
            status = "used" if v.used else f"rejected: {v.reason}"
            out.append(f"{v.name:<14}{v.corners_left:>6}/{v.corners_right:<5}{f(v.rms_left_px)}"
                       f"{f(v.rms_right_px)}{f(v.rms_stereo_px)}{f(v.epipolar_rms_px)}  {status}")
        out.append(f"views used {self.n_used}/{len(self.views)}; RMS reprojection left {self.rms_left_px:.3f} px, "
                   f"right {self.rms_right_px:.3f} px, stereo {self.rms_stereo_px:.3f} px")
        out.append(f"epipolar error RMS {self.epipolar_rms_px:.3f} px, max {self.epipolar_max_px:.3f} px")
        out.append(f"coverage left {100 * self.coverage_left:.0f}%, right {100 * self.coverage_right:.0f}% "
                   f"of {self.coverage_map_left.shape[1]}x{self.coverage_map_left.shape[0]} cells")
        out.extend(f"warning: {w}" for w in self.warnings)
        return out


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """The calibrated pair (``rig``, world = left camera frame, mm) and its report."""

    rig: Rig
    report: CalibrationReport


def _dist_flags(options: CalibrationOptions) -> int:
    flags = 0
    if options.fix_k3:
        flags |= cv2.CALIB_FIX_K3
    if options.rational:
        flags |= cv2.CALIB_RATIONAL_MODEL
    return flags


def _outliers(errors: np.ndarray, options: CalibrationOptions) -> np.ndarray:
    """Boolean mask of outlier views from per-view RMS errors (px)."""
    med = float(np.median(errors))
    limit = min(max(options.outlier_factor * med, options.min_outlier_rms_px), options.max_view_rms_px)
    return errors > limit


def _calibrate_one(dets: list[Detection], image_size: tuple[int, int], options: CalibrationOptions):
    obj = [d.object_points.reshape(-1, 1, 3) for d in dets]
    img = [d.corners.reshape(-1, 1, 2) for d in dets]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    flags = _dist_flags(options)
    rms, K, dist, _, _, _, _, per_view = cv2.calibrateCameraExtended(
        obj, img, image_size, None, None, flags=flags, criteria=crit)
    return float(rms), K, dist.reshape(-1), per_view.reshape(-1)


def calibrate_camera(detections: Sequence[Detection], image_size: tuple[int, int],
                     options: CalibrationOptions | None = None, names: Sequence[str] | None = None,
                     camera: str = "camera"):
    """Calibrate one camera, rejecting outlier views until none is left.

    Returns (CameraModel, per_view_rms (len(detections),) float64 px of the final fit (NaN for
    rejected views, their error at rejection time in ``rejected``), rejected: dict index -> reason).
    """
    options = options or CalibrationOptions()
    names = list(names) if names is not None else [str(i) for i in range(len(detections))]
    active = list(range(len(detections)))
    rejected: dict[int, str] = {}
    for round_ in range(10):
        if len(active) < max(3, options.min_views):
            raise ValueError(_too_few(f"board views for the {camera} camera", len(active),
                                      max(3, options.min_views), names, rejected))
        _, K, dist, per_view = _calibrate_one([detections[i] for i in active], image_size, options)
        bad = _outliers(per_view, options)
        if not bad.any() or round_ == 9:
            break
        for i, e in zip(np.array(active)[bad], per_view[bad]):
            rejected[int(i)] = f"{camera} reprojection {e:.2f} px is an outlier (median {np.median(per_view):.2f} px)"
        active = [i for i, b in zip(active, bad) if not b]
    errs = np.full(len(detections), np.nan)
    errs[active] = per_view
    return CameraModel(K, dist, image_size), errs, rejected


def _common(a: Detection, b: Detection) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    _, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    return a.object_points[ia], a.corners[ia], b.corners[ib]


def epipolar_errors_px(left: CameraModel, right: CameraModel, R: np.ndarray, T: np.ndarray,
                       pts_left: np.ndarray, pts_right: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance of matched pixels, px: (N,) float64.

    pts_left, pts_right : (N, 2) pixels, distorted (as detected). Each point's distance from the
    epipolar line of its match, in its own image, averaged over both images.
    """
    def norm(cam: CameraModel, p: np.ndarray) -> np.ndarray:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        n = cv2.undistortPoints(np.asarray(p, np.float64).reshape(-1, 1, 2), cam.K, cam.dist, None, None, None, crit)
        return np.concatenate([n.reshape(-1, 2), np.ones((n.shape[0], 1))], axis=1)
    xl, xr = norm(left, pts_left), norm(right, pts_right)
    t = np.asarray(T, np.float64)
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ np.asarray(R, np.float64)
    lr = xl @ E.T  # lines in the right image: xr . (E xl) = 0
    ll = xr @ E    # lines in the left image
    alg = np.sum(xr * lr, axis=1)
    d_right = np.abs(alg) / np.hypot(lr[:, 0], lr[:, 1]) * np.sqrt(right.K[0, 0] * right.K[1, 1])
    d_left = np.abs(alg) / np.hypot(ll[:, 0], ll[:, 1]) * np.sqrt(left.K[0, 0] * left.K[1, 1])
    return 0.5 * (d_left + d_right)


def calibrate_stereo(left: Sequence[Detection | None], right: Sequence[Detection | None],
                     image_size_left: tuple[int, int], image_size_right: tuple[int, int] | None = None,
                     *, names: Sequence[str] | None = None,
                     options: CalibrationOptions | None = None) -> StereoCalibration:
    """Calibrate the stereo pair from board views.

    left, right : per view, the board detected in that camera's image or None (not found).
        Views seen by one camera only still help that camera's intrinsics.
    image_size_left, image_size_right : (width, height) px.
    names : per view, a name for the report (default its number).

    Returns ``StereoCalibration`` (rig with ``X_right = R @ X_left + T``, mm as the board's units).
    Raises ValueError when too few views remain, naming the views and why each was rejected.
    """
    options = options or CalibrationOptions()
    n = len(left)
    if len(right) != n:
        raise ValueError(f"left has {n} views but right has {len(right)}")
    names = [str(v) for v in names] if names is not None else [f"{i:03d}" for i in range(n)]
    if len(names) != n:
        raise ValueError(f"names has {len(names)} entries for {n} views")
    size_l = tuple(int(v) for v in image_size_left)
    size_r = tuple(int(v) for v in (image_size_right or image_size_left))
    reason: dict[int, str] = {}

    def usable(side: str, dets: Sequence[Detection | None]) -> list[int]:
        keep = []
        for i, d in enumerate(dets):
            if d is None:
                reason.setdefault(i, f"board not found in the {side} image")
            elif len(d) < options.min_corners:
                reason.setdefault(i, f"only {len(d)} corners in the {side} image (need {options.min_corners})")
            else:
                keep.append(i)
        return keep

    idx_l, idx_r = usable("left", left), usable("right", right)
    if len(idx_l) < options.min_views or len(idx_r) < options.min_views:
        raise ValueError(_too_few("board views", min(len(idx_l), len(idx_r)), options.min_views, names, reason))
    cam_l, err_l_sub, rej_l = calibrate_camera([left[i] for i in idx_l], size_l, options,
                                               [names[i] for i in idx_l], "left")
    cam_r, err_r_sub, rej_r = calibrate_camera([right[i] for i in idx_r], size_r, options,
                                               [names[i] for i in idx_r], "right")
    err_l = np.full(n, np.nan)
    err_l[idx_l] = err_l_sub
    err_r = np.full(n, np.nan)
    err_r[idx_r] = err_r_sub
    for sub, why in rej_l.items():
        reason.setdefault(idx_l[sub], why)
    for sub, why in rej_r.items():
        reason.setdefault(idx_r[sub], why)

    stereo = [i for i in range(n) if i not in reason]
    for i in list(stereo):
        if len(_common(left[i], right[i])[0]) < options.min_corners:
            reason[i] = "too few corners seen by both cameras"
            stereo.remove(i)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    per_view_stereo = np.full(n, np.nan)
    for round_ in range(10):
        if len(stereo) < options.min_views:
            raise ValueError(_too_few("stereo views", len(stereo), options.min_views, names, reason))
        obj, pl, pr = zip(*(_common(left[i], right[i]) for i in stereo))
        obj = [o.reshape(-1, 1, 3) for o in obj]
        pl = [p.reshape(-1, 1, 2) for p in pl]
        pr = [p.reshape(-1, 1, 2) for p in pr]
        rms, K1, d1, K2, d2, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
            obj, pl, pr, cam_l.K.copy(), cam_l.dist.copy(), cam_r.K.copy(), cam_r.dist.copy(), size_l,
            None, None, flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit)
        # per_view : (n, 2) RMS in the left and right image; one number per view.
        e = np.sqrt(np.mean(np.asarray(per_view).reshape(-1, 2) ** 2, axis=1))
        bad = _outliers(e, options)
        if not bad.any() or round_ == 9:
            break
        med = float(np.median(e))
        for i, ei in zip(np.array(stereo)[bad], e[bad]):
            reason[int(i)] = f"stereo reprojection {ei:.2f} px is an outlier (median {med:.2f} px)"
        stereo = [i for i, b in zip(stereo, bad) if not b]

    if options.joint_refine:
        flags = cv2.CALIB_USE_INTRINSIC_GUESS | _dist_flags(options)
        rms, K1, d1, K2, d2, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
            obj, pl, pr, K1, d1, K2, d2, size_l, R, T, flags=flags | cv2.CALIB_USE_EXTRINSIC_GUESS,
            criteria=crit)
        e = np.sqrt(np.mean(np.asarray(per_view).reshape(-1, 2) ** 2, axis=1))
        cam_l = CameraModel(K1, d1.reshape(-1), size_l)
        cam_r = CameraModel(K2, d2.reshape(-1), size_r)
    per_view_stereo[stereo] = e
    R = np.asarray(R, np.float64)
    T = np.asarray(T, np.float64).reshape(3)
    # Project R onto SO(3): stereoCalibrate's R is a rotation to ~1e-15, Rig checks 1e-6.
    u, _, vt = np.linalg.svd(R)
    R = u @ vt

    epi_all, views = [], []
    for i in range(n):
        epi = np.nan
        if left[i] is not None and right[i] is not None:
            _, a, b = _common(left[i], right[i])
            if len(a):
                ev = epipolar_errors_px(cam_l, cam_r, R, T, a, b)
                epi = float(np.sqrt(np.mean(ev ** 2)))
                if i in stereo:
                    epi_all.append(ev)
        views.append(ViewReport(names[i], len(left[i]) if left[i] is not None else 0,
                                len(right[i]) if right[i] is not None else 0,
                                float(err_l[i]), float(err_r[i]), float(per_view_stereo[i]), epi,
                                i in stereo, reason.get(i, "")))
    epi_all = np.concatenate(epi_all)
    used_l = [left[i] for i in stereo]
    used_r = [right[i] for i in stereo]
    cov_l = coverage_map(used_l, size_l, options.coverage_cells)
    cov_r = coverage_map(used_r, size_r, options.coverage_cells)
    warnings = []
    for side, cov in (("left", cov_l), ("right", cov_r)):
        frac = np.count_nonzero(cov) / cov.size
        if frac < 0.6:
            warnings.append(f"{side} image coverage only {100 * frac:.0f}%: show the board near the image "
                            f"edges and corners too (distortion is extrapolated there)")
    rms_l = float(np.sqrt(np.nanmean(err_l[stereo] ** 2)))
    rms_r = float(np.sqrt(np.nanmean(err_r[stereo] ** 2)))
    report = CalibrationReport(tuple(views), rms_l, rms_r, float(rms), float(np.sqrt(np.mean(epi_all ** 2))),
                               float(epi_all.max()), np.count_nonzero(cov_l) / cov_l.size,
                               np.count_nonzero(cov_r) / cov_r.size, cov_l, cov_r, tuple(warnings))
    return StereoCalibration(Rig(cam_l, cam_r, R, T), report)


def _too_few(what: str, have: int, need: int, names: Sequence[str], reason: Mapping[int, str]) -> str:
    lines = [f"only {have} usable {what} (need at least {need})"]
    lines += [f"  view {names[i]}: {why}" for i, why in sorted(reason.items())]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- projector response
def isotonic(y: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares non-decreasing fit of ``y`` (pool adjacent violators): (n,) float64."""
    y = np.asarray(y, np.float64)
    w = np.ones_like(y) if w is None else np.asarray(w, np.float64)
    vals, wts, lens = [], [], []
    for yi, wi in zip(y, w):
        vals.append(yi)
        wts.append(wi)
        lens.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            v2, w2, l2 = vals.pop(), wts.pop(), lens.pop()
            v1, w1, l1 = vals.pop(), wts.pop(), lens.pop()
            vals.append((v1 * w1 + v2 * w2) / (w1 + w2))
            wts.append(w1 + w2)
            lens.append(l1 + l2)
    return np.repeat(vals, lens)


def fit_response(levels: np.ndarray, signal: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Monotone projector response from a measured grey ramp.

    levels : (L,) ints in 0..255, commanded grey levels; must include 0 and 255.
    signal : (L,) float, mean camera signal at each level (any linear unit: grey levels).
    weights : optional (L,) confidence of each mean (e.g. pixel count / variance).

    Returns (256,) float64 LUT in 0..1, non-decreasing, entry i the emitted intensity for command
    i/255 relative to 255, with the black level (command 0: ambient light and projector leakage)
    removed. Assumes the camera is linear and not saturated at level 255.
    """
    from scipy.interpolate import PchipInterpolator

    lv = np.asarray(levels)
    sig = np.asarray(signal, np.float64)
    if lv.ndim != 1 or sig.shape != lv.shape:
        raise ValueError(f"levels and signal must be 1-D of equal length, got {lv.shape} and {sig.shape}")
    if not np.all(np.isfinite(sig)):
        raise ValueError("signal holds NaN or infinite values")
    if np.any(lv != np.round(lv)) or lv.min() < 0 or lv.max() > 255:
        raise ValueError("levels must be integers in 0..255")
    lv = lv.astype(int)
    if 0 not in lv or 255 not in lv:
        raise ValueError("levels must include 0 (black level) and 255 (full scale)")
    if len(np.unique(lv)) < 4:
        raise ValueError(f"need at least 4 distinct ramp levels, got {len(np.unique(lv))}")
    w = np.ones_like(sig) if weights is None else np.asarray(weights, np.float64)
    # Average repeated levels before the fit.
    uniq = np.unique(lv)
    s = np.array([np.average(sig[lv == u], weights=w[lv == u]) for u in uniq])
    ww = np.array([w[lv == u].sum() for u in uniq])
    black, white = s[0], s[-1]
    if white - black <= 0:
        raise ValueError(f"level 255 ({white:.2f}) is not brighter than level 0 ({black:.2f}): "
                         "is the projector on and the region lit?")
    r = isotonic((s - black) / (white - black), ww)
    r = np.clip(r, 0.0, 1.0)
    r[0], r[-1] = 0.0, 1.0
    lut = PchipInterpolator(uniq.astype(np.float64), r)(np.arange(256.0))
    lut = np.maximum.accumulate(np.clip(lut, 0.0, 1.0))
    lut[0], lut[255] = 0.0, 1.0
    return lut


def lit_region(black: np.ndarray, white: np.ndarray, *, min_fraction: float = 0.3,
               saturation: float | None = None) -> np.ndarray:
    """(H, W) bool mask of pixels the projector lights well and the camera does not saturate.

    black, white : (H, W) images at ramp level 0 and 255 (uint8/uint16 or float, same units).
    A pixel is lit when white - black exceeds ``min_fraction`` of the 99th percentile of that
    difference; pixels within 2% of ``saturation`` (default: the dtype's maximum) at level 255 are
    left out, and the mask is eroded so that blur at the lit border does not leak in.
    """
    b = np.asarray(black, np.float64)
    wht = np.asarray(white, np.float64)
    if b.shape != wht.shape or b.ndim != 2:
        raise ValueError(f"black and white must be the same 2-D shape, got {b.shape} and {wht.shape}")
    if saturation is None:
        saturation = float(np.iinfo(white.dtype).max) if np.issubdtype(np.asarray(white).dtype, np.integer) else np.inf
    diff = wht - b
    top = np.percentile(diff, 99)
    if top <= 0:
        raise ValueError("the level-255 image is no brighter than the level-0 image: nothing is lit")
    mask = (diff > min_fraction * top) & (wht < 0.98 * saturation)
    mask = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    return mask


@dataclass(frozen=True, eq=False)
class ResponseFit:
    """Projector response measured in both cameras.

    lut : (256,) float64 in 0..1, the fit to both cameras' means.  per_camera : name -> (256,) fit
    of each camera alone.  disagreement : max |left - right| of the per-camera fits.
    levels : (L,) the commanded levels.  signal : name -> (L,) mean signal over the lit region.
    lit_pixels : name -> number of pixels averaged.  saturated_fraction : name -> share of lit
    pixels at the camera's maximum at level 255 (before they were left out).
    """

    lut: np.ndarray
    per_camera: dict[str, np.ndarray]
    disagreement: float
    levels: np.ndarray
    signal: dict[str, np.ndarray]
    lit_pixels: dict[str, int]
    saturated_fraction: dict[str, float] = field(default_factory=dict)


def measure_response(ramp: Mapping[int, Mapping[str, np.ndarray]]) -> ResponseFit:
    """Fit the projector response from ramp images.

    ramp : level -> {camera name -> (H, W) or (H, W, 3) image of a matte surface lit by the
    projector showing that uniform level}; levels 0 and 255 required, every level holding the same
    cameras.
    """
    if not ramp:
        raise ValueError("ramp is empty")
    levels = np.array(sorted(int(k) for k in ramp))
    if levels[0] != 0 or levels[-1] != 255:
        raise ValueError(f"the ramp must include levels 0 and 255, got {levels[0]}..{levels[-1]}")
    cams = sorted(ramp[int(levels[0])])
    for lv in levels:
        if sorted(ramp[int(lv)]) != cams:
            raise ValueError(f"ramp level {lv} has cameras {sorted(ramp[int(lv)])}, expected {cams}")

    def gray(img: np.ndarray) -> np.ndarray:
        a = np.asarray(img)
        if a.ndim == 3:
            a = a.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
        return a

    per_cam, signal, lit, sat = {}, {}, {}, {}
    for cam in cams:
        black_img, white_img = ramp[0][cam], ramp[255][cam]
        dtype = np.asarray(white_img).dtype
        maxval = float(np.iinfo(dtype).max) if np.issubdtype(dtype, np.integer) else np.inf
        mask = lit_region(gray(black_img), gray(white_img), saturation=maxval)
        loose = lit_region(gray(black_img), gray(white_img), saturation=np.inf)
        sat[cam] = float(1 - mask.sum() / max(loose.sum(), 1))
        if mask.sum() < 100:
            raise ValueError(f"camera {cam}: fewer than 100 well-lit, unsaturated pixels in the ramp; "
                             "lower the exposure or light a larger surface")
        means = np.array([gray(ramp[int(lv)][cam])[mask].mean() for lv in levels])
        signal[cam] = means
        lit[cam] = int(mask.sum())
        per_cam[cam] = fit_response(levels, means)
    # Joint fit: average the normalised curves (each camera has its own gain and black level).
    norm = [(signal[c] - signal[c][0]) / (signal[c][-1] - signal[c][0]) for c in cams]
    lut = fit_response(levels, np.mean(norm, axis=0))
    dis = float(max(np.max(np.abs(per_cam[a] - per_cam[b])) for a in cams for b in cams))
    return ResponseFit(lut, per_cam, dis, levels, signal, lit, sat)
