"""GenICam driver against the real GenTL producer shipped in the genicam wheel (viky.cti)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from fringescan.drivers.base import DeviceError, DeviceTimeout
from fringescan.drivers.genicam import GenICamCamera, convert_pixels, list_devices


def test_lists_the_producers_devices():
    devices = list_devices()
    assert len(devices) >= 2
    assert len({d.serial for d in devices}) == len(devices)


def test_two_cameras_stream_at_once_with_format_conversion():
    left = GenICamCamera("left", serial="0", pixel_format="Mono8")
    right = GenICamCamera("right", model="Viky", serial="1", pixel_format="RGBa8")
    with left, right:
        assert left.size == right.size == (400, 400)
        seqs = {"left": [], "right": []}
        for _ in range(3):
            for cam in (left, right):
                img = cam.grab(timeout_s=5.0)
                seqs[img.camera_id].append(img.sequence)
                if cam is left:
                    assert img.pixels.shape == (400, 400) and img.pixels.dtype == np.uint8
                else:  # RGBa8 comes back as RGB, alpha dropped
                    assert img.pixels.shape == (400, 400, 3) and img.pixels.dtype == np.uint8
                assert img.pixels.std() > 0  # a real picture, not an empty buffer
                assert not img.pixels.flags.writeable
                assert img.timestamp_source == "host"  # viky has no device timestamps
        for s in seqs.values():
            assert s == sorted(s) and len(set(s)) == 3
        assert not left.supports_timestamps
        assert not left.supports_software_trigger  # viky has no trigger nodes
        assert left.trigger_mode == "free"


def test_fetch_timeout_then_stop_and_restart():
    cam = GenICamCamera("left", serial="2")
    try:
        cam._ia.remote_device.node_map.AcquisitionFrameRate.value = 1.0  # one image a second
        cam.start()
        with pytest.raises(DeviceError, match="already started"):
            cam.start()
        cam.grab(timeout_s=5.0)
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="'left'.*within 0.2 s"):
            cam.grab(timeout_s=0.2)
        assert 0.15 < time.monotonic() - t0 < 0.9
        cam.stop()
        with pytest.raises(DeviceError, match="start"):
            cam.grab(timeout_s=0.1)
        cam.start()
        assert cam.grab(timeout_s=5.0).pixels.size > 0
    finally:
        cam.close()
        cam.close()  # idempotent
    with pytest.raises(DeviceError, match="closed"):
        cam.start()


def test_unknown_device_and_missing_nodes_are_clear_errors():
    with pytest.raises(DeviceError, match=r"no GenICam device with serial=nope.*devices: .*Viky"):
        GenICamCamera("left", serial="nope")
    with pytest.raises(DeviceError, match="no ExposureTime node"):
        GenICamCamera("left", serial="0", exposure_s=0.01)
    with pytest.raises(DeviceError, match="no TriggerMode node"):
        GenICamCamera("left", serial="0", trigger="software")
    with pytest.raises(ValueError, match="pixel_format 'YUV422'"):
        GenICamCamera("left", serial="0", pixel_format="YUV422")


@pytest.mark.parametrize("seed", [0, 1])
def test_pixel_format_conversion_round_trips(seed):
    rng = np.random.default_rng(seed)
    h, w = 6, 8
    mono10 = rng.integers(0, 1024, (h, w), dtype=np.uint16)
    out = convert_pixels(mono10.ravel(), "Mono10", w, h)
    assert out.dtype == np.uint16 and np.array_equal(out >> 6, mono10)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    bgra = np.concatenate([rgb[:, :, ::-1], np.full((h, w, 1), 255, np.uint8)], axis=2)
    assert np.array_equal(convert_pixels(bgra.ravel(), "BGRa8", w, h), rgb)
    assert np.array_equal(convert_pixels(rgb.ravel(), "RGB8", w, h), rgb)
    # A flat colour mosaicked in each PFNC layout demosaics back to that colour.
    colour = rng.integers(20, 230, 3).astype(np.uint8)
    layouts = {"RG": "RGGB", "GR": "GRBG", "GB": "GBRG", "BG": "BGGR"}
    for code, layout in layouts.items():
        mosaic = np.zeros((h, w), np.uint8)
        for k, (dy, dx) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
            mosaic[dy::2, dx::2] = colour["RGB".index(layout[k])]
        out = convert_pixels(mosaic.ravel(), f"Bayer{code}8", w, h)
        assert out.shape == (h, w, 3)
        assert np.abs(out[2:-2, 2:-2].astype(int) - colour).max() <= 1, code
    with pytest.raises(DeviceError, match="not supported"):
        convert_pixels(rgb.ravel(), "YCbCr8", w, h)
