"""Live scanning: projector and cameras in sync, triplets checked, reconstructed off the capture thread.

Stages (after SLStudio: capture has priority, stale work is dropped, shutdown goes upstream first)::

    capture (calling thread)  show pattern -> wait display + settle -> trigger -> grab both cameras
        |                     images tagged (pattern, sequence); TripletAssembler by sequence number;
        |                     check_triplet discards torn / out-of-order triplets (counted)
        +--> SessionRecorder thread (--record): every accepted triplet, atomically, in order
        +--> FrameQueue (bounded; drop-oldest live, blocking where time is simulated or replayed)
                 |
                 v
             ReconstructionWorker thread: reconstruct_frame -> [TemporalFuser] -> on_result (viewer)

The capture loop runs on the calling thread because the projector window's GL context belongs to
the thread that made it (pyglet/glfw), and so does the simulator's. Reconstruction runs on a thread:
numpy and OpenCV release the GIL for the heavy parts, and a thread hands frames over without copying
or pickling 6 images (a process pool would pay ~10 MB of pickling per 1600x1200 triplet).

Shutdown (``--frames N`` reached, Ctrl-C, or a device fault): stop capturing, projector to white,
cameras stopped, the queue drained until the deadline and the rest dropped, recorder finished,
viewer flushed; all within ``capture.shutdown_timeout_s`` (2 s). Two exceptions: a recorded frame is
never dropped (the recorder may take longer, and says so), and a simulated scan on virtual time that
reached ``--frames N`` reconstructs all N (its capture was paced by the worker; nobody waits).
"""
from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from fringescan.core.records import StereoFrame, Triplet
from fringescan.drivers.base import TRIPLET_PATTERNS, CapturedImage, DeviceError, DeviceTimeout

log = logging.getLogger(__name__)
CAMERAS = ("left", "right")


class ScanError(RuntimeError):
    """A scan that had to stop: a camera that stopped answering, a recording that failed."""


class CameraStopped(ScanError):
    pass


class RecordingFailed(ScanError):
    pass


# ------------------------------------------------------------------ triplet checks

def _grey_rows(img: np.ndarray) -> np.ndarray:
    """Every second row, as float32 grey: enough to judge a triplet at a fraction of the cost."""
    a = img[::2].astype(np.float32)
    return a.mean(axis=2) if a.ndim == 3 else a


def triplet_fault(triplet: Triplet, *, min_white_gain: float = 0.05,
                  max_pos_neg_correlation: float = -0.2) -> str | None:
    """Why a camera's triplet is not a clean pos/neg/white capture, or None if it is.

    - white must be brighter than the fringe mean: ``mean(white) > (1 + min_white_gain) *
      mean((pos + neg) / 2)`` (It = Ib + Ia against Ib);
    - pos and neg must be anti-correlated: the correlation of their gradients along the rows (the
      fringes' direction of change, which removes the shared background Ib) must be at most
      ``max_pos_neg_correlation``. A camera that exposed the previous pattern gives a positive or
      zero correlation.
    """
    p, n, w = (_grey_rows(a) for a in (triplet.pos, triplet.neg, triplet.white))
    fringe_mean = float((p.mean() + n.mean()) / 2)
    white_mean = float(w.mean())
    if not white_mean > (1 + min_white_gain) * fringe_mean:
        return (f"white not brighter than the fringe mean ({white_mean:.1f} vs {fringe_mean:.1f}): "
                "torn or out of order")
    gp, gn = np.diff(p, axis=1).ravel(), np.diff(n, axis=1).ravel()
    denom = math.sqrt(float(gp @ gp) * float(gn @ gn))
    corr = float(gp @ gn) / denom if denom > 0 else 0.0
    if corr > max_pos_neg_correlation:
        return f"pos and neg not anti-correlated (correlation {corr:+.2f}): torn or out of order"
    return None


# ------------------------------------------------------------------ assembly

@dataclass
class Counters:
    """Running totals the operator sees (logged each frame)."""

    triplets_accepted: int = 0
    discarded_torn: int = 0
    discarded_incomplete: int = 0
    discarded_out_of_order: int = 0
    images_timed_out: int = 0
    queue_dropped: int = 0
    reconstructed: int = 0
    empty_clouds: int = 0
    reconstruct_errors: int = 0
    unfinished_at_stop: int = 0
    recorded: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class CaptureItem:
    """One accepted triplet pair and when its white images were grabbed (host monotonic ns)."""

    frame: StereoFrame
    white_grabbed_ns: int
    capture_ms: float


