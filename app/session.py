"""Session folders (`fringescan-session/1`, see SESSION_FORMAT.md): read, validate, write atomically.

Every fault raises `SessionError` naming the file and what is wrong with it. Files and folders the
format does not name are ignored; hidden entries under ``frames/`` are in-progress writes and ignored.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import struct
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from fringescan.core.records import StereoFrame, Triplet
from fringescan.core.rig import CameraModel, Rig

RIG_FORMAT = "fringescan-rig/1"
CAMERAS = ("left", "right")
PATTERNS = ("pos", "neg", "white")
FRAME_NAME = re.compile(r"^\d{6}$")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# PNG colour types the format allows: 0 grey, 2 RGB.
PNG_COLOUR_TYPES = {0: "grey", 2: "RGB", 3: "palette", 4: "grey+alpha", 6: "RGBA"}


class SessionError(ValueError):
    """A session file that does not follow the format; ``path`` names it, ``fault`` says what is wrong."""

    def __init__(self, path: str | os.PathLike, fault: str):
        self.path = Path(path)
        self.fault = fault
        super().__init__(f"{self.path}: {fault}")


def image_name(camera: str, pattern: str) -> str:
    return f"{camera}_{pattern}.png"


# ---------------------------------------------------------------- rig.json

def rig_to_json(rig: Rig) -> dict:
    def cam(c: CameraModel) -> dict:
        return {"K": c.K.tolist(), "dist": c.dist.tolist(), "size": list(c.size)}

    doc = {
        "format": RIG_FORMAT,
        "units": "mm",
        "cameras": {"left": cam(rig.left), "right": cam(rig.right)},
        "R": rig.R.tolist(),
        "T": rig.T.tolist(),
    }
    if rig.response_lut is not None:
        doc["projector"] = {"response_lut": rig.response_lut.tolist()}
    return doc


def rig_from_json(doc: object, path: Path) -> Rig:
    """Validate a parsed rig.json document; every fault names the key."""
    if not isinstance(doc, dict):
        raise SessionError(path, "top level must be a JSON object")
    fmt = doc.get("format")
    if fmt is None:
        raise SessionError(path, f'missing "format" (expected "{RIG_FORMAT}")')
    if fmt != RIG_FORMAT:
        raise SessionError(path, f'unknown format version {fmt!r} (this reader knows "{RIG_FORMAT}")')
    if doc.get("units", "mm") != "mm":
        raise SessionError(path, f'units must be "mm", got {doc.get("units")!r}')

    def array(key: str, value: object, shape: tuple[int, ...] | None) -> np.ndarray:
        try:
            a = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise SessionError(path, f"{key} must be numbers, got {value!r:.80}") from None
        if shape is not None and a.shape != shape:
            raise SessionError(path, f"{key} must have shape {shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SessionError(path, f"{key} holds NaN or infinite values")
        return a

    cams = doc.get("cameras")
    if not isinstance(cams, dict):
        raise SessionError(path, 'missing "cameras" object')
    models = {}
    for name in CAMERAS:
        c = cams.get(name)
        if not isinstance(c, dict):
            raise SessionError(path, f'missing camera "cameras.{name}"')
        for key in ("K", "dist", "size"):
            if key not in c:
                raise SessionError(path, f'missing "cameras.{name}.{key}"')
        K = array(f"cameras.{name}.K", c["K"], (3, 3))
        dist = array(f"cameras.{name}.dist", c["dist"], None)
        size = array(f"cameras.{name}.size", c["size"], (2,))
        if np.any(size != np.round(size)) or np.any(size <= 0):
            raise SessionError(path, f"cameras.{name}.size must be two positive integers, got {c['size']}")
        try:
            models[name] = CameraModel(K=K, dist=dist.reshape(-1), size=(int(size[0]), int(size[1])))
        except ValueError as exc:
            raise SessionError(path, f"cameras.{name}: {exc}") from None
    for key in ("R", "T"):
        if key not in doc:
            raise SessionError(path, f'missing "{key}"')
    R = array("R", doc["R"], (3, 3))
    T = array("T", doc["T"], None).reshape(-1)
    lut = None
    proj = doc.get("projector")
    if proj is not None:
        if not isinstance(proj, dict):
            raise SessionError(path, '"projector" must be an object')
        if "response_lut" in proj:
            lut = array("projector.response_lut", proj["response_lut"], None).reshape(-1)
    try:
        return Rig(left=models["left"], right=models["right"], R=R, T=T, response_lut=lut)
    except ValueError as exc:
        raise SessionError(path, str(exc)) from None


def read_rig(path: str | os.PathLike) -> Rig:
    path = Path(path)
    if not path.is_file():
        raise SessionError(path, "missing rig.json" if path.name == "rig.json" else "file not found")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SessionError(path, f"not valid JSON ({exc})") from None
    return rig_from_json(doc, path)


def write_rig(path: str | os.PathLike, rig: Rig) -> None:
    _atomic_write(Path(path), (json.dumps(rig_to_json(rig), indent=2) + "\n").encode())


# ---------------------------------------------------------------- images

def read_png(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Read one session image: (H, W) or (H, W, 3) RGB, uint8 or uint16; checked against size (w, h)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SessionError(path, "missing image") from None
    if not data.startswith(PNG_SIGNATURE):
        raise SessionError(path, "not a PNG file (bad signature)")
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise SessionError(path, "unreadable PNG (no IHDR header)")
    width, height, bit_depth, colour = struct.unpack(">IIBB", data[16:26])
    if PNG_IEND not in data[-1024:]:
        raise SessionError(path, "truncated PNG (no IEND chunk: cut off while writing?)")
    if colour not in (0, 2):
        raise SessionError(path, f"PNG colour type {PNG_COLOUR_TYPES.get(colour, colour)} not allowed "
                                 "(grey or RGB only)")
    if bit_depth not in (8, 16):
        raise SessionError(path, f"PNG bit depth {bit_depth} not allowed (8 or 16 only)")
    if (width, height) != tuple(size):
        raise SessionError(path, f"image is {width}x{height}, rig.json says {size[0]}x{size[1]}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.shape[:2] != (height, width):
        raise SessionError(path, "unreadable PNG (corrupt image data)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def encode_png(img: np.ndarray) -> bytes:
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"images must be uint8 or uint16, got {img.dtype}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


# ---------------------------------------------------------------- reading

class SessionReader:
    """Open and validate a session folder; frames are decoded lazily by `read_frame` or iteration."""

    def __init__(self, session_dir: str | os.PathLike):
        self.path = Path(session_dir)
        if not self.path.is_dir():
            raise SessionError(self.path, "session folder not found")
        self.rig = read_rig(self.path / "rig.json")
        self.meta = _read_json_object(self.path / "session.json", optional=True)
        self.indices = _frame_indices(self.path / "frames")
        for index in self.indices:
            folder = self.frame_dir(index)
            for cam in CAMERAS:
                for pat in PATTERNS:
                    if not (folder / image_name(cam, pat)).is_file():
                        raise SessionError(folder / image_name(cam, pat), "missing image")

    def frame_dir(self, index: int) -> Path:
        return self.path / "frames" / f"{index:06d}"

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[StereoFrame]:
        for index in self.indices:
            yield self.read_frame(index)

    def read_frame(self, index: int) -> StereoFrame:
        if index not in self.indices:
            raise SessionError(self.frame_dir(index), "no such frame in this session")
        folder = self.frame_dir(index)
        triplets = {}
        for cam in CAMERAS:
            size = getattr(self.rig, cam).size
            imgs = {pat: read_png(folder / image_name(cam, pat), size) for pat in PATTERNS}
            ref = imgs["pos"]
            for pat, img in imgs.items():
                if img.dtype != ref.dtype or img.shape != ref.shape:
                    raise SessionError(folder / image_name(cam, pat),
                                       f"{img.dtype} {img.shape} differs from {cam}_pos.png "
                                       f"({ref.dtype} {ref.shape}): a camera's three images must match")
            triplets[cam] = Triplet(**imgs)
        meta = _read_json_object(folder / "meta.json", optional=True)
        if "t" in meta and not isinstance(meta["t"], (int, float)):
            raise SessionError(folder / "meta.json", f'"t" must be a number of seconds, got {meta["t"]!r}')
        return StereoFrame(index=index, left=triplets["left"], right=triplets["right"], meta=meta)


def _frame_indices(frames: Path) -> list[int]:
    if not frames.is_dir():
        raise SessionError(frames, "missing frames folder")
    indices = []
    for entry in frames.iterdir():
        if entry.name.startswith(".") or not entry.is_dir():
            continue  # in-progress writes and stray files
        if not FRAME_NAME.match(entry.name):
            raise SessionError(entry, "bad frame folder name (six digits expected, e.g. 000000)")
        indices.append(int(entry.name))
    indices.sort()
    for expected, index in enumerate(indices):
        if index != expected:
            raise SessionError(frames / f"{expected:06d}",
                               f"frame folders have a gap: {expected:06d} is missing before {index:06d}")
    return indices


def _read_json_object(path: Path, *, optional: bool) -> dict:
    if optional and not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SessionError(path, f"not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise SessionError(path, "must hold a JSON object")
    return doc


# ---------------------------------------------------------------- writing

def _atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary name, fsync, rename: a crash or full disk never leaves a partial file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class SessionWriter:
    """Write a new session: rig.json at once, then frames in order, each one atomically.

    A frame is written into a hidden folder and renamed into place only when complete, so a frame cut
    off by a crash or a full disk never reads as valid and the frames before it stay intact.
    """

    def __init__(self, session_dir: str | os.PathLike, rig: Rig, meta: dict | None = None):
        self.path = Path(session_dir)
        if self.path.exists() and any(self.path.iterdir()):
            raise SessionError(self.path, "session folder exists and is not empty")
        (self.path / "frames").mkdir(parents=True, exist_ok=True)
        self.rig = rig
        write_rig(self.path / "rig.json", rig)
        if meta is not None:
            _atomic_write(self.path / "session.json", (json.dumps(meta, indent=2) + "\n").encode())
        self.next_index = 0
        self.closed = False

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write_frame(self, frame: StereoFrame) -> Path:
        if self.closed:
            raise ValueError(f"{self.path}: session writer is closed")
        if frame.index != self.next_index:
            raise ValueError(f"frame index {frame.index} out of order: session expects {self.next_index}")
        for cam in CAMERAS:
            size = getattr(self.rig, cam).size
            if getattr(frame, cam).size != size:
                raise ValueError(f"{cam} images are {getattr(frame, cam).size}, rig says {size}")
        blobs = {image_name(cam, pat): encode_png(img)
                 for cam in CAMERAS for pat, img in getattr(frame, cam).items()}
        if frame.meta:
            blobs["meta.json"] = (json.dumps(frame.meta) + "\n").encode()
        final = self.path / "frames" / f"{frame.index:06d}"
        tmp = self.path / "frames" / f".{frame.index:06d}.partial-{os.getpid()}"
        try:
            tmp.mkdir()
            for name, data in blobs.items():
                with open(tmp / name, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.next_index += 1
        return final

    def close(self) -> None:
        self.closed = True
