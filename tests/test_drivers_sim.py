"""Simulated projector and cameras: vsync, display latency, torn exposures, drops, stalls."""
from __future__ import annotations

import numpy as np
import pytest

from fringescan.drivers.base import DeviceError, DeviceTimeout
from fringescan.sim.devices import SimCameraPair, SimClock, SimProjector, SimTiming
from fringescan.sim.render import Renderer, RenderOptions
from fringescan.sim.rig import SimRig
from fringescan.sim.scenes import make_scene


@pytest.fixture(scope="module")
def world():
    rig = SimRig.default(size=(64, 48))
    renderer = Renderer(rig, make_scene("plane", rig=rig, seed=3),
                        RenderOptions(noise=False, msaa_samples=0, shadow_scale=1))
    return rig, renderer


def _devices(world, **timing):
    rig, renderer = world
    clock = SimClock()
    tm = SimTiming(**timing)
    projector = SimProjector(rig.projector, clock, tm)
    pair = SimCameraPair(renderer, projector, clock, tm, seed=5,
                         sizes={"left": rig.left.size, "right": rig.right.size})
    return clock, projector, pair


@pytest.mark.parametrize("refresh_hz", [60.0, 75.0])
def test_projector_swaps_on_vsync(world, refresh_hz):
    clock, projector, _ = _devices(world, refresh_hz=refresh_hz)
    period_ns = 1e9 / refresh_hz
    with projector:
        clock.sleep(0.004)
        events = [projector.show(p) for p in ("pos", "neg", "white")]
    for i, ev in enumerate(events, start=1):
        assert ev.frame == i
        assert ev.timestamp_ns == pytest.approx(i * period_ns, abs=2)  # every show waits one vsync
    assert clock.now_ns() == events[-1].timestamp_ns


def _grab_after(clock, projector, cam, pattern, settle_s):
    ev = projector.show(pattern)
    clock.sleep_until(ev.timestamp_ns + int(settle_s * 1e9))
    cam.trigger()
    return cam.grab(timeout_s=1.0)


@pytest.mark.parametrize("latency_s", [0.010, 0.016])
def test_camera_sees_what_the_screen_shows_during_its_exposure(world, latency_s):
    rig, renderer = world
    exposure_s, trig_s = 0.004, 0.0005
    clock, projector, pair = _devices(world, display_latency_s=latency_s, exposure_s=exposure_s,
                                      trigger_latency_s=trig_s, jitter_s=0.0)
    cam = pair["left"]
    black = renderer.render_images(0.0, "black")["left"].astype(float)
    white = renderer.render_images(0.0, "white")["left"].astype(float)
    with projector, cam:
        projector.show("black")
        early = _grab_after(clock, projector, cam, "white", 0.0)              # light not changed yet
        projector.show("black")
        late = _grab_after(clock, projector, cam, "white", latency_s + 0.001)  # settled
        projector.show("black")
        # exposure starts 1/4 of the way before the change: a torn image, 1/4 black, 3/4 white
        torn = _grab_after(clock, projector, cam, "white", latency_s - trig_s - exposure_s / 4)
    assert np.abs(early.pixels - black).max() <= 0.5
    assert np.abs(late.pixels - white).max() <= 0.5
    assert np.abs(torn.pixels - (0.25 * black + 0.75 * white)).max() <= 1.0
    assert white.mean() > black.mean() + 50
    assert late.timestamp_source == "device" and late.sequence == early.sequence + 1


@pytest.mark.parametrize("seed,rate", [(0, 0.2), (1, 0.4)])
def test_dropped_frames_time_out_at_the_configured_rate(world, seed, rate):
    rig, renderer = world
    clock = SimClock()
    tm = SimTiming(drop_rate=rate)
    projector = SimProjector(rig.projector, clock, tm)
    pair = SimCameraPair(renderer, projector, clock, tm, seed=seed)
    cam = pair["right"]
    lost = 0
    with projector, cam:
        projector.show("white")
        for _ in range(150):
            cam.trigger()
            t0 = clock.now_ns()
            try:
                cam.grab(timeout_s=0.05)
            except DeviceTimeout:
                lost += 1
                assert clock.now_ns() - t0 == pytest.approx(0.05e9, abs=1)  # the wait is simulated
    assert abs(lost / 150 - rate) < 0.12  # 3 sigma of a binomial fraction at n = 150


def test_stalled_camera_and_lifecycle(world):
    rig, renderer = world
    clock = SimClock()
    projector = SimProjector(rig.projector, clock)
    pair = SimCameraPair(renderer, projector, clock, stall_after_images={"right": 2})
    cam = pair["right"]
    with pytest.raises(DeviceError, match="start"):
        cam.trigger()
    with projector:
        projector.show("white")
        cam.start()
        with pytest.raises(DeviceError, match="already started"):
            cam.start()
        for _ in range(2):
            cam.trigger()
            cam.grab(timeout_s=0.5)
        cam.trigger()
        with pytest.raises(DeviceTimeout, match="'right' sent no image within 0.5 s"):
            cam.grab(timeout_s=0.5)
        cam.stop()
        cam.start()  # restart works (the fault stays: it is the device's)
        cam.close()
        cam.close()
    with pytest.raises(DeviceError, match="closed"):
        cam.start()
    with pytest.raises(DeviceError, match="closed"):
        projector.start()


def test_realtime_clock_never_runs_ahead_of_the_host_and_render_time_does_not_move_the_scene():
    import time

    clock = SimClock(realtime=True)
    t0 = time.monotonic()
    clock.sleep(0.05)
    assert time.monotonic() - t0 >= 0.05 and clock.now_ns() == 50_000_000
    time.sleep(0.1)  # a slow render: the host runs ahead
    t1 = time.monotonic()
    clock.sleep(0.01)
    assert time.monotonic() - t1 < 0.05  # no waiting: already behind real time
    assert clock.now_ns() == 60_000_000  # simulated time moved by what was slept only
    t2 = time.monotonic()
    clock.sleep(0.03)  # paced again from the new origin
    assert time.monotonic() - t2 >= 0.03 and clock.now_ns() == 90_000_000
