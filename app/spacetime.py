"""Space-time super-resolution (paper section 5, over a window of K frames): ``TemporalFuser``.

Each call to :meth:`TemporalFuser.push` takes the spatial reconstruction of the newest frame and returns
a fused cloud for it:

1. the previous frame's cloud is registered onto this one with non-rigid CPD (``core.cpd``) fitted on a
   few thousand points; the smooth displacement field moves every stored point of the window into the
   newest frame (fields compose frame to frame, so one registration per frame);
2. every stored sample is projected onto this frame's camera grids and gets a robust weight: it must agree
   (range along the camera ray) with a median-filtered reference of the newest frame within a gate set
   from the frame's own noise, except where the newest frame has no data (that is how holes fill);
3. per camera, X, Y, Z and texture are super-resolved on a finer grid (``core.superres``, L1 + bilateral
   TV) from the newest frame's and the registered frames' samples; the left and right results are merged.
   X, Y, Z are solved as the range along each HR pixel's ray (the three maps under the constraint that
   a camera's points lie on its rays), texture by the robust shift-and-add;
4. earlier surface that the newest frame has no sample of (turned away from its cameras, behind the nose,
   or in a hole of its maps) cannot sit on a camera grid: the window's stored samples there are returned
   as well, merged per voxel ("carried" points), unless a newest camera sees through their place, and only
   where every registration that moved them was anchored nearby (see ``TemporalOptions.carry``).

Robustness: a frame is stored only with its self-consistent samples (outliers never enter the window); a
registration that does not agree with the new frame drops the history; a blank frame is passed through
and leaves the window alone.  ``push`` never raises on frame content; what happened is in ``last``.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from .core.cpd import CPDOptions, CPDResult, DisplacementField, ransac_rigid, refit_field, register, voxel_subsample
from .core.records import DenseMaps, PointCloud
from .core.rig import Rig
from .core.superres import SuperResOptions, super_resolve
from .core.temporal import (between_samples, fit_ray_homography, nanmedian_filter, nearest_corner_gap, normal_map,
                            project_rays, sample_maps, texture_flow)

CAMERAS = ("left", "right")


@dataclass(frozen=True)
class TemporalOptions:
    """Parameters of :class:`TemporalFuser` (the window size is the constructor's ``window``).

    registration_points : points of each frame used to fit the CPD motion.
    min_agreement : share of registered points that must agree with the new frame, else history is dropped.
    gate_sigmas, min_gate_mm : a sample agrees with the reference when its range differs by less than
        ``max(min_gate_mm, gate_sigmas * noise)``, noise being the frame's robust (MAD) range noise, mm.
    median_radius : radius of the reference median filter, camera pixels.
    age_decay : weight of a sample per frame of age (1: all frames of the window count alike).
    bias_px : width (camera pixels) of the smooth range correction of registered frames against the
        newest one (0: none); residuals beyond ``bias_clip_mm`` do not enter it.
    temporal_gate_mm : floor of the gate for registered earlier samples against the newest frame, mm
        (their gate is ``max(temporal_gate_mm, gate_sigmas * noise)``: tighter than the frame's own; see ``local_gate``).
    fill_max_spread_mm : an earlier frame fills the newest frame's holes only if its registered samples
        agree with the newest frame to this robust spread (MAD; or twice the frame's noise if larger), mm;
        and only as far as the range correction (``bias_px``) reaches from the newest frame's data.
    fill_margin_px : a hole-filling sample within this many camera pixels of the newest frame's data must
        lie within that data's local range envelope (else it is across a depth discontinuity).
    min_noise_mm : floor on the noise scale handed to the super-resolution, mm: below it both penalties are
        quadratic, so that inliers average like a mean (the robust L1 part is for residuals above it);
        0.2 instead of 0.05 lowered the fused RMS by 1-5 % on the static and moving heads and on the
        synthetic face.
    flow_refine : refine the CPD motion by texture flow between the previous and the newest frame (CPD
        matches shapes: on smooth cheeks points slide along the surface; the texture pins them).
    flow_stride : every how many camera pixels a flow correspondence enters the refit of the field.
    flow_window_px : Lucas-Kanade window (Gaussian sigma), camera pixels.
    flow_prior : weight of the CPD field in the refit (relative; small: dense correspondences decide).
    min_flow_points : fewer good flow correspondences than this keep the CPD field as it is.
    feature_init : start CPD from the rigid motion of texture feature matches (ORB, RANSAC) between the
        previous and the newest frame: a head turning several degrees a frame slides its points farther
        along the surface than CPD alone recovers.
    feature_min_inliers : fewer RANSAC inliers than this: CPD starts from no motion.
    flow_max_change_mm : a refined field that moves the registration points by more than this (median)
        from where CPD put them is refused (the flow only corrects sliding of about a pixel).
    warp_stride : the motion's kernel part is evaluated exactly on every n-th pixel of a stored frame's map
        and interpolated in between where the surface is smooth (``DisplacementField.on_grid``).
    started_iterations : caps on CPD's rigid and non-rigid EM iterations when the feature matches give it its
        start (the texture flow then refines it): the same registration on the moving heads as the full
        caps of ``cpd`` (used without a start) at about 60 % of the time.
    carry : also return earlier surface the newest frame has no sample of (hidden from its cameras, or in
        a hole of its maps that no newest camera contradicts), as registered points beside the maps' points.
    carry_support_mm : a stored point is carried only within this distance of the subsample the motion was
        fitted on (each registration of its way into the newest frame): farther, the field is extrapolated
        (a quarter of the field's 50 mm kernel width: the motion of a turning head changes little over it).
    carry_check_mm, carry_agree_mm, carry_max_bad : of the registration points within ``carry_check_mm`` of a
        carried point that a newest camera sees, at most the share ``carry_max_bad`` may disagree with it by
        more than ``max(carry_agree_mm, gate_sigmas * noise)`` (where the motion is not smooth, as between
        chin and neck, they do); a registration point more than ``carry_hidden_mm`` behind the newest surface
        is hidden from that camera, not in disagreement.  0.75 mm: on the moving heads (two seeds) the
        registration under the chin lands 0.5-0.75 mm off a newest frame that sees more of it, while the
        samples it carries there stay within 1 mm of the surface (0.5 dropped them; no more carried point
        lands beyond 2 mm at 0.75).
    carry_max_dev_mm : a carried point's displacement may differ from its registration neighbours' by this.
    carry_voxel_mm, carry_min_samples : carried samples are merged per voxel (mean position and colour);
        a voxel with fewer samples than this in the 3 x 3 x 3 voxels around it is dropped (isolated samples).
    carry_stride : the support and consistency tests are evaluated on every n-th pixel of a stored map.
    reach_hr_px : an HR pixel farther than this (HR pixels) beyond the samples around it is not returned: it is
        extrapolated, and at a grazing face border steeply (on the static head the HR pixels half a camera
        pixel out had 0.22 mm RMS, the border samples 0.14).  0.5 keeps the HR pixel nearest to a border
        sample beyond it (1/6 camera px out on the 1.5x grid: the border's coverage) and drops those farther.
    local_gate : the temporal gate is also ``gate_sigmas`` times the local spread of the frame's residuals
        against the newest one (``_smooth_bias``; 8 px around the sample), where that is wider: the frame's
        own noise scale comes from its smoothed map and misses the frame-to-frame noise of faint or border
        pixels (static head: 0.04 mm RMS inside, 0.28 at averaged border pixels), whose samples the 0.3 mm
        gate dropped instead of averaging.
    merge_views : average each HR point with the other camera's HR map at its projection there, where that one
        holds a point within the temporal gate (as the spatial cloud averages the two views).
    cpd, superres : options of the two stages.
    """

    registration_points: int = 1000
    min_agreement: float = 0.6
    gate_sigmas: float = 4.0
    min_gate_mm: float = 1.0
    median_radius: int = 2
    age_decay: float = 1.0
    temporal_gate_mm: float = 0.3
    fill_max_spread_mm: float = 0.15
    bias_px: float = 8.0
    fill_margin_px: int = 3
    min_noise_mm: float = 0.2
    bias_clip_mm: float = 2.0
    flow_refine: bool = True
    flow_stride: int = 3
    flow_window_px: float = 5.0
    flow_prior: float = 1e-4
    min_flow_points: int = 300
    flow_max_change_mm: float = 1.5
    warp_stride: int = 4
    feature_init: bool = True
    feature_min_inliers: int = 25
    started_iterations: tuple[int, int] = (15, 20)
    carry: bool = True
    carry_support_mm: float = 12.0
    carry_check_mm: float = 12.0
    carry_agree_mm: float = 0.75
    carry_max_bad: float = 0.25
    carry_hidden_mm: float = 3.0
    carry_max_dev_mm: float = 1.0
    carry_voxel_mm: float = 0.8
    carry_min_samples: int = 3
    carry_stride: int = 3
    reach_hr_px: float = 0.5
    local_gate: bool = True
    merge_views: bool = True
    # 1000 points query the k-d tree faster on one thread than the threads take to start
    cpd: CPDOptions = field(default_factory=lambda: CPDOptions(workers=1))
    superres: SuperResOptions = field(default_factory=SuperResOptions)

    def __post_init__(self) -> None:
        if self.registration_points < 50:
            raise ValueError(f"TemporalOptions.registration_points must be >= 50, got {self.registration_points}")
        if not 0 <= self.min_agreement <= 1:
            raise ValueError(f"TemporalOptions.min_agreement must be in [0, 1], got {self.min_agreement}")
        if not self.gate_sigmas > 0 or not self.min_gate_mm > 0:
            raise ValueError("TemporalOptions.gate_sigmas and min_gate_mm must be > 0")
        if int(self.warp_stride) != self.warp_stride or self.warp_stride < 1:
            raise ValueError(f"TemporalOptions.warp_stride must be an integer >= 1, got {self.warp_stride}")
        if len(self.started_iterations) != 2 or min(self.started_iterations) < 0:
            raise ValueError(f"TemporalOptions.started_iterations must be two counts >= 0, got {self.started_iterations}")
        if not 0 <= self.reach_hr_px <= 1:
            raise ValueError(f"TemporalOptions.reach_hr_px must be in [0, 1], got {self.reach_hr_px}")
        if int(self.carry_stride) != self.carry_stride or self.carry_stride < 1:
            raise ValueError(f"TemporalOptions.carry_stride must be an integer >= 1, got {self.carry_stride}")
        if not (self.carry_support_mm > 0 and self.carry_check_mm > 0 and self.carry_voxel_mm > 0):
            raise ValueError("TemporalOptions.carry_support_mm, carry_check_mm and carry_voxel_mm must be > 0")
        if not 0 < self.age_decay <= 1:
            raise ValueError(f"TemporalOptions.age_decay must be in (0, 1], got {self.age_decay}")


@dataclass
class FusionReport:
    """What :meth:`TemporalFuser.push` did with one frame.

    index : frame number.  fused : False when the spatial cloud was passed through.
    frames_used : frames whose samples entered the result (1 = only the newest).
    registration : the CPD outcome against the previous frame (None when there was none).
    agreement : share of registered points agreeing with the new frame.
    noise_mm : robust range noise of the new frame per camera, mm.
    kept : share of the new frame's valid pixels that passed its own outlier test, per camera.
    spread_mm : per camera, the robust spread of each earlier frame's registered samples against the new
        frame (newest first), mm.
    carried : points of earlier frames' surface returned beside the maps' points (not on the HR grids).
    maps : {"left", "right"}: the fused DenseMaps on each camera's HR grid (``scale`` times finer).
    grids : {"left", "right"}: ((u0, v0), scale) of each HR grid: HR pixel (i, j) is camera pixel
        ``u = u0 + (j + 0.5) / scale - 0.5``, ``v = v0 + (i + 0.5) / scale - 0.5``.
    timings_ms : per stage.  warnings : what went wrong, in words.
    """

    index: int
    fused: bool = False
    frames_used: int = 0
    registration: CPDResult | None = None
    agreement: float | None = None
    noise_mm: dict[str, float] = field(default_factory=dict)
    kept: dict[str, float] = field(default_factory=dict)
    spread_mm: dict[str, list[float]] = field(default_factory=dict)
    carried: int = 0
    maps: dict[str, DenseMaps] = field(default_factory=dict)
    grids: dict[str, tuple[tuple[float, float], float]] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


@dataclass
class _Stored:
    """One frame of the window: self-consistent samples per camera, moved into the newest frame."""

    index: int
    # per camera, the frame's crop of the camera map moved into the newest frame: (h, w, 3) float32 mm, NaN
    # off the self-consistent pixels (organised, so that the motion is evaluated on a coarse lattice)
    points: dict[str, np.ndarray]
    keep: dict[str, np.ndarray]       # (h, w) bool, the self-consistent pixels
    colors: dict[str, np.ndarray]     # (N, 3) float32, texture of the keep pixels (row-major order)
    reg_points: np.ndarray            # (S, 3) float64 mm, in this frame's own coordinates
    # per camera, its own crop for the texture flow: ((u0, v0), xyz (h, w, 3), grey (h, w), keep (h, w))
    crops: dict[str, tuple] = field(default_factory=dict)
    # per camera, ORB features of the crop: (positions (n, 2) crop pixels, descriptors) or None
    features: dict[str, tuple | None] = field(default_factory=dict)
    # per camera, (h, w) bool: keep pixels whose every registration into the newest frame was anchored
    carry: dict[str, np.ndarray] = field(default_factory=dict)


class TemporalFuser:
    """Streaming space-time fusion over the last ``window`` frames.

    Parameters
    ----------
    rig : the calibrated rig (camera centres; the grids themselves are read from the data).
    window : K >= 1, frames fused per result (the newest and K - 1 before it).
    options : TemporalOptions.
    """

    def __init__(self, rig: Rig, window: int = 3, options: TemporalOptions | None = None):
        if not isinstance(rig, Rig):
            raise ValueError(f"rig must be a fringescan.core.rig.Rig, got {type(rig).__name__}")
        if int(window) != window or window < 1:
            raise ValueError(f"window must be an integer >= 1, got {window}")
        self.rig = rig
        self.window = int(window)
        self.options = options or TemporalOptions()
        self.centres = {"left": np.zeros(3), "right": rig.right_centre}
        self._frames: list[_Stored] = []
        self._grid: dict[str, tuple[tuple[int, int], np.ndarray]] = {}
        self.last: FusionReport | None = None

    def reset(self) -> None:
        """Forget the window (e.g. when the subject changes)."""
        self._frames.clear()

    def __len__(self) -> int:
        return len(self._frames)

    # ------------------------------------------------------------------------------------------------
    def push(self, result) -> PointCloud:
        """Fuse the newest frame's spatial result with the window; returns the fused cloud.

        result : a ``FrameResult`` (``index``, ``cloud``, ``maps`` {"left", "right"} of DenseMaps).
        Never raises on a blank or bad frame: the spatial cloud is returned and ``self.last`` says why.
        """
        index = int(getattr(result, "index", -1))
        report = FusionReport(index=index)
        self.last = report
        spatial = getattr(result, "cloud", None)
        spatial = spatial if isinstance(spatial, PointCloud) else PointCloud.empty()
        try:
            maps = self._usable_maps(result, report)
        except ValueError as exc:
            report.warnings.append(f"frame {index}: {exc}; spatial cloud passed through")
            return spatial
        if not maps:
            report.warnings.append(f"frame {index}: no valid dense point; spatial cloud passed through, "
                                   f"window of {len(self._frames)} kept")
            return spatial
        try:
            return self._fuse(index, maps, report)
        except (ValueError, np.linalg.LinAlgError) as exc:   # never let one frame stop a live scan
            report.warnings.append(f"frame {index}: space-time fusion failed ({exc}); spatial cloud passed "
                                   "through and window reset")
            report.fused = False
            self._frames.clear()
            return spatial

    # ------------------------------------------------------------------------------------------------
    def _usable_maps(self, result, report: FusionReport) -> dict[str, DenseMaps]:
        maps = getattr(result, "maps", None)
        if not isinstance(maps, dict):
            raise ValueError("result has no maps dict")
        out = {}
        for cam in CAMERAS:
            m = maps.get(cam)
            if m is None:
                continue
            if m.xyz.ndim != 3 or m.xyz.shape[2] != 3 or m.valid.shape != m.xyz.shape[:2] \
                    or m.texture.shape[:2] != m.valid.shape:
                raise ValueError(f"maps[{cam!r}] has inconsistent shapes {m.xyz.shape}, {m.texture.shape}, "
                                 f"{m.valid.shape}")
            valid = m.valid.astype(bool) & np.all(np.isfinite(m.xyz), axis=2)
            if valid.sum() >= 16:
                out[cam] = DenseMaps(m.xyz, m.texture, valid)
        return out

    def _grid_projection(self, cam: str, m: DenseMaps, report: FusionReport) -> np.ndarray:
        """H with [u, v, 1] ~ H (X - centre) for this camera's grid; refitted when it stops fitting."""
        cached = self._grid.get(cam)
        shape = m.valid.shape
        if cached is not None and cached[0] == shape:
            H = cached[1]
            vs, us = np.nonzero(m.valid)
            pick = slice(None, None, max(1, len(us) // 2000))
            uv = project_rays(H, m.xyz[vs[pick], us[pick]], self.centres[cam])
            err = np.nanmedian(np.linalg.norm(uv - np.stack([us[pick], vs[pick]], 1), axis=1))
            if err < 0.05:
                return H
        H, residual = fit_ray_homography(m.xyz, m.valid, self.centres[cam])
        if residual > 0.5:
            report.warnings.append(f"{cam} dense points lie {residual:.2f} px off their pixels' rays")
        self._grid[cam] = (shape, H)
        return H

    def _fuse(self, index: int, maps: dict[str, DenseMaps], report: FusionReport) -> PointCloud:
        opt = self.options
        t_start = time.perf_counter()
        tick = t_start

        def lap(name):
            nonlocal tick
            now = time.perf_counter()
            report.timings_ms[name] = report.timings_ms.get(name, 0.0) + 1000 * (now - tick)
            tick = now

        # --- per camera: crop, reference, noise, self-consistent samples of the newest frame -----------
        cams = {}
        for cam, m in maps.items():
            vs, us = np.nonzero(m.valid)
            u0, u1 = max(us.min() - 2, 0), min(us.max() + 3, m.valid.shape[1])
            v0, v1 = max(vs.min() - 2, 0), min(vs.max() + 3, m.valid.shape[0])
            xyz = m.xyz[v0:v1, u0:u1]
            valid = m.valid[v0:v1, u0:u1]
            rng_map = np.where(valid, np.linalg.norm(xyz - self.centres[cam].astype(np.float32), axis=2), np.nan)
            ref = nanmedian_filter(rng_map, opt.median_radius, min_count=3)
            noise = _noise_mm(rng_map)
            noise = opt.min_gate_mm / opt.gate_sigmas if noise is None else noise
            gate = max(opt.min_gate_mm, opt.gate_sigmas * noise)
            keep = valid & (np.abs(rng_map - ref) <= gate)    # NaN ref (sparse support) fails: dropped
            H = self._grid_projection(cam, m, report)
            lo, hi = _range_envelope(ref, opt.fill_margin_px)
            cams[cam] = dict(box=(u0, v0, u1 - u0, v1 - v0), ref=ref, gate=gate, keep=keep, H=H,
                             ref_lo_hi=np.stack([ref, lo, hi]), ref_span=hi - lo,
                             xyz=xyz, tex=m.texture[v0:v1, u0:u1], valid=valid)
            cams[cam]["grey"] = _grey(cams[cam]["tex"])
            report.noise_mm[cam] = noise
            report.kept[cam] = float(keep.sum() / max(valid.sum(), 1))
        lap("reference")

        # --- registration points of the newest frame (both cameras), with normals ---------------------
        pts, nrm = [], []
        for c in cams.values():
            n = normal_map(c["xyz"], c["keep"])
            ok = c["keep"] & np.all(np.isfinite(n), axis=2)
            pts.append(c["xyz"][ok])
            nrm.append(n[ok])
        pts = np.concatenate(pts).astype(np.float64)
        nrm = np.concatenate(nrm).astype(np.float64)
        if len(pts) < 50:
            raise ValueError(f"only {len(pts)} self-consistent points with normals")
        sel = voxel_subsample(pts, opt.registration_points, seed=index & 0xFFFF)
        reg_points, reg_normals = pts[sel], nrm[sel]
        lap("subsample")

        # --- register the previous frame onto this one; move the whole window -------------------------
        features: dict[str, tuple | None] = {}     # the newest frame's ORB features, kept for the next one
        if self._frames:
            prev = self._frames[-1]
            try:
                initial = self._feature_motion(prev, cams, features, report) if opt.feature_init else None
                lap("features")
                cpd = opt.cpd
                if initial is not None:
                    cpd = dataclasses.replace(cpd, rigid_iterations=min(cpd.rigid_iterations, opt.started_iterations[0]),
                                              nonrigid_iterations=min(cpd.nonrigid_iterations, opt.started_iterations[1]))
                reg = register(prev.reg_points, reg_points, cpd, target_normals=reg_normals, initial=initial)
                agreement = self._agreement(reg.moved, cams)
                lap("registration")
                if opt.flow_refine and agreement >= opt.min_agreement:
                    reg, agreement = self._refine_by_flow(reg, agreement, prev, cams, report)
                    lap("flow")
                report.registration = reg
            except (ValueError, np.linalg.LinAlgError) as exc:
                reg, agreement = None, 0.0
                report.warnings.append(f"registration failed: {exc}")
            report.agreement = agreement
            lap("registration")
            if reg is None or agreement < opt.min_agreement:
                report.warnings.append(f"frame {index}: registration to frame {prev.index} agrees on "
                                       f"{agreement:.0%} < {opt.min_agreement:.0%}: history of "
                                       f"{len(self._frames)} frame(s) dropped")
                self._frames.clear()
            else:
                anchors = self._anchors(prev, reg, cams, report) if opt.carry else None
                for f in self._frames:
                    for cam in f.points:
                        moved = reg.field.on_grid(f.points[cam], f.keep[cam], opt.warp_stride)
                        if anchors is not None and cam in f.carry:
                            f.carry[cam] &= _anchored(f.points[cam], moved, f.carry[cam], anchors, opt)
                        f.points[cam] = moved
                lap("warp")

        # --- per camera: weighted samples, super-resolution ------------------------------------------
        out_pts, out_col, out_src = [], [], []
        hr = {}         # per camera: (HR range map, NaN where not valid; origin; scale), for the carry test
        used = 1
        for cam, c in cams.items():
            u0, v0, bw, bh = c["box"]
            vs, us = np.nonzero(c["keep"])
            uv = [np.stack([us + u0, vs + v0], 1).astype(np.float64)]
            vals = [np.concatenate([c["xyz"][vs, us], c["tex"][vs, us].astype(np.float32)], 1)]
            wts = [np.ones(len(us), np.float32)]
            for age, f in enumerate(reversed(self._frames), start=1):
                if cam not in f.points or not f.keep[cam].any():
                    continue
                p = f.points[cam][f.keep[cam]]
                puv = project_rays(c["H"], p, self.centres[cam])
                ray = p - self.centres[cam].astype(np.float32)
                prng = np.linalg.norm(ray, axis=1)
                (refv, lo_v, hi_v), slope = sample_maps(c["ref_lo_hi"], puv[:, 0] - u0, puv[:, 1] - v0)
                corrected = np.ones(len(p), bool)
                local_spread = np.zeros(len(p), np.float32)
                if opt.bias_px > 0:
                    # what the sparse registration left: a smooth range offset against the newest frame,
                    # measured densely and removed along each camera ray
                    bias, corrected, local_spread = _smooth_bias(prng - refv, puv[:, 0] - u0, puv[:, 1] - v0,
                                                                 c["ref"].shape, opt.bias_px, opt.bias_clip_mm)
                    prng = prng - bias
                    p = p - ray * (bias / np.maximum(prng + bias, 1e-6))[:, None]
                resid = prng - refv
                fin = np.isfinite(resid)
                spread = float(1.4826 * np.median(np.abs(resid[fin]))) if fin.sum() >= 16 else np.inf
                report.spread_mm.setdefault(cam, []).append(spread)
                tgate = max(opt.temporal_gate_mm, opt.gate_sigmas * report.noise_mm[cam])
                if opt.local_gate:
                    # where the residuals scatter more (faint hair, a map border: noise that the frame's own
                    # scale, read off its spatially smoothed map, does not see) the gate widens with them
                    tgate = np.maximum(tgate, opt.gate_sigmas * np.where(np.isfinite(local_spread),
                                                                         local_spread, 0.0))
                # a hole is filled only by a well-registered frame, only as far as the range correction
                # measured against the newest frame reaches (beyond it the motion field is extrapolated), and
                # only where that frame agrees with the newest one around the hole too (where the motion is
                # not smooth, as between chin and neck, the field is wrong and the residuals there show it)
                fill_ok = max(opt.fill_max_spread_mm, 2.0 * report.noise_mm[cam])
                w = np.where(fin, np.abs(resid) <= tgate + 0.25 * slope,
                             (spread <= fill_ok) & corrected & (local_spread <= 2.0 * fill_ok))
                # a sample that fills a hole must not sit beside the newest frame's data at another depth:
                # that is a depth discontinuity (nose side, face border), where filling makes flying points
                beside = ~np.isfinite(refv) & np.isfinite(lo_v)
                w &= ~(beside & ((prng < lo_v - c["gate"]) | (prng > hi_v + c["gate"])))
                w &= np.all(np.isfinite(puv), axis=1)
                w = w.astype(np.float32) * opt.age_decay ** age
                uv.append(puv)
                vals.append(np.concatenate([p, f.colors[cam]], 1))
                wts.append(w)
                used = max(used, age + 1)
            uv, vals, wts = np.concatenate(uv), np.concatenate(vals), np.concatenate(wts)
            # the HR grid covers what earlier frames saw beyond the newest frame's extent (face border)
            hgt, wid = maps[cam].valid.shape
            fin = np.all(np.isfinite(uv), axis=1) & (wts > 0)
            uv_in = uv[fin]
            lo = np.maximum(np.floor(uv_in.min(0)) - 2, 0).astype(int)
            hi = np.minimum(np.ceil(uv_in.max(0)) + 3, [wid, hgt]).astype(int)
            box = (int(lo[0]), int(lo[1]), int(hi[0] - lo[0]), int(hi[1] - lo[1]))
            # X, Y, Z of a camera's map are one range per pixel ray (every dense point, and every
            # registered sample at its projected position, lies on its ray): super-resolve the range and
            # rebuild X, Y, Z on the HR rays -- a third of the unknowns, and points stay on their rays
            centre32 = self.centres[cam].astype(np.float32)
            rng_s = np.linalg.norm(vals[:, :3] - centre32, axis=1, keepdims=True)
            eps = np.array([max(report.noise_mm[cam], opt.min_noise_mm)], np.float32)
            # texture: the shift-and-add is enough (it is looked at, not measured)
            sr = super_resolve(uv, rng_s, wts, box, eps, opt.superres, shift_add=vals[:, 3:])
            valid = sr.valid & np.isfinite(sr.image[0]) & np.all(np.isfinite(sr.shift_add), axis=0)
            iv, ju = np.nonzero(valid)
            gu = sr.origin[0] + (ju + 0.5) / sr.scale - 0.5
            gv = sr.origin[1] + (iv + 0.5) / sr.scale - 0.5
            rng_hr = sr.image[0][iv, ju]
            # an HR range between two depths of the newest frame (a pixel straddling a depth step mixes
            # samples of both sides) is a flying point: keep an HR pixel only near one of its camera
            # pixels' reference ranges (or where the newest frame has none: a filled hole); the
            # tolerance is the gate plus what the local range slope gives over a pixel (steep face sides)
            nearest = nearest_corner_gap(c["ref"], gu - u0, gv - v0, rng_hr)
            span, _ = sample_maps(c["ref_span"], gu - u0, gv - v0)
            per_px = np.nan_to_num(span, nan=0.0) / (2 * opt.fill_margin_px + 1)
            flying = nearest > c["gate"] + 1.5 * per_px
            # the splat and the prior reach half a camera pixel past the outermost samples: what they extrapolate
            # there, at a grazing face border, is the worst of the cloud (see ``reach_hr_px``)
            flying |= ~between_samples(uv_in, box, gu, gv, min(opt.reach_hr_px / sr.scale, 0.5))
            valid[iv[flying], ju[flying]] = False
            keep_hr = ~flying
            iv, ju, gu, gv, rng_hr = iv[keep_hr], ju[keep_hr], gu[keep_hr], gv[keep_hr], rng_hr[keep_hr]
            rays = np.stack([gu, gv, np.ones_like(gu)], -1) @ np.linalg.inv(c["H"]).T
            rays *= (rng_hr / np.linalg.norm(rays, axis=-1))[:, None]
            xyz_hr = np.full(valid.shape + (3,), np.nan, np.float32)
            xyz_hr[iv, ju] = self.centres[cam] + rays
            tex_hr = np.clip(np.rint(np.moveaxis(sr.shift_add, 0, -1)), 0, 255)
            tex_hr = np.where(valid[..., None], tex_hr, 0).astype(np.uint8)
            report.maps[cam] = DenseMaps(xyz=xyz_hr, texture=tex_hr, valid=valid)
            report.grids[cam] = (sr.origin, sr.scale)
            if opt.carry:
                rng_map = np.full(valid.shape, np.nan, np.float32)
                rng_map[iv, ju] = rng_hr
                hr[cam] = (rng_map, sr.origin, sr.scale)
            out_pts.append(xyz_hr[iv, ju])
            out_col.append(tex_hr[iv, ju])
            out_src.append(np.full(len(iv), CAMERAS.index(cam), np.uint8))
            lap(f"superres_{cam}")

        if opt.merge_views and len(report.maps) == 2:
            # where both HR maps hold the surface, each point is averaged with the other map's (as the spatial
            # cloud averages the two views): their errors are partly independent.  The maps take the merged
            # points too, so that a mesh of them is the cloud's surface
            merged = self._merge_views(cams, report, opt)
            for k, cam in enumerate(report.maps):
                m = report.maps[cam]
                xyz = m.xyz.copy()
                xyz[m.valid] = merged[cam]
                report.maps[cam] = dataclasses.replace(m, xyz=xyz)
                out_pts[k] = merged[cam]
            lap("merge_views")

        # --- earlier surface the newest frame has no sample of ------------------------------------------
        if opt.carry and self._frames:
            carried = self._carried(cams, hr)
            if carried is not None:
                out_pts.append(carried[0])
                out_col.append(carried[1])
                out_src.append(carried[2])
                report.carried = len(carried[0])
            lap("carry")

        # --- store the newest frame (its own self-consistent samples) and trim the window ------------
        self._frames.append(_Stored(
            index=index,
            points={cam: np.where(c["keep"][..., None], c["xyz"], np.nan).astype(np.float32) for cam, c in cams.items()},
            keep={cam: c["keep"] for cam, c in cams.items()},
            colors={cam: c["tex"][c["keep"]].astype(np.float32) for cam, c in cams.items()},
            reg_points=reg_points,
            crops={cam: ((c["box"][0], c["box"][1]), c["xyz"], c["grey"], c["keep"]) for cam, c in cams.items()},
            features=features,
            carry={cam: c["keep"].copy() for cam, c in cams.items()}))
        keep_frames = self.window - 1          # the next frame fuses with at most K - 1 earlier ones
        del self._frames[:len(self._frames) - keep_frames]
        report.fused = True
        report.frames_used = used
        report.timings_ms["total"] = 1000 * (time.perf_counter() - t_start)
        return PointCloud(np.concatenate(out_pts).astype(np.float32), np.concatenate(out_col),
                          np.concatenate(out_src))

    def _merge_views(self, cams: dict, report: FusionReport, opt: TemporalOptions) -> dict[str, np.ndarray]:
        """Per camera, its HR map's valid points (raster order), each averaged with the other camera's HR map
        at its projection there where that one holds a point within the temporal gate."""
        gate = max(opt.temporal_gate_mm, opt.gate_sigmas * min(report.noise_mm.values()))
        out = {}
        for a, b in (("left", "right"), ("right", "left")):
            ma, mb = report.maps[a], report.maps[b]
            (ub, vb), sb = report.grids[b]
            p = ma.xyz[ma.valid]
            uv = project_rays(cams[b]["H"], p, self.centres[b])
            other = np.moveaxis(np.where(mb.valid[..., None], mb.xyz, np.nan), -1, 0)
            q, _ = sample_maps(other, (uv[:, 0] - ub + 0.5) * sb - 0.5, (uv[:, 1] - vb + 0.5) * sb - 0.5)
            q = q.T
            with np.errstate(invalid="ignore"):
                ok = np.all(np.isfinite(q), axis=1) & (np.linalg.norm(q - p, axis=1) < gate)
            p = p.copy()
            p[ok] = 0.5 * (p[ok] + q[ok])
            out[a] = p
        return out

    def _anchors(self, prev: _Stored, reg: CPDResult, cams: dict, report: FusionReport) -> dict:
        """The registration's support for the carry test: the previous frame's subsample (the points the
        motion was fitted on, in that frame's coordinates), its displacement, and per point whether a
        newest camera sees it moved (``seen``) and agrees with it there (``agree``)."""
        from scipy.spatial import cKDTree

        opt = self.options
        moved = np.asarray(reg.moved, np.float64)
        seen = np.zeros(len(moved), bool)
        agree = np.zeros(len(moved), bool)
        for cam, c in cams.items():
            _, refv, slope, rng_ = self._on_reference(cam, c, moved)
            ok = np.isfinite(refv)
            tol = max(opt.carry_agree_mm, opt.gate_sigmas * report.noise_mm[cam])
            resid = rng_ - refv
            tol = tol + 0.5 * slope
            # far behind the newest surface the point is hidden from this camera (not a disagreement)
            seen |= ok & (resid <= tol + opt.carry_hidden_mm)
            agree |= ok & (np.abs(resid) <= tol)
        return dict(tree=cKDTree(prev.reg_points), disp=moved - prev.reg_points, seen=seen, bad=seen & ~agree)

    def _carried(self, cams: dict, hr: dict):
        """(points, colours, source) of the window's stored samples that the newest frame has no sample of,
        merged per voxel; None when there are none.  A stored sample is dropped where a newest camera sees
        a surface at it or behind it along its ray (the newest frame has it, or contradicts it: the camera
        saw through that place), and where a fused HR map already holds it."""
        opt = self.options
        pts, col, src = [], [], []
        for f in self._frames:
            for cam in f.points:
                if cam not in f.carry:
                    continue
                sel = f.carry[cam]
                pts.append(f.points[cam][sel])
                col.append(f.colors[cam][sel[f.keep[cam]]])
                src.append(np.full(int(sel.sum()), CAMERAS.index(cam), np.uint8))
        if not pts:
            return None
        p, colors, source = np.concatenate(pts), np.concatenate(col), np.concatenate(src)
        ok = np.all(np.isfinite(p), axis=1)
        p, colors, source = p[ok], colors[ok], source[ok]
        keep = np.ones(len(p), bool)
        for cam, c in cams.items():
            uv, refv, slope, rng_ = self._on_reference(cam, c, p)
            # hidden behind the newest surface (by more than the gate): the newest camera cannot have it
            keep &= ~(np.isfinite(refv) & (rng_ < refv + c["gate"] + 0.5 * slope))
            if cam in hr:
                rmap, (ox, oy), scale = hr[cam]
                hu = (uv[:, 0] - ox + 0.5) * scale - 0.5
                hv = (uv[:, 1] - oy + 0.5) * scale - 0.5
                hrv, hslope = sample_maps(rmap, hu, hv)
                keep &= ~(np.isfinite(hrv) & (np.abs(rng_ - hrv) <= c["gate"] + 0.5 * hslope))
        p, colors, source = p[keep], colors[keep], source[keep]
        if not len(p):
            return None
        key = np.floor(p / opt.carry_voxel_mm).astype(np.int64)
        key -= key.min(0) - 1           # a free cell on every side for the neighbourhood lookup
        dims = key.max(0) + 2
        flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
        cells, inv, count = np.unique(flat, return_inverse=True, return_counts=True)
        n = len(cells)
        mean = np.stack([np.bincount(inv, p[:, k], n) for k in range(3)], 1) / count[:, None]
        cmean = np.stack([np.bincount(inv, colors[:, k], n) for k in range(3)], 1) / count[:, None]
        csrc = np.bincount(inv, source.astype(np.float64), n) / count
        # an isolated sample (few samples in the 3 x 3 x 3 voxels around it) is a stray, not surface; a
        # voxel's own count would drop sparse surface seen at a grazing angle
        around = np.zeros(n, np.int64)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    q = cells + (dx * dims[1] + dy) * dims[2] + dz
                    at = np.minimum(np.searchsorted(cells, q), n - 1)
                    around += np.where(cells[at] == q, count[at], 0)
        good = around >= opt.carry_min_samples
        return (mean[good].astype(np.float32), np.clip(np.rint(cmean[good]), 0, 255).astype(np.uint8),
                (csrc[good] > 0.5).astype(np.uint8))

    def _feature_motion(self, prev: _Stored, cams: dict, features: dict, report: FusionReport):
        """Rigid (R, t) from ORB matches of the previous and newest frames' textures lifted to 3D by their
        maps (RANSAC), or None when too few matches agree.  The newest frame's features go into
        ``features`` (the next frame matches against them instead of detecting them again)."""
        import cv2

        orb = cv2.ORB_create(nfeatures=1500, fastThreshold=10)
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

        def detect(grey, keep):
            mask = cv2.erode(keep.astype(np.uint8), np.ones((9, 9), np.uint8))
            kp, des = orb.detectAndCompute(np.clip(grey, 0, 255).astype(np.uint8), mask)
            if des is None or len(kp) < 3:
                return None
            return np.array([k.pt for k in kp]), des

        src, dst = [], []
        for cam, c in cams.items():
            features[cam] = detect(c["grey"], c["keep"])
            if cam not in prev.crops:
                continue
            _, pxyz, pgrey, pkeep = prev.crops[cam]
            if cam not in prev.features:
                prev.features[cam] = detect(pgrey, pkeep)
            if prev.features[cam] is None or features[cam] is None:
                continue
            (pt0, d0), (pt1, d1) = prev.features[cam], features[cam]
            matches = matcher.match(d0, d1)
            if not matches:
                continue
            i0 = pt0[[m.queryIdx for m in matches]]
            i1 = pt1[[m.trainIdx for m in matches]]
            r0, r1 = np.rint(i0).astype(int), np.rint(i1).astype(int)
            p0 = pxyz[r0[:, 1], r0[:, 0]]
            p1 = c["xyz"][r1[:, 1], r1[:, 0]]
            ok = pkeep[r0[:, 1], r0[:, 0]] & c["keep"][r1[:, 1], r1[:, 0]]
            src.append(p0[ok])
            dst.append(p1[ok])
        if not src:
            return None
        fit = ransac_rigid(np.concatenate(src), np.concatenate(dst), seed=len(self._frames))
        if fit is None or fit[2].sum() < self.options.feature_min_inliers:
            n = 0 if fit is None else int(fit[2].sum())
            report.warnings.append(f"texture features: {n} consistent matches < {self.options.feature_min_inliers}: "
                                   "CPD starts from no motion")
            return None
        return fit[0], fit[1]

    def _refine_by_flow(self, reg: CPDResult, agreement: float, prev: _Stored, cams: dict,
                        report: FusionReport) -> tuple[CPDResult, float]:
        """The CPD result with its field refitted to dense correspondences from texture flow, and its
        agreement.  Per camera, each pixel of the previous frame, moved by the field and projected into the
        newest frame, is slid until its texture matches there; its correspondence is the newest frame's
        surface (reference range) at that place.  The refit is refused (CPD's field kept) when it moves
        the registration points farther than the flow may correct, or agrees worse with the new frame."""
        refined = self._flow_field(reg.field, prev, cams, report)
        if refined is reg.field:
            return reg, agreement
        moved = refined(prev.reg_points).astype(np.float64)
        change = float(np.median(np.linalg.norm(moved - reg.moved, axis=1)))
        new_agreement = self._agreement(moved, cams)
        if change > self.options.flow_max_change_mm or new_agreement < agreement - 0.05:
            report.warnings.append(f"texture-flow refinement refused (moves points by {change:.2f} mm, "
                                   f"agreement {agreement:.0%} -> {new_agreement:.0%}): CPD motion kept")
            return reg, agreement
        return dataclasses.replace(reg, field=refined, moved=moved), new_agreement

    def _flow_field(self, reg_field: DisplacementField, prev: _Stored, cams: dict,
                    report: FusionReport) -> DisplacementField:
        opt = self.options
        src, dst = [], []
        for cam, c in cams.items():
            if cam not in prev.crops:
                continue
            (pu0, pv0), pxyz, pgrey, pkeep = prev.crops[cam]
            u0, v0 = c["box"][:2]
            s = opt.flow_stride
            # the flow solves every s-th pixel only: the motion is needed there only
            sub = np.zeros_like(pkeep)
            sub[::s, ::s] = pkeep[::s, ::s]
            vs, us = np.nonzero(sub)
            p = pxyz[vs, us]
            uv = project_rays(c["H"], reg_field(p), self.centres[cam]) - [u0, v0]
            uv_map = np.full(pkeep.shape + (2,), np.nan, np.float32)
            uv_map[vs, us] = uv
            # pixels of the newest frame with a reference range: where the correspondence can be read
            have_ref = np.isfinite(c["ref"])
            uv_new, ok = texture_flow(pgrey, pkeep, c["grey"], have_ref, uv_map, window_px=opt.flow_window_px,
                                      stride=s)
            pick = ok[vs // s, us // s]
            uvp = uv_new[vs[pick] // s, us[pick] // s].astype(np.float64)
            rng_, _ = sample_maps(c["ref"], uvp[:, 0], uvp[:, 1])
            fin = np.isfinite(rng_)
            pix = np.stack([uvp[fin, 0] + u0, uvp[fin, 1] + v0, np.ones(int(fin.sum()))], 1)
            rays = pix @ np.linalg.inv(c["H"]).T
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            src.append(p[pick][fin].astype(np.float64))
            dst.append(self.centres[cam] + rays * rng_[fin, None].astype(np.float64))
        n = sum(len(a) for a in src)
        if n < opt.min_flow_points:
            report.warnings.append(f"texture flow gave {n} correspondences < {opt.min_flow_points}: CPD motion kept")
            return reg_field
        return refit_field(reg_field, np.concatenate(src), np.concatenate(dst), prior=opt.flow_prior)

    def _on_reference(self, cam: str, c: dict, points: np.ndarray):
        """Where (N, 3) ``points`` land on camera ``cam``'s newest reference range map ``c["ref"]``: their
        grid coordinates (u, v), the reference range there and its slope (``sample_maps``), and their own
        range from the camera (in the points' float precision)."""
        u0, v0 = c["box"][:2]
        uv = project_rays(c["H"], points, self.centres[cam])
        refv, slope = sample_maps(c["ref"], uv[:, 0] - u0, uv[:, 1] - v0)
        rng_ = np.linalg.norm(points - self.centres[cam].astype(points.dtype), axis=1)
        return uv, refv, slope, rng_

    def _agreement(self, points: np.ndarray, cams: dict) -> float:
        """Share of ``points`` that land on a camera's reference and agree with it within its gate."""
        agree = np.zeros(len(points), bool)
        seen = np.zeros(len(points), bool)
        for cam, c in cams.items():
            _, refv, slope, rng_ = self._on_reference(cam, c, points)
            ok = np.isfinite(refv)
            seen |= ok
            agree |= ok & (np.abs(rng_ - refv) <= 2.0 * c["gate"] + 0.5 * slope)
        if not seen.any():
            return 0.0
        return float(agree.sum() / seen.sum())


def _anchored(before: np.ndarray, after: np.ndarray, mask: np.ndarray, anchors: dict,
              opt: TemporalOptions) -> np.ndarray:
    """(h, w) bool: the ``mask`` pixels of a stored map that one registration moved reliably: within
    ``carry_support_mm`` of the subsample it was fitted on, no nearby registration point that a newest
    camera sees disagreeing with it, and a displacement like that of the nearby registration points.
    before, after : (h, w, 3) the map before and after the motion.  Evaluated on every ``carry_stride``-th
    pixel; the other pixels take their lattice node's verdict (or their own where the node has no data)."""
    s = opt.carry_stride
    h, w = mask.shape
    node = np.zeros(mask.shape, bool)
    node[::s, ::s] = mask[::s, ::s]
    rep = np.repeat(np.repeat(node[::s, ::s], s, 0), s, 1)[:h, :w]
    own = mask & ~rep             # pixels whose lattice node has no data: tested themselves
    vs, us = np.nonzero(node | own)
    pb = before[vs, us].astype(np.float64)
    disp = after[vs, us].astype(np.float64) - pb
    k = 8
    d, idx = anchors["tree"].query(pb, k=k, distance_upper_bound=opt.carry_check_mm)
    near = np.isfinite(d)
    m = anchors["disp"].shape[0]
    idx = np.where(near, idx, 0)
    ok = d[:, 0] <= opt.carry_support_mm
    seen = near & anchors["seen"][idx]
    bad = (near & anchors["bad"][idx]).sum(1)
    ok &= bad <= opt.carry_max_bad * seen.sum(1)
    wgt = near.astype(np.float64)
    mean_disp = np.einsum("nk,nkc->nc", wgt, anchors["disp"][idx]) / np.maximum(wgt.sum(1), 1)[:, None]
    ok &= np.linalg.norm(disp - mean_disp, axis=1) <= opt.carry_max_dev_mm
    ok &= m > 0
    verdict = np.zeros(mask.shape, bool)
    verdict[vs, us] = ok
    lattice = np.repeat(np.repeat(verdict[::s, ::s], s, 0), s, 1)[:h, :w]
    return mask & np.where(own, verdict, lattice)


def _grey(texture: np.ndarray) -> np.ndarray:
    """(h, w) float32 grey levels of an (h, w, 3) texture."""
    return texture.astype(np.float32).mean(axis=2)


def _smooth_bias(residual: np.ndarray, u: np.ndarray, v: np.ndarray, shape: tuple[int, int],
                 sigma_px: float, clip_mm: float) -> np.ndarray:
    """Low-pass of scattered range residuals (normalised Gaussian convolution on the crop grid), read back
    at each sample (0 where no residual is near), whether a residual was near, and the residuals' local
    standard deviation around that low-pass (inf where none is near).
    residual, u, v : (N,) (NaN residual: no reference)."""
    import cv2

    h, w = shape
    ok = np.isfinite(residual) & (np.abs(residual) < clip_mm) & np.isfinite(u) & np.isfinite(v)
    iu = np.clip(np.rint(np.nan_to_num(u)).astype(np.int64), 0, w - 1)
    iv = np.clip(np.rint(np.nan_to_num(v)).astype(np.int64), 0, h - 1)
    idx = iv[ok] * w + iu[ok]
    num = np.bincount(idx, residual[ok], minlength=h * w).reshape(h, w).astype(np.float32)
    den = np.bincount(idx, minlength=h * w).reshape(h, w).astype(np.float32)
    k = int(2 * np.ceil(3 * sigma_px) + 1)
    num = cv2.GaussianBlur(num, (k, k), sigma_px)
    den = cv2.GaussianBlur(den, (k, k), sigma_px)
    sq = cv2.GaussianBlur(np.bincount(idx, residual[ok] ** 2, minlength=h * w).reshape(h, w).astype(np.float32),
                          (k, k), sigma_px)
    near = den > 0.05
    field = np.where(near, num / np.maximum(den, 1e-6), 0.0)
    spread = np.where(near, np.sqrt(np.maximum(sq / np.maximum(den, 1e-6) - field**2, 0.0)), np.inf)
    inside = np.isfinite(u) & np.isfinite(v) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    out = field[iv, iu].astype(np.float32)
    out[~inside] = 0.0
    local = spread[iv, iu].astype(np.float32)
    local[~inside] = np.inf
    return out, near[iv, iu] & inside, local


def _range_envelope(ref: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Local min and max of a range map (NaN: none) over a (2 radius + 1)^2 window; NaN where the
    window holds no finite value."""
    import cv2

    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    fin = np.isfinite(ref)
    lo = cv2.erode(np.where(fin, ref, np.inf).astype(np.float32), k)
    hi = cv2.dilate(np.where(fin, ref, -np.inf).astype(np.float32), k)
    # beyond the image border OpenCV pads with +-FLT_MAX, finite: treat as "no value" too
    lo[~(np.abs(lo) < 1e30)] = np.nan
    hi[~(np.abs(hi) < 1e30)] = np.nan
    return lo, hi


def _noise_mm(rng_map: np.ndarray) -> float | None:
    """Robust noise of a range map (mm) from second differences along rows and columns (MAD / sqrt 6),
    which a smooth surface leaves near zero; None when too few pixels have both neighbours."""
    ests = []
    for d2 in (rng_map[:, :-2] - 2 * rng_map[:, 1:-1] + rng_map[:, 2:],
               rng_map[:-2] - 2 * rng_map[1:-1] + rng_map[2:]):
        d2 = d2[np.isfinite(d2)]
        if len(d2) >= 16:
            ests.append(1.4826 * float(np.median(np.abs(d2))) / np.sqrt(6.0))
    return min(ests) if ests else None


