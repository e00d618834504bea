"""The live pipeline on the simulated rig: sync, triplet checks, drops, faults, recording, shutdown.

Small images (160x120, plane) keep it fast; the reconstruction is the real one.
"""
from __future__ import annotations

import dataclasses
import errno
import math

import pytest

from fringescan import session as session_module
from fringescan.config import CaptureConfig, ScanConfig, SimConfig
from fringescan.live import Scanner, SessionRecorder, open_devices
from fringescan.session import SessionReader

SIM = SimConfig(scene="plane", size=(160, 120), render={"msaa_samples": 0, "shadow_scale": 1}, jitter_s=0.0001)


def _devices(**sim):
    return open_devices(ScanConfig(sim=dataclasses.replace(SIM, **sim)))


@pytest.mark.parametrize("frames,settle_s,refresh_hz,seed,worker",
                         [(100, 0.03, 60.0, 0, "process"), (25, 0.015, 75.0, 1, "thread")])
def test_100_triplets_no_unexpected_drop_at_the_simulators_rate(frames, settle_s, refresh_hz, seed, worker):
    devices = _devices(refresh_hz=refresh_hz, seed=seed)
    scanner = Scanner(devices, CaptureConfig(settle_s=settle_s, worker=worker), drop_oldest=True)
    try:
        report = scanner.run(frames=frames)
        elapsed_s = devices.clock.now_ns() / 1e9
    finally:
        devices.close()
    c = report.counters
    assert report.error is None and report.triplets_attempted == frames
    assert (c.triplets_accepted, c.discarded_torn, c.discarded_incomplete, c.discarded_out_of_order,
            c.images_timed_out) == (frames, 0, 0, 0, 0)
    assert devices.extra["pair"].renders == 3 * frames  # both cameras of a trigger share one render
    # every accepted triplet was reconstructed, dropped-oldest by design (where the reconstruction falls
    # behind capture), or still in progress at stop: none lost otherwise
    assert c.reconstructed + c.queue_dropped + c.unfinished_at_stop == frames and c.reconstruct_errors == 0
    # at the simulator's rate: each pattern costs the vsyncs that settle + trigger + exposure + transfer need
    sc = SIM
    per_pattern_s = settle_s + sc.trigger_latency_s + sc.exposure_s + sc.transfer_s
    vsyncs = math.ceil(per_pattern_s * refresh_hz)
    expected_s = 3 * frames * vsyncs / refresh_hz
    assert abs(elapsed_s - expected_s) < 2.0 / refresh_hz
    assert report.shutdown_s < 2.0


@pytest.mark.parametrize("latency_s", [0.012, 0.025])
def test_triggering_before_the_display_settles_gives_torn_triplets_that_are_discarded(latency_s):
    devices = _devices(display_latency_s=latency_s)
    scanner = Scanner(devices, CaptureConfig(worker="thread", settle_s=0.0))
    try:
        report = scanner.run(frames=6)
    finally:
        devices.close()
    c = report.counters
    assert report.triplets_attempted == 6
    assert c.triplets_accepted == 0 and c.discarded_torn == 6 and c.reconstructed == 0
    assert any("torn" in f for f in report.faults)


@pytest.mark.parametrize("seed", [2, 3])
def test_dropped_images_make_incomplete_triplets_that_are_counted(seed):
    devices = _devices(drop_rate=0.08, seed=seed)
    scanner = Scanner(devices, CaptureConfig(worker="thread", grab_timeout_s=0.2, max_consecutive_timeouts=6))
    try:
        report = scanner.run(frames=20)
    finally:
        devices.close()
    c = report.counters
    assert report.error is None
    assert c.images_timed_out >= 1 and c.discarded_incomplete >= 1
    assert c.discarded_incomplete <= c.images_timed_out
    assert c.triplets_accepted + c.discarded_incomplete == 20 and c.discarded_torn == 0
    assert c.reconstructed == c.triplets_accepted  # simulated time: the queue waits, drops nothing


