"""V4L2 driver through an OpenCV image sequence (CAP_IMAGES): no /dev/video* on CI machines."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from fringescan.drivers.base import DeviceError
from fringescan.drivers.v4l2 import V4L2Camera


def _sequence(folder, n, size, seed, colour):
    rng = np.random.default_rng(seed)
    w, h = size
    frames = []
    for i in range(n):
        img = rng.integers(0, 256, (h, w, 3) if colour else (h, w), dtype=np.uint8)
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), img)
        frames.append(img)
    return str(folder / "img_%03d.png"), frames


@pytest.mark.parametrize("size,seed", [((64, 48), 0), ((37, 81), 1)])
def test_reads_the_sequence_in_order_with_exact_pixels(tmp_path, size, seed):
    pattern, frames = _sequence(tmp_path, 4, size, seed, colour=False)
    with V4L2Camera("left", pattern) as cam:
        for i, truth in enumerate(frames):
            img = cam.grab(timeout_s=2.0)
            assert img.camera_id == "left" and img.sequence == i
            assert img.size == size and img.pixels.dtype == np.uint8
            assert np.array_equal(img.pixels, truth)
        assert cam.size == size
        with pytest.raises(DeviceError, match="no more images"):
            cam.grab(timeout_s=2.0)


def test_colour_is_rgb_and_grey_conversion(tmp_path):
    pattern, frames = _sequence(tmp_path, 2, (16, 12), 3, colour=True)
    with V4L2Camera("right", pattern, gray=False) as cam:
        assert np.array_equal(cam.grab(timeout_s=2.0).pixels, frames[0][:, :, ::-1])  # BGR file -> RGB
    with V4L2Camera("right", pattern, gray=True) as cam:
        assert np.array_equal(cam.grab(timeout_s=2.0).pixels, cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY))


def test_start_stop_reopen_and_errors(tmp_path):
    pattern, frames = _sequence(tmp_path, 3, (20, 10), 4, colour=False)
    cam = V4L2Camera("left", pattern, size=(20, 10))
    cam.start()
    with pytest.raises(DeviceError, match="already started"):
        cam.start()
    with pytest.raises(DeviceError, match="no trigger"):
        cam.trigger()
    assert np.array_equal(cam.grab(timeout_s=2.0).pixels, frames[0])
    cam.stop()
    cam.start()  # restart reopens the stream from its start
    assert np.array_equal(cam.grab(timeout_s=2.0).pixels, frames[0])
    cam.close()
    cam.close()
    with pytest.raises(DeviceError, match="closed"):
        cam.start()
    with pytest.raises(DeviceError, match="cannot open"):
        V4L2Camera("left", str(tmp_path / "missing_%03d.png")).start()
    with pytest.raises(DeviceError, match="image is 20x10, expected 30x10"):
        with V4L2Camera("left", pattern, size=(30, 10)) as cam:
            cam.grab(timeout_s=2.0)
