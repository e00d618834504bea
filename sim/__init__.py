"""The simulated rig: scenes, a GL renderer of what the cameras see, truth, and `simulate`.

``simulate(scene, out_dir, ...)`` writes ``out_dir/session`` (a `fringescan-session/1` folder, see
SESSION_FORMAT.md) and ``out_dir/truth`` (layout in `fringescan.sim.truth`).  The parts:

- `fringescan.sim.rig`: `ProjectorModel`, `SimRig` (``SimRig.default(**overrides)``, ``to_rig()``).
- `fringescan.sim.scenes`: ``make_scene("plane" | "sphere" | "head" | "moving-head", rig, seed)``.
- `fringescan.sim.render`: ``Renderer(sim_rig, scene, RenderOptions(...))`` with
  ``render_frame(index)`` (a `StereoFrame`), ``render_images(t, pattern_or_image)`` (one grab of
  both cameras), ``render_linear`` (noise-free radiance), ``truth_maps(t)`` / ``truth_depth(t)``.
- `fringescan.sim.truth`: `Truth` reads a truth folder back.
- `fringescan.sim.gl`: the process's one offscreen GL context.

Example::

    from fringescan.sim import simulate
    simulate("head", "/tmp/scan", frames=3, size=(1600, 1200), seed=1)
    # or: fringescan simulate head --out /tmp/scan --frames 3
"""
from __future__ import annotations

from pathlib import Path


def simulate(scene, out_dir, frames: int = 1, size: tuple[int, int] = (1600, 1200), seed: int = 0,
             rig=None, options=None, measured_response: bool = False, truth: bool = True,
             progress: bool = False, **rig_kw) -> Path:
    """Render ``frames`` frames of ``scene`` into ``out_dir/session`` and ``out_dir/truth``.

    scene : a scene name ("plane", "sphere", "head", "moving-head") or a scene object.
    size : camera (width, height) in pixels for the default rig.  seed : scene pose and noise seed.
    rig : a `SimRig` (default ``SimRig.default(size=size, **rig_kw)``).
    options : `RenderOptions` (default ``RenderOptions(seed=seed)``).
    measured_response : rig.json carries the projector's true response LUT (as measured).
    truth : write the truth folder.  progress : show a tqdm progress bar.
    Returns the session folder.
    """
    import dataclasses

    from fringescan.session import SessionWriter
    from fringescan.sim.render import Renderer, RenderOptions
    from fringescan.sim.rig import SimRig
    from fringescan.sim.scenes import make_scene
    from fringescan.sim.truth import write_truth_frame, write_truth_static

    if int(frames) != frames or frames < 1:
        raise ValueError(f"frames must be an integer >= 1, got {frames}")
    out = Path(out_dir)
    session_dir, truth_dir = out / "session", out / "truth"
    for d in (session_dir, truth_dir):
        if d.exists() and any(d.iterdir()):
            raise ValueError(f"{d}: exists and is not empty (choose another --out or remove it)")
    if rig is None:
        rig = SimRig.default(size=size, **rig_kw)
    elif rig_kw:
        raise ValueError(f"rig given: rig keywords {sorted(rig_kw)} cannot apply")
    name = scene if isinstance(scene, str) else type(scene).__name__
    if isinstance(scene, str):
        scene = make_scene(scene, rig, seed=seed)
    options = options if options is not None else RenderOptions(seed=seed)
    renderer = Renderer(rig, scene, options)
    p = rig.projector
    meta = {"simulated": True, "scene": name, "seed": seed, "frames": int(frames),
            "period_px": p.period_px, "period_camera_px": round(rig.camera_period_px("left"), 3),
            "gamma": p.gamma, "precompensated": p.precompensated,
            "render_options": dataclasses.asdict(options)}
    scene_doc = {"name": name, "seed": seed}
    if hasattr(scene, "plane_at"):
        n, d = scene.plane_at(0)
        scene_doc["plane"] = {"normal": n.tolist(), "offset_mm": d}
    if hasattr(scene, "sphere_at"):
        c, r = scene.sphere_at(0)
        scene_doc["sphere"] = {"centre": c.tolist(), "radius_mm": r}
    if truth:
        write_truth_static(truth_dir, rig, scene_doc)
    indices = range(int(frames))
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"simulate {name}", unit="frame")
    with renderer, SessionWriter(session_dir, rig.to_rig(measured_response=measured_response), meta) as writer:
        for i in indices:
            frame = renderer.render_frame(i)
            writer.write_frame(frame)
            if truth:
                mesh = renderer.mesh_at(float(i))
                write_truth_frame(truth_dir, i, mesh.vertices, mesh.faces, renderer.truth_maps(float(i)))
    return session_dir
