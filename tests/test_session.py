"""Session format round trips and every fault the format names, each with its own error."""
from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fringescan.core.records import StereoFrame, Triplet
from fringescan.core.rig import CameraModel, Rig
from fringescan.session import SessionError, SessionReader, SessionWriter, read_rig, write_rig


def small_rig(w=64, h=48, lut=False) -> Rig:
    K = [[80.0, 0, w / 2 - 0.5], [0, 80.0, h / 2 - 0.5], [0, 0, 1]]
    c = np.cos(np.radians(10)), np.sin(np.radians(10))
    R = [[c[0], 0, -c[1]], [0, 1, 0], [c[1], 0, c[0]]]
    return Rig(CameraModel(K, [0.01, -0.02, 0, 0, 0], (w, h)), CameraModel(K, [0.0] * 8, (w, h)),
               R, [-180.0, 0.5, 10.0], np.linspace(0, 1, 256) ** 2.2 if lut else None)


def frames(rig: Rig, n: int, rgb: bool = False, dtype=np.uint8, seed: int = 0):
    rng = np.random.default_rng(seed)
    hi = np.iinfo(dtype).max
    for i in range(n):
        def trip(cam):
            shape = (cam.height, cam.width) + ((3,) if rgb else ())
            return Triplet(*(rng.integers(0, hi, shape, dtype=dtype, endpoint=True) for _ in range(3)))
        yield StereoFrame(i, trip(rig.left), trip(rig.right), {"t": i / 20})


def write_session(path: Path, n=3, **kw) -> tuple[Rig, list[StereoFrame]]:
    rig = small_rig(lut=kw.pop("lut", False))
    fs = list(frames(rig, n, **kw))
    with SessionWriter(path, rig, meta={"period_px": 12}) as w:
        for f in fs:
            w.write_frame(f)
    return rig, fs


@pytest.mark.parametrize("rgb,dtype", [(False, np.uint8), (True, np.uint8), (False, np.uint16), (True, np.uint16)])
def test_round_trip_is_exact(tmp_path, rgb, dtype):
    rig, fs = write_session(tmp_path / "s", rgb=rgb, dtype=dtype, lut=True)
    r = SessionReader(tmp_path / "s")
    assert r.indices == [0, 1, 2] and len(r) == 3 and r.meta == {"period_px": 12}
    np.testing.assert_array_equal(r.rig.R, rig.R)
    np.testing.assert_array_equal(r.rig.left.dist, rig.left.dist)
    assert r.rig.right.dist.size == 8 and r.rig.response_lut.shape == (256,)
    for a, b in zip(fs, r):
        assert a.index == b.index and b.meta == {"t": a.index / 20}
        for cam in ("left", "right"):
            for (pa, ia), (pb, ib) in zip(getattr(a, cam).items(), getattr(b, cam).items()):
                assert pa == pb and ib.dtype == dtype
                np.testing.assert_array_equal(ia, ib)


def test_unknown_extras_are_ignored(tmp_path):
    write_session(tmp_path / "s", n=2)
    (tmp_path / "s" / "notes.txt").write_text("hello")
    (tmp_path / "s" / "truth").mkdir()
    (tmp_path / "s" / "frames" / "README").write_text("x")
    (tmp_path / "s" / "frames" / "000000" / "extra.png").write_bytes(b"junk")
    (tmp_path / "s" / "frames" / ".000002.partial-1").mkdir()  # a write cut off by a crash
    assert SessionReader(tmp_path / "s").indices == [0, 1]


def _expect(path_suffix: str, fault_words: str, exc_info) -> None:
    err = exc_info.value
    assert isinstance(err, SessionError)
    assert str(err.path).endswith(path_suffix), err.path
    assert fault_words in err.fault, err.fault


def _edit_rig(s: Path, edit) -> None:
    doc = json.loads((s / "rig.json").read_text())
    edit(doc)
    (s / "rig.json").write_text(json.dumps(doc))


RIG_FAULTS = {
    "missing-format": (lambda d: d.pop("format"), 'missing "format"'),
    "unknown-format": (lambda d: d.update(format="fringescan-rig/2"), "unknown format version"),
    "K-shape": (lambda d: d["cameras"]["left"].update(K=[[1, 0], [0, 1]]), "cameras.left.K must have shape (3, 3)"),
    "K-nan": (lambda d: d["cameras"]["right"]["K"][0].__setitem__(0, float("nan")), "NaN"),
    "T-inf": (lambda d: d.update(T=[float("inf"), 0, 0]), "NaN or infinite"),
    "R-not-rotation": (lambda d: d.update(R=[[1, 0, 0], [0, 2, 0], [0, 0, 1]]), "not a rotation"),
    "R-reflection": (lambda d: d.update(R=[[-1, 0, 0], [0, 1, 0], [0, 0, 1]]), "not a rotation"),
    "R-shape": (lambda d: d.update(R=[1, 0, 0]), "R must have shape (3, 3)"),
    "dist-length": (lambda d: d["cameras"]["left"].update(dist=[0, 0, 0]), "4, 5, 8, 12 or 14"),
    "missing-camera": (lambda d: d["cameras"].pop("right"), 'missing camera "cameras.right"'),
    "bad-size": (lambda d: d["cameras"]["left"].update(size=[64.5, 48]), "two positive integers"),
    "lut-length": (lambda d: d.update(projector={"response_lut": [0, 1]}), "256 entries"),
    "not-numbers": (lambda d: d.update(T=["a", 0, 0]), "must be numbers"),
}


