"""Scan configuration: TOML in, frozen dataclasses out (and back to TOML, saved with each session).

Example (every key optional; these are the defaults)::

    backend = "sim"            # sim | genicam | v4l2
    rig = ""                   # rig.json of a real rig (sim makes its own)

    [capture]
    settle_s = 0.03            # wait after the display swap before exposing (display latency)
    grab_timeout_s = 1.0
    max_consecutive_timeouts = 3
    queue_size = 2             # reconstruction queue; the oldest triplet is dropped when full
    shutdown_timeout_s = 2.0
    min_white_gain = 0.05      # white must be this much brighter than the fringe mean
    max_pos_neg_correlation = -0.2
    worker = "process"         # reconstruction in a child process, or "thread"

    [projector]                # genicam / v4l2 backends: the window on the projector's monitor
    backend = "pyglet"         # pyglet | glfw
    monitor = "0"              # index or part of the monitor's name
    period_px = 16.0
    phase0_rad = 0.0
    precompensate = true       # apply the rig's response LUT to the patterns
    headless = false

    [cameras.left]             # genicam: serial / model / device_id, pixel_format, exposure_s,
    serial = "0"               #   gain_db, trigger ("software", "Line0", "free")
    [cameras.right]            # v4l2: source ("/dev/video0", an index, "seq/img_%03d.png")
    serial = "1"

    [sim]
    scene = "moving-head"
    size = [640, 480]
    seed = 0
    ...                        # timing and fault fields of SimConfig
    [sim.render]               # passed to fringescan.sim.render.RenderOptions
    noise = true
"""
from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

BACKENDS = ("sim", "genicam", "v4l2")


@dataclass(frozen=True)
class CaptureConfig:
    settle_s: float = 0.03
    grab_timeout_s: float = 1.0
    max_consecutive_timeouts: int = 3
    queue_size: int = 2
    shutdown_timeout_s: float = 2.0
    min_white_gain: float = 0.05
    max_pos_neg_correlation: float = -0.2
    worker: str = "process"      # reconstruction in a child "process" or on a "thread"

    def __post_init__(self) -> None:
        if self.worker not in ("process", "thread"):
            raise ValueError(f"capture.worker must be 'process' or 'thread', got {self.worker!r}")
        _positive(self, "grab_timeout_s", "shutdown_timeout_s")
        if self.settle_s < 0:
            raise ValueError(f"capture.settle_s must be >= 0, got {self.settle_s}")
        if self.queue_size < 1 or self.max_consecutive_timeouts < 1:
            raise ValueError("capture.queue_size and capture.max_consecutive_timeouts must be >= 1")
        if not -1 <= self.max_pos_neg_correlation <= 1:
            raise ValueError(f"capture.max_pos_neg_correlation must be in [-1, 1], got {self.max_pos_neg_correlation}")


@dataclass(frozen=True)
class ProjectorConfig:
    backend: str = "pyglet"
    monitor: str = "0"
    period_px: float = 16.0
    phase0_rad: float = 0.0
    precompensate: bool = True
    headless: bool = False

    def __post_init__(self) -> None:
        if self.backend not in ("pyglet", "glfw"):
            raise ValueError(f"projector.backend must be 'pyglet' or 'glfw', got {self.backend!r}")
        _positive(self, "period_px")
        object.__setattr__(self, "monitor", str(self.monitor))


@dataclass(frozen=True)
class CameraConfig:
    serial: str = ""
    model: str = ""
    device_id: str = ""
    pixel_format: str = ""
    exposure_s: float = 0.0      # 0 = leave as the device has it
    gain_db: float | None = None
    trigger: str = "free"        # genicam: "software", a line ("Line0"), or "free"
    source: str = ""             # v4l2: device path, index or image sequence
    gray: bool = True

    def __post_init__(self) -> None:
        for name in ("serial", "model", "device_id", "source"):
            object.__setattr__(self, name, str(getattr(self, name)))
        if self.exposure_s < 0:
            raise ValueError(f"exposure_s must be >= 0, got {self.exposure_s}")


