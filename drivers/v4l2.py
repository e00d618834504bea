"""V4L2 cameras (webcams, USB3 UVC cameras) through OpenCV's VideoCapture.

``source`` is a device path (``/dev/video0``), an index (``0``), or, for tests and offline
playback, an image sequence (``seq/img_%03d.png``, OpenCV's CAP_IMAGES) or a video file. These
cameras run free: no trigger, host timestamps. A read runs on the camera's own thread so that
``grab(timeout_s=...)`` can give up on a device that stopped answering.
"""
from __future__ import annotations

import queue
import threading
import time

import numpy as np

from .base import CapturedImage, DeviceError, DeviceTimeout, Lifecycle


def _open_capture(source: str | int):
    import cv2

    if isinstance(source, int) or (isinstance(source, str) and source.isdigit()):
        return cv2.VideoCapture(int(source), cv2.CAP_V4L2)
    if "%" in str(source):
        return cv2.VideoCapture(str(source), cv2.CAP_IMAGES)
    if str(source).startswith("/dev/"):
        return cv2.VideoCapture(str(source), cv2.CAP_V4L2)
    return cv2.VideoCapture(str(source), cv2.CAP_ANY)


class V4L2Camera(Lifecycle):
    """A free-running OpenCV/V4L2 camera.

    Parameters
    ----------
    camera_id : the name this camera has in fringescan ("left", "right").
    source : device path, index, image-sequence pattern or video file.
    size : (width, height) to ask for, or None to keep the device's.
    exposure_s : manual exposure where the device supports it (V4L2 counts in 100 us units).
    gray : convert to (H, W) grey; else (H, W, 3) RGB.
    """

    def __init__(self, camera_id: str, source: str | int, *, size: tuple[int, int] | None = None,
                 exposure_s: float | None = None, gray: bool = True) -> None:
        super().__init__()
        self._name = f"V4L2 camera {camera_id!r} ({source})"
        self._id = camera_id
        self._source = source
        self._requested_size = size
        self._exposure_s = exposure_s
        self._gray = gray
        self._cap = None
        self._size = tuple(size) if size else None
        self._requests: queue.Queue = queue.Queue()
        self._results: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._counter = 0
        self._pending = 0

    @property
    def camera_id(self) -> str:
        return self._id

    @property
    def size(self) -> tuple[int, int]:
        if self._size is None:
            raise DeviceError(f"{self._name}: size is known once started")
        return self._size

    supports_software_trigger = property(lambda self: False)
    supports_hardware_trigger = property(lambda self: False)
    supports_timestamps = property(lambda self: False)
    trigger_mode = property(lambda self: "free")

    def start(self) -> None:
        import cv2

        self._begin_start()
        try:
            cap = _open_capture(self._source)
            if not cap.isOpened():
                raise DeviceError(f"{self._name}: cannot open (no such device, file or image sequence)")
            if self._requested_size is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(self._requested_size[0]))
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(self._requested_size[1]))
            if self._exposure_s is not None:
                cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2 "manual"
                if not cap.set(cv2.CAP_PROP_EXPOSURE, float(self._exposure_s) * 1e4):
                    cap.release()
                    raise DeviceError(f"{self._name}: the device refused exposure {self._exposure_s} s")
        except BaseException:
            self._end_start()
            raise
        self._cap = cap
        self._stop_event = threading.Event()
        self._thread = threading.Thread(target=self._reader, name=f"v4l2-{self._id}", daemon=True)
        self._thread.start()

    def _reader(self) -> None:
        # Serve one read per request, so a stuck device blocks this thread, never the caller.
        while not self._stop_event.is_set():
            try:
                self._requests.get(timeout=0.1)
            except queue.Empty:
                continue
            ok, img = self._cap.read()
            self._results.put((ok, img, time.monotonic_ns()))

    def trigger(self) -> None:
        raise DeviceError(f"{self._name} runs free: it has no trigger")

    def grab(self, *, timeout_s: float = 1.0) -> CapturedImage:
        import cv2

        self._require_started("grab()")
        if self._pending == 0:
            self._requests.put(True)
            self._pending = 1
        try:
            ok, img, stamp = self._results.get(timeout=float(timeout_s))
        except queue.Empty:
            raise DeviceTimeout(f"{self._name} sent no image within {timeout_s} s") from None
        self._pending = 0
        if not ok or img is None:
            raise DeviceError(f"{self._name}: no more images (device gone or end of stream)")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if self._gray else cv2.COLOR_BGR2RGB)
        h, w = img.shape[:2]
        if self._size is not None and (w, h) != tuple(self._size):
            raise DeviceError(f"{self._name}: image is {w}x{h}, expected {self._size[0]}x{self._size[1]}")
        self._size = (w, h)
        seq = self._counter
        self._counter += 1
        return CapturedImage(self._id, "", seq, stamp, np.ascontiguousarray(img), "host")

    def stop(self) -> None:
        with self._lock:
            thread, self._thread = self._thread, None
            if thread is not None:
                self._stop_event.set()
                thread.join(timeout=1.0)
                if thread.is_alive():
                    import logging

                    logging.getLogger(__name__).warning("%s: reader thread did not stop within 1 s", self._name)
            if self._cap is not None:
                self._cap.release()
                self._cap = None
            self._requests = queue.Queue()
            self._results = queue.Queue()
            self._pending = 0
            self._end_start()

    def close(self) -> None:
        if self._begin_close():
            self._closed = False  # let stop() run its normal path once
            self.stop()
            self._closed = True
