"""Device interfaces: a projector that shows patterns and cameras that grab them.

Small on purpose (after SLStudio's ``Projector``/``Camera``): the capture loop needs to show a
pattern and learn when it is on screen, then trigger and grab each camera. Capabilities are
properties (``supports_hardware_trigger``), never ``isinstance`` checks on a vendor class.

Every device is a context manager: ``with`` starts it and closes it; ``close()`` is idempotent and
a second ``start()`` raises ``DeviceError``. Every blocking call takes a keyword-only timeout in
seconds and raises ``DeviceTimeout`` (a ``TimeoutError``) when it runs out.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

#: Patterns a projector can show: the three of a triplet, plus black for setup.
PATTERN_NAMES = ("pos", "neg", "white", "black")
TRIPLET_PATTERNS = ("pos", "neg", "white")


class DeviceError(RuntimeError):
    """A device that cannot do what was asked (not found, already started, closed, ...)."""


class DeviceTimeout(TimeoutError):
    """A blocking device call ran out of time; the message names the device and the call."""


@dataclass(frozen=True)
class DisplayEvent:
    """A pattern reached the screen.

    frame : the projector's frame counter (one per vsync'd buffer swap that changed the image).
    timestamp_ns : when it became visible, on the clock the devices share (ns).
    pattern : the pattern's name.
    """

    frame: int
    timestamp_ns: int
    pattern: str


@dataclass(frozen=True, eq=False)
class CapturedImage:
    """One image from one camera; immutable (``pixels`` is read-only).

    camera_id : the camera's id.  pattern : what the projector showed for it ("" if unknown).
    sequence : the camera's frame number (device frame id where the device has one).
    timestamp_ns : exposure time, device clock where ``timestamp_source == "device"``, else the host
    clock when the image arrived.  pixels : (H, W) or (H, W, 3) uint8/uint16 ndarray.
    device_sequence : the camera's own frame number once the capture loop has relabelled
    ``sequence`` with its own numbering (`tagged`); -1 before.
    """

    camera_id: str
    pattern: str
    sequence: int
    timestamp_ns: int
    pixels: np.ndarray
    timestamp_source: str = "host"
    device_sequence: int = -1

    def __post_init__(self) -> None:
        px = self.pixels
        if not isinstance(px, np.ndarray) or px.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"pixels must be a uint8 or uint16 ndarray, got {getattr(px, 'dtype', type(px))}")
        if px.ndim not in (2, 3) or (px.ndim == 3 and px.shape[2] != 3):
            raise ValueError(f"pixels must be (H, W) or (H, W, 3), got {px.shape}")
        if px.flags.writeable:  # a read-only view: the record cannot be changed through it
            px = px.view()
            px.setflags(write=False)
            object.__setattr__(self, "pixels", px)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.pixels.shape[1], self.pixels.shape[0]

    def tagged(self, *, pattern: str, sequence: int) -> "CapturedImage":
        """The same image, relabelled with the pattern and sequence the capture loop assigned."""
        return CapturedImage(self.camera_id, pattern, sequence, self.timestamp_ns, self.pixels,
                             self.timestamp_source, device_sequence=self.sequence)


@runtime_checkable
class Projector(Protocol):
    """A projector: shows one full-screen pattern at a time."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the projected image in pixels."""

    @property
    def frame(self) -> int:
        """Frame counter: number of patterns shown so far."""

    def start(self) -> None: ...

    def show(self, pattern: str, *, timeout_s: float = 1.0) -> DisplayEvent:
        """Show ``pattern`` (one of PATTERN_NAMES); returns once it is on screen."""

    def white(self, *, timeout_s: float = 1.0) -> DisplayEvent: ...

    def black(self, *, timeout_s: float = 1.0) -> DisplayEvent: ...

    def close(self) -> None: ...

    def __enter__(self) -> "Projector": ...

    def __exit__(self, *exc) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """A camera: started, optionally triggered, grabbed."""

    @property
    def camera_id(self) -> str: ...

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of its images in pixels."""

    @property
    def supports_software_trigger(self) -> bool: ...

    @property
    def supports_hardware_trigger(self) -> bool: ...

    @property
    def supports_timestamps(self) -> bool:
        """True where images carry the device's exposure timestamps."""

    @property
    def trigger_mode(self) -> str:
        """"software" (expose on `trigger()`), "hardware" (on a line, e.g. the projector's sync
        output) or "free" (free running: the capture loop picks the images exposed after a pattern
        settled)."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def trigger(self) -> None:
        """Expose one image now (software trigger); DeviceError where unsupported."""

    def grab(self, *, timeout_s: float = 1.0) -> CapturedImage:
        """The next image; DeviceTimeout after ``timeout_s``."""

    def close(self) -> None: ...

    def __enter__(self) -> "Camera": ...

    def __exit__(self, *exc) -> None: ...


class Clock(Protocol):
    """The time base devices share: ``now_ns()``, ``sleep(s)``, ``sleep_until(t_ns)``."""

    def now_ns(self) -> int: ...

    def sleep(self, seconds: float) -> None: ...

    def sleep_until(self, t_ns: int) -> None: ...


class HostClock:
    """The host's monotonic clock."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def sleep_until(self, t_ns: int) -> None:
        self.sleep((t_ns - time.monotonic_ns()) / 1e9)


class Lifecycle:
    """Start/close bookkeeping shared by drivers: second start raises, close is idempotent."""

    _name = "device"

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._started = False
        self._closed = False

    @property
    def started(self) -> bool:
        return self._started and not self._closed

    def _begin_start(self) -> None:
        with self._lock:
            if self._closed:
                raise DeviceError(f"{self._name} is closed; open a new one")
            if self._started:
                raise DeviceError(f"{self._name} is already started")
            self._started = True

    def _end_start(self) -> None:
        """Undo ``_begin_start`` (a start that failed, or ``stop()``): start may be called again."""
        with self._lock:
            self._started = False

    def _require_started(self, what: str) -> None:
        if not self.started:
            raise DeviceError(f"{self._name}: {what} needs a started device (call start() first)")

    def _begin_close(self) -> bool:
        """True the first time only: the caller then releases its resources."""
        with self._lock:
            if self._closed:
                return False
            self._closed = True
            return True

    def __enter__(self):
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