@dataclass(frozen=True)
class SimConfig:
    """The simulated rig and its devices' timing (seconds) and faults."""

    scene: str = "moving-head"
    size: tuple[int, int] = (640, 480)
    seed: int = 0
    period_camera_px: float = 12.0
    refresh_hz: float = 60.0
    display_latency_s: float = 0.012
    trigger_latency_s: float = 0.0005
    jitter_s: float = 0.0002
    exposure_s: float = 0.008
    transfer_s: float = 0.004
    drop_rate: float = 0.0
    stall_after_images: int = 0  # > 0: the right camera stops answering after that many images
    trigger: str = "software"    # "hardware": the cameras expose on the projector's sync output
    trigger_delay_s: float = 0.02  # hardware: the cameras' trigger delay after the sync pulse
    scene_rate_hz: float = 20.0  # scene frames (mesh_at t) per simulated second
    realtime: bool = False       # True: paced to the host clock (drop-oldest queue, as a real rig)
    render: dict = field(default_factory=dict)  # [sim.render]: fringescan.sim.render.RenderOptions fields

    def __post_init__(self) -> None:
        size = tuple(int(v) for v in self.size)
        if len(size) != 2 or min(size) < 16:
            raise ValueError(f"sim.size must be [width, height] >= 16, got {self.size}")
        object.__setattr__(self, "size", size)
        _positive(self, "refresh_hz", "exposure_s", "scene_rate_hz", "period_camera_px")
        for name in ("display_latency_s", "trigger_latency_s", "jitter_s", "transfer_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"sim.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.drop_rate < 1:
            raise ValueError(f"sim.drop_rate must be in [0, 1), got {self.drop_rate}")
        if self.stall_after_images < 0:
            raise ValueError(f"sim.stall_after_images must be >= 0, got {self.stall_after_images}")
        if self.trigger not in ("software", "hardware"):
            raise ValueError(f"sim.trigger must be 'software' or 'hardware', got {self.trigger!r}")
        if self.trigger_delay_s < 0:
            raise ValueError(f"sim.trigger_delay_s must be >= 0, got {self.trigger_delay_s}")
        if not isinstance(self.render, dict):
            raise ValueError(f"[sim.render] must be a table of RenderOptions fields, got {self.render!r}")


@dataclass(frozen=True)
class ScanConfig:
    backend: str = "sim"
    rig: str = ""
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    projector: ProjectorConfig = field(default_factory=ProjectorConfig)
    cameras: dict[str, CameraConfig] = field(default_factory=lambda: {
        "left": CameraConfig(serial="0"), "right": CameraConfig(serial="1")})
    sim: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if set(self.cameras) != {"left", "right"}:
            raise ValueError(f"cameras must be [cameras.left] and [cameras.right], got {sorted(self.cameras)}")

    def replace(self, **changes) -> "ScanConfig":
        return dataclasses.replace(self, **changes)


def _positive(obj, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if not v > 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be > 0, got {v}")


def _build(cls, doc: dict, where: str):
    if not isinstance(doc, dict):
        raise ValueError(f"[{where}] must be a table")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(doc) - set(known))
    if unknown:
        raise ValueError(f"unknown key(s) in [{where}]: {', '.join(unknown)}; known: {', '.join(known)}")
    kw = {}
    for name, value in doc.items():
        default = getattr(cls(), name) if cls is not ScanConfig else None
        if isinstance(default, bool) and not isinstance(value, bool):
            raise ValueError(f"{where}.{name} must be true or false, got {value!r}")
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{where}.{name} must be a number, got {value!r}")
            value = type(default)(value) if isinstance(default, float) or float(value).is_integer() else value
        if isinstance(default, tuple):
            value = tuple(value)
        if isinstance(default, dict) and not isinstance(value, dict):
            raise ValueError(f"[{where}.{name}] must be a table, got {value!r}")
        kw[name] = value
    return cls(**kw)


def config_from_dict(doc: dict, *, source: str = "config") -> ScanConfig:
    """Validate a parsed TOML document; every fault names the key."""
    top = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in doc.items() if isinstance(v, dict)}
    unknown = sorted(set(top) - {"backend", "rig"}) + sorted(set(tables) - {"capture", "projector", "cameras", "sim"})
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {', '.join(unknown)}")
    try:
        cams = tables.get("cameras", {})
        cameras = dict(ScanConfig().cameras)
        for name, c in cams.items():
            if name not in ("left", "right"):
                raise ValueError(f"unknown camera [cameras.{name}] (left and right only)")
            cameras[name] = _build(CameraConfig, c, f"cameras.{name}")
        return ScanConfig(
            backend=str(top.get("backend", "sim")), rig=str(top.get("rig", "")),
            capture=_build(CaptureConfig, tables.get("capture", {}), "capture"),
            projector=_build(ProjectorConfig, tables.get("projector", {}), "projector"),
            cameras=cameras,
            sim=_build(SimConfig, tables.get("sim", {}), "sim"))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_config(path: str | os.PathLike) -> ScanConfig:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"--config {path}: file not found") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    return config_from_dict(doc, source=str(path))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def config_to_toml(cfg: ScanConfig) -> str:
    """TOML text that `load_config` reads back to an equal config (None values are left out)."""
    lines = [f"backend = {_toml_value(cfg.backend)}", f"rig = {_toml_value(cfg.rig)}"]

    def table(name: str, obj) -> None:
        lines.append("")
        lines.append(f"[{name}]")
        subtables = []
        for f in fields(obj):
            v = getattr(obj, f.name)
            if isinstance(v, dict):
                subtables.append((f.name, v))
            elif v is not None:
                lines.append(f"{f.name} = {_toml_value(v)}")
        for sub, d in subtables:
            lines.append("")
            lines.append(f"[{name}.{sub}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in d.items())

    table("capture", cfg.capture)
    table("projector", cfg.projector)
    for cam in ("left", "right"):
        table(f"cameras.{cam}", cfg.cameras[cam])
    table("sim", cfg.sim)
    return "\n".join(lines) + "\n"


def save_config(path: str | os.PathLike, cfg: ScanConfig) -> None:
    """Write atomically (temporary name, then rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(config_to_toml(cfg), encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
