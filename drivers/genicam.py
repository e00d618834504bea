"""GenICam cameras through harvesters (any GenTL producer, ``.cti``).

Devices are found by serial number, model, user-defined name or GenTL id. Pixel formats Mono8,
Mono10/12/14/16 (16-bit containers), RGB8, BGR8, RGBa8/BGRa8 (alpha dropped) and the Bayer
mosaics (8 and 16 bit, demosaiced with OpenCV) are converted to (H, W) or (H, W, 3) RGB images.
Exposure, gain and trigger (software, or a hardware line) are set where the device has the nodes;
asking for one it lacks is a ``DeviceError`` naming the node. Images carry the device's
timestamp where it has one, else the host time of arrival.

Tests run against the GenTL producer shipped in the ``genicam`` wheel (``viky.cti``); set
``FRINGESCAN_GENTL_CTI`` to a vendor producer to use real cameras.
"""
from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from .base import CapturedImage, DeviceError, DeviceTimeout, Lifecycle

# GenICam PFNC name -> (channels in the buffer, bits per sample container)
MONO_FORMATS = {"Mono8": 8, "Mono10": 16, "Mono12": 16, "Mono14": 16, "Mono16": 16}
COLOUR_FORMATS = {"RGB8": (3, False), "BGR8": (3, True), "RGBa8": (4, False), "BGRa8": (4, True)}
BAYER_CODES = {"RG": "BayerRG", "GR": "BayerGR", "GB": "BayerGB", "BG": "BayerBG"}
SUPPORTED_FORMATS = (tuple(MONO_FORMATS) + tuple(COLOUR_FORMATS)
                     + tuple(f"Bayer{p}{b}" for p in BAYER_CODES for b in (8, 10, 12, 16)))


def default_cti_files() -> list[str]:
    """GenTL producers to load: ``FRINGESCAN_GENTL_CTI`` (os.pathsep-separated) or genicam's viky.cti."""
    env = os.environ.get("FRINGESCAN_GENTL_CTI")
    if env:
        return [p for p in env.split(os.pathsep) if p]
    import genicam

    return [os.path.join(genicam.__path__[0], "viky.cti")]


def convert_pixels(data: np.ndarray, pixel_format: str, width: int, height: int) -> np.ndarray:
    """Turn a GenTL buffer into an image.

    Parameters
    ----------
    data : (N,) uint8 or uint16 ndarray, the component's samples as harvesters gives them.
    pixel_format : PFNC name, one of SUPPORTED_FORMATS.
    width, height : image size in pixels.

    Returns
    -------
    (H, W) uint8/uint16 for mono formats, (H, W, 3) RGB uint8/uint16 for colour and Bayer.
    Mono10/12/14 values are scaled to the full 16-bit range so that 0..65535 means black..white.
    """
    if pixel_format in MONO_FORMATS:
        bits = MONO_FORMATS[pixel_format]
        img = np.asarray(data).reshape(height, width)
        if bits == 8:
            return img.astype(np.uint8, copy=True)
        depth = int(pixel_format[4:])
        return (img.astype(np.uint16) << (16 - depth)).astype(np.uint16)
    if pixel_format in COLOUR_FORMATS:
        channels, bgr = COLOUR_FORMATS[pixel_format]
        img = np.asarray(data, dtype=np.uint8).reshape(height, width, channels)[:, :, :3]
        return np.ascontiguousarray(img[:, :, ::-1] if bgr else img)
    if pixel_format.startswith("Bayer") and pixel_format[5:7] in BAYER_CODES:
        import cv2

        depth = int(pixel_format[7:])
        mosaic = np.asarray(data).reshape(height, width)
        mosaic = mosaic.astype(np.uint8) if depth == 8 else (mosaic.astype(np.uint16) << (16 - depth))
        # OpenCV names a Bayer pattern by the second row's first two pixels: PFNC BayerRG is cv2 BayerBG.
        cv_names = {"RG": "BG", "GR": "GB", "GB": "GR", "BG": "RG"}
        code = getattr(cv2, f"COLOR_Bayer{cv_names[pixel_format[5:7]]}2RGB")
        return cv2.cvtColor(mosaic, code)
    raise DeviceError(f"pixel format {pixel_format!r} is not supported; supported: {', '.join(SUPPORTED_FORMATS)}")