def test_camera_that_stops_answering_stops_the_scan_cleanly_with_the_recording_intact(tmp_path):
    devices = _devices(stall_after_images=3 * 5 + 1)  # the right camera dies during triplet 5
    record = SessionRecorder(tmp_path / "session", devices.rig, config_toml="backend = \"sim\"\n")
    scanner = Scanner(devices, CaptureConfig(grab_timeout_s=0.3, max_consecutive_timeouts=2), record=record)
    try:
        report = scanner.run(frames=20)
        assert devices.projector.current_pattern == "white"  # shutdown left the subject in white light
    finally:
        devices.close()
    assert report.error is not None and "camera 'right' stopped answering" in report.error
    assert report.counters.triplets_accepted == 5 and report.recorded == 5
    assert report.shutdown_s < 2.0
    reader = SessionReader(tmp_path / "session")
    assert reader.indices == [0, 1, 2, 3, 4]
    for frame in reader:
        assert frame.left.white.mean() > frame.left.pos.mean()
    assert (tmp_path / "session" / "scan_config.toml").read_text() == "backend = \"sim\"\n"


def test_full_disk_while_recording_loses_no_completed_frame(tmp_path, monkeypatch):
    real_open = open
    budget = {"bytes": None}

    class FullDisk:
        """A real file whose writes stop at a byte budget with ENOSPC, as a full disk does."""

        def __init__(self, f):
            self.f = f

        def write(self, data):
            room = budget["bytes"]
            if room is not None and len(data) > room:
                self.f.write(data[:room])
                budget["bytes"] = 0
                raise OSError(errno.ENOSPC, "No space left on device")
            if room is not None:
                budget["bytes"] = room - len(data)
            return self.f.write(data)

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    def full_disk_open(path, mode="r", *a, **kw):
        f = real_open(path, mode, *a, **kw)
        return FullDisk(f) if "w" in mode else f

    devices = _devices()
    record = SessionRecorder(tmp_path / "s", devices.rig)
    monkeypatch.setattr(session_module, "open", full_disk_open, raising=False)
    frame_bytes = None

    scanner = Scanner(devices, CaptureConfig(worker="thread"), record=record)
    # room for about 3.5 frames of PNGs: learn a frame's size from the first one written
    orig_write = record.writer.write_frame

    def write_frame(frame):
        nonlocal frame_bytes
        out = orig_write(frame)
        if frame_bytes is None:
            frame_bytes = sum(p.stat().st_size for p in out.iterdir())
            budget["bytes"] = int(2.5 * frame_bytes)
        return out

    record.writer.write_frame = write_frame
    try:
        report = scanner.run(frames=12)
    finally:
        devices.close()
    assert report.error is not None and "No space left on device" in report.error
    assert "failed after" in report.error and "intact" in report.error
    written = report.recorded
    assert 2 <= written <= 4
    reader = SessionReader(tmp_path / "s")
    assert reader.indices == list(range(written))
    for frame in reader:  # every frame complete and decodable
        assert frame.left.pos.shape == (120, 160)
    leftovers = [p.name for p in (tmp_path / "s" / "frames").iterdir() if p.name.startswith(".")]
    assert leftovers == []
    assert report.counters.triplets_accepted < 12  # the scan stopped


def test_start_stop_and_reopen():
    devices = _devices(seed=4)
    try:
        first = Scanner(devices, CaptureConfig(worker="thread")).run(frames=3)
        second = Scanner(devices, CaptureConfig(worker="thread")).run(frames=2)  # same devices, started again
    finally:
        devices.close()
        devices.close()
    reopened = _devices(seed=4)
    try:
        third = Scanner(reopened, CaptureConfig(worker="thread")).run(frames=2)
    finally:
        reopened.close()
    for report, n in ((first, 3), (second, 2), (third, 2)):
        assert report.error is None and report.counters.triplets_accepted == n
        assert report.counters.reconstructed == n


def test_genicam_backend_runs_the_real_producer_and_rejects_non_fringe_images(tmp_path):
    """The hardware path end to end: headless projector window, two GenTL cameras (viky.cti, which
    films a game, not fringes), free-running grabs after the display settles. Every triplet is
    captured and then discarded by the checks; the scan stops cleanly."""
    import numpy as np

    from fringescan.config import CameraConfig, ProjectorConfig
    from fringescan.core.rig import CameraModel, Rig
    from fringescan.session import write_rig

    K = np.array([[500.0, 0, 200], [0, 500, 200], [0, 0, 1]])
    cam = CameraModel(K, np.zeros(5), (400, 400))
    write_rig(tmp_path / "rig.json", Rig(cam, cam, np.eye(3), np.array([-180.0, 0, 0])))
    cfg = ScanConfig(backend="genicam", rig=str(tmp_path / "rig.json"),
                     projector=ProjectorConfig(headless=True, period_px=20.0),
                     cameras={"left": CameraConfig(serial="0", pixel_format="Mono8"),
                              "right": CameraConfig(serial="1", pixel_format="RGBa8")})
    devices = open_devices(cfg)
    try:
        report = Scanner(devices, CaptureConfig(worker="thread", settle_s=0.02, grab_timeout_s=2.0)).run(frames=2)
        assert devices.projector.current_pattern == "white"
    finally:
        devices.close()
    c = report.counters
    assert report.error is None and report.triplets_attempted == 2 and c.images_timed_out == 0
    assert c.triplets_accepted + c.discarded_torn == 2 and c.discarded_torn >= 1


