"""`fringescan reconstruct` on a session with one corrupt image: that frame is named, the rest go on."""
import subprocess
import sys

from fringescan.export import read_ply
from fringescan.sim import simulate


def test_corrupt_frame_is_reported_and_the_others_reconstructed(tmp_path):
    simulate("sphere", tmp_path / "sim", frames=3, size=(320, 240), seed=3)
    bad = tmp_path / "sim" / "session" / "frames" / "000001" / "right_white.png"
    bad.write_bytes(bad.read_bytes()[:2000])
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "fringescan", "reconstruct", str(tmp_path / "sim" / "session"),
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr
    assert "000001/right_white.png: truncated PNG" in r.stderr
    assert len(read_ply(out / "cloud_000001.ply")) == 0
    assert len(read_ply(out / "cloud_000000.ply")) > 1000 and len(read_ply(out / "cloud_000002.ply")) > 1000
