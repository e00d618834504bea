"""`fringescan calibrate`: stereo calibration from board views, projector response from a grey ramp.

From saved images:
  fringescan calibrate --from DIR --board 9x6 --square-mm 20 --out rig.json
      DIR holds pairs left_NNN.png / right_NNN.png (same NNN = same instant). --board gives the
      checkerboard's INNER corners (COLSxROWS; use an asymmetric board such as 9x6).
  fringescan calibrate --from DIR --charuco 7x5 --square-mm 30 --marker-mm 22 [--dict DICT_5X5_100] --out rig.json
      a ChArUco board of 7x5 squares; partial views count.
  ... --response RAMP_DIR
      also fit the projector response from RAMP_DIR/ramp_LLL_left.png, ramp_LLL_right.png: a matte
      surface (a white wall or card filling the projector's light) photographed by both cameras
      while the projector shows the uniform grey level LLL (000..255; 000 and 255 required, 16-32
      levels recommended, camera exposure fixed and not saturating at 255). The fitted response
      (black level removed, normalised by level 255, monotone) goes into rig.json as
      projector.response_lut.
  fringescan calibrate --rig rig.json --response RAMP_DIR --out rig.json
      only (re)measure the response; the stereo calibration is copied from --rig.

Live (no --from): the projector shows white and both cameras watch the board; a view is taken
when the board has been still for a few frames and adds image coverage or a new pose, until
--views views; detections and coverage are drawn in Rerun (see --save/--connect/--serve). With
--measure-response the ramp is shown afterwards (hold a white card or face a wall).
  fringescan calibrate --backend sim --board 9x6 --square-mm 20 --views 15 --out rig.json --save calib.rrd

The report (per-view and overall RMS reprojection error, epipolar error, coverage, rejected
views and why) is printed; --report FILE.json also writes it.
"""
from __future__ import annotations

import argparse
import sys


