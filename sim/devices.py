"""Simulated projector and cameras on a shared simulated clock.

The projector swaps on its vsync (``refresh_hz``) and its light changes ``display_latency_s``
after the swap (an LCD's latency). A camera triggered at time t exposes from
``t + trigger_latency_s + jitter`` for ``exposure_s`` and sees whatever the projector shows during
that window: if the pattern changes while it exposes, the image mixes the two patterns (a torn
image), exactly as a real camera that was triggered too early. The image is delivered
``transfer_s`` after the exposure ends, or never (``drop_rate``; a camera may also stop answering
altogether after ``stall_after_images``). Images come from the SIM renderer:
``renderer.render_images(t_frames, projector_image) -> {"left": img, "right": img}``, where
``t_frames`` is scene time in frames (``scene_rate_hz`` frames per simulated second).

`SimClock` is virtual by default: ``sleep`` advances it at once, so a simulated scan runs as fast
as the renderer draws; ``realtime=True`` paces it to the host clock (never faster than real time).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from fringescan.core.patterns import inverse_response_lut, pattern_image
from fringescan.drivers.base import (CapturedImage, DeviceError, DeviceTimeout, DisplayEvent, Lifecycle,
                                     PATTERN_NAMES)


class SimClock:
    """Shared time base of the simulated devices, ns.

    Virtual by default: ``sleep`` advances it at once, so the simulated rig runs as fast as the
    renderer draws. ``realtime=True`` paces it to the host clock: ``sleep`` also waits until the host
    has caught up, so the rig never runs faster than real time; time spent rendering does not move
    the scene (a renderer slower than real time makes the whole rig slower, not the subject faster).
    """

    def __init__(self, *, realtime: bool = False) -> None:
        self.realtime = realtime
        self._lock = threading.Lock()
        self._t_ns = 0
        self._origin_ns = time.monotonic_ns()

    def now_ns(self) -> int:
        with self._lock:
            return self._t_ns

    def sleep(self, seconds: float) -> None:
        if seconds <= 0:
            return
        with self._lock:
            self._t_ns += int(round(seconds * 1e9))
            target = self._t_ns
        if self.realtime:
            lag_s = (target - (time.monotonic_ns() - self._origin_ns)) / 1e9
            if lag_s > 0:
                time.sleep(lag_s)
            else:  # behind real time: take the host's pace from here on
                with self._lock:
                    self._origin_ns = time.monotonic_ns() - self._t_ns

    def sleep_until(self, t_ns: int) -> None:
        self.sleep((t_ns - self.now_ns()) / 1e9)


@dataclass(frozen=True)
class SimTiming:
    """Device timing of the simulated rig, seconds; see the module docstring."""

    refresh_hz: float = 60.0
    display_latency_s: float = 0.012
    trigger_latency_s: float = 0.0005
    jitter_s: float = 0.0002
    exposure_s: float = 0.008
    transfer_s: float = 0.004
    drop_rate: float = 0.0
    scene_rate_hz: float = 20.0

    def __post_init__(self) -> None:
        if not (self.refresh_hz > 0 and self.exposure_s > 0 and self.scene_rate_hz > 0):
            raise ValueError("refresh_hz, exposure_s and scene_rate_hz must be > 0")
        for name in ("display_latency_s", "trigger_latency_s", "jitter_s", "transfer_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.drop_rate < 1:
            raise ValueError(f"drop_rate must be in [0, 1), got {self.drop_rate}")


class SimProjector(Lifecycle):
    """The sim rig's projector: shows `pattern_image` patterns of its `ProjectorModel`.

    Patterns are pre-compensated with the inverse of the projector's true response where the model
    says ``precompensated`` (as a calibrated real rig would do).
    """

    def __init__(self, projector_model, clock: SimClock, timing: SimTiming = SimTiming()) -> None:
        super().__init__()
        self._name = "simulated projector"
        self.model = projector_model
        self.clock = clock
        self.timing = timing
        inv = inverse_response_lut(projector_model.response_lut()) if projector_model.precompensated else None
        w, h = projector_model.size
        self._images = {name: pattern_image(name, (w, h), projector_model.period_px,
                                            projector_model.phase0_rad, inv) for name in PATTERN_NAMES}
        for img in self._images.values():
            img.setflags(write=False)
        self._lock = threading.RLock()
        # (time light changes, ns, frame, pattern): what the screen emits from that time on.
        self._history: list[tuple[int, int, str]] = [(-(2 ** 62), 0, "black")]
        self._frame = 0
        self._sync_listeners: list = []  # hardware-triggered cameras: called with each swap time

    def add_sync_listener(self, fn) -> None:
        """Call ``fn(swap_ns)`` at every buffer swap: the projector's sync output, wired to the
        trigger line of hardware-triggered cameras."""
        self._sync_listeners.append(fn)

    def remove_sync_listener(self, fn) -> None:
        if fn in self._sync_listeners:
            self._sync_listeners.remove(fn)

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.model.size)

    @property
    def frame(self) -> int:
        return self._frame

    supports_display_timestamps = property(lambda self: True)

    @property
    def current_pattern(self) -> str | None:
        """The pattern last shown (None before the first)."""
        return self._history[-1][2] if self._frame else None

    def start(self) -> None:
        self._begin_start()

    def load(self, name: str, image: np.ndarray) -> None:
        """Add a pattern (e.g. a grey level): (H, W) uint8 at the projector's size."""
        w, h = self.model.size
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.shape != (h, w):
            raise ValueError(f"pattern {name!r} must be ({h}, {w}) uint8, got {image.shape} {image.dtype}")
        self._images[name] = image.copy()

    def show(self, pattern: str, *, timeout_s: float = 1.0) -> DisplayEvent:
        self._require_started("show()")
        if pattern not in self._images:
            raise ValueError(f"unknown pattern {pattern!r}; loaded: {', '.join(self._images)}")
        period_ns = int(round(1e9 / self.timing.refresh_hz))
        now = self.clock.now_ns()
        swap_ns = (now // period_ns + 1) * period_ns  # the next vsync
        if (swap_ns - now) / 1e9 > timeout_s:
            raise DeviceTimeout(f"{self._name}: no vsync within {timeout_s} s")
        self.clock.sleep_until(swap_ns)
        with self._lock:
            self._frame += 1
            visible_ns = swap_ns + int(round(self.timing.display_latency_s * 1e9))
            self._history.append((visible_ns, self._frame, pattern))
            del self._history[:-64]  # cameras look back one exposure at most
            listeners = list(self._sync_listeners)
        for fn in listeners:
            fn(swap_ns)
        return DisplayEvent(self._frame, swap_ns, pattern)

    def white(self, *, timeout_s: float = 1.0) -> DisplayEvent:
        return self.show("white", timeout_s=timeout_s)

    def black(self, *, timeout_s: float = 1.0) -> DisplayEvent:
        return self.show("black", timeout_s=timeout_s)

    def emitted(self, t0_ns: int, t1_ns: int) -> list[tuple[float, int, str]]:
        """What was on screen during [t0, t1): [(fraction of the interval, frame, pattern), ...]."""
        with self._lock:
            hist = list(self._history)
        out = []
        span = max(t1_ns - t0_ns, 1)
        for i, (start, frame, pattern) in enumerate(hist):
            end = hist[i + 1][0] if i + 1 < len(hist) else 2 ** 62
            overlap = min(end, t1_ns) - max(start, t0_ns)
            if overlap > 0:
                out.append((overlap / span, frame, pattern))
        return out

    def image(self, pattern: str) -> np.ndarray:
        return self._images[pattern]

    def close(self) -> None:
        self._begin_close()


class SimCameraPair:
    """The two simulated cameras of one rig, sharing the renderer and the clock.

    Both cameras triggered for the same projector frame at nearly the same time share one render
    (``render_images`` draws both views at once).
    """

    def __init__(self, renderer, projector: SimProjector, clock: SimClock, timing: SimTiming = SimTiming(),
                 *, seed: int = 0, stall_after_images: dict[str, int] | None = None,
                 sizes: dict[str, tuple[int, int]] | None = None, trigger: str = "software",
                 trigger_delay_s: float = 0.0) -> None:
        self.renderer = renderer
        self.projector = projector
        self.clock = clock
        self.timing = timing
        self.rng = np.random.default_rng(seed)
        self._cache: dict[tuple, dict[str, np.ndarray]] = {}
        self._lock = threading.RLock()
        stall = stall_after_images or {}
        sizes = sizes or {}
        self.cameras = {name: SimCamera(name, self, stall_after_images=stall.get(name, 0), size=sizes.get(name),
                                        trigger=trigger, trigger_delay_s=trigger_delay_s)
                        for name in ("left", "right")}
        self.renders = 0

    def __getitem__(self, name: str) -> "SimCamera":
        return self.cameras[name]

    def render(self, camera: str, t0_ns: int, t1_ns: int) -> np.ndarray:
        """The image ``camera`` integrates over the exposure [t0, t1)."""
        t_frames = (t0_ns + t1_ns) / 2e9 * self.timing.scene_rate_hz
        # Both cameras of one trigger expose within a jitter of each other: they share one render
        # when their mid-exposure times are within 5 jitters (the scene barely moves in that time).
        tolerance = (5 * self.timing.jitter_s + 1e-4) * self.timing.scene_rate_hz
        parts = self.projector.emitted(t0_ns, t1_ns)
        acc = None
        for weight, frame, pattern in parts:
            with self._lock:
                views = next((v for (tc, fr), v in self._cache.items()
                              if fr == frame and abs(tc - t_frames) <= tolerance), None)
                if views is None:
                    # A standard pattern goes by name (the renderer's exact fringe profile, the one
                    # pattern_image draws); a loaded one as the image itself.
                    shown = pattern if pattern in PATTERN_NAMES else self.projector.image(pattern)
                    views = self.renderer.render_images(t_frames, shown)
                    self.renders += 1
                    if len(self._cache) > 8:
                        self._cache.pop(next(iter(self._cache)))
                    self._cache[(t_frames, frame)] = views
            img = views[camera]
            if len(parts) == 1:
                return img
            acc = img.astype(np.float32) * weight if acc is None else acc + img.astype(np.float32) * weight
        top = 65535 if img.dtype == np.uint16 else 255
        return np.clip(np.round(acc), 0, top).astype(img.dtype)


class SimCamera(Lifecycle):
    """One simulated camera with device timestamps.

    trigger : "software" (exposes on `trigger()`) or "hardware" (its trigger line is wired to the
    projector's sync output: it exposes ``trigger_delay_s`` after every swap, the camera's own
    trigger delay covering the display latency).
    """

    def __init__(self, camera_id: str, pair: SimCameraPair, *, stall_after_images: int = 0,
                 size: tuple[int, int] | None = None, trigger: str = "software",
                 trigger_delay_s: float = 0.0) -> None:
        super().__init__()
        if trigger not in ("software", "hardware"):
            raise ValueError(f"trigger must be 'software' or 'hardware', got {trigger!r}")
        if trigger_delay_s < 0:
            raise ValueError(f"trigger_delay_s must be >= 0, got {trigger_delay_s}")
        self._trigger_mode = trigger
        self._trigger_delay_ns = int(round(trigger_delay_s * 1e9))
        self._name = f"simulated camera {camera_id!r}"
        self._id = camera_id
        self._pair = pair
        self._stall_after = int(stall_after_images)
        self._pending: list[tuple[int, int, int]] = []  # (exposure start, end, delivery), ns
        self._delivered = 0
        self._size = size

    @property
    def camera_id(self) -> str:
        return self._id

    @property
    def size(self) -> tuple[int, int]:
        if self._size is None:
            raise DeviceError(f"{self._name}: size unknown (give it to SimCameraPair)")
        return self._size

    supports_software_trigger = property(lambda self: True)
    supports_hardware_trigger = property(lambda self: True)
    supports_timestamps = property(lambda self: True)
    trigger_mode = property(lambda self: self._trigger_mode)

    def start(self) -> None:
        self._begin_start()
        self._pending.clear()
        if self._trigger_mode == "hardware":
            self._pair.projector.add_sync_listener(self._on_sync)

    def stop(self) -> None:
        self._end_start()
        self._pending.clear()
        self._pair.projector.remove_sync_listener(self._on_sync)

    def _on_sync(self, swap_ns: int) -> None:
        if self.started:
            self._expose(swap_ns + self._trigger_delay_ns)

    def trigger(self) -> None:
        self._require_started("trigger()")
        if self._trigger_mode != "software":
            raise DeviceError(f"{self._name} is hardware-triggered (by the projector's sync output)")
        self._expose(self._pair.clock.now_ns())

    def _expose(self, now: int) -> None:
        pair, tm = self._pair, self._pair.timing
        with pair._lock:
            jitter = pair.rng.normal(0.0, tm.jitter_s) if tm.jitter_s > 0 else 0.0
            dropped = tm.drop_rate > 0 and pair.rng.random() < tm.drop_rate
        t0 = now + int(round(max(tm.trigger_latency_s + jitter, 0.0) * 1e9))
        t1 = t0 + int(round(tm.exposure_s * 1e9))
        if dropped:
            return  # the frame is lost on the wire: grab() will time out
        self._pending.append((t0, t1, t1 + int(round(tm.transfer_s * 1e9))))

    def grab(self, *, timeout_s: float = 1.0) -> CapturedImage:
        self._require_started("grab()")
        clock = self._pair.clock
        now = clock.now_ns()
        stalled = 0 < self._stall_after <= self._delivered
        if not self._pending or stalled or self._pending[0][2] - now > timeout_s * 1e9:
            clock.sleep(timeout_s)
            if self._pending and not stalled and self._pending[0][2] <= clock.now_ns():
                pass  # it arrived while we waited after all
            else:
                raise DeviceTimeout(f"{self._name} sent no image within {timeout_s} s")
        t0, t1, delivery = self._pending.pop(0)
        clock.sleep_until(delivery)
        pixels = self._pair.render(self._id, t0, t1)
        seq = self._delivered
        self._delivered += 1
        return CapturedImage(self._id, "", seq, (t0 + t1) // 2, pixels, "device")

    def close(self) -> None:
        if self._begin_close():
            self._pending.clear()
            self._pair.projector.remove_sync_listener(self._on_sync)
