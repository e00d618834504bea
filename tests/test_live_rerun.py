"""End to end: simulated scans streamed to an .rrd, read back with rerun.chunk.RrdReader; the CLI's
scan / replay; Ctrl-C; the TOML config."""
from __future__ import annotations

import argparse
import collections
import os
import re
import signal
import subprocess
import sys
import time

import pyarrow as pa
import pytest

from fringescan.cli import main
from fringescan.config import ScanConfig, SimConfig, config_from_dict, config_to_toml, load_config
from fringescan.live import Scanner, ViewerSink, open_devices
from fringescan.session import SessionReader
from fringescan import viewer

FAST_RENDER = {"msaa_samples": 0, "shadow_scale": 1}


def read_rrd(path):
    """{entity: [(frame or None, row's point count or 1), ...]} and the set of static entities."""
    from rerun.chunk import RrdReader

    rows = collections.defaultdict(list)
    static = set()
    for chunk in RrdReader(str(path)).stream().to_chunks():
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if "frame" not in names:
            static.add(chunk.entity_path)
            continue
        frames = rb.column("frame").cast(pa.int64()).to_pylist()
        if "Points3D:positions" in names:
            counts = rb.column("Points3D:positions").value_lengths().to_pylist()
        else:
            counts = [1] * len(frames)
        rows[chunk.entity_path].extend(zip(frames, counts, strict=True))
    return {k: sorted(v) for k, v in rows.items()}, static


def _args(**kw):
    base = dict(headless=True, connect=False, serve=False, url=None, save=None, stdout=False)
    base.update(kw)
    return argparse.Namespace(**base)


@pytest.mark.parametrize("frames,seed", [(4, 0), (3, 5)])
def test_scan_to_rrd_holds_one_cloud_per_triplet_of_the_expected_size(tmp_path, frames, seed):
    cfg = ScanConfig(sim=SimConfig(scene="plane", size=(160, 120), seed=seed, render=FAST_RENDER))
    devices = open_devices(cfg)
    path = tmp_path / "scan.rrd"
    rec = viewer.open_recording(_args(save=str(path)))
    scanner = Scanner(devices, cfg.capture)
    sink = ViewerSink(rec, devices.rig, scanner.counters)
    sizes = {}

    def on_result(item, result, fused, timings):
        sizes[item.frame.index] = len(result.cloud)
        return sink(item, result, fused, timings)

    scanner.worker.on_result = on_result
    try:
        report = scanner.run(frames=frames)
    finally:
        viewer.close_recording(rec)
        devices.close()
    assert report.error is None and sorted(sizes) == list(range(frames))
    assert all(n > 1000 for n in sizes.values())  # a 160x120 plane fills much of the view
    rows, static = read_rrd(path)
    assert rows["/world/cloud"] == sorted(sizes.items())
    for cam in ("left", "right"):
        assert [f for f, _ in rows[f"/world/{cam}/image"]] == list(range(frames))
        assert f"/world/{cam}" in static
    assert "/world" in static
    assert [f for f, _ in rows["/timings/latency"]] == list(range(frames))
    assert [f for f, _ in rows["/counters/queue_dropped"]] == list(range(frames))
    # the drops view holds only what was lost; the running totals of what went well are apart
    assert "/totals/reconstructed" in rows and "/counters/reconstructed" not in rows