class TripletAssembler:
    """Builds StereoFrames from tagged images by sequence number (``sequence = 3 n + k`` for
    pattern k of triplet n), never by arrival order.

    A triplet is complete when both cameras delivered all three patterns. An image of a triplet
    older than the newest one started, or a camera frame number that goes backwards, is out of
    order; a triplet left incomplete when a newer one completes is discarded. Both are counted.
    """

    def __init__(self, counters: Counters, *, check: Callable[[Triplet], str | None] = triplet_fault,
                 cameras: tuple[str, ...] = CAMERAS) -> None:
        self.counters = counters
        self.check = check
        self.cameras = cameras
        self._open: dict[int, dict[tuple[str, str], CapturedImage]] = {}
        self._closed_upto = -1  # every triplet <= this is emitted or discarded
        self._last_device_seq: dict[str, int] = {}
        self.next_index = 0
        self.faults: list[str] = []

    def add(self, img: CapturedImage) -> tuple[int, dict[str, Triplet]] | None:
        """Add one tagged image; returns (triplet number, {camera: Triplet}) when one completes and
        passes the checks."""
        n, k = divmod(img.sequence, len(TRIPLET_PATTERNS))
        if img.pattern != TRIPLET_PATTERNS[k] or img.camera_id not in self.cameras:
            raise ValueError(f"image tagged {img.camera_id}/{img.pattern} at sequence {img.sequence}: "
                             f"expected pattern {TRIPLET_PATTERNS[k]!r} from one of {self.cameras}")
        if n <= self._closed_upto:
            self.counters.discarded_out_of_order += 1
            self.faults.append(f"triplet {n}: {img.camera_id} {img.pattern} arrived after the triplet closed")
            return None
        slots = self._open.setdefault(n, {})
        key = (img.camera_id, img.pattern)
        if key in slots:
            self._discard(n, "out_of_order", f"triplet {n}: two {img.camera_id} {img.pattern} images")
            return None
        slots[key] = img
        if len(slots) < len(self.cameras) * len(TRIPLET_PATTERNS):
            return None
        for older in sorted(m for m in self._open if m < n):  # left incomplete: a camera lost an image
            self._discard(older, "incomplete", f"triplet {older}: incomplete")
        del self._open[n]
        self._closed_upto = n
        for cam in self.cameras:  # the camera's own frame numbers must run forwards
            seqs = [slots[(cam, p)].device_sequence for p in TRIPLET_PATTERNS]
            last = self._last_device_seq.get(cam, -1)
            if min(seqs) >= 0 and (seqs != sorted(seqs) or len(set(seqs)) < len(seqs) or seqs[0] <= last):
                self.counters.discarded_out_of_order += 1
                self.faults.append(f"triplet {n}: {cam} camera frame numbers {seqs} after {last} run backwards")
                self._last_device_seq[cam] = max(max(seqs), last)
                return None
            self._last_device_seq[cam] = max(seqs)
        triplets = {}
        for cam in self.cameras:
            trip = Triplet(*(slots[(cam, p)].pixels for p in TRIPLET_PATTERNS))
            fault = self.check(trip)
            if fault is not None:
                self.counters.discarded_torn += 1
                self.faults.append(f"triplet {n}: {cam} camera: {fault}")
                return None
            triplets[cam] = trip
        self.counters.triplets_accepted += 1
        return n, triplets

    def close_incomplete(self, upto: int) -> None:
        """Discard every open triplet numbered <= upto (capture moved on or stopped)."""
        for m in sorted(m for m in self._open if m <= upto):
            self._discard(m, "incomplete", f"triplet {m}: incomplete")
        self._closed_upto = max(self._closed_upto, upto)

    def _discard(self, n: int, kind: str, why: str) -> None:
        self._open.pop(n, None)
        self._closed_upto = max(self._closed_upto, n)
        if kind == "incomplete":
            self.counters.discarded_incomplete += 1
        else:
            self.counters.discarded_out_of_order += 1
        self.faults.append(why)


# ------------------------------------------------------------------ queue and worker

