"""The truth beside a simulated session, and its reader.

Layout of ``OUT/truth`` (written by `fringescan.sim.simulate`), all in millimetres in the left
camera frame unless said otherwise::

    truth/
      sim_rig.json              the full simulated rig (`SimRig.to_json`): cameras, R, T, projector,
                                subject point
      projector.json            the projector: K (3x3, projector pixels), size [w, h], R, T
                                (X_proj = R @ X_left + T), period_px, phase0_rad, gamma,
                                precompensated, black_level, defocus_px, pixelated, levels,
                                reference_distance_mm, and "axis": {"point": centre (3,),
                                "direction": unit (3,)}: the projector's vertical axis, the line
                                through its centre along its y axis, shared by every fringe plane
      scene.json                scene name, seed, options, and analytic surface where there is one
                                ({"plane": {"normal", "offset_mm"}} with normal . X = offset, or
                                {"sphere": {"centre", "radius_mm"}})
      frames/NNNNNN/
        mesh.npz                vertices (V, 3) float64 mm, faces (F, 3) int32 (same faces in every
                                frame: vertex i is the same material point across frames)
        left_depth.npy          (H, W) float32: z of the surface in the left camera's frame at each
                                pixel centre (distorted image grid, as captured), NaN: no surface
        right_depth.npy         the same for the right camera, z in the right camera's frame
        left_phase.npy          (H, W) float32 rad: projector phase 2 pi x_proj / period_px +
                                phase0_rad of the surface point at the pixel centre, NaN where the
                                projector does not light it (shadow, outside its image)
        right_phase.npy
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from fringescan.sim.rig import ProjectorModel, SimRig, apply_rows

CAMERAS = ("left", "right")


class Truth:
    """Read a truth folder (see the module docstring).  Raises ValueError naming a missing file."""

    def __init__(self, truth_dir):
        self.path = Path(truth_dir)
        if not self.path.is_dir():
            raise ValueError(f"{self.path}: truth folder does not exist")
        self.sim_rig = SimRig.from_json(self._json("sim_rig.json"))
        self.projector = ProjectorModel.from_json(self._json("projector.json"))
        self.scene = self._json("scene.json") if (self.path / "scene.json").exists() else {}
        frames = self.path / "frames"
        self.indices = sorted(int(p.name) for p in frames.iterdir() if p.is_dir() and p.name.isdigit()) \
            if frames.is_dir() else []

    def _json(self, name: str) -> dict:
        p = self.path / name
        if not p.exists():
            raise ValueError(f"{p}: missing truth file")
        return json.loads(p.read_text())

    def _file(self, index: int, name: str) -> Path:
        p = self.path / "frames" / f"{int(index):06d}" / name
        if not p.exists():
            raise ValueError(f"{p}: missing truth file (frame {index})")
        return p

    def __len__(self) -> int:
        return len(self.indices)

    def mesh(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (V, 3) float64 mm, faces (F, 3) int32) of frame ``index``, left camera frame."""
        with np.load(self._file(index, "mesh.npz")) as z:
            return z["vertices"], z["faces"]

    def depth(self, index: int, cam: str) -> np.ndarray:
        """(H, W) float32 z mm in camera ``cam``'s frame, NaN where no surface."""
        if cam not in CAMERAS:
            raise ValueError(f"cam must be 'left' or 'right', got {cam!r}")
        return np.load(self._file(index, f"{cam}_depth.npy"))

    def phase(self, index: int, cam: str) -> np.ndarray:
        """(H, W) float32 projector phase (rad) at each pixel of camera ``cam``, NaN where unlit."""
        if cam not in CAMERAS:
            raise ValueError(f"cam must be 'left' or 'right', got {cam!r}")
        return np.load(self._file(index, f"{cam}_phase.npy"))

    def points(self, index: int, cam: str) -> np.ndarray:
        """(H, W, 3) float64 mm: the surface point at each pixel of ``cam`` in the left frame (NaN: none),
        from the depth map and the camera model."""
        from fringescan.sim.render import undistort_pixels

        depth = self.depth(index, cam).astype(np.float64)
        c = self.sim_rig.camera(cam)
        R, T = self.sim_rig.pose(cam)
        h, w = depth.shape
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        n = undistort_pixels(c, np.stack([gx.ravel(), gy.ravel()], 1))
        Xc = np.concatenate([n, np.ones((len(n), 1))], 1) * depth.reshape(-1, 1)
        return apply_rows(Xc - T, R.T).reshape(h, w, 3)


def write_truth_static(truth_dir: Path, sim_rig: SimRig, scene_doc: dict) -> None:
    """The files of a truth folder that do not change per frame."""
    truth_dir.mkdir(parents=True, exist_ok=True)
    (truth_dir / "frames").mkdir(exist_ok=True)
    (truth_dir / "sim_rig.json").write_text(json.dumps(sim_rig.to_json(), indent=2) + "\n")
    (truth_dir / "projector.json").write_text(json.dumps(sim_rig.projector.to_json(), indent=2) + "\n")
    (truth_dir / "scene.json").write_text(json.dumps(scene_doc, indent=2) + "\n")


def write_truth_frame(truth_dir: Path, index: int, vertices: np.ndarray, faces: np.ndarray,
                      maps: dict) -> None:
    """One frame's truth: mesh.npz and the per-camera depth and phase maps (see module docstring)."""
    d = truth_dir / "frames" / f"{int(index):06d}"
    d.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(d / "mesh.npz", vertices=np.asarray(vertices, np.float64),
                        faces=np.asarray(faces, np.int32))
    for cam in CAMERAS:
        np.save(d / f"{cam}_depth.npy", maps[cam]["depth"].astype(np.float32))
        np.save(d / f"{cam}_phase.npy", maps[cam]["phase"].astype(np.float32))