def add_parser(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = __doc__
    src = p.add_argument_group("input")
    src.add_argument("--from", dest="from_dir", metavar="DIR", help="folder of left_NNN.png / right_NNN.png pairs")
    src.add_argument("--response", metavar="RAMP_DIR",
                     help="folder of ramp_LLL_left.png / ramp_LLL_right.png grey-ramp images")
    src.add_argument("--rig", metavar="RIG.json", help="start from this calibration (with --response only)")
    board = p.add_argument_group("board")
    kind = board.add_mutually_exclusive_group()
    kind.add_argument("--board", metavar="COLSxROWS", help="checkerboard inner corners, e.g. 9x6")
    kind.add_argument("--charuco", metavar="SQUARESxSQUARES", help="ChArUco board squares, e.g. 7x5")
    board.add_argument("--square-mm", type=float, help="square side, mm")
    board.add_argument("--marker-mm", type=float, help="ChArUco marker side, mm")
    board.add_argument("--dict", default="DICT_5X5_100", metavar="DICT",
                       help="ChArUco marker dictionary, an OpenCV name such as DICT_4X4_50, DICT_5X5_100 "
                            "(default), DICT_6X6_250, DICT_APRILTAG_36h11")
    fit = p.add_argument_group("fit")
    fit.add_argument("--fix-k3", action="store_true", help="do not fit k3 (narrow lenses)")
    fit.add_argument("--rational", action="store_true", help="8-coefficient rational distortion model")
    fit.add_argument("--min-views", type=int, default=5, help="fewest views left after rejection (default 5)")
    fit.add_argument("--max-view-rms-px", type=float, default=2.0,
                     help="reject any view whose RMS reprojection error exceeds this (default 2 px)")
    out = p.add_argument_group("output")
    out.add_argument("--out", metavar="RIG.json", required=True, help="where to write rig.json")
    out.add_argument("--report", metavar="FILE.json", help="also write the report as JSON")
    live = p.add_argument_group("live (no --from)")
    live.add_argument("--backend", choices=("sim", "genicam", "v4l2"), default="sim",
                      help="devices (default sim: a simulated rig and board)")
    live.add_argument("--config", metavar="FILE.toml", help="device configuration (as for fringescan scan)")
    live.add_argument("--views", type=int, default=15, help="views to collect (default 15)")
    live.add_argument("--size", nargs=2, type=int, default=(800, 600), metavar=("W", "H"),
                      help="sim and v4l2: camera image size (default 800 600)")
    live.add_argument("--seed", type=int, default=0, help="sim: seed of the board's poses and noise")
    live.add_argument("--save-views", metavar="DIR", help="write the accepted views as left_NNN.png / right_NNN.png")
    live.add_argument("--measure-response", action="store_true", help="show and measure the grey ramp after the views")
    live.add_argument("--ramp-levels", type=int, default=17, help="grey levels of the live ramp (default 17)")
    from fringescan.viewer import add_viewer_args

    add_viewer_args(p)


def _board(args):
    from fringescan.core.calibration import parse_board

    if not (args.board or args.charuco):
        return None
    if args.square_mm is None:
        raise ValueError("--square-mm is needed with --board/--charuco")
    if args.board and args.marker_mm is not None:
        raise ValueError("--marker-mm applies to --charuco only")
    return parse_board(args.board or args.charuco, args.square_mm, charuco=bool(args.charuco),
                       marker_mm=args.marker_mm, dictionary=args.dict)


def run(args: argparse.Namespace) -> int:
    from fringescan import calibration as cal
    from fringescan.core.calibration import CalibrationOptions
    from fringescan.session import read_rig, write_rig

    board = _board(args)
    options = CalibrationOptions(min_views=args.min_views, max_view_rms_px=args.max_view_rms_px,
                                 fix_k3=args.fix_k3, rational=args.rational)
    if args.rig and (args.from_dir or board):
        raise ValueError("--rig is for re-measuring the response of an existing calibration; "
                         "give it without --from/--board")
    response = None
    report = None
    if args.from_dir or args.rig:
        if args.from_dir:
            if board is None:
                raise ValueError("--from needs the board: --board COLSxROWS or --charuco SQUARESxSQUARES")
            print(f"calibrating from {args.from_dir} ({cal.describe_board(board)})", flush=True)
            result = cal.calibrate_folder(args.from_dir, board, options, progress=_progress)
            rig, report = result.rig, result.report
            print("\n".join(report.lines()))
        else:
            if not args.response:
                raise ValueError("--rig needs --response RAMP_DIR (there is nothing else to do)")
            rig = read_rig(args.rig)
        if args.response:
            response = cal.response_from_folder(args.response)
            print("\n".join(cal.response_lines(response)))
            rig = cal.with_response(rig, response.lut)
    else:
        if board is None:
            raise ValueError("live calibration needs the board: --board COLSxROWS or --charuco SQUARESxSQUARES")
        if args.response:
            raise ValueError("--response RAMP_DIR needs --from DIR (board views) or --rig RIG.json (an existing "
                             "calibration); to measure the ramp live, use --measure-response")
        rig, report, response = _live(args, board, options)
    write_rig(args.out, rig)
    if args.report:
        cal.write_report(args.report, report, response)
    print(f"wrote {args.out}" + (f" and {args.report}" if args.report else ""))
    return 0


def _progress(items):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency; without it, no bar
        return items
    return tqdm(items, desc="detecting", unit="pair", file=sys.stderr, leave=False)


def _live(args, board, options):
    from fringescan import calibration as cal
    from fringescan import viewer

    if args.views < 3:
        raise ValueError(f"--views must be >= 3, got {args.views}")
    projector, cameras, scene = _open_devices(args, board)
    rec = viewer.open_calibration_recording(args)
    live = cal.LiveCalibrator(projector, cameras, board, cal.LiveOptions(views=args.views),
                              on_update=lambda images, state: viewer.log_calibration_update(rec, images, state))
    response = None
    from fringescan.drivers.base import DeviceError

    try:
        _start(projector, "projector")
        for name, cam in cameras.items():
            _start(cam, f"{name} camera")
        try:
            live.collect()
        except (DeviceError, TimeoutError) as exc:
            raise OSError(f"capture stopped: {exc}") from exc
        if args.measure_response:
            if scene is not None:
                scene.mode = "ramp"  # sim: the operator now faces the wall
            from fringescan.sim.boards import ramp_levels

            ramp = cal.measure_ramp_live(projector, cameras, ramp_levels(args.ramp_levels))
            response = cal.measure_response(ramp)
    except BaseException:
        viewer.close_recording(rec)
        raise
    finally:
        for cam in cameras.values():
            cam.close()
        projector.close()
    if args.save_views:
        live.save_views(args.save_views)
    try:
        result = live.calibrate(options)
        print("\n".join(result.report.lines()))
        rig = result.rig
        if response is not None:
            print("\n".join(cal.response_lines(response)))
            rig = cal.with_response(rig, response.lut)
        viewer.log_calibration_result(rec, rig, result.report)
    finally:
        viewer.close_recording(rec)
    return rig, result.report, response


def _start(device, what: str) -> None:
    """Start a device; any failure becomes one clear error naming it (no driver traceback)."""
    try:
        device.start()
    except Exception as exc:  # drivers raise their toolkit's own types (pyglet, harvesters, cv2)
        raise OSError(f"cannot start the {what}: {type(exc).__name__}: {exc}") from exc


def _open_devices(args, board):
    """(projector, cameras, sim scene or None) for the live loop."""
    if args.backend == "sim":
        from fringescan.sim.boards import open_sim_devices
        from fringescan.sim.rig import SimRig

        sim_rig = SimRig.default(size=tuple(args.size), gamma=2.2)
        projector, cameras, scene = open_sim_devices(sim_rig, board, seed=args.seed, n_poses=max(2 * args.views, 10))
        return projector, cameras, scene
    from fringescan.config import ScanConfig, load_config

    cfg = load_config(args.config) if args.config else ScanConfig()
    cfg = cfg.replace(backend=args.backend)
    from fringescan.drivers.projector import WindowProjector

    p = cfg.projector
    projector = WindowProjector(backend=p.backend, monitor=p.monitor, period_px=p.period_px,
                                phase0_rad=p.phase0_rad, inverse_response=None, headless=p.headless)
    cameras = {}
    try:
        for name in ("left", "right"):
            c = cfg.cameras[name]
            if args.backend == "genicam":
                from fringescan.drivers.genicam import GenICamCamera

                cameras[name] = GenICamCamera(name, serial=c.serial or None, model=c.model or None,
                                              device_id=c.device_id or None, pixel_format=c.pixel_format or None,
                                              exposure_s=c.exposure_s or None, gain_db=c.gain_db, trigger=c.trigger)
            else:
                from fringescan.drivers.v4l2 import V4L2Camera

                if not c.source:
                    raise ValueError(f"[cameras.{name}] needs source = \"/dev/videoN\" for the v4l2 backend")
                cameras[name] = V4L2Camera(name, c.source, size=tuple(args.size), exposure_s=c.exposure_s or None,
                                           gray=c.gray)
    except BaseException:
        for cam in cameras.values():
            cam.close()
        projector.close()
        raise
    return projector, cameras, None