def test_cli_scan_records_and_replay_streams_the_same_clouds(tmp_path):
    config = tmp_path / "scan.toml"
    config.write_text('backend = "sim"\n[sim]\nscene = "sphere"\nseed = 7\n[sim.render]\nmsaa_samples = 0\n'
                      'shadow_scale = 1\n')
    scan_rrd, replay_rrd, session = tmp_path / "scan.rrd", tmp_path / "replay.rrd", tmp_path / "session"
    rc = main(["scan", "--config", str(config), "--size", "160", "120", "--frames", "3",
               "--save", str(scan_rrd), "--record", str(session)])
    assert rc == 0
    reader = SessionReader(session)
    assert reader.indices == [0, 1, 2]
    saved = load_config(session / "scan_config.toml")
    assert saved.sim.scene == "sphere" and saved.sim.size == (160, 120) and saved.sim.seed == 7
    assert main(["replay", str(session), "--save", str(replay_rrd)]) == 0
    scan_rows, _ = read_rrd(scan_rrd)
    replay_rows, _ = read_rrd(replay_rrd)
    assert [f for f, _ in scan_rows["/world/cloud"]] == [0, 1, 2]
    # PNG is lossless and the reconstruction deterministic: the same clouds
    assert replay_rows["/world/cloud"] == scan_rows["/world/cloud"]
    # space-time fusion on top: one fused (non-empty) cloud per frame
    fused_rrd = tmp_path / "fused.rrd"
    assert main(["replay", str(session), "--frames", "2", "--spacetime", "--save", str(fused_rrd)]) == 0
    fused_rows, _ = read_rrd(fused_rrd)
    assert [f for f, _ in fused_rows["/world/fused"]] == [0, 1]
    assert all(n > 0 for _, n in fused_rows["/world/fused"])


def test_cli_errors_name_the_fault(tmp_path, capsys):
    assert main(["scan", "--frames", "-1", "--save", str(tmp_path / "x.rrd")]) == 2
    assert "--frames must be >= 0" in capsys.readouterr().err
    assert main(["scan", "--config", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml: file not found" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing"), "--save", str(tmp_path / "x.rrd")]) == 2
    assert "session folder not found" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[capture]\nsettle = 0.1\n')
    assert main(["scan", "--config", str(bad)]) == 2
    assert "unknown key(s) in [capture]: settle" in capsys.readouterr().err


def test_ctrl_c_stops_cleanly_within_2_s(tmp_path):
    config = tmp_path / "scan.toml"
    config.write_text('[sim]\nscene = "plane"\nsize = [160, 120]\n[sim.render]\nmsaa_samples = 0\nshadow_scale = 1\n')
    path = tmp_path / "live.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "fringescan", "scan", "--config", str(config),
                             "--save", str(path)], stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        # the reconstruction is made ready (kernels compiled or loaded) before any pattern is shown
        assert "preparing the reconstruction" in proc.stderr.readline()
        assert "reconstruction ready in" in proc.stderr.readline()
        assert "scanning with the sim rig" in proc.stderr.readline()
        deadline = time.monotonic() + 60
        while not proc.stderr.readline().startswith("frame 1:"):  # two clouds reached the viewer
            assert proc.poll() is None and time.monotonic() < deadline
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=30)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped by Ctrl-C" in err
    shutdown_s = float(re.search(r"shutdown ([0-9.]+) s", err).group(1))
    assert shutdown_s < 2.0
    rows, _ = read_rrd(path)  # the file is complete and readable
    assert len(rows["/world/cloud"]) >= 2


@pytest.mark.parametrize("seed", [0, 3])
def test_config_round_trips_and_rejects_bad_values(seed):
    cfg = ScanConfig(sim=SimConfig(seed=seed, size=(200 + seed, 100), render={"noise": False}))
    back = config_from_dict(__import__("tomllib").loads(config_to_toml(cfg)))
    assert back == cfg
    with pytest.raises(ValueError, match="sim.drop_rate must be in"):
        config_from_dict({"sim": {"drop_rate": 1.5}})
    with pytest.raises(ValueError, match="backend must be one of"):
        config_from_dict({"backend": "usb"})
    with pytest.raises(ValueError, match="capture.settle_s must be a number"):
        config_from_dict({"capture": {"settle_s": "fast"}})
    with pytest.raises(ValueError, match=r"unknown camera \[cameras.middle\]"):
        config_from_dict({"cameras": {"middle": {}}})
