"""Projector window: headless (pyglet EGL) and under Xvfb (pyglet and glfw), screenshots checked
pixel by pixel against the pattern asked for.

Each backend runs in its own subprocess: pyglet's headless choice and glfw's init are per process.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

CHILD = r"""
import subprocess, sys, json
import numpy as np
from fringescan.core.patterns import pattern_image, inverse_response_lut
from fringescan.drivers.base import DeviceError
from fringescan.drivers.projector import WindowProjector, list_monitors

backend, headless, screenshot = sys.argv[1], sys.argv[2] == "1", sys.argv[6] == "1"
period, phase0, gamma = (float(v) for v in sys.argv[3:6])
inv = inverse_response_lut((np.arange(256) / 255.0) ** gamma) if gamma != 1 else None
report = {"monitors": list_monitors(backend, headless=headless)}
try:
    WindowProjector(backend=backend, headless=headless, monitor=7).start()
except DeviceError as exc:
    report["missing_monitor"] = str(exc)
p = WindowProjector(backend=backend, headless=headless, period_px=period, phase0_rad=phase0, inverse_response=inv)
with p:
    report["size"] = list(p.size)
    errors = {}
    for name in ("pos", "neg", "white", "black", "pos"):
        ev = p.show(name)
        want = pattern_image(name, p.size, period, phase0, inv)
        if screenshot:  # the real screen, as the X server holds it
            import cv2
            png = subprocess.run(["import", "-window", "root", "png:-"], capture_output=True, timeout=30).stdout
            shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:, :, 1]
        else:
            shot = p.read_back()
        errors[name] = int(np.abs(shot.astype(int) - want.astype(int)).max())
        report.setdefault("frames", []).append(ev.frame)
    report["errors"] = errors
    try:
        p.start()
    except DeviceError as exc:
        report["second_start"] = str(exc)
p.close()
print("REPORT" + json.dumps(report))
"""


def _run_child(env, *args, timeout_s=90):
    out = subprocess.run([sys.executable, "-c", CHILD, *map(str, args)], env=env, capture_output=True,
                         text=True, timeout=timeout_s)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("REPORT")]
    assert line, f"child failed:\n{out.stdout}\n{out.stderr}"
    import json

    return json.loads(line[0][6:])


def _check(report, size):
    assert report["size"] == list(size)
    assert report["errors"] == {"pos": 0, "neg": 0, "white": 0, "black": 0}
    assert report["frames"] == [1, 2, 3, 4, 5]
    assert "already started" in report["second_start"]
    assert "no monitor 7" in report["missing_monitor"] and "monitors: 0:" in report["missing_monitor"]


def test_headless_pyglet_window_draws_exact_patterns():
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    report = _run_child(env, "pyglet", 1, 17.3, 0.4, 2.2, 0)
    _check(report, (1920, 1080))


@pytest.fixture(scope="module")
def xvfb():
    if shutil.which("Xvfb") is None or shutil.which("import") is None:
        pytest.skip("Xvfb and ImageMagick's import are installed by .ci/setup")
    for number in range(90, 140):  # a display number no other server holds
        if not Path(f"/tmp/.X11-unix/X{number}").exists() and not Path(f"/tmp/.X{number}-lock").exists():
            break
    proc = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", "1024x600x24", "+extension", "GLX",
                             "-noreset"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not Path(f"/tmp/.X11-unix/X{number}").exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"Xvfb :{number} did not start")
        time.sleep(0.05)
    env = dict(os.environ, DISPLAY=f":{number}")
    yield env
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.mark.parametrize("backend,period,phase0,gamma", [("pyglet", 24.0, 0.0, 1.0), ("glfw", 11.7, 1.1, 1.8)])
def test_xvfb_fullscreen_screenshot_matches_pattern(xvfb, backend, period, phase0, gamma):
    report = _run_child(xvfb, backend, 0, period, phase0, gamma, 1)
    _check(report, (1024, 600))
