"""Shared synthetic setup of the space-time tests (no tests here): a small stereo pair watching the synthetic face."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from fringescan.core.records import PointCloud
from fringescan.core.rig import CameraModel, Rig
from fringescan.sim.synthetic_face import SyntheticCamera, SyntheticFace, synthetic_frame

SIZE = (160, 120)
FOCAL_PX = 1200.0


def pair(toe_deg: float = 14.7, baseline_mm: float = 180.0):
    return SyntheticCamera.pair(size=SIZE, focal_px=FOCAL_PX, baseline_mm=baseline_mm, toe_deg=toe_deg)


def rig_for(cams) -> Rig:
    """A Rig whose right camera centre is the synthetic one (the fuser only reads the centres)."""
    k = cams["left"].K
    return Rig(CameraModel(k, np.zeros(5), SIZE), CameraModel(k, np.zeros(5), SIZE), np.eye(3),
               -cams["right"].centre)


def static_face(**kw) -> SyntheticFace:
    return SyntheticFace(yaw_deg_per_frame=0, pitch_deg_per_frame=0, shift_mm_per_frame=(0, 0, 0),
                         expression_mm=0, **kw)


def result_of(frame) -> SimpleNamespace:
    """What reconstruct_frame returns, as far as the fuser reads it: index, cloud (both maps), maps."""
    pts = np.concatenate([m.xyz[m.valid] for m in frame.maps.values()]).astype(np.float32)
    cols = np.concatenate([m.texture[m.valid] for m in frame.maps.values()])
    return SimpleNamespace(index=frame.index, cloud=PointCloud(pts, cols), maps=frame.maps)


def frames(face, cams, n, **kw):
    return [synthetic_frame(face, cams, i, **kw) for i in range(n)]
