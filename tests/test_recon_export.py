"""PLY / OBJ files and the `fringescan reconstruct` command."""
from __future__ import annotations

import numpy as np
import pytest
from fringescan.core.mesh import grid_mesh
from fringescan.core.records import PointCloud, StereoFrame, Triplet
from fringescan.export import read_ply, write_mesh_ply, write_obj, write_ply


@pytest.mark.parametrize("with_source", [False, True])
def test_ply_round_trip(tmp_path, with_source):
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 100, (1234, 3)).astype(np.float32)
    col = rng.integers(0, 256, (1234, 3)).astype(np.uint8)
    src = rng.integers(0, 3, 1234).astype(np.uint8) if with_source else None
    path = tmp_path / "c.ply"
    write_ply(path, PointCloud(pts, col, src))
    head = path.read_bytes()[:400]
    assert b"format binary_little_endian 1.0" in head and b"property float x" in head
    assert b"property uchar red" in head
    back = read_ply(path)
    assert np.array_equal(back.points, pts) and np.array_equal(back.colors, col)
    assert (back.source is None) == (src is None)
    if src is not None:
        assert np.array_equal(back.source, src)
    write_ply(tmp_path / "e.ply", PointCloud.empty())
    assert len(read_ply(tmp_path / "e.ply")) == 0


def test_read_ply_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"hello")
    with pytest.raises(ValueError, match="bad.ply: not a PLY"):
        read_ply(bad)
    good = tmp_path / "g.ply"
    write_ply(good, PointCloud(np.ones((10, 3), np.float32), np.ones((10, 3), np.uint8)))
    cut = tmp_path / "cut.ply"
    cut.write_bytes(good.read_bytes()[:-20])
    with pytest.raises(ValueError, match="cut.ply: PLY file truncated"):
        read_ply(cut)
    asc = tmp_path / "a.ply"
    asc.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n1 2 3\n4 5 6\n")
    c = read_ply(asc)
    assert np.allclose(c.points, [[1, 2, 3], [4, 5, 6]]) and np.all(c.colors == 255)


def test_mesh_files(tmp_path):
    h, w = 20, 30
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    xyz = np.stack([xx, yy, 600 + 0.1 * xx], -1)
    tex = np.zeros((h, w, 3), np.uint8)
    tex[..., 1] = 200
    m = grid_mesh(xyz, np.ones((h, w), bool), tex)
    write_mesh_ply(tmp_path / "m.ply", m)
    data = (tmp_path / "m.ply").read_bytes()
    assert b"element face %d" % len(m.faces) in data
    n_v = len(m.vertices)
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    assert len(data) - header_end == n_v * 15 + len(m.faces) * 13
    assert np.array_equal(read_ply(tmp_path / "m.ply").points, m.vertices)
    write_obj(tmp_path / "m.obj", m, tex)
    obj = (tmp_path / "m.obj").read_text().splitlines()
    assert obj[0] == "mtllib m.mtl"
    assert sum(1 for s in obj if s.startswith("v ")) == n_v
    assert sum(1 for s in obj if s.startswith("vt ")) == n_v
    assert sum(1 for s in obj if s.startswith("f ")) == len(m.faces)
    assert "map_Kd m.png" in (tmp_path / "m.mtl").read_text()
    import cv2
    assert cv2.imread(str(tmp_path / "m.png")).shape == (h, w, 3)
    with pytest.raises(ValueError, match="texture"):
        write_obj(tmp_path / "x.obj", m, np.zeros((4, 4), np.uint8))


def test_reconstruct_command(tmp_path, capsys, caplog):
    pytest.importorskip("fringescan.sim")
    from fringescan.cli import main
    from fringescan.session import SessionReader, SessionWriter
    from fringescan.sim import simulate
    from fringescan.sim.render import RenderOptions
    from fringescan.sim.rig import SimRig

    rig = SimRig.default(size=(320, 240))
    src = simulate("sphere", tmp_path / "sim", frames=1, seed=5, rig=rig, options=RenderOptions(seed=5),
                   progress=False)
    reader = SessionReader(src)
    frame = reader.read_frame(0)
    # a session with the simulated frame and a black one after it
    black = np.zeros_like(frame.left.pos)
    sess = tmp_path / "session"
    with SessionWriter(sess, reader.rig, reader.meta) as wr:
        wr.write_frame(frame)
        wr.write_frame(StereoFrame(1, Triplet(black, black, black), Triplet(black, black, black)))
    out = tmp_path / "out"
    assert main(["reconstruct", str(sess), "--out", str(out), "--mesh"]) == 0
    text = capsys.readouterr()
    assert "frame 000000:" in text.out and "sparse" in text.out and "dense" in text.out
    c0, c1 = read_ply(out / "cloud_000000.ply"), read_ply(out / "cloud_000001.ply")
    assert len(c0) > 5000 and len(c1) == 0
    assert any("000001" in r.getMessage() for r in caplog.records if r.levelname == "WARNING")
    for name in ("mesh_000000.ply", "mesh_000000.obj", "mesh_000000.mtl", "mesh_000000.png"):
        assert (out / name).exists()
    # points of the sphere are about 80 mm from its centre
    r = np.linalg.norm(c0.points - np.median(c0.points, axis=0), axis=1)
    assert r.max() < 120
    # bad arguments are clear errors
    assert main(["reconstruct", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert main(["reconstruct", str(sess), "--out", str(out), "--temporal", "0"]) == 2
    assert "--temporal must be >= 1" in capsys.readouterr().err


def test_stereo_mesh_adds_what_only_the_right_camera_saw():
    from fringescan.core.mesh import stereo_mesh

    h, w = 20, 30
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    xyz = np.stack([xx, yy, 600 + 0.1 * xx], -1)
    left_valid = xx < 20                      # the left map misses the right third
    right_only = xx >= 20                     # which the right camera saw
    tl = np.full((h, w, 3), 50, np.uint8)
    tr = np.full((h, w, 3), 150, np.uint8)
    alone = grid_mesh(xyz, left_valid, tl)
    mesh, tex = stereo_mesh(xyz, left_valid, tl, xyz, right_only, tr)
    assert tex.shape == (h, 2 * w, 3)
    # the right part is there, grown by a pixel so that the two parts meet (no gap at x = 19..20)
    assert len(mesh.faces) > len(alone.faces) + 2 * (h - 1) * (w - 21)
    verts_x = mesh.vertices[len(alone.vertices):, 0]
    assert verts_x.min() == 19 and verts_x.max() == w - 1
    # left vertices sample the left half of the texture, right ones the right half
    assert np.all(mesh.uv[:len(alone.vertices), 0] < 0.5) and np.all(mesh.uv[len(alone.vertices):, 0] > 0.5)
    px = np.clip((mesh.uv[:, 0] * 2 * w).astype(int), 0, 2 * w - 1)
    assert np.all(tex[0, px[:len(alone.vertices)], 0] == 50) and np.all(tex[0, px[len(alone.vertices):], 0] == 150)
    # with nothing right-only it is the left mesh
    same, t2 = stereo_mesh(xyz, left_valid, tl, xyz, np.zeros((h, w), bool), tr)
    assert len(same.faces) == len(alone.faces) and t2.shape == tl.shape