def test_v4l2_backend_end_to_end_on_image_sequences(tmp_path):
    """Free-running V4L2 cameras (OpenCV image sequences holding a simulated rig's pos/neg/white
    frames in capture order) with the headless projector window: triplets assemble, pass the checks
    and reconstruct to the same cloud size as the frames reconstructed directly."""
    import cv2

    from fringescan.config import CameraConfig, ProjectorConfig
    from fringescan.reconstruction import reconstruct_frame
    from fringescan.session import write_rig
    from fringescan.sim.render import Renderer, RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.scenes import make_scene

    sim_rig = SimRig.default(size=(160, 120))
    renderer = Renderer(sim_rig, make_scene("sphere", rig=sim_rig, seed=2), RenderOptions(seed=2))
    frames = [renderer.render_frame(i) for i in range(2)]
    for cam in ("left", "right"):
        (tmp_path / cam).mkdir()
        for i, frame in enumerate(frames):
            for k, (_, img) in enumerate(getattr(frame, cam).items()):
                cv2.imwrite(str(tmp_path / cam / f"img_{3 * i + k:03d}.png"), img)
    write_rig(tmp_path / "rig.json", sim_rig.to_rig())
    cfg = ScanConfig(backend="v4l2", rig=str(tmp_path / "rig.json"),
                     projector=ProjectorConfig(headless=True),
                     cameras={c: CameraConfig(source=str(tmp_path / c / "img_%03d.png")) for c in ("left", "right")})
    devices = open_devices(cfg)
    sizes = {}
    try:
        scanner = Scanner(devices, CaptureConfig(worker="thread", settle_s=0.0), drop_oldest=False,
                          on_result=lambda item, result, fused, t: sizes.__setitem__(item.frame.index,
                                                                                      len(result.cloud)))
        report = scanner.run(frames=2)
    finally:
        devices.close()
    c = report.counters
    assert report.error is None and c.triplets_accepted == 2 and c.discarded_torn == 0
    rig = sim_rig.to_rig()
    assert sizes == {i: len(reconstruct_frame(rig, f).cloud) for i, f in enumerate(frames)}
    assert min(sizes.values()) > 100


@pytest.mark.parametrize("delay_s,latency_s,clean", [(0.02, 0.012, True), (0.0, 0.012, False), (0.03, 0.025, True)])
def test_hardware_triggered_cameras_expose_on_the_projector_sync(delay_s, latency_s, clean):
    """Cameras on the projector's sync line: no software trigger; their trigger delay must cover the
    display latency, or every triplet is torn."""
    devices = _devices(trigger="hardware", trigger_delay_s=delay_s, display_latency_s=latency_s)
    assert devices.cameras["left"].trigger_mode == "hardware"
    try:
        report = Scanner(devices, CaptureConfig(worker="thread", settle_s=0.0)).run(frames=4)
    finally:
        devices.close()
    c = report.counters
    assert report.error is None and c.images_timed_out == 0
    assert (c.triplets_accepted, c.discarded_torn) == ((4, 0) if clean else (0, 4))


def test_simulated_scans_before_during_and_after_a_projector_window_in_the_same_process():
    """A projector window has its own GL context; the simulator's renders stay right around it."""
    from fringescan.drivers.projector import WindowProjector

    def scan(seed):
        devices = _devices(seed=seed)
        try:
            c = Scanner(devices, CaptureConfig(worker="thread")).run(frames=2).counters
        finally:
            devices.close()
        return c.triplets_accepted, c.discarded_torn

    assert scan(6) == (2, 0)
    with WindowProjector(headless=True) as projector:
        projector.show("pos")
        assert scan(7) == (2, 0)
        projector.show("neg")  # and the window still draws
        assert projector.read_back().std() > 50
    assert scan(8) == (2, 0)