class FrameQueue:
    """Bounded queue. ``drop_oldest=True``: a full queue drops its oldest item (counted) so live
    data never waits; False: ``put`` blocks (simulated time or replay, where waiting costs nothing)."""

    def __init__(self, maxsize: int, *, drop_oldest: bool, counters: Counters) -> None:
        if maxsize < 1:
            raise ValueError(f"queue size must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self.drop_oldest = drop_oldest
        self.counters = counters
        self._items: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._closed = False

    def put(self, item, *, timeout_s: float = 10.0) -> None:
        with self._cv:
            if self._closed:
                raise RuntimeError("frame queue is closed")
            if len(self._items) >= self.maxsize:
                if self.drop_oldest:
                    self._items.popleft()
                    self.counters.queue_dropped += 1
                elif not self._cv.wait_for(lambda: len(self._items) < self.maxsize or self._closed,
                                           timeout=timeout_s):
                    raise TimeoutError(f"reconstruction worker took no frame within {timeout_s} s")
            self._items.append(item)
            self._cv.notify_all()

    def get(self, *, timeout_s: float) -> object | None:
        """The oldest item, or None when closed and empty or when ``timeout_s`` passes."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._items or self._closed, timeout=timeout_s):
                return None
            if not self._items:
                return None
            item = self._items.popleft()
            self._cv.notify_all()
            return item

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def drop_all(self) -> int:
        with self._cv:
            n = len(self._items)
            self._items.clear()
            self.counters.queue_dropped += n
            self._cv.notify_all()
            return n

    def __len__(self) -> int:
        with self._cv:
            return len(self._items)


def default_reconstruct():
    """``fringescan.reconstruction.ScanReconstructor()``: ``reconstruct_frame`` that carries the projector
    pencil from frame to frame."""
    from fringescan.reconstruction import ScanReconstructor

    return ScanReconstructor()


def _warm_up(rig, fuser=None) -> None:
    """Compile (or load from the disk cache) the reconstruction's kernels, and the fuser's, on a
    synthetic frame: the first real frame then costs what every frame costs."""
    from fringescan.reconstruction import reconstruct_frame, warm_up_frame, warm_up_kernels

    result = reconstruct_frame(rig, warm_up_frame(rig))
    warm_up_kernels()
    if fuser is not None:
        fuser.push(result)
        fuser.push(result)
        fuser.reset()


@dataclass(frozen=True, eq=False)
class RemoteResult:
    """What a reconstruction process sends back: the parts of a FrameResult the live pipeline uses
    (the dense maps stay in the process: at 1600x1200 they would cost ~60 MB of pickling a frame),
    and the space-time fused cloud where the process fuses."""

    index: int
    cloud: object
    sparse: np.ndarray
    timings_ms: dict
    warnings: list
    fused: object = None


def _reconstruction_process(conn, rig, fuse_window: int) -> None:
    """Child process: reconstruct (and fuse) frames received on ``conn`` until None arrives."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    from fringescan.reconstruction import ScanReconstructor

    reconstruct_frame = ScanReconstructor()
    fuser = None
    if fuse_window:
        from fringescan.spacetime import TemporalFuser

        fuser = TemporalFuser(rig, window=fuse_window)
    try:
        _warm_up(rig, fuser)
        conn.send("ready")
    except Exception as exc:  # not fatal: the first frame compiles instead
        conn.send(RuntimeError(f"warm-up failed: {type(exc).__name__}: {exc}"))
    while True:
        try:
            frame = conn.recv()
        except EOFError:
            return
        if frame is None:
            return
        try:
            result = reconstruct_frame(rig, frame)
            fused = fuser.push(result) if fuser is not None else None
            conn.send(RemoteResult(result.index, result.cloud, np.asarray(result.sparse), dict(result.timings_ms),
                                   list(result.warnings), fused))
        except Exception as exc:  # sent back and reported by the worker thread, never lost
            conn.send(exc)


class ProcessReconstructor:
    """``reconstruct(rig, frame)`` run in a child process (spawned, so no GL context or thread is
    forked). The worker thread only waits on a pipe, so a capture loop that holds the GIL (the
    simulator renders with it held) cannot starve the reconstruction, and an in-progress frame can
    be abandoned at shutdown by ending the process.

    fuse_window : > 0 to run the space-time `TemporalFuser` in the process as well (its state
    stays there; results carry ``fused``).
    """

    fuses = property(lambda self: self.fuse_window > 0)

    def __init__(self, rig, *, fuse_window: int = 0) -> None:
        import multiprocessing as mp

        self.rig = rig
        self.fuse_window = int(fuse_window)
        self._mp = mp.get_context("spawn")
        self._start()

    def _start(self) -> None:
        self._ready = False  # the process says "ready" once its kernels are compiled
        self._conn, child = self._mp.Pipe()
        self._proc = self._mp.Process(target=_reconstruction_process, args=(child, self.rig, self.fuse_window),
                                      name="fringescan-reconstruction", daemon=True)
        self._proc.start()
        child.close()

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Wait until the process has compiled its kernels (a minute on a first run, a few seconds
        from the cache); False if ``timeout_s`` passed first.  A failed warm-up is logged, not raised."""
        if self._ready:
            return True
        if not self._conn.poll(timeout_s):
            return False
        try:
            msg = self._conn.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"the reconstruction process ended while starting (exit code {self._proc.exitcode})") \
                from None
        if isinstance(msg, Exception):
            log.warning("reconstruction process: %s", msg)
        self._ready = True
        return True

    def __call__(self, rig, frame) -> RemoteResult:
        if not self._proc.is_alive():
            code = self._proc.exitcode
            self._start()  # one frame lost to a crash, not the whole scan
            raise RuntimeError(f"the reconstruction process had died (exit code {code}); restarted it")
        self.wait_ready()
        self._conn.send(frame)
        try:
            out = self._conn.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"the reconstruction process ended while reconstructing frame {frame.index} "
                               f"(exit code {self._proc.exitcode})") from None
        if isinstance(out, Exception):
            raise out
        return out

    def abort(self) -> None:
        """End the process now (shutdown gave up on the frame in progress)."""
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=1.0)

    def close(self, *, timeout_s: float = 1.0) -> None:
        try:
            if self._proc.is_alive():
                self._conn.send(None)
                self._proc.join(timeout=timeout_s)
        except (OSError, BrokenPipeError):
            pass
        if self._proc.is_alive():
            self.abort()
        self._conn.close()


class LatencyTracker:
    """End-to-end latency samples (white grabbed -> cloud logged), ms."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.samples_ms: list[float] = []

    def add(self, ms: float) -> None:
        with self._lock:
            self.samples_ms.append(float(ms))

    def percentile(self, q: float) -> float:
        with self._lock:
            return float(np.percentile(self.samples_ms, q)) if self.samples_ms else float("nan")


def make_reconstructor(rig, worker: str, fuser=None):
    """(reconstruct, fuser) for the worker kind: "process" runs the real reconstruction (and the
    fuser, by its window) in a child process; "thread" calls it on the worker thread."""
    if worker == "process":
        return ProcessReconstructor(rig, fuse_window=getattr(fuser, "window", 0) if fuser is not None else 0), None
    if worker == "thread":
        return default_reconstruct(), fuser
    raise ValueError(f"worker must be 'process' or 'thread', got {worker!r}")


class ReconstructionWorker:
    """Takes CaptureItems off the queue, reconstructs, fuses (optional), hands the result on.

    ``on_result(item, result, fused_cloud, timings_ms)`` runs on the worker thread (viewer logging).
    """

    def __init__(self, rig, frame_queue: FrameQueue, counters: Counters, *,
                 reconstruct: Callable | None = None, fuser=None,
                 on_result: Callable | None = None, latency: LatencyTracker | None = None) -> None:
        self.rig = rig
        self.queue = frame_queue
        self.counters = counters
        self.reconstruct = reconstruct if reconstruct is not None else default_reconstruct()
        self.fuser = fuser
        self.on_result = on_result
        self.latency = latency or LatencyTracker()
        self._stop = threading.Event()
        self._abandoned = threading.Event()
        self._busy = False
        self._thread = threading.Thread(target=self._run, name="reconstruction", daemon=True)
        self.errors: list[str] = []

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            item = self.queue.get(timeout_s=0.05)
            if item is None:
                if self.queue._closed and len(self.queue) == 0:
                    return
                continue
            self._busy = True
            try:
                self._process(item)
            finally:
                self._busy = False

    def _process(self, item: CaptureItem) -> None:
        t0 = time.perf_counter()
        queued_ms = (time.monotonic_ns() - item.white_grabbed_ns) / 1e6
        try:
            result = self.reconstruct(self.rig, item.frame)
            if self.fuser is not None:
                fused = self.fuser.push(result)
            else:  # a ProcessReconstructor fuses in its process
                fused = getattr(result, "fused", None)
        except Exception as exc:  # contract: reconstruct never raises; a bug must still not kill the scan
            if self._abandoned.is_set():
                return  # shutdown ended this frame's process on purpose (counted unfinished)
            self.counters.reconstruct_errors += 1
            msg = f"frame {item.frame.index}: reconstruction failed: {type(exc).__name__}: {exc}"
            self.errors.append(msg)
            log.error(msg)
            return
        recon_ms = (time.perf_counter() - t0) * 1e3
        if self._abandoned.is_set():
            return  # shutdown gave up on this frame (counted unfinished); the viewer is closed
        self.counters.reconstructed += 1
        if len(result.cloud) == 0:
            self.counters.empty_clouds += 1
        timings = {"capture": item.capture_ms, "queue_wait": queued_ms,
                   "reconstruction": recon_ms}
        timings.update({f"recon/{k}": float(v) for k, v in getattr(result, "timings_ms", {}).items()})
        latency_ms = None
        if self.on_result is not None:
            latency_ms = self.on_result(item, result, fused, timings)
        if latency_ms is None:
            latency_ms = (time.monotonic_ns() - item.white_grabbed_ns) / 1e6
        self.latency.add(latency_ms)

    def stop(self, *, deadline: float, drain: bool = True) -> bool:
        """Finish queued frames until ``deadline`` (time.monotonic()), drop the rest; True if the
        thread stopped."""
        self.queue.close()
        if not drain:
            self.queue.drop_all()
        while self._thread.is_alive() and time.monotonic() < deadline - 0.2:
            self._thread.join(timeout=0.02)
        if self._thread.is_alive():
            dropped = self.queue.drop_all()
            if dropped:
                log.info("shutdown: dropped %d queued frame(s) to stop in time", dropped)
            self._stop.set()
            self._thread.join(timeout=max(deadline - time.monotonic(), 0.05))
        if self._thread.is_alive():
            self._abandoned.set()
            if self._busy:
                self.counters.unfinished_at_stop += 1
            abort = getattr(self.reconstruct, "abort", None)
            if abort is not None:  # a process: end the frame in progress now
                abort()
                self._thread.join(timeout=0.5)
            log.warning("reconstruction did not stop in time (a frame still in progress): "
                        "its result is discarded")
        close = getattr(self.reconstruct, "close", None)
        if close is not None:
            close(timeout_s=max(deadline - time.monotonic(), 0.1))
        return not self._thread.is_alive()


# ------------------------------------------------------------------ recording

class SessionRecorder:
    """Writes accepted frames to a session folder on its own thread, each frame atomically.

    A failed write (disk full, ...) stops the recorder; ``error`` says why and the capture loop
    stops the scan. Frames already written stay intact (SessionWriter renames a frame into place
    only once complete).
    """

    def __init__(self, session_dir: str | Path, rig, *, meta: dict | None = None,
                 config_toml: str | None = None, maxsize: int = 64) -> None:
        from fringescan.session import SessionWriter

        self.path = Path(session_dir)
        self.writer = SessionWriter(self.path, rig, meta=meta)
        if config_toml is not None:
            from fringescan.session import _atomic_write

            _atomic_write(self.path / "scan_config.toml", config_toml.encode())
        self.written = 0
        self.error: BaseException | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def submit(self, frame: StereoFrame, *, timeout_s: float = 5.0) -> None:
        if self.error is not None:
            raise RecordingFailed(self.describe_error())
        try:
            self._queue.put(frame, timeout=timeout_s)
        except queue.Full:
            raise RecordingFailed(f"recording to {self.path} fell {self._queue.maxsize} frames behind "
                                  f"for {timeout_s} s (disk too slow)") from None

    def _run(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            if self.error is not None:
                continue
            try:
                self.writer.write_frame(frame)
                self.written += 1
            except BaseException as exc:  # the capture loop reports it, once
                self.error = exc

    def describe_error(self) -> str:
        return (f"recording to {self.path} failed after {self.written} complete frame(s): {self.error}; "
                f"the {self.written} frame(s) written are intact")

    def close(self, *, deadline: float, grace_s: float = 30.0) -> bool:
        """Write what is queued, then stop; True if every frame was written.

        A recorded frame is never dropped to meet the shutdown deadline: past ``deadline`` the
        recorder gets ``grace_s`` more (and says so) before giving up.
        """
        self._queue.put(None)  # unbounded wait is fine: the thread drains the queue
        self._thread.join(timeout=max(deadline - time.monotonic(), 0.01))
        if self._thread.is_alive():
            log.warning("shutdown: still writing %d recorded frame(s) to %s", self._queue.qsize(), self.path)
            self._thread.join(timeout=grace_s)
        self.writer.close()
        if self._thread.is_alive():
            self.error = self.error or OSError(f"recorder still busy after {grace_s} s more")
        return not self._thread.is_alive() and self.error is None


# ------------------------------------------------------------------ capture

@dataclass
class ScanReport:
    triplets_attempted: int = 0
    counters: Counters = field(default_factory=Counters)
    latency: LatencyTracker = field(default_factory=LatencyTracker)
    error: str | None = None
    interrupted: bool = False
    shutdown_s: float = 0.0
    capture_s: float = 0.0
    recorded: int = 0
    faults: list[str] = field(default_factory=list)

    def summary(self) -> str:
        c = self.counters
        lines = [f"{self.triplets_attempted} triplets captured in {self.capture_s:.2f} s: "
                 f"{c.triplets_accepted} accepted, {c.discarded_torn} torn, {c.discarded_incomplete} incomplete, "
                 f"{c.discarded_out_of_order} out of order; {c.images_timed_out} image timeouts",
                 f"{c.reconstructed} reconstructed ({c.empty_clouds} empty, {c.reconstruct_errors} errors), "
                 f"{c.queue_dropped} dropped from the queue, {c.unfinished_at_stop} unfinished at stop",
                 f"latency white grabbed -> cloud logged: p50 {self.latency.percentile(50):.0f} ms, "
                 f"p95 {self.latency.percentile(95):.0f} ms; shutdown {self.shutdown_s:.2f} s"]
        if self.recorded:
            lines.append(f"{self.recorded} frame(s) recorded")
        return "\n".join(lines)


@dataclass
class Devices:
    """What a scan drives: a projector, two cameras, the rig they were calibrated as, the clock."""

    projector: object
    cameras: dict
    rig: object
    clock: object
    virtual_time: bool = False
    extra: dict = field(default_factory=dict)

    def close(self) -> None:
        for cam in self.cameras.values():
            try:
                cam.close()
            except Exception as exc:
                log.warning("closing camera %s: %s", getattr(cam, "camera_id", "?"), exc)
        try:
            self.projector.close()
        except Exception as exc:
            log.warning("closing projector: %s", exc)


class Scanner:
    """Runs a scan: capture loop on the calling thread, worker and recorder threads.

    Parameters
    ----------
    devices : projector, cameras ("left", "right"), rig, clock.
    capture : `fringescan.config.CaptureConfig`.
    on_result : viewer callback ``(item, result, fused, timings_ms)`` (worker thread).
    reconstruct : ``(rig, StereoFrame) -> FrameResult``; default the real reconstruction.
    record : a SessionRecorder, or None.
    drop_oldest : queue policy; default: drop-oldest unless the devices run on simulated time.
    """

    def __init__(self, devices: Devices, capture, *, on_result=None, reconstruct=None, fuser=None,
                 record: SessionRecorder | None = None, drop_oldest: bool | None = None) -> None:
        self.devices = devices
        self.cfg = capture
        self.report = ScanReport()
        self.counters = self.report.counters
        self.record = record
        if drop_oldest is None:
            drop_oldest = not devices.virtual_time
        if reconstruct is None:
            reconstruct, fuser = make_reconstructor(devices.rig, capture.worker, fuser)
        self.queue = FrameQueue(capture.queue_size, drop_oldest=drop_oldest, counters=self.counters)
        self.worker = ReconstructionWorker(devices.rig, self.queue, self.counters, reconstruct=reconstruct,
                                           fuser=fuser, on_result=on_result, latency=self.report.latency)
        self.assembler = TripletAssembler(self.counters, check=lambda t: triplet_fault(
            t, min_white_gain=capture.min_white_gain, max_pos_neg_correlation=capture.max_pos_neg_correlation))
        self._stop = threading.Event()
        self._prepared = False

    def request_stop(self) -> None:
        """Ask the capture loop to stop after the current pattern (thread-safe)."""
        self._stop.set()

    def prepare(self, timeout_s: float = 600.0) -> float:
        """Get the reconstruction ready before any pattern is shown: its kernels compile on a first
        run (about a minute; later runs load them from the disk cache in seconds), which would
        otherwise stall the first frame and the capture queue behind it.  Returns the seconds it
        took; `run` calls it when the caller did not."""
        t0 = time.monotonic()
        rec = self.worker.reconstruct
        if hasattr(rec, "wait_ready"):
            if not rec.wait_ready(timeout_s):
                raise ScanError(f"the reconstruction process was not ready after {timeout_s:.0f} s")
        elif rec is default_reconstruct():
            _warm_up(self.devices.rig, self.worker.fuser)
        self._prepared = True
        return time.monotonic() - t0

    def run(self, frames: int | None = None) -> ScanReport:
        """Capture ``frames`` triplets (None: until `request_stop` or Ctrl-C); returns the report.

        A device fault or failed recording ends the scan cleanly; ``report.error`` says why.
        """
        d = self.devices
        started_cams = []
        if not self._prepared:
            try:
                self.prepare()
            except ScanError as exc:
                self.report.error = str(exc)
                return self.report
        self.worker.start()
        t_start = time.monotonic()
        try:
            if not d.projector.started:
                d.projector.start()
            for name in CAMERAS:
                d.cameras[name].start()
                started_cams.append(d.cameras[name])
            self._capture_loop(frames)
        except KeyboardInterrupt:
            self.report.interrupted = True
        except ScanError as exc:
            self.report.error = str(exc)
        except (DeviceError, DeviceTimeout, OSError) as exc:
            self.report.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.report.capture_s = time.monotonic() - t_start
            self._shutdown(started_cams)
        self.report.faults = list(self.assembler.faults) + list(self.worker.errors)
        return self.report

    def _grab(self, cam, ev, settle_ns: int) -> CapturedImage:
        timeout_s = self.cfg.grab_timeout_s
        if cam.trigger_mode != "free":
            return cam.grab(timeout_s=timeout_s)
        # A free-running camera: skip images that may have been exposed before the pattern settled.
        # Without device timestamps the host arrival time bounds the exposure from above.
        for _ in range(16):
            img = cam.grab(timeout_s=timeout_s)
            if img.timestamp_source != "host" or img.timestamp_ns >= ev.timestamp_ns + settle_ns:
                return img
        return img

    def _capture_loop(self, frames: int | None) -> None:
        d = self.devices
        clock = d.clock
        settle_ns = int(round(self.cfg.settle_s * 1e9))
        host_clock_devices = not d.virtual_time
        consecutive = {name: 0 for name in CAMERAS}
        t0_ns = clock.now_ns()
        n = 0
        while not self._stop.is_set() and (frames is None or n < frames):
            if self.record is not None:
                if self.record.error is not None:
                    raise RecordingFailed(self.record.describe_error())
                self.counters.recorded = self.record.written
            t_first = time.perf_counter()
            white_host_ns = 0
            result = None
            for k, pattern in enumerate(TRIPLET_PATTERNS):
                ev = d.projector.show(pattern, timeout_s=max(self.cfg.grab_timeout_s, 0.5))
                clock.sleep_until(ev.timestamp_ns + settle_ns)
                cams = [d.cameras[name] for name in CAMERAS]
                for cam in cams:
                    if cam.trigger_mode == "software":
                        cam.trigger()
                for cam in cams:
                    try:
                        img = self._grab(cam, ev, settle_ns if host_clock_devices else 0)
                    except DeviceTimeout as exc:
                        self.counters.images_timed_out += 1
                        consecutive[cam.camera_id] += 1
                        if consecutive[cam.camera_id] >= self.cfg.max_consecutive_timeouts:
                            raise CameraStopped(
                                f"camera {cam.camera_id!r} stopped answering: {consecutive[cam.camera_id]} "
                                f"grabs in a row timed out ({exc}); scan stopped at triplet {n}, "
                                f"{self.counters.triplets_accepted} triplet(s) accepted") from None
                        continue
                    consecutive[cam.camera_id] = 0
                    got = self.assembler.add(img.tagged(pattern=pattern, sequence=3 * n + k))
                    if got is not None:
                        result = got
                if pattern == "white":
                    white_host_ns = time.monotonic_ns()
            self.assembler.close_incomplete(n)
            self.report.triplets_attempted = n + 1
            if result is not None:
                _, trips = result
                index = self.counters.triplets_accepted - 1
                meta = {"t": (clock.now_ns() - t0_ns) / 1e9, "capture_sequence": n}
                frame = StereoFrame(index=index, left=trips["left"], right=trips["right"], meta=meta)
                if self.record is not None:
                    self.record.submit(frame)
                self.queue.put(CaptureItem(frame, white_host_ns, (time.perf_counter() - t_first) * 1e3),
                               timeout_s=30.0)
            n += 1

    def _shutdown(self, started_cams) -> None:
        t0 = time.monotonic()
        deadline = t0 + self.cfg.shutdown_timeout_s
        d = self.devices
        try:  # projector to white first: the subject sees a steady light, not fringes
            if d.projector.started:
                d.projector.white(timeout_s=0.2)
        except Exception as exc:
            log.warning("shutdown: projector to white failed: %s", exc)
        for cam in started_cams:
            try:
                cam.stop()
            except Exception as exc:
                log.warning("shutdown: stopping camera %s: %s", cam.camera_id, exc)
        # The recorder comes first: a recorded frame matters more than a viewed one.
        if self.record is not None:
            if not self.record.close(deadline=t0 + 0.6 * self.cfg.shutdown_timeout_s):
                if self.record.error is not None and self.report.error is None:
                    self.report.error = self.record.describe_error()
            self.report.recorded = self.record.written
            self.counters.recorded = self.record.written
        finished = not (self.report.interrupted or self.report.error)
        if finished and not self.queue.drop_oldest:
            # Paced capture (simulated time): capture ran only as far ahead as the queue allows and
            # nobody waits in real time; the frames asked for are all reconstructed (Ctrl-C keeps
            # the 2 s budget).
            self.worker.stop(deadline=time.monotonic() + 600.0)
        else:
            self.worker.stop(deadline=deadline - 0.1)
        self.report.shutdown_s = time.monotonic() - t0


# ------------------------------------------------------------------ devices from a config

def open_devices(cfg, *, scene: str | None = None, size: tuple[int, int] | None = None) -> Devices:
    """The projector, cameras, rig and clock a `fringescan.config.ScanConfig` describes.

    sim: the simulated rig (``scene`` and ``size`` override ``[sim]``); genicam / v4l2: the window
    projector and real cameras, calibrated as the ``rig`` file says.
    """
    from fringescan.drivers.base import HostClock

    if cfg.backend == "sim":
        return _open_sim(cfg.sim, scene=scene, size=size)
    if not cfg.rig:
        raise ValueError(f"backend {cfg.backend!r} needs the rig's calibration: set rig = \"path/rig.json\" "
                         "in the config")
    from fringescan.core.patterns import inverse_response_lut
    from fringescan.drivers.projector import WindowProjector
    from fringescan.session import read_rig

    rig = read_rig(cfg.rig)
    p = cfg.projector
    inverse = inverse_response_lut(rig.response_lut) if (p.precompensate and rig.response_lut is not None) else None
    projector = WindowProjector(backend=p.backend, monitor=p.monitor, period_px=p.period_px,
                                phase0_rad=p.phase0_rad, inverse_response=inverse, headless=p.headless)
    cameras = {}
    try:
        for name in CAMERAS:
            c = cfg.cameras[name]
            if cfg.backend == "genicam":
                from fringescan.drivers.genicam import GenICamCamera

                cameras[name] = GenICamCamera(
                    name, serial=c.serial or None, model=c.model or None, device_id=c.device_id or None,
                    pixel_format=c.pixel_format or None, exposure_s=c.exposure_s or None,
                    gain_db=c.gain_db, trigger=c.trigger)
            else:
                from fringescan.drivers.v4l2 import V4L2Camera

                if not c.source:
                    raise ValueError(f"[cameras.{name}] needs source = \"/dev/videoN\" for the v4l2 backend")
                cameras[name] = V4L2Camera(name, c.source, size=getattr(rig, name).size,
                                           exposure_s=c.exposure_s or None, gray=c.gray)
    except BaseException:
        for cam in cameras.values():
            cam.close()
        raise
    return Devices(projector, cameras, rig, HostClock(), virtual_time=False)


def _open_sim(sc, *, scene: str | None, size: tuple[int, int] | None) -> Devices:
    from fringescan.sim.devices import SimCameraPair, SimClock, SimProjector, SimTiming
    from fringescan.sim.render import Renderer, RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.scenes import make_scene

    size = tuple(size) if size else sc.size
    sim_rig = SimRig.default(size=size, period_camera_px=sc.period_camera_px)
    scene_obj = make_scene(scene or sc.scene, rig=sim_rig, seed=sc.seed)
    try:
        options = RenderOptions(**{"seed": sc.seed, "frame_rate_hz": sc.scene_rate_hz, **sc.render})
    except TypeError as exc:
        raise ValueError(f"[sim.render]: {exc}") from None
    renderer = Renderer(sim_rig, scene_obj, options)
    clock = SimClock(realtime=sc.realtime)
    timing = SimTiming(refresh_hz=sc.refresh_hz, display_latency_s=sc.display_latency_s,
                       trigger_latency_s=sc.trigger_latency_s, jitter_s=sc.jitter_s, exposure_s=sc.exposure_s,
                       transfer_s=sc.transfer_s, drop_rate=sc.drop_rate, scene_rate_hz=sc.scene_rate_hz)
    projector = SimProjector(sim_rig.projector, clock, timing)
    stall = {"right": sc.stall_after_images} if sc.stall_after_images else None
    pair = SimCameraPair(renderer, projector, clock, timing, seed=sc.seed, stall_after_images=stall,
                         sizes={"left": sim_rig.left.size, "right": sim_rig.right.size},
                         trigger=sc.trigger, trigger_delay_s=sc.trigger_delay_s)
    return Devices(projector, dict(pair.cameras), sim_rig.to_rig(), clock, virtual_time=not sc.realtime,
                   extra={"sim_rig": sim_rig, "scene": scene_obj, "renderer": renderer, "pair": pair})


# ------------------------------------------------------------------ viewer and replay

class ViewerSink:
    """Sends each reconstructed frame to Rerun (through `fringescan.viewer`, which holds every
    Rerun call); returns the frame's end-to-end latency, measured once its cloud is logged."""

    def __init__(self, rec, rig, counters: Counters) -> None:
        from fringescan import viewer

        self.viewer = viewer
        self.rec = rec
        self.counters = counters
        viewer.log_rig(rec, rig)
        self.logged = 0

    def __call__(self, item: CaptureItem, result, fused, timings_ms: dict[str, float]) -> float:
        v, rec = self.viewer, self.rec
        t0 = time.perf_counter()
        frame = item.frame
        v.set_frame_time(rec, frame.index, frame.meta.get("t"))
        v.log_images(rec, {"left": frame.left.white, "right": frame.right.white})
        if len(result.sparse):
            v.log_sparse(rec, np.asarray(result.sparse, np.float32))
        if fused is not None:
            v.log_cloud(rec, fused, entity="world/fused")
        v.log_cloud(rec, result.cloud)
        latency_ms = (time.monotonic_ns() - item.white_grabbed_ns) / 1e6
        timings = dict(timings_ms, log=(time.perf_counter() - t0) * 1e3, latency=latency_ms)
        v.log_timings(rec, timings)
        v.log_counters(rec, self.counters.as_dict())
        for w in result.warnings:
            # the reconstruction's own warnings name their frame already
            v.log_message(rec, w if w.startswith("frame ") else f"frame {frame.index}: {w}")
        self.logged += 1
        return latency_ms

    def message(self, text: str, level: str = "WARN") -> None:
        self.viewer.log_message(self.rec, text, level=level)


def replay_session(session_dir, *, on_result=None, reconstruct=None, fuser=None, rig=None,
                   queue_size: int = 2, frames: int | None = None, worker_kind: str = "process",
                   shutdown_timeout_s: float = 2.0) -> ScanReport:
    """Stream a recorded session through the same worker (every frame: the queue blocks).

    The frames' white images count as grabbed when read from disk.
    """
    from fringescan.session import SessionReader

    reader = SessionReader(session_dir)
    if reconstruct is None:
        reconstruct, fuser = make_reconstructor(rig or reader.rig, worker_kind, fuser)
    report = ScanReport()
    q = FrameQueue(queue_size, drop_oldest=False, counters=report.counters)
    worker = ReconstructionWorker(rig or reader.rig, q, report.counters, reconstruct=reconstruct, fuser=fuser,
                                  on_result=on_result, latency=report.latency)
    worker.start()
    t_start = time.monotonic()
    try:
        for i, index in enumerate(reader.indices):
            if frames is not None and i >= frames:
                break
            t0 = time.perf_counter()
            frame = reader.read_frame(index)
            report.counters.triplets_accepted += 1
            report.triplets_attempted += 1
            q.put(CaptureItem(frame, time.monotonic_ns(), (time.perf_counter() - t0) * 1e3), timeout_s=60.0)
    except KeyboardInterrupt:
        report.interrupted = True
    finally:
        report.capture_s = time.monotonic() - t_start
        t0 = time.monotonic()
        # Replay waits for the frames it read unless interrupted.
        budget = shutdown_timeout_s if report.interrupted else 600.0
        worker.stop(deadline=t0 + budget)
        report.shutdown_s = time.monotonic() - t0
    report.faults = list(worker.errors)
    return report