@pytest.mark.parametrize("case", sorted(RIG_FAULTS))
def test_rig_faults(tmp_path, case):
    s = tmp_path / "s"
    write_session(s, n=1)
    edit, words = RIG_FAULTS[case]
    _edit_rig(s, edit)
    with pytest.raises(SessionError) as e:
        SessionReader(s)
    _expect("rig.json", words, e)


def test_missing_and_invalid_rig(tmp_path):
    s = tmp_path / "s"
    write_session(s, n=1)
    (s / "rig.json").write_text("{ not json")
    with pytest.raises(SessionError) as e:
        SessionReader(s)
    _expect("rig.json", "not valid JSON", e)
    (s / "rig.json").unlink()
    with pytest.raises(SessionError) as e:
        SessionReader(s)
    _expect("rig.json", "missing rig.json", e)


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


IMAGE_FAULTS = {
    "missing": (lambda p: p.unlink(), "missing image"),
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), "truncated PNG"),
    "not-png": (lambda p: p.write_bytes(b"GIF89a" + bytes(100)), "not a PNG"),
    "wrong-size": (lambda p: p.write_bytes(_png(np.zeros((48, 63), np.uint8))), "image is 63x48"),
    "rgba": (lambda p: p.write_bytes(_png(np.zeros((48, 64, 4), np.uint8))), "RGBA not allowed"),
    "dtype-mismatch": (lambda p: p.write_bytes(_png(np.zeros((48, 64), np.uint16))), "differs from left_pos.png"),
    "corrupt-data": (lambda p: p.write_bytes(_corrupt_idat(p.read_bytes())), "corrupt image data"),
}


def _corrupt_idat(data: bytes) -> bytes:
    i = data.index(b"IDAT") + 8
    return data[:i] + bytes(b ^ 0x5A for b in data[i:i + 40]) + data[i + 40:]


@pytest.mark.parametrize("case", sorted(IMAGE_FAULTS))
def test_image_faults(tmp_path, case):
    s = tmp_path / "s"
    write_session(s, n=2)
    target = s / "frames" / "000001" / "left_neg.png"
    edit, words = IMAGE_FAULTS[case]
    edit(target)
    with pytest.raises(SessionError) as e:
        list(SessionReader(s))
    _expect("000001/left_neg.png", words, e)


def test_bit_depth_fault(tmp_path):
    s = tmp_path / "s"
    write_session(s, n=1)
    p = s / "frames" / "000000" / "right_white.png"
    data = bytearray(p.read_bytes())
    data[24] = 4  # IHDR bit depth
    p.write_bytes(bytes(data))
    with pytest.raises(SessionError) as e:
        SessionReader(s).read_frame(0)
    _expect("right_white.png", "bit depth 4", e)


def test_frame_folder_faults(tmp_path):
    s = tmp_path / "s"
    write_session(s, n=3)
    shutil.rmtree(s / "frames" / "000001")
    with pytest.raises(SessionError) as e:
        SessionReader(s)
    _expect("frames/000001", "gap", e)
    (s / "frames" / "000002").rename(s / "frames" / "00001")
    with pytest.raises(SessionError) as e:
        SessionReader(s)
    _expect("frames/00001", "bad frame folder name", e)
    shutil.rmtree(s / "frames")
    with pytest.raises(SessionError) as e:
        SessionReader(s)
    _expect("frames", "missing frames folder", e)


def test_meta_fault(tmp_path):
    s = tmp_path / "s"
    write_session(s, n=1)
    (s / "frames" / "000000" / "meta.json").write_text("[1, 2")
    with pytest.raises(SessionError) as e:
        SessionReader(s).read_frame(0)
    _expect("000000/meta.json", "not valid JSON", e)


def test_write_rig_round_trip_and_writer_refuses_existing(tmp_path):
    rig = small_rig(lut=True)
    write_rig(tmp_path / "rig.json", rig)
    back = read_rig(tmp_path / "rig.json")
    np.testing.assert_array_equal(back.T, rig.T)
    np.testing.assert_array_equal(back.response_lut, rig.response_lut)
    write_session(tmp_path / "s", n=1)
    with pytest.raises(SessionError, match="not empty"):
        SessionWriter(tmp_path / "s", rig)


def test_full_disk_mid_frame_keeps_earlier_frames(tmp_path, monkeypatch):
    rig = small_rig()
    fs = list(frames(rig, 3))
    s = tmp_path / "s"
    w = SessionWriter(s, rig)
    w.write_frame(fs[0])
    w.write_frame(fs[1])
    real_fsync, calls = os.fsync, []

    def failing_fsync(fd):  # the disk fills while the third frame's fourth image is flushed
        calls.append(fd)
        if len(calls) == 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="No space"):
        w.write_frame(fs[2])
    monkeypatch.setattr(os, "fsync", real_fsync)
    r = SessionReader(s)
    assert r.indices == [0, 1]
    np.testing.assert_array_equal(r.read_frame(1).right.white, fs[1].right.white)
    assert not any(p.name.startswith(".") for p in (s / "frames").iterdir())
    w.write_frame(fs[2])  # space freed: the same frame can be written again
    assert SessionReader(s).indices == [0, 1, 2]


def test_writer_rejects_wrong_size_and_order(tmp_path):
    rig = small_rig()
    f0, f1 = frames(rig, 2)
    w = SessionWriter(tmp_path / "s", rig)
    with pytest.raises(ValueError, match="out of order"):
        w.write_frame(f1)
    bad = Triplet(*(np.zeros((10, 10), np.uint8),) * 3)
    with pytest.raises(ValueError, match="left images are"):
        w.write_frame(StereoFrame(0, bad, f0.right))
