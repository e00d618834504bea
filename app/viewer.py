"""Every Rerun call of fringescan lives here (live scan, replay, calibration).

Entity layout (world frame = left camera frame, mm, ``rr.ViewCoordinates.RDF``)::

    world                    static: view coordinates RDF
    world/cloud              per frame: the frame's dense cloud (Points3D)
    world/sparse             per frame: the sparse model (hidden in the default 3D view)
    world/fused              per frame, with --spacetime: the space-time fused cloud
    world/left, world/right  static: camera pose (Transform3D) and intrinsics (Pinhole)
    world/left/image         per frame: that camera's white image (texture)
    timings/<stage>          per frame: stage durations, ms (Scalars)
    counters/<name>          per frame: drop and discard counters (Scalars)
    totals/<name>            per frame: triplets accepted, reconstructed, recorded (Scalars)
    log                      warnings and errors (TextLog)

Each frame sets its timelines first: ``frame`` (sequence = frame index) and ``capture_time``
(duration since the scan started).

Where to send the data follows ``rr.script_add_args``: ``--save FILE.rrd`` writes a file,
``--connect`` / ``--url URL`` stream to a running viewer, ``--stdout`` pipes, ``--serve`` starts
a gRPC server bound to 127.0.0.1 (the ``rerun`` CLI as a child process: the SDK's in-process server
listens on every interface) and keeps it serving after the scan until Ctrl-C. With no flag: spawn a
native viewer where there is a display (``DISPLAY`` or ``WAYLAND_DISPLAY`` set); else (no display,
or ``--headless``) save to ``fringescan-YYYYmmdd-HHMMSS.rrd`` in the working folder and print its
path: a headless machine has no viewer to show it, and a file loses nothing.
"""
from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import time
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import rerun as rr

    from fringescan.core.records import PointCloud
    from fringescan.core.rig import Rig

APPLICATION_ID = "fringescan"
CAMERAS = ("left", "right")


def add_viewer_args(parser: argparse.ArgumentParser) -> None:
    """Add the Rerun sink options (``rr.script_add_args`` conventions) to ``parser``."""
    import rerun as rr

    rr.script_add_args(parser)
    helps = {"serve": "serve gRPC on 127.0.0.1 (URL printed), kept up after the scan until Ctrl-C",
             "headless": "spawn no viewer (without another option: save to fringescan-DATE.rrd here)",
             "save": "save to this .rrd file"}
    for action in parser._actions:  # say what these options do here (see the module docstring)
        if action.dest in helps:
            action.help = helps[action.dest]


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def blueprint(subject_mm: tuple[float, float, float] = (90.0, 0.0, 700.0)):
    """3D view beside both camera images; stage timings and drop counters below.

    The 3D eye starts behind and above the rig looking at ``subject_mm`` (world frame, mm): a face
    700 mm ahead is a small thing in a view fitted to the cameras and the subject together.
    """
    import rerun.blueprint as rrb

    x, y, z = subject_mm
    eye = rrb.EyeControls3D(position=[x - 70.0, y - 90.0, z - 330.0], look_target=[x, y, z],
                            eye_up=[0.0, -1.0, 0.0])
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial3DView(name="3D", origin="world", eye_controls=eye,
                                  # the sparse model is logged but hidden: it would cover the dense cloud
                                  contents=["+ world/**", "- world/sparse"]),
                rrb.Vertical(
                    rrb.Spatial2DView(name="left camera", origin="world/left"),
                    rrb.Spatial2DView(name="right camera", origin="world/right"),
                ),
                column_shares=[3, 1],
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="stage timings (ms)", origin="timings"),
                rrb.TimeSeriesView(name="drops and discards", origin="counters"),
                rrb.TextLogView(name="log", origin="log"),
            ),
            row_shares=[3, 1],
        ),
        collapse_panels=True,
    )


def open_recording(args: argparse.Namespace, *, application_id: str = APPLICATION_ID,
                   recording_id: str | None = None) -> "rr.RecordingStream":
    """A RecordingStream connected to the sink the options ask for (see module docstring)."""
    import rerun as rr

    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    bp = blueprint()
    save = getattr(args, "save", None)
    if getattr(args, "stdout", False):
        rec.stdout(default_blueprint=bp)
    elif getattr(args, "serve", False):
        url = _start_server(rec)
        rec.connect_grpc(url, default_blueprint=bp)
        print(f"rerun: serving gRPC on 127.0.0.1: open it with `rerun {url}`", file=sys.stderr)
    elif getattr(args, "connect", False) or getattr(args, "url", None):
        rec.connect_grpc(getattr(args, "url", None), default_blueprint=bp)
    elif save is not None:
        parent = os.path.dirname(os.path.abspath(save))
        if not os.path.isdir(parent):
            raise ValueError(f"--save {save}: folder {parent} does not exist")
        rec.save(save, default_blueprint=bp)
    elif not getattr(args, "headless", False) and has_display():
        rec.spawn(default_blueprint=bp)
    else:
        path = os.path.abspath(time.strftime("fringescan-%Y%m%d-%H%M%S.rrd"))
        rec.save(path, default_blueprint=bp)
        print(f"rerun: no display: saving to {path} (view it with `rerun {path}`)", file=sys.stderr)
    return rec