class _HarvesterPool:
    """One Harvester per process, shared by every GenICam camera (refcounted)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._harvester = None
        self._files: tuple[str, ...] = ()
        self._users = 0

    def acquire(self, cti_files: list[str]):
        from harvesters.core import Harvester

        with self._lock:
            files = tuple(cti_files)
            if self._harvester is None:
                for f in files:
                    if not os.path.isfile(f):
                        raise DeviceError(f"GenTL producer {f} not found")
                h = Harvester()
                for f in files:
                    h.add_file(f)
                h.update()
                self._harvester, self._files = h, files
            elif files != self._files:
                raise DeviceError(f"GenTL producers {files} differ from those already loaded {self._files}")
            self._users += 1
            return self._harvester

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            if self._users <= 0 and self._harvester is not None:
                self._harvester.reset()
                self._harvester, self._files, self._users = None, (), 0


_POOL = _HarvesterPool()


@dataclass(frozen=True)
class DeviceInfo:
    id: str
    serial: str
    model: str
    vendor: str
    user_name: str

    def describe(self) -> str:
        return f"{self.vendor} {self.model} serial {self.serial} (id {self.id})"


def list_devices(cti_files: list[str] | None = None) -> list[DeviceInfo]:
    """Every device the GenTL producers see."""
    h = _POOL.acquire(cti_files or default_cti_files())
    try:
        return [_info(d) for d in h.device_info_list]
    finally:
        _POOL.release()


def _info(d) -> DeviceInfo:
    p = d.property_dict
    return DeviceInfo(str(p.get("id_") or ""), str(p.get("serial_number") or ""), str(p.get("model") or ""),
                      str(p.get("vendor") or ""), str(p.get("user_defined_name") or ""))


class GenICamCamera(Lifecycle):
    """A GenICam camera.

    Parameters
    ----------
    camera_id : the name this camera has in fringescan ("left", "right").
    serial, model, device_id : how to find it; at least one (all given must match).
    pixel_format : PFNC name to set, or None to keep the device's.
    exposure_s, gain_db : set where given (DeviceError if the device lacks the node).
    trigger : "software", a hardware line name ("Line0", ...), or "free" (free running).
    cti_files : GenTL producers; default `default_cti_files()`.
    """

    def __init__(self, camera_id: str, *, serial: str | None = None, model: str | None = None,
                 device_id: str | None = None, pixel_format: str | None = None,
                 exposure_s: float | None = None, gain_db: float | None = None,
                 trigger: str = "free", cti_files: list[str] | None = None, buffers: int = 4) -> None:
        super().__init__()
        self._name = f"GenICam camera {camera_id!r}"
        if serial is None and model is None and device_id is None:
            raise ValueError(f"camera {camera_id!r}: give serial, model or device_id")
        if pixel_format is not None and pixel_format not in SUPPORTED_FORMATS:
            raise ValueError(f"camera {camera_id!r}: pixel_format {pixel_format!r} is not supported; "
                             f"supported: {', '.join(SUPPORTED_FORMATS)}")
        self._id = camera_id
        self._harvester = _POOL.acquire(cti_files or default_cti_files())
        self._ia = None
        try:
            infos = list(self._harvester.device_info_list)
            wanted = {"serial": serial, "model": model, "id": device_id}
            matches = [d for d in infos if all(v is None or str(v) == getattr(_info(d), k)
                                               for k, v in wanted.items())]
            if not matches:
                seen = "; ".join(_info(d).describe() for d in infos) or "none"
                asked = ", ".join(f"{k}={v}" for k, v in wanted.items() if v is not None)
                raise DeviceError(f"camera {camera_id!r}: no GenICam device with {asked}; devices: {seen}")
            self.info = _info(matches[0])
            self._ia = self._harvester.create({"id_": self.info.id})
            self._ia.num_buffers = buffers
            nm = self._ia.remote_device.node_map
            self._nodes = set(n for n in dir(nm) if not n.startswith("_"))
            if pixel_format is not None:
                self._set("PixelFormat", pixel_format)
            if exposure_s is not None:
                self._set("ExposureTime", float(exposure_s) * 1e6)  # GenICam SFNC: microseconds
            if gain_db is not None:
                self._set("Gain", float(gain_db))
            self._trigger = trigger
            if trigger != "free":
                self._set("TriggerMode", "On")
                self._set("TriggerSource", "Software" if trigger == "software" else trigger)
            self._pixel_format = str(nm.PixelFormat.value)
            self._size = (int(nm.Width.value), int(nm.Height.value))
        except BaseException:
            self._release()
            raise
        self._timestamps: bool | None = None  # learnt from the first buffer
        self._counter = 0

    def _set(self, node: str, value) -> None:
        if node not in self._nodes:
            raise DeviceError(f"camera {self._id!r} ({self.info.describe()}) has no {node} node")
        try:
            getattr(self._ia.remote_device.node_map, node).value = value
        except Exception as exc:  # genicam raises its own types; say which node refused what
            raise DeviceError(f"camera {self._id!r}: cannot set {node} = {value!r}: {exc}") from None

    # -- capabilities
    @property
    def camera_id(self) -> str:
        return self._id

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def pixel_format(self) -> str:
        return self._pixel_format

    @property
    def supports_software_trigger(self) -> bool:
        return {"TriggerMode", "TriggerSoftware"} <= self._nodes

    @property
    def supports_hardware_trigger(self) -> bool:
        return {"TriggerMode", "TriggerSource"} <= self._nodes

    @property
    def supports_timestamps(self) -> bool:
        """Known after the first grab; False until then."""
        return bool(self._timestamps)

    @property
    def trigger_mode(self) -> str:
        return {"free": "free", "software": "software"}.get(self._trigger, "hardware")

    # -- lifecycle
    def start(self) -> None:
        self._begin_start()
        try:
            self._ia.start()
        except Exception as exc:
            self._end_start()
            raise DeviceError(f"camera {self._id!r}: cannot start acquisition: {exc}") from None

    def stop(self) -> None:
        with self._lock:
            if self._ia is not None and self._started and not self._closed:
                self._ia.stop()
            self._end_start()

    def trigger(self) -> None:
        self._require_started("trigger()")
        if self._trigger != "software":
            raise DeviceError(f"camera {self._id!r} is not in software-trigger mode (trigger={self._trigger!r})")
        self._ia.remote_device.node_map.TriggerSoftware.execute()

    def grab(self, *, timeout_s: float = 1.0) -> CapturedImage:
        self._require_started("grab()")
        buf = self._ia.try_fetch(timeout=float(timeout_s))
        if buf is None:
            raise DeviceTimeout(f"camera {self._id!r} ({self.info.describe()}) sent no image within {timeout_s} s")
        try:
            arrival_ns = time.monotonic_ns()
            comp = buf.payload.components[0]
            fmt = str(comp.data_format)
            pixels = convert_pixels(comp.data, fmt, int(comp.width), int(comp.height))
            try:
                stamp, source = int(buf.timestamp_ns), "device"
                self._timestamps = True
            except Exception:  # the producer has no timestamps (viky): host time of arrival
                stamp, source = arrival_ns, "host"
                self._timestamps = False
            try:
                seq = int(buf.frame_id)
            except Exception:
                seq = self._counter
            self._counter += 1
        finally:
            buf.queue()
        return CapturedImage(self._id, "", seq, stamp, pixels, source)

    def close(self) -> None:
        if not self._begin_close():
            return
        self._release()

    def _release(self) -> None:
        if self._ia is not None:
            try:
                if self._ia.is_acquiring():
                    self._ia.stop()
            finally:
                self._ia.destroy()
                self._ia = None
        if self._harvester is not None:
            self._harvester = None
            _POOL.release()

    def __del__(self) -> None:  # a camera dropped without close() must not hold the producer
        try:
            self.close()
        except Exception:
            pass