_SERVERS: dict[int, subprocess.Popen] = {}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(rec, *, timeout_s: float = 10.0) -> str:
    """A ``rerun --serve-grpc`` child bound to 127.0.0.1; returns its proxy URL."""
    exe = shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
    if not os.path.exists(exe):
        raise OSError("--serve: the rerun command (rerun-sdk) is not installed")
    port = int(os.environ.get("FRINGESCAN_RERUN_PORT", 0)) or _free_port()
    proc = subprocess.Popen([exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    while True:  # wait for it to listen
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise OSError(f"--serve: the rerun gRPC server did not start on 127.0.0.1:{port}") from None
            time.sleep(0.05)
    _SERVERS[id(rec)] = proc
    return f"rerun+http://127.0.0.1:{port}/proxy"


def serve_until_interrupted(rec: "rr.RecordingStream") -> None:
    """With ``--serve``: keep the server up for viewers until Ctrl-C (``rr.script_teardown``)."""
    proc = _SERVERS.get(id(rec))
    if proc is None:
        return
    print("rerun: still serving; Ctrl-C to stop", file=sys.stderr)
    try:
        while proc.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass


def flush_recording(rec: "rr.RecordingStream", *, timeout_s: float = 1.0) -> None:
    """Send what is buffered, waiting at most ``timeout_s``."""
    rec.flush(timeout_sec=timeout_s)


def close_recording(rec: "rr.RecordingStream", *, timeout_s: float = 1.0) -> None:
    """Flush what is buffered (bounded by ``timeout_s``) and close the sink (and its server)."""
    try:
        rec.flush(timeout_sec=timeout_s)
    finally:
        rec.disconnect()
        proc = _SERVERS.pop(id(rec), None)
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()


def log_rig(rec: "rr.RecordingStream", rig: "Rig") -> None:
    """Static: coordinates (RDF) and both cameras' pose and intrinsics."""
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    # X_right = R X_left + T, so the right camera's pose in the world is (R^T, -R^T T).
    poses = {"left": (np.eye(3), np.zeros(3)), "right": (rig.R.T, -rig.R.T @ rig.T)}
    for name in CAMERAS:
        cam = getattr(rig, name)
        rot, trans = poses[name]
        rec.log(f"world/{name}", rr.Transform3D(translation=trans, mat3x3=rot), static=True)
        rec.log(f"world/{name}", rr.Pinhole(image_from_camera=cam.K, resolution=list(cam.size),
                                           camera_xyz=rr.ViewCoordinates.RDF,
                                           image_plane_distance=100.0), static=True)


def set_frame_time(rec: "rr.RecordingStream", index: int, capture_time_s: float | None = None) -> None:
    """Set this frame's timelines; call first for every frame."""
    rec.set_time("frame", sequence=int(index))
    if capture_time_s is not None:
        rec.set_time("capture_time", duration=float(capture_time_s))


def log_images(rec: "rr.RecordingStream", images: dict[str, np.ndarray]) -> None:
    """Per frame: each camera's white image, (H, W) or (H, W, 3) uint8/uint16."""
    import rerun as rr

    for name, img in images.items():
        if img.dtype == np.uint16:  # the viewer shows 8 bits; keep the image light on the wire
            img = (img >> 8).astype(np.uint8)
        rec.log(f"world/{name}/image", rr.Image(img))


def log_cloud(rec: "rr.RecordingStream", cloud: "PointCloud", *, entity: str = "world/cloud",
              radius_mm: float = 0.4) -> None:
    """Per frame: a cloud (points in mm in the world frame, RGB colours) at ``entity``:
    "world/cloud" the frame's own, "world/fused" the space-time one."""
    import rerun as rr

    rec.log(entity, rr.Points3D(cloud.points, colors=cloud.colors, radii=radius_mm))


def log_sparse(rec: "rr.RecordingStream", points_mm: np.ndarray, *, radius_mm: float = 0.8) -> None:
    """Per frame: the sparse model (matched fringe change-overs), (N, 3) mm, drawn in one colour."""
    import rerun as rr

    rec.log("world/sparse", rr.Points3D(points_mm, colors=[255, 160, 0], radii=radius_mm))


def log_timings(rec: "rr.RecordingStream", timings_ms: dict[str, float]) -> None:
    """Per frame: one scalar per stage, ms."""
    import rerun as rr

    for stage, value in timings_ms.items():
        rec.log(f"timings/{stage}", rr.Scalars(float(value)))


# running totals of what went well: logged apart, so that the drops view shows only what was lost
_TOTALS = ("triplets_accepted", "reconstructed", "recorded")


def log_counters(rec: "rr.RecordingStream", counters: dict[str, int]) -> None:
    """Per frame: running totals of drops and discards (``counters/``), and of the triplets
    accepted, reconstructed and recorded (``totals/``)."""
    import rerun as rr

    for name, value in counters.items():
        rec.log(f"{'totals' if name in _TOTALS else 'counters'}/{name}", rr.Scalars(float(value)))


def log_message(rec: "rr.RecordingStream", text: str, *, level: str = "WARN") -> None:
    import rerun as rr

    rec.log("log", rr.TextLog(text, level=level))


# ---- calibration (appended by the calibration engineer below this line) ----
#
# Entity layout of `fringescan calibrate` (its own blueprint; timeline ``grab`` = grab number):
#
#     calibration/<cam>/image            per grab: the camera's image
#     calibration/<cam>/image/corners    per grab: detected board corners (green: still, orange: moving)
#     calibration/<cam>/image/uncovered  per grab: coverage cells no accepted view has reached (red boxes)
#     calibration/accepted               per grab: number of views accepted so far (Scalars)
#     calibration/status                 per grab: what the operator should do next (TextLog)
#     world/...                          at the end: the calibrated rig (see log_rig)

def calibration_blueprint():
    """Both camera images with their detections and coverage; accepted count and status below."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(name="left camera", origin="calibration/left/image"),
                rrb.Spatial2DView(name="right camera", origin="calibration/right/image"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="views accepted", origin="calibration/accepted"),
                rrb.TextLogView(name="status", origin="calibration/status"),
            ),
            row_shares=[3, 1],
        ),
        collapse_panels=True,
    )


def open_calibration_recording(args: argparse.Namespace) -> "rr.RecordingStream":
    """A recording for `fringescan calibrate` (same sink options as a scan), with its blueprint."""
    rec = open_recording(args, application_id=f"{APPLICATION_ID}-calibrate")
    rec.send_blueprint(calibration_blueprint())
    return rec


def log_calibration_update(rec: "rr.RecordingStream", images: dict[str, np.ndarray], state) -> None:
    """Per grab of the live calibration: images, detected corners, uncovered cells, status.

    state : `fringescan.calibration.LiveState` (grabs, accepted, detections, still_count,
    coverage: camera -> (ny, nx) corner counts, last_event).
    """
    import rerun as rr

    rec.set_time("grab", sequence=int(state.grabs))
    for name, img in images.items():
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        rec.log(f"calibration/{name}/image", rr.Image(img))
        det = (state.detections or {}).get(name)
        if det is not None:
            colour = [60, 220, 60] if state.still_count > 0 else [255, 160, 0]
            rec.log(f"calibration/{name}/image/corners", rr.Points2D(det.corners, colors=colour, radii=3.0))
        else:
            rec.log(f"calibration/{name}/image/corners", rr.Clear(recursive=False))
        counts = (state.coverage or {}).get(name)
        if counts is not None:
            ny, nx = counts.shape
            h, w = img.shape[:2]
            cy, cx = np.nonzero(counts == 0)
            if cx.size:
                mins = np.stack([cx * w / nx, cy * h / ny], axis=1)
                sizes = np.tile([w / nx, h / ny], (cx.size, 1))
                rec.log(f"calibration/{name}/image/uncovered",
                        rr.Boxes2D(mins=mins, sizes=sizes, colors=[255, 60, 60]))
            else:
                rec.log(f"calibration/{name}/image/uncovered", rr.Clear(recursive=False))
    rec.log("calibration/accepted", rr.Scalars(float(state.accepted)))
    if state.last_event:
        rec.log("calibration/status", rr.TextLog(state.last_event, level="INFO"))


def log_calibration_result(rec: "rr.RecordingStream", rig: "Rig", report) -> None:
    """At the end of a calibration: the rig (static, as a scan logs it) and the report's lines."""
    import rerun as rr

    log_rig(rec, rig)
    for line in report.lines():
        rec.log("calibration/status", rr.TextLog(line, level="WARN" if line.startswith("warning") else "INFO"))
